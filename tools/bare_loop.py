"""A bare sleep-and-spin loop at a fixed rate, timed like the runtime loop (absolute deadlines,
sleep then spin, missed periods skipped and counted): the host's floor for tools/bench_loop.

    python3 tools/bare_loop.py RATE_HZ DURATION_S SPIN_US [--realtime]

Prints one JSON line: cycles, missed, missed_fraction, lateness p50/p99/max [us], cpu_percent."""
from __future__ import annotations

import json
import os
import resource
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from plant_emulator.realtime import realtime, sleep_until  # noqa: E402


def main() -> int:
    rate, duration, spin_us = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    if "--realtime" in sys.argv[4:]:
        realtime(50, None, lock=True)
    period = round(1e9 / rate)
    spin = round(spin_us * 1e3)
    mono = time.monotonic_ns
    lat = []
    missed = 0
    t0 = mono() + period
    k = 0
    n = int(duration * rate)
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.monotonic()
    while k < n:
        deadline = t0 + k * period
        sleep_until(deadline, spin)
        late = mono() - deadline
        if late >= period:
            skip = late // period
            missed += skip
            k += skip
            late -= skip * period
        lat.append(late)
        k += 1
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    wall = time.monotonic() - w0
    lat.sort()
    q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] // 1000  # noqa: E731
    cpu = (c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime) / wall
    print(json.dumps({"cycles": len(lat), "missed": missed, "missed_fraction": missed / max(1, len(lat) + missed),
                      "lateness_us": {"p50": q(0.5), "p99": q(0.99), "max": lat[-1] // 1000},
                      "cpu_percent": 100 * cpu}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
