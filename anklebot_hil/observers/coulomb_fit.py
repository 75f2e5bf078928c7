"""Online Coulomb level from the passive lumped model, instrumented by the reference (SAKF, issue #14).

Why: the friction in the emulator (and on a robot) differs from the profile's Eq. 4 level (15 % on
the emulator), and every sliding sample carries that error into an observer's estimate as
``dtau_c sgn(dtheta)``. Under a *passive* model the patient is relaxed (``tau_a`` ~ effort noise), so
the lumped Eq. 3 with Eq. 4's sliding friction is a linear regression::

    tau_r - G(theta) - I_hr theta'' = B dtheta + K theta + c + tau_c sgn(dtheta)   (sliding samples)

with ``B`` the lumped damping plus ``tau_v``, ``c`` a gravity/offset error. Ordinary least squares
is biased here: the effort noise moves the joint through the closed loop, so it correlates with the
regressors (measured on the emulator: ``B`` came out negative). The instruments are the daemon's
own reference ``[dtheta_ref, theta_ref, 1, sgn(dtheta_ref)]`` (Eq. 2): they drive the motion and
are independent of the patient. ``I_hr`` stays nominal (a sine reference's ``theta_ref''`` is
collinear with ``theta_ref``). Samples in the stick band and for ``guard_s`` after it are left out
(Eq. 4's breakaway friction is not ``tau_c``), and every ``decimation``-th sample is used.

Measured (study seeds 0 and 7, batch over Exp 1's 20 s passive segment, six users each): Coulomb
error RMS 0.12-0.16 N m against the emulator's truth; the innovation LMS it replaces was 0.40 N m
(seed 7), often of the wrong sign, because the innovation also carries the foot-damping mismatch.
"""

from __future__ import annotations

import math

import numpy as np

#: use every n-th eligible sample (the moments need no more; saves the hot path)
DECIMATION = 8
#: samples this long after the stick band are left out (Karnopp breakaway, velocity filter transient)
GUARD_S = 0.025
#: the estimate is used once this much sliding data (s) is in the moments
MIN_DATA_S = 2.0
#: solve the 4x4 system every this many accepted samples (~0.25 s at 2 kHz)
SOLVE_EVERY = 64


class CoulombFit:
    """``step(...)`` once per cycle under a passive model; :attr:`tau_c` is the latest estimate or None.

    Exponentially weighted instrumental-variable moments with memory ``memory_s`` (seconds of
    sliding data), updated in blocks: each accepted sample is one row store into a preallocated
    block; every :data:`SOLVE_EVERY` samples the block's moments ``Z'X``, ``Z'y`` are added (older
    blocks decayed by ``(1 - a)^SOLVE_EVERY``, ``a = DECIMATION ts / memory_s``) and the 4x4 system
    is solved (one small ``numpy.linalg.solve``).
    """

    __slots__ = (
        "ts",
        "memory_s",
        "inertia",
        "gravity_mgx",
        "_a",
        "_decay",
        "_guard",
        "_min_n",
        "_m",
        "_b",
        "_mb",
        "_bb",
        "_block",
        "_v_prev",
        "_since",
        "_k",
        "_i",
        "_n",
        "tau_c",
    )

    def __init__(self, ts: float, memory_s: float, inertia: float, gravity_mgx: float) -> None:
        self.ts = ts
        self.memory_s = memory_s
        self.inertia = inertia
        self.gravity_mgx = gravity_mgx
        self._a = min(1.0, DECIMATION * ts / memory_s) if memory_s > 0.0 else 0.0
        self._decay = (1.0 - self._a) ** SOLVE_EVERY
        self._guard = max(1, round(GUARD_S / ts))
        self._min_n = max(SOLVE_EVERY, round(MIN_DATA_S / (DECIMATION * ts)))
        self._m = np.zeros((4, 4))
        self._b = np.zeros(4)
        self._mb = np.zeros((4, 4))
        self._bb = np.zeros(4)
        # one row per accepted sample: instruments z (4), regressors x (4), y
        self._block = np.zeros((SOLVE_EVERY, 9))
        self.reset()

    @property
    def key(self) -> tuple[float, float, float]:
        """What the moments depend on: ``(inertia, gravity_mgx, memory_s)``."""
        return (self.inertia, self.gravity_mgx, self.memory_s)

    def reset(self) -> None:
        """Forget the moments and the estimate."""
        self._m[:] = 0.0
        self._b[:] = 0.0
        self._v_prev = 0.0
        self._since = 0
        self._k = 0
        self._i = 0
        self._n = 0
        self.tau_c: float | None = None

    def step(self, theta: float, dtheta: float, tau_r: float, ref: float, dref: float, stuck: bool) -> None:
        """One cycle's sample (rad, rad/s, N m; the reference in rad, rad/s)."""
        acc = (dtheta - self._v_prev) / self.ts
        self._v_prev = dtheta
        if stuck:
            self._since = 0
            return
        self._since += 1
        if self._since <= self._guard:
            return
        self._k += 1
        if self._k < DECIMATION:
            return
        self._k = 0
        y = tau_r - self.gravity_mgx * math.cos(theta) - self.inertia * acc
        sz = 1.0 if dref > 0.0 else -1.0 if dref < 0.0 else 0.0
        self._block[self._i] = (dref, ref, 1.0, sz, dtheta, theta, 1.0, 1.0 if dtheta > 0.0 else -1.0, y)
        self._i += 1
        if self._i == SOLVE_EVERY:
            self._i = 0
            self._absorb()

    def _absorb(self) -> None:
        """Add the full block to the moments and solve (every SOLVE_EVERY accepted samples)."""
        blk = self._block
        z = blk[:, :4]
        np.matmul(z.T, blk[:, 4:8], out=self._mb)
        np.matmul(z.T, blk[:, 8], out=self._bb)
        a, d = self._a, self._decay
        self._m *= d
        self._mb *= a
        self._m += self._mb
        self._b *= d
        self._bb *= a
        self._b += self._bb
        self._n += SOLVE_EVERY
        if self._n < self._min_n:
            return
        try:
            w = np.linalg.solve(self._m, self._b)
        except np.linalg.LinAlgError:  # the reference has not excited it (e.g. held still)
            return
        tc = float(w[3])
        if math.isfinite(tc):
            self.tau_c = tc
