"""``piezohil emulate RIG --link URL``: run the plant emulator (a bench amplifier, its beam and
sensors) in real time on a link.

stdout carries exactly two JSON lines, each flushed: ``{"event": "ready", ...}`` once the link is
open (with ``peer_url``, the path a controller opens for a ``pty`` link) and ``{"event":
"summary", ...}`` at exit. SIGINT/SIGTERM end the run cleanly (outputs to 0 V first), exit 0.
Exit 1 when the link closes under it, 2 on a rig or usage error.
"""
from __future__ import annotations

import json
import math
import os
import signal


def register(sub) -> None:
    p = sub.add_parser("emulate", help="run the plant emulator (amplifier + beam + sensors) on a link")
    p.add_argument("rig", help="rig file (TOML) or built-in rig name")
    p.add_argument("--link", default=None, metavar="URL",
                   help="link URL: pty, auto, can://INTERFACE/CHANNEL, serial://DEVICE (default: the rig's)")
    p.add_argument("--rate", type=float, default=0.0, metavar="HZ",
                   help="step rate (default: [emulator].rate, else [control].rate)")
    p.add_argument("--duration", type=float, default=math.inf, metavar="S",
                   help="stop after S seconds of device time (default: until SIGINT/SIGTERM)")
    p.add_argument("--no-schedule", action="store_true",
                   help="do not run the rig's [excitation] at start; only excite on command")
    p.add_argument("--spin-us", type=float, default=100.0, metavar="US",
                   help="spin this long before each deadline instead of sleeping (default 100)")
    p.add_argument("--realtime", action="store_true",
                   help="ask for SCHED_FIFO, locked memory (and --cpu pinning); reported in the ready line")
    p.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority with --realtime (default 50)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    p.add_argument("--rrd", default=None, metavar="FILE", help="write the ground truth to this .rrd")
    p.add_argument("--recording-id", default=None, metavar="ID",
                   help="rerun recording id (share the controller's); without --rrd, stream to a viewer")
    p.add_argument("--rerun-url", default=None, metavar="URL",
                   help="viewer gRPC URL for --recording-id without --rrd (default: rerun's)")
    p.set_defaults(func=run)


def run(args) -> int:
    from controller.cli import UsageError
    from plant_emulator import rig as rigmod
    from plant_emulator.emulator import Emulator, Options, serve

    r = rigmod.load(args.rig)
    if args.duration <= 0:
        raise UsageError("--duration must be positive")
    if args.spin_us < 0:
        raise UsageError("--spin-us must not be negative")
    try:
        emu = Emulator(r, Options(rate=args.rate, schedule=not args.no_schedule, spin=args.spin_us * 1e-6))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from firmware_protocol.links import open_link

    url = args.link or r.link.url
    try:
        link = open_link(url, role="amplifier", node=r.link.node_id)
    except (ValueError, OSError) as exc:
        raise UsageError(f"cannot open link {url!r}: {exc}") from None
    log = None
    # The log (and rerun's own threads) start before any real-time request, so they stay at
    # normal priority: the loop preempts them, never the other way round.
    if args.rrd or args.recording_id:
        from plant_emulator.truth_log import TruthLog

        log = TruthLog(emu, rrd=args.rrd, recording_id=args.recording_id, url=args.rerun_url)
        emu.recorder = log.recorder
        log.start()
    granted = None
    if args.realtime or args.cpu is not None:
        from plant_emulator.realtime import realtime

        granted = realtime(args.priority if args.realtime else None, args.cpu, lock=args.realtime)
    stopping = []

    def on_signal(signum, _frame):
        stopping.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ready = {"event": "ready", "rig": r.name, "link": link.url or url, "peer_url": link.peer_url,
             "rate_hz": int(emu.rate), "dt_s": emu.dt, "truth_modes": emu.truth.n_modes,
             "outputs": len(emu.clamp), "inputs": len(emu.sensors.sensors), "clamp_v": emu.clamp,
             "pid": os.getpid(), "rrd": args.rrd, "recording_id": args.recording_id, "realtime": granted}
    print(json.dumps(ready), flush=True)
    code = 0
    try:
        reason = serve(emu, link, args.duration, stop=lambda: bool(stopping))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        counters = link.counters.as_dict()
        if link.peer_url:
            # A pty discards what the peer has not read yet when its master closes: give the
            # last Status (0 V, disarmed) time to be read.
            import time

            time.sleep(0.2)
        link.close()
        logged = log.stop() if log is not None else None
    if reason == "link_closed":
        code = 1
    out = {"event": "summary", "reason": reason, "exit_code": code, **emu.summary(), "link": counters}
    if logged is not None:
        out["rerun"] = logged
    print(json.dumps(out), flush=True)
    return code
