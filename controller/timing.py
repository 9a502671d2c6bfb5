"""Fixed-bin microsecond histograms for the loop's lateness and compute time: O(1) per cycle,
no allocation, percentiles on demand."""
from __future__ import annotations

import numpy as np

BINS = 20000  #: 1 us bins up to 20 ms; the last bin collects everything above


class Histogram:
    """Counts of integer microseconds."""

    def __init__(self, bins: int = BINS):
        self.counts = np.zeros(bins, dtype=np.int64)
        self._top = bins - 1
        self.n = 0
        self.max_us = 0

    def add_ns(self, ns: int) -> None:
        us = ns // 1000 if ns > 0 else 0
        if us > self.max_us:
            self.max_us = us
        self.counts[us if us < self._top else self._top] += 1
        self.n += 1

    def percentile(self, p: float) -> float | None:
        """The ``p``-th percentile [us] (bin value), None when empty."""
        if self.n == 0:
            return None
        c = np.cumsum(self.counts)
        return float(np.searchsorted(c, p / 100.0 * self.n, side="left"))

    def summary(self) -> dict:
        return {"p50": self.percentile(50), "p99": self.percentile(99), "p999": self.percentile(99.9),
                "max": float(self.max_us) if self.n else None}
