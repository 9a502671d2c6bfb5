"""``piezohil emulate RIG --link URL``: run the plant emulator (a bench amplifier, its beam and
sensors) in real time on a link.

stdout carries exactly two JSON lines, each flushed: ``{"event": "ready", ...}`` once the link is
open (with ``peer_url``, the path a controller opens for a ``pty`` link) and ``{"event":
"summary", ...}`` at exit. SIGINT/SIGTERM/SIGHUP end the run cleanly (outputs to 0 V first), exit 0.
Exit 1 when the link closes under it, 2 on a rig or usage error.
"""
from __future__ import annotations

import json
import math
import os
import signal

from controller import argtypes


def register(sub) -> None:
    p = sub.add_parser("emulate", help="run the plant emulator (amplifier + beam + sensors) on a link")
    p.add_argument("rig", help="rig file (TOML) or built-in rig name")
    p.add_argument("--link", default=None, metavar="URL",
                   help="link URL: pty, auto, can://INTERFACE/CHANNEL, serial://DEVICE (default: the rig's)")
    p.add_argument("--rate", type=argtypes.rate_hz(), default=0.0, metavar="HZ",
                   help="step rate (default: [emulator].rate, else [control].rate)")
    p.add_argument("--duration", type=argtypes.seconds(), default=math.inf, metavar="S",
                   help="stop after S seconds of device time (default: until SIGINT/SIGTERM)")
    p.add_argument("--no-schedule", action="store_true",
                   help="do not run the rig's [excitation] at start; only excite on command")
    p.add_argument("--spin-us", type=argtypes.number(0.0, 1e5, unit="us"), default=100.0, metavar="US",
                   help="spin this long before each deadline instead of sleeping, at most a tenth of the period (default 100)")
    p.add_argument("--realtime", action="store_true",
                   help="ask for SCHED_FIFO, locked memory (and --cpu pinning); reported in the ready line")
    p.add_argument("--priority", type=argtypes.count(1, 99), default=50, help="SCHED_FIFO priority with --realtime (default 50)")
    p.add_argument("--cpu", type=argtypes.count(0, 4095), default=None, help="pin the loop to this CPU")
    p.add_argument("--rrd", default=None, metavar="FILE", help="write the ground truth to this .rrd")
    p.add_argument("--recording-id", default=None, metavar="ID",
                   help="rerun recording id (share the controller's); without --rrd, stream to a viewer")
    p.add_argument("--rerun-url", default=None, metavar="URL",
                   help="viewer gRPC URL for --recording-id without --rrd (default: rerun's)")
    p.add_argument("--faults", metavar="SPEC", default=None,
                   help="inject faults into what the emulator sends, e.g. loss=0.01,flip=1e-4 "
                        "(see firmware_protocol.faults)")
    p.add_argument("--trace", action="store_true",
                   help="report every change of the safety state and of the outputs between 0 V and "
                        "energised, with CLOCK_MONOTONIC times, in the summary (for time-to-0 V tests)")
    p.add_argument("--actuator-gain", type=float, default=1.0, metavar="G",
                   help="multiply every actuator's effect on the truth model by G (-1: a piezo wired "
                        "backwards; the handshake is unchanged). For supervision tests, never on a bench")
    p.set_defaults(func=run)


