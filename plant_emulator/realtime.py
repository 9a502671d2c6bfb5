"""Real-time treatment for a loop process: SCHED_FIFO, CPU pinning, locked memory.

Kept apart from the FE code so the runtime controller can use it without importing the model.
"""
from __future__ import annotations


def realtime(priority: int | None = 50, cpu: int | None = None, lock: bool = True) -> dict:
    """Ask for real-time treatment: SCHED_FIFO at ``priority`` (None: leave the policy),
    pinning to ``cpu`` and locked memory. Each is tried on its own and reported as granted
    (True) or why not."""
    import ctypes
    import os

    got: dict = {}
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got["sched_fifo"] = priority
        except (OSError, AttributeError) as exc:
            got["sched_fifo"] = f"refused: {exc}"
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except (OSError, ValueError) as exc:
            got["cpu"] = f"refused: {exc}"
    if lock:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            MCL_CURRENT, MCL_FUTURE = 1, 2
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            got["mlockall"] = True
        except (OSError, AttributeError) as exc:
            got["mlockall"] = f"refused: {exc}"
    return got


def sleep_until(deadline_ns: int, spin_ns: int) -> None:
    """Wait for the monotonic clock to reach ``deadline_ns``: sleep until ``spin_ns`` before it
    (the kernel's wake-up is late by tens of microseconds), then spin the rest."""
    import time

    now = time.monotonic_ns()
    if deadline_ns - now > spin_ns:
        time.sleep((deadline_ns - now - spin_ns) * 1e-9)
    while time.monotonic_ns() < deadline_ns:
        pass
