"""The loop's microsecond histograms: one implementation, in the loop kernel
(:class:`plant_emulator.realtime.Histogram`), shared with the emulator."""
from __future__ import annotations

from plant_emulator.realtime import Histogram

BINS = Histogram.BINS

__all__ = ["BINS", "Histogram"]