class OutputTrace:
    """Recorder hook (``Emulator.recorder``): logs ``(monotonic s, device s, state, peak |V|)``
    whenever the safety state changes or the outputs go between exactly 0 V and energised.
    CLOCK_MONOTONIC is system-wide, so another process can time its own events against it."""

    MAX = 10000  #: events kept (the first ones, then the last ones)

    def __init__(self, inner=None):
        import time

        self.inner = inner
        self.events: list = []
        self.dropped = 0
        self._key = None
        self._mono = time.monotonic
        self._at_clamp = None  # |V| at or above this counts as at the clamp (99 % of the smallest)
        self.clamp_steps = 0  # steps with an output at the clamp
        self.clamp_first = self.clamp_last = None  # monotonic s of the first and last such step
        self._large = None  # |V| above this (a quarter of the clamp) counts as large
        self.large_steps = 0
        self.large_first = self.large_last = None

    def record(self, emu) -> None:
        v = max(abs(x) for x in emu.volts)
        if self._at_clamp is None:
            self._at_clamp, self._large = 0.99 * min(emu.clamp), 0.25 * min(emu.clamp)
        if v > self._large:
            self.large_steps += 1
            self.large_last = now = self._mono()
            if self.large_first is None:
                self.large_first = now
            if v >= self._at_clamp:
                self.clamp_steps += 1
                self.clamp_last = now
                if self.clamp_first is None:
                    self.clamp_first = now
        key = (emu.safety.state, v != 0.0)
        if key != self._key:
            self._key = key
            if len(self.events) >= self.MAX:
                del self.events[self.MAX // 2]
                self.dropped += 1
            self.events.append((self._mono(), emu.t, key[0], v))
        if self.inner is not None:
            self.inner.record(emu)

    def as_list(self) -> list[dict]:
        from firmware_protocol.messages import State

        return [{"mono_s": m, "t_s": t, "state": State(s).name, "v": v} for m, t, s, v in self.events]

    def at_clamp(self, dt: float) -> dict:
        """How long the outputs were at the clamp: steps, their time [s], first and last (monotonic s)."""
        return {"steps": self.clamp_steps, "time_s": self.clamp_steps * dt, "first_mono_s": self.clamp_first,
                "last_mono_s": self.clamp_last,
                "large": {"above_v": self._large, "steps": self.large_steps, "time_s": self.large_steps * dt,
                          "first_mono_s": self.large_first, "last_mono_s": self.large_last}}


def run(args) -> int:
    from controller.cli import UsageError
    from plant_emulator.model import rig as rigmod
    from plant_emulator.emulator import Emulator, Options, serve
    from plant_emulator.realtime import ExitReason

    if args.rrd:
        argtypes.check_output(args.rrd, "--rrd", min_free=argtypes.MIN_FREE_RRD)
    r = rigmod.load(args.rig)
    if args.duration <= 0:
        raise UsageError("--duration must be positive")
    if args.spin_us < 0:
        raise UsageError("--spin-us must not be negative")
    try:
        emu = Emulator(r, Options(rate=args.rate, schedule=not args.no_schedule, spin=args.spin_us * 1e-6,
                                  actuator_gain=args.actuator_gain))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from controller.commands.linkopen import open_cli_link

    url = args.link or r.link.url
    link = open_cli_link(url, "amplifier", r.link.node_id, args.faults)
    log = None
    # The log (and rerun's own threads) start before any real-time request, so they stay at
    # normal priority: the loop preempts them, never the other way round.
    if args.rrd or args.recording_id:
        from plant_emulator.truth_log import TruthLog

        log = TruthLog(emu, rrd=args.rrd, recording_id=args.recording_id, url=args.rerun_url)
        emu.recorder = log.recorder
        log.start()
    trace = None
    if args.trace:
        trace = emu.recorder = OutputTrace(emu.recorder)
    granted = None
    if args.realtime or args.cpu is not None:
        from plant_emulator.realtime import realtime

        granted = realtime(args.priority if args.realtime else None, args.cpu, lock=args.realtime)
    stopping = []

    def on_signal(signum, _frame):
        stopping.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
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
        logged = log.close() if log is not None else None
    if reason == ExitReason.LINK_CLOSED:
        code = 1
    out = {"event": "summary", "reason": str(reason), "exit_code": code, **emu.summary(), "link": counters}
    if logged is not None:
        out["rerun"] = logged
    if hasattr(link, "faults"):
        out["faults_injected"] = link.faults.as_dict()
    if trace is not None:
        out["trace"] = trace.as_list()
        out["trace_dropped"] = trace.dropped
        out["at_clamp"] = trace.at_clamp(emu.dt)
    print(json.dumps(out), flush=True)
    if logged and logged.get("error"):  # e.g. a full disk: the run was unaffected, the recording is not whole
        import sys

        print(f"piezohil emulate: warning: the recording failed: {logged['error']}", file=sys.stderr)
    return code
