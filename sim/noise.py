"""Noise for compiled kernels: a buffer of draws from one rng, consumed in order.

A kernel cannot hold a numpy Generator, so its caller draws ahead: the
kernel reads ``buf[cursor[0]]`` and advances ``cursor[0]``; between kernel
calls ``ensure(n)`` keeps at least n unread values. Draws are appended in the
rng's own order, and numpy's Generator gives the same values whether drawn
one by one or in blocks of any size, so the kernel sees exactly the stream
the Python reference (sim.wind._NoiseStream, sim.sensors.SensorSuite) draws.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

BLOCK = 4096  # values drawn at the first refill at least
# Each refill draws twice the one before, up to MAX_BLOCK (512 KiB): a refill is one return of a compiled
# loop to Python, which costs far more than its draws, so a long run refills rarely and a short one draws
# little ahead.
MAX_BLOCK = 1 << 16


class NoiseBuffer:
    """``buf`` (float64) and ``cursor`` (int64 (1,)): the kernel's view of one noise stream."""

    __slots__ = ("rng", "kind", "buf", "cursor", "block")

    def __init__(self, rng: np.random.Generator, kind: Literal["normal", "uniform"]) -> None:
        if kind not in ("normal", "uniform"):
            raise ValueError(f"noise kind must be 'normal' or 'uniform', got {kind!r}")
        self.rng, self.kind = rng, kind
        self.buf = np.zeros(0)
        self.cursor = np.zeros(1, dtype=np.int64)
        self.block = BLOCK  # the next refill's size at least

    def _draw(self, n: int) -> np.ndarray:
        return self.rng.standard_normal(n) if self.kind == "normal" else self.rng.uniform(-1.0, 1.0, n)

    def ensure(self, n: int) -> None:
        """At least ``n`` unread values in ``buf`` from ``cursor[0]`` on (drops the read ones)."""
        c = int(self.cursor[0])
        left = self.buf.shape[0] - c
        if left >= n:
            return
        self.buf = np.concatenate((self.buf[c:], self._draw(max(self.block, n - left))))
        self.cursor[0] = 0
        self.block = min(2 * self.block, MAX_BLOCK)
