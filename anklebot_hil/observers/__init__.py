"""Disturbance observers (paper Section 2.4): GMO, KF (sinusoidal model), KF-M, and the SAKF (ours).

Which observers exist, on which nominal models, in which order, with which tunable parameters: the
observer catalog (:mod:`anklebot_hil.observers.catalog`, one declaration per observer); the bank
(:mod:`anklebot_hil.observers.bank`) builds and steps them. :func:`default_observers` is the full set
of the catalog in force.
"""

from __future__ import annotations

from collections.abc import Sequence

from anklebot_hil.core.model import active_model
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import Profile
from anklebot_hil.observers import bank
from anklebot_hil.observers.bank import ObserverSet, all_active_models
from anklebot_hil.observers.base import (
    INPUT_FIELDS,
    TRAJECTORY_FIELDS,
    KnownTorqueObserver,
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
    "KnownTorqueObserver",
    "TRAJECTORY_FIELDS",
    "Observer",
    "ObserverParams",
    "ObserverSet",
    "all_active_models",
    "bank",
    "default_observers",
    "disturbance_companion",
    "kf_momentum_matrices",
    "kf_sine_matrices",
    "run_offline",
    "set_user_mode",
    "steady_state_gain",
]


def __getattr__(name: str) -> object:
    """``ESTIMATE_COLUMNS``: the bank's record columns, in its order, at the time of the lookup."""
    if name == "ESTIMATE_COLUMNS":
        return bank.columns()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def default_observers(
    profile: Profile,
    user_id: int | str,
    mode: Mode,
    omegas: Sequence[float],
    ts: float,
    params: ObserverParams | None = None,
) -> ObserverSet:
    """Every observer of the catalog in force (:func:`bank.build`): by default GMO, KF, KF-M on the
    interaction model, then on the active model of ``user_id`` in ``mode``, then the SAKF on both."""
    return bank.build(profile, user_id, mode, omegas, ts, params)


def set_user_mode(observers: Sequence[Observer], profile: Profile, user_id: int | str, mode: Mode) -> None:
    """Switch the active-model observers (and the user-following ones, the SAKF) to ``user_id`` in
    ``mode`` (the other interaction ones are unchanged).

    Call it before the observers' :meth:`~Observer.update` of the first cycle in the new mode, and
    record ``user`` and ``mode`` of that cycle: together with the inputs they replay the run.
    """
    m_act = active_model(profile, user_id, Mode(mode))
    for obs in observers:
        if obs.kind == "active" or obs.follows_user_model:
            obs.set_model(m_act)
