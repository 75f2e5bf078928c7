"""Pickling of frozen dataclasses that the optional mypyc build compiles (anklebot_hil/hot_path.py).

A compiled frozen dataclass cannot be restored attribute by attribute (``copy``/``pickle`` would call
its ``__setattr__``, which a frozen class refuses), so those classes define
``__reduce__ = ...`` through :func:`reduce_by_constructor`: rebuilt by calling the class with every
field in order, in both builds (a pickle made by one build loads in the other).
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any


def reduce_by_constructor(obj: Any) -> tuple[type, tuple[Any, ...]]:
    """``(type(obj), (field_1, field_2, ...))``: ``__reduce__`` for a frozen dataclass whose every field
    is an ``__init__`` argument."""
    return type(obj), tuple(getattr(obj, f.name) for f in fields(obj))
