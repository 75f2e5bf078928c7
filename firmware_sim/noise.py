"""Seeded noise sources with a plain-float per-sample cost (block-drawn from a numpy Generator)."""

from __future__ import annotations

import math

import numpy as np


def child_rngs(seed: int | None, n: int) -> list[np.random.Generator]:
    """``n`` independent Generators from one seed (``SeedSequence.spawn``), one per consumer, so that
    adding draws in one consumer never changes another's stream."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]


class Gauss:
    """Standard-normal samples drawn in blocks; ``next()`` costs a list index, not a numpy call.
    ``uniform=True``: uniform samples on [0, 1) instead."""

    __slots__ = ("_rng", "_buf", "_i", "_n", "_uniform")

    def __init__(self, rng: np.random.Generator, block: int = 4096, uniform: bool = False) -> None:
        self._rng = rng
        self._n = block
        self._buf: list[float] = []
        self._i = block
        self._uniform = uniform

    def next(self) -> float:
        i = self._i
        if i >= self._n:
            rng = self._rng
            self._buf = (rng.random(self._n) if self._uniform else rng.standard_normal(self._n)).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]


class LowPassNoise:
    """First-order low-pass filtered white noise with steady-state standard deviation ``sigma``.

    ``y[k] = a y[k-1] + (1 - a) x[k]``, ``a = exp(-2 pi fc dt)``; the white input is scaled by
    ``sqrt((1 + a) / (1 - a))`` so that ``std(y) = sigma``.
    """

    __slots__ = ("_g", "_a", "_b", "_y")

    def __init__(self, rng: np.random.Generator, sigma: float, cutoff_hz: float, dt: float) -> None:
        self._g = Gauss(rng)
        a = math.exp(-2.0 * math.pi * cutoff_hz * dt)
        self._a = a
        self._b = (1.0 - a) * sigma * math.sqrt((1.0 + a) / (1.0 - a)) if a < 1.0 else 0.0
        self._y = 0.0

    def next(self) -> float:
        self._y = self._a * self._y + self._b * self._g.next()
        return self._y
