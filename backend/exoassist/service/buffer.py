"""The samples of one run, kept in a bounded ring for late joiners and slow clients.

A :class:`RunBuffer` belongs to one run of one session.  Rows arrive in order (sample index
k = 0, 1, ... of the run); the last ``capacity`` rows are kept.  Readers keep their own
cursor (the next k they need), so one slow reader never holds up the others and no
per-reader queue grows: a reader whose cursor fell off the start of the ring has lost
samples and is told so (:class:`FellBehind`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..sim.columns import COLUMNS

FloatArray = NDArray[np.float64]
NCOL = len(COLUMNS)


class FellBehind(Exception):
    """A reader asked for samples that have already left the ring."""


class RunBuffer:
    """Rows k in [start, end) of run ``run`` (at most ``capacity`` of them)."""

    def __init__(self, run: int, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be positive")
        self.run = run
        self.capacity = capacity
        self._data = np.empty((min(capacity, 1024), NCOL))
        self.end = 0  # k of the next row to arrive
        self.closed = False  # no more rows will come (the run ended)

    @property
    def start(self) -> int:
        """Smallest k still held."""
        return max(0, self.end - self.capacity)

    def __len__(self) -> int:
        return self.end - self.start

    def append(self, rows: FloatArray) -> None:
        """Add rows k = end, end + 1, ...; oldest rows beyond capacity are dropped."""
        n = rows.shape[0]
        if n == 0:
            return
        if rows.ndim != 2 or rows.shape[1] != NCOL:
            raise ValueError(f"rows must have shape (n, {NCOL}), got {rows.shape}")
        if n > self.capacity:
            self.end += n - self.capacity
            rows = rows[-self.capacity:]
            n = self.capacity
        self._grow(min(self.capacity, len(self) + n))
        cap = self._data.shape[0]
        pos = self.end % cap
        first = min(n, cap - pos)
        self._data[pos:pos + first] = rows[:first]
        if first < n:
            self._data[: n - first] = rows[first:]
        self.end += n

    def _grow(self, need: int) -> None:
        cap = self._data.shape[0]
        if need <= cap:
            return
        new_cap = min(self.capacity, max(need, 2 * cap))
        keep = self.read(self.start, self.end)
        self._data = np.empty((new_cap, NCOL))
        self._data[np.arange(self.start, self.end) % new_cap] = keep

    def read(self, k_from: int, k_to: int) -> FloatArray:
        """Copy of rows [k_from, k_to); FellBehind if k_from < start."""
        if k_from < self.start:
            raise FellBehind(f"samples from k = {k_from} are gone (the buffer holds k >= {self.start})")
        k_to = min(k_to, self.end)
        n = max(0, k_to - k_from)
        cap = self._data.shape[0]
        if n == 0:
            return np.empty((0, NCOL))
        idx = (np.arange(k_from, k_to) % cap)
        return self._data[idx].copy()

    def all(self) -> FloatArray:
        return self.read(self.start, self.end)
