"""Robot-side inertia from the perturbation record (design notes' robot equation). Pure numpy/scipy.

``I_r th'' + c_v th' + tau_c sgn(th') = tau_r + tau_int`` while sliding (``c_v = B_r + tau_v``), with
``tau_r`` from the motor current and ``tau_int`` from the AFO load cell. Least squares over the sliding
samples for ``(I_r, c_v, tau_c)``; derivatives by Savitzky-Golay, the torques smoothed by the same
filter so both sides see the same linear filtering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from anklebot_hil.identification.frf import FitFailed


@dataclass(frozen=True)
class RobotSide:
    inertia: float
    viscous_total: float
    coulomb: float
    n_samples: int


def robot_side_ls(
    theta: np.ndarray,
    tau_r: np.ndarray,
    tau_int: np.ndarray,
    fs: float,
    window: int = 15,
    min_speed: float = 0.3,
) -> RobotSide:
    dt = 1.0 / fs
    v = savgol_filter(theta, window, 3, deriv=1, delta=dt)
    a = savgol_filter(theta, window, 3, deriv=2, delta=dt)
    tau = savgol_filter(tau_r + tau_int, window, 3)
    sel = np.abs(v) > min_speed
    sel[:window] = sel[-window:] = False
    n = int(sel.sum())
    if n < 1000:
        raise FitFailed(f"too few sliding samples ({n} < 1000) for the robot-side fit")
    m = np.column_stack([a[sel], v[sel], np.sign(v[sel])])
    (i_r, c_v, t_c), *_ = np.linalg.lstsq(m, tau[sel], rcond=None)
    if i_r <= 0:
        raise FitFailed(f"non-physical robot inertia {i_r:.4g}")
    return RobotSide(float(i_r), float(c_v), float(t_c), n)
