"""Disturbance observers (paper Section 2.4): GMO, KF (sinusoidal model) and KF-M.

The default set (:func:`default_observers`) runs the three algorithms on the two nominal models
(interaction and active, design notes "Observers"), in the order of the record's estimate columns.
"""

from __future__ import annotations

from collections.abc import Sequence

from anklebot_hil.core.model import NominalModel, active_model, interaction_model
from anklebot_hil.core.record import ESTIMATE_FIELDS
from anklebot_hil.device.profile import Mode, Profile
from anklebot_hil.observers.base import (
    INPUT_FIELDS,
    Observer,
    ObserverParams,
    run_offline,
    steady_state_gain,
)
from anklebot_hil.observers.gmo import GMO
from anklebot_hil.observers.kf_momentum import KFMomentum, kf_momentum_matrices
from anklebot_hil.observers.kf_sine import KFSine, disturbance_companion, kf_sine_matrices

__all__ = [
    "ESTIMATE_COLUMNS",
    "GMO",
    "INPUT_FIELDS",
    "KFMomentum",
    "KFSine",
    "Observer",
    "ObserverParams",
    "all_active_models",
    "default_observers",
    "disturbance_companion",
    "kf_momentum_matrices",
    "kf_sine_matrices",
    "run_offline",
    "set_user_mode",
    "steady_state_gain",
]

#: Record columns filled by :func:`default_observers`, in its order (see ``record.ESTIMATE_FIELDS``).
ESTIMATE_COLUMNS: tuple[str, ...] = ESTIMATE_FIELDS


def all_active_models(profile: Profile) -> dict[tuple[str, Mode], NominalModel]:
    """The active model of every user and mode of ``profile`` (to precompute for cheap switching)."""
    return {(uid, mode): active_model(profile, uid, mode) for uid in profile.users for mode in Mode}


def default_observers(
    profile: Profile,
    user_id: int | str,
    mode: Mode,
    omegas: Sequence[float],
    ts: float,
    params: ObserverParams | None = None,
) -> list[Observer]:
    """GMO, KF, KF-M on the interaction model, then on the active model of ``user_id`` in ``mode``.

    The order matches :data:`ESTIMATE_COLUMNS`. ``omegas`` are the trajectory's angular frequencies
    (rad/s, ``2 pi f_n`` of Table 1) for the KF's disturbance model. The active observers
    precompute every user's and mode's model, so :func:`set_user_mode` is cheap at run time.
    Construction costs a DARE per model (tens of ms in all): build the set before the loop starts.
    """
    params = params if params is not None else ObserverParams()
    m_int = interaction_model(profile)
    actives = all_active_models(profile)
    m_act = active_model(profile, user_id, Mode(mode))
    extra = list(actives.values())
    return [
        GMO(m_int, params, ts),
        KFSine(m_int, params, ts, omegas),
        KFMomentum(m_int, params, ts),
        GMO(m_act, params, ts, models=extra),
        KFSine(m_act, params, ts, omegas, models=extra),
        KFMomentum(m_act, params, ts, models=extra),
    ]


def set_user_mode(observers: Sequence[Observer], profile: Profile, user_id: int | str, mode: Mode) -> None:
    """Switch the active-model observers to ``user_id`` in ``mode`` (interaction ones are unchanged).

    Call it before the observers' :meth:`~Observer.update` of the first cycle in the new mode, and
    record ``user`` and ``mode`` of that cycle: together with the inputs they replay the run.
    """
    m_act = active_model(profile, user_id, Mode(mode))
    for obs in observers:
        if obs.kind == "active":
            obs.set_model(m_act)
