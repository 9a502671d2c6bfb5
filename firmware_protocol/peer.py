"""A minimal echo amplifier and a ping-pong controller, for bring-up, two-process tests and benchmarks.

    python -m firmware_protocol.peer serve URL [--outputs 2 --inputs 3]
    python -m firmware_protocol.peer client URL [--count 1000 --rate 0 --timeout 0.05]

``serve`` (role amplifier) prints one JSON line ``{"ready": true, "peer_url": ...}``, repeats its
handshake until the controller talks, answers every Setpoint(seq, V) with Sample(seq, readings) where
``readings[j] = V[j % n_out] * ECHO_GAIN`` (m/m per V), answers a Status with its own Status, and on
SIGTERM prints its counters as one JSON line. ``client`` (role controller) waits for the handshake,
sends ``count`` setpoints one at a time, waits for each echo, checks the values and prints one JSON line
with the counts, round-trip percentiles (us) and counters.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from .links import open_link
from .messages import (Command, CommandCode, Handshake, InputChannel, InputKind, OutputChannel, Sample,
                       Setpoint, State, Status)

ECHO_GAIN = 1e-6  #: m/m of echoed reading per V of setpoint
OUT_FS, OUT_LIMIT, IN_FS = 200.0, 150.0, 1e-3


def _handshake(n_out: int, n_in: int, seq: int = 0) -> Handshake:
    return Handshake(tuple(OutputChannel(OUT_FS, OUT_LIMIT) for _ in range(n_out)),
                     tuple(InputChannel(InputKind.STRAIN, IN_FS) for _ in range(n_in)),
                     rate_hz=5000, node_id=1, seq=seq)


def serve(args) -> int:
    link = open_link(args.url, role="amplifier")
    stop = False

    def on_term(*_):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    print(json.dumps({"ready": True, "peer_url": link.peer_url}), flush=True)
    hs = _handshake(args.outputs, args.inputs)
    state, heard, last_hs, status_seq, ok = State.IDLE, False, 0.0, 0, 0
    t0 = time.monotonic_ns()
    try:
        while not stop:
            now = time.monotonic()
            if not heard and now - last_hs > 0.05:  # until the controller talks (frames may be lost)
                link.send(hs)
                last_hs = now
            m = link.recv(0.01)
            if m is None:
                continue
            heard = True
            ok += 1
            if type(m) is Setpoint:
                n_out = len(m.voltages)
                readings = tuple(m.voltages[j % n_out] * ECHO_GAIN for j in range(args.inputs))
                link.send(Sample(m.seq, (time.monotonic_ns() - t0) // 1000, readings))
            elif type(m) is Status:
                status_seq += 1
                link.send(Status(status_seq, state, 0, ok & 0xFFFF, link.counters.frames_bad & 0xFFFF, session=hs.session))
            elif type(m) is Command:
                if m.code is CommandCode.ARM:
                    state = State.ARMED
                elif m.code in (CommandCode.DISARM, CommandCode.CLEAR_FAULT):
                    state = State.IDLE
                elif m.code is CommandCode.ESTOP:
                    state = State.ESTOP
                elif m.code is CommandCode.REQUEST_HANDSHAKE:
                    link.send(hs)
                status_seq += 1
                link.send(Status(status_seq, state, 0, ok & 0xFFFF, session=hs.session))
    finally:
        print(json.dumps({"counters": link.counters.as_dict()}), flush=True)
        link.close()
    return 0


def percentiles(xs: list[float], ps=(50, 90, 99, 99.9)) -> dict[str, float]:
    if not xs:
        return {}
    s = sorted(xs)
    return {f"p{p:g}": s[min(len(s) - 1, int(round(p / 100 * (len(s) - 1))))] for p in ps}


def client(args) -> int:
    link = open_link(args.url, role="controller")
    deadline = time.monotonic() + args.handshake_timeout
    hs = None
    while time.monotonic() < deadline and hs is None:
        m = link.recv(0.1)
        if type(m) is Handshake:
            hs = m
    if hs is None:
        print(json.dumps({"error": "no handshake", "counters": link.counters.as_dict()}), flush=True)
        return 1
    n_out = len(hs.outputs)
    lsb_out = hs.outputs[0].full_scale / 32767
    lsb_in = hs.inputs[0].full_scale / 32767
    link.send(Command(CommandCode.ARM, session=hs.session))
    state = None
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end and state is None:
        m = link.recv(0.05)
        if type(m) is Status:
            state = m.state
    rtts, received, bad, stale = [], 0, 0, 0
    period = 1.0 / args.rate if args.rate else 0.0
    next_t = time.perf_counter()
    for seq in range(args.count):
        volts = tuple(((seq * 7 + 13 * j) % 301 - 150) * 1.0 for j in range(n_out))
        t_send = time.perf_counter()
        link.send(Setpoint(seq, volts, hs.session))
        t_stop = t_send + args.timeout
        while True:
            left = t_stop - time.perf_counter()
            m = link.recv(max(left, 0.0))
            if m is None:
                break
            if type(m) is not Sample:
                continue
            if m.seq != seq & 0xFFFF:
                stale += 1  # a late echo of an earlier setpoint
                continue
            rtts.append((time.perf_counter() - t_send) * 1e6)
            received += 1
            want = [volts[j % n_out] * ECHO_GAIN for j in range(len(m.readings))]
            tol = lsb_out * ECHO_GAIN + lsb_in
            if len(m.readings) != len(hs.inputs) or any(abs(a - b) > tol for a, b in zip(m.readings, want)):
                bad += 1
            break
        if period:
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    out = {"sent": args.count, "received": received, "bad": bad, "stale": stale,
           "armed": state is State.ARMED, "n_out": n_out, "n_in": len(hs.inputs),
           "rtt_us": percentiles(rtts), "counters": link.counters.as_dict()}
    if args.raw:
        out["rtts"] = rtts
    link.send(Command(CommandCode.DISARM))
    print(json.dumps(out), flush=True)
    link.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware_protocol.peer", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("serve")
    s.add_argument("url")
    s.add_argument("--outputs", type=int, default=2)
    s.add_argument("--inputs", type=int, default=3)
    s.set_defaults(func=serve)
    c = sub.add_parser("client")
    c.add_argument("url")
    c.add_argument("--count", type=int, default=1000)
    c.add_argument("--rate", type=float, default=0.0, help="setpoints per second (0: back to back)")
    c.add_argument("--timeout", type=float, default=0.05, help="s to wait for each echo")
    c.add_argument("--handshake-timeout", type=float, default=5.0)
    c.add_argument("--raw", action="store_true", help="include every round-trip time")
    c.set_defaults(func=client)
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
