"""Observer-parameter events for the session log, so that replay reproduces a session bit-exact.

Two entries, appended by the loop to the command audit (:attr:`CommandInbox.audit`, logged on the MCAP
``/operator`` channel by :class:`~anklebot_hil.io.mcap_log.McapLogger`; the logger also copies the first
``observers_in_force`` into an MCAP metadata record ``observers``):

* ``observers_in_force``: a new observer set took effect (``start_experiment``), with every observer's
  ``describe()``; args ``{"cycle", "observers"}``.
* ``observer_param_applied``: a ``set_observer_param`` change took effect, i.e. the first cycle whose
  ``update`` used it (the gains are computed off the loop, so this is later than the command's reply);
  args ``{"cycle", "observer", "param", "field", "value"}``.

Rare events (never per cycle): building the dicts on the loop thread is acceptable here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

IN_FORCE = "observers_in_force"
APPLIED = "observer_param_applied"
AuditEntry = tuple[float | None, str, dict[str, Any], dict[str, Any]]


def in_force_entry(t_s: float, cycle: int, observers: Sequence[Any]) -> AuditEntry:
    args = {"cycle": cycle, "observers": [o.describe() for o in observers]}
    return t_s, IN_FORCE, args, {"ok": True, "message": f"observer set in force from cycle {cycle}"}


def applied_entry(t_s: float, cycle: int, observer: str, param: str, field: str, value: float) -> AuditEntry:
    args = {"cycle": cycle, "observer": observer, "param": param, "field": field, "value": float(value)}
    return t_s, APPLIED, args, {"ok": True, "message": f"{observer}.{param} = {value:g} from cycle {cycle}"}
