"""The closed loop with nothing in it: a bare device and a bare controller in two processes over a
pty, timed like ``piezohil emulate`` and ``piezohil control`` but with no protocol, no model and no
law. The floor of a two-process loop over a pty on this host, for tools/bench_loop.

    python3 tools/bare_pty_loop.py RATE_HZ DURATION_S SPIN_US [--realtime]

The device (this process) keeps absolute deadlines with the emulator's timer (timer slack 1 us,
sleep then spin at most a tenth of a period, a step a whole period late skips), and at each step
reads what came (non-blocking) and then writes a 40-byte sample that carries its step index. The
controller (a child process) blocks until bytes come, and answers the newest sample it read with
a 30-byte setpoint; a sample read together with a newer one was superseded (the closed loop's
"missed"). Prints one JSON line: the device's missed steps, the controller's superseded samples
(and their fraction of the samples it read), the share of device steps without a setpoint since
the step before (the amplifier's view), lateness p50/p99 [us] and each process's CPU share [%].
"""
from __future__ import annotations

import json
import os
import pty
import resource
import select
import struct
import sys
import time
import tty

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from plant_emulator.realtime import MAX_SLEEP, MonotonicClock, Rate, realtime, timer_slack  # noqa: E402

SAMPLE = 40  #: bytes of a 4-channel sample frame, about what the serial codec sends
SETPOINT = 30

MAX_SPIN_FRACTION = 0.1  # as plant_emulator.emulator


def controller(fd: int, rt: bool, out_fd: int) -> None:
    """Answer the newest sample of each read with a setpoint until the device hangs up."""
    if rt:
        realtime(50, None, lock=True)
    reads = superseded = samples = 0
    buf = b""
    reply = b"\x01" * (SETPOINT - 1) + b"\x00"
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.monotonic()
    while True:
        select.select((fd,), (), ())
        try:
            data = os.read(fd, 65536)
        except OSError:
            break
        if not data:
            break
        buf += data
        n = len(buf) // SAMPLE
        if n == 0:
            continue
        buf = buf[n * SAMPLE:]
        reads += 1
        samples += n
        superseded += n - 1
        try:
            os.write(fd, reply)
        except BlockingIOError:
            pass
        except OSError:
            break
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    wall = time.monotonic() - w0
    cpu = (c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime) / wall
    os.write(out_fd, json.dumps({"reads": reads, "samples": samples, "superseded": superseded,
                                 "cpu_percent": 100 * cpu}).encode())


def main() -> int:
    rate, duration, spin_us = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    rt = "--realtime" in sys.argv[4:]
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    r_out, w_out = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(master)
        os.close(r_out)
        try:
            controller(slave, rt, w_out)
        finally:
            os._exit(0)
    os.close(slave)
    os.close(w_out)
    os.set_blocking(master, False)
    if rt:
        realtime(50, None, lock=True)
    timer_slack()
    period = round(1e9 / rate)
    clock = MonotonicClock(min(round(spin_us * 1e3), round(MAX_SPIN_FRACTION * period)))
    time.sleep(0.2)  # the child is blocked in its read
    r = Rate(period, clock)
    n = int(duration * rate)
    lat: list[int] = []
    steps = without = 0
    pad = b"\x02" * (SAMPLE - 5)
    c0 = resource.getrusage(resource.RUSAGE_SELF)
    w0 = time.monotonic()
    while r.k < n:
        late = r.wait()
        try:
            got = os.read(master, 65536)
        except BlockingIOError:
            got = b""
        if not got and steps:
            without += 1 + r.skipped
        try:
            os.write(master, struct.pack("<I", r.k & 0xFFFFFFFF) + pad + b"\x00")
        except BlockingIOError:
            pass
        lat.append(late)
        steps += 1
        r.tick()
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    wall = time.monotonic() - w0
    time.sleep(min(MAX_SLEEP * 4, 0.2))
    os.close(master)  # the controller's read fails: it reports and exits
    ctl = json.loads(os.read(r_out, 4096).decode() or "{}")
    os.waitpid(pid, 0)
    lat.sort()
    q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] // 1000  # noqa: E731
    dev_cpu = 100 * (c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime) / wall
    armed = steps + r.missed
    print(json.dumps({
        "device_steps": steps, "device_missed": r.missed, "device_missed_fraction": r.missed / max(1, armed),
        "superseded": ctl.get("superseded"), "samples_read": ctl.get("samples"),
        "missed_fraction": (ctl.get("superseded", 0) / max(1, ctl.get("samples", 0))),
        "steps_without_setpoint_fraction": without / max(1, armed),
        "lateness_us": {"p50": q(0.5), "p99": q(0.99)},
        "cpu_percent": [round(dev_cpu, 1), round(ctl.get("cpu_percent", 0.0), 1)]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
