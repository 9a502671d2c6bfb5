"""Real-time treatment for a loop process (SCHED_FIFO, CPU pinning, locked memory) and the
sleep-then-spin wait: kept under this name for callers; both live in the loop kernel,
:mod:`plant_emulator.loop`."""
from __future__ import annotations

from .loop import realtime, sleep_until

__all__ = ["realtime", "sleep_until"]
