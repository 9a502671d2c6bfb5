"""``piezohil control RIG --link URL``: the real-time controller against an amplifier (or the
emulator). RIG is a rig (designed on the spot) or a design file from ``piezohil design``.

Exit codes: 0 when the run ended by its duration or Ctrl-C/SIGTERM/SIGHUP; 3 when it ended on a
fault (a supervision guard, link loss, the amplifier's state, a law error: one line ``control:
fault REASON: why`` on stderr); 2 on a usage, rig, design or handshake error. Every way out sends
0 V and DISARM first. A signal during the connection ends the run before anything is armed.
"""
from __future__ import annotations

import json
import math
import signal
import sys
import time

from controller import argtypes


def register(sub) -> None:
    p = sub.add_parser("control", help="run the real-time controller on a link")
    p.add_argument("rig", help="rig file, built-in rig name, or a design file (.npz) from `piezohil design`")
    p.add_argument("--link", required=True, metavar="URL",
                   help="link URL: serial:///dev/pts/N (an emulator's pty), can://socketcan/vcan0, ...")
    p.add_argument("--rate", type=argtypes.rate_hz(), default=None, metavar="HZ", help="loop rate when designing from a rig")
    p.add_argument("--duration", type=argtypes.seconds(), default=math.inf, metavar="S", help="stop after S seconds")
    p.add_argument("--rrd", metavar="FILE", help="save the log to this .rrd")
    p.add_argument("--spawn-viewer", action="store_true", help="open the rerun viewer and stream to it")
    p.add_argument("--recording-id", metavar="ID", help="rerun recording id (share the emulator's)")
    p.add_argument("--impulse", type=argtypes.number(-10.0, 10.0, unit="N"), default=None, metavar="N",
                   help="ask the emulator for an impulse of N newtons at the rig's excitation node on start")
    p.add_argument("--no-control", action="store_true", help="arm and estimate but command 0 V")
    p.add_argument("--force", action="store_true", help="arm even when the stability check fails")
    p.add_argument("--model", default=None, metavar="MODEL.npz",
                   help="the identified model of the plant (`piezohil identify`): refuse a design whose "
                        "robust range (see `piezohil design`) excludes it")
    p.add_argument("--realtime", action="store_true", help="ask for SCHED_FIFO and locked memory")
    p.add_argument("--cpu", type=argtypes.count(0, 4095), default=None, help="pin the loop to this CPU")
    p.add_argument("--spin-us", type=argtypes.number(0.0, 1e5, unit="us"), default=60.0, metavar="US",
                   help="spin this long before a timed wait (default 60; the loop itself wakes on the sample)")
    p.add_argument("--core", choices=("auto", "c", "python"), default="auto",
                   help="where observer, law and clamp run: the compiled core (c), numpy (python), or auto "
                        "(c when the install built it); the summary's `core` says which ran")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--faults", metavar="SPEC", default=None,
                   help="inject faults into what this side sends, e.g. loss=0.01,flip=1e-4,die=5 "
                        "(see firmware_protocol.faults; for tests and soaks, never on a bench)")
    p.set_defaults(func=run)


def load_design(ref: str, rate: float | None):
    """A RuntimeDesign from a design file (numpy only: no FE code on the bench) or from a rig."""
    from pathlib import Path

    p = Path(ref)
    if p.suffix == ".npz" or (p.is_file() and p.read_bytes()[:2] == b"PK"):
        from controller.runtime.design_file import RuntimeDesign

        return RuntimeDesign.load(p)  # checks every field the runtime reads: DesignFileError
    from controller.method import runtime_design as rd
    from plant_emulator.model import rig as rigmod

    return rd.build(rigmod.load(ref), rate)


def stability_problem(d) -> str | None:
    st = d.stability
    for which in ("design", "truth"):
        s = st.get(which)
        if s is not None and not s.get("stable", False):
            return (f"the closed loop is unstable on the {which} model (cycle radius {s['radius']:.6f}"
                    + (f", controlled modes {s['controlled_radius']:.4f}" if "controlled_radius" in s else "") + ")")
    return None


def _refused(msg: str, as_json: bool, reason: str) -> int:
    """The amplifier is in FAULT/ESTOP (or ARMED by another controller): say so and how to clear
    it, exit 3 (a fault, not a usage error)."""
    if as_json:
        print(json.dumps({"reason": reason, "fault": True, "faults": [msg], "cycles": 0}, indent=2))
    print(f"piezohil control: {msg}", file=sys.stderr)
    return 3


def robust_range_problem(d, model_path: str | None) -> str | None:
    """Commissioning (issue 11): the plant's identified model outside the design's robust range."""
    if not model_path:
        return None
    from controller.method import robustness
    from controller.cli import UsageError
    from plant_emulator.model.modal_model import ModalModel, ModelFileError

    try:
        mm = ModalModel.load(model_path)
    except ModelFileError as exc:
        raise UsageError(str(exc)) from None
    rob = d.meta.get("robustness")
    if not isinstance(rob, dict):  # designed on the spot, or an older file: compute it (needs scipy)
        rob = robustness.analyse(d)
    why = robustness.check_against(rob, d.meta, robustness.design_plant(d), mm)
    return f"the plant's model {model_path} is outside the design's stable range: {why}" if why else None


def run(args) -> int:
    from controller.runtime import loop as runtime
    from controller.cli import UsageError
    from controller.errors import DesignFileError
    from controller.commands.linkopen import open_cli_link
    from firmware_protocol.links import LinkClosed
    from firmware_protocol.messages import CommandCode

    if args.rrd:
        argtypes.check_output(args.rrd, "--rrd", min_free=argtypes.MIN_FREE_RRD)
    try:
        d = load_design(args.rig, args.rate)
    except DesignFileError as exc:
        raise UsageError(str(exc)) from None
    problem = stability_problem(d) or robust_range_problem(d, args.model)
    if problem and not args.force:
        raise UsageError(f"refusing to arm: {problem}; change R, the modes or the rate, or pass --force")
    if args.duration <= 0:
        raise UsageError("--duration must be positive")
    try:  # before anything is opened: --core c on an install without the compiled core
        runtime.pick_core(args.core, True)
    except runtime.ControlError as exc:
        raise UsageError(f"--core c: {exc}") from None
    url = args.link
    if url == "auto":
        from firmware_protocol.links.url import vcan0_up

        if not vcan0_up():
            raise UsageError("--link auto needs SocketCAN vcan0 up; for a pty give the emulator's peer path "
                             "(serial:///dev/pts/N, printed in its ready line)")
        url = "can://socketcan/vcan0"
    if url == "pty":
        raise UsageError("a pty is served by the amplifier side (piezohil emulate --link pty); give the path "
                         "it prints: --link serial:///dev/pts/N")
    from controller.commands.linkopen import link_capacity

    link_capacity(url, d.n_outputs, d.n_inputs, d.rate_hz, 1000.0 / d.amplifier.get("heartbeat_ms", 20))
    link = open_cli_link(url, "controller", d.node_id, args.faults)
    log = None
    if args.rrd or args.spawn_viewer:
        from controller.runtime.rerun_log import RingLog

        log = RingLog.for_design(d, rrd=args.rrd, spawn=args.spawn_viewer, recording_id=args.recording_id)
        if log.note:  # e.g. no display for --spawn-viewer: the recording goes to a file instead
            print(f"piezohil control: note: {log.note}", file=sys.stderr)
    granted = None
    if args.realtime or args.cpu is not None:
        from plant_emulator.realtime import realtime

        granted = realtime(50 if args.realtime else None, args.cpu, lock=args.realtime)
    ctl = runtime.Controller(d, link, log, runtime.Options(duration=args.duration, control=not args.no_control,
                                                           spin=max(0.0, args.spin_us) * 1e-6, core=args.core))
    stopping: list[int] = []
    old = {s: signal.signal(s, lambda n, f: stopping.append(n))
           for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    refused = None
    try:
        try:
            ctl.connect(stop=lambda: bool(stopping))
        except runtime.AmplifierFaulted as exc:
            # No 0 V / DISARM here: the amplifier is already at 0 V, or another controller drives it.
            refused = str(exc)
        except (runtime.ControlError, LinkClosed) as exc:  # LinkClosed: a stale pty (its emulator gone)
            try:
                ctl.safe_stop()
            except LinkClosed:
                pass
            what = "the link closed during the handshake (is the emulator on that pty still running?): " \
                if isinstance(exc, LinkClosed) else ""
            raise UsageError(f"{what}{exc}") from None
        if refused:
            return _refused(refused, args.json, ctl.reason)
        on_start = None
        if args.impulse:
            ex = d.excitation
            on_start = lambda: ctl.command(CommandCode.IMPULSE, node=ex.node, amplitude=args.impulse,  # noqa: E731
                                           duration=ex.duration)
        if log is not None:
            log.event(f"arm; control {'off (--no-control)' if args.no_control else 'on'}; core {ctl.core}")
        ctl.run(stop=lambda: bool(stopping), on_start=on_start)
        if log is not None:
            log.event(f"disarm: {ctl.reason}", "ERROR" if ctl.summary()["fault"] else "INFO")
            for f in ctl.summary()["faults"]:
                log.event(f"fault: {f}", "ERROR")
        ended = time.monotonic()  # after safe_stop: CLOCK_MONOTONIC, comparable across processes
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        logged = log.close() if log is not None else None
        link.close()
    out = ctl.summary()
    out["realtime"] = granted
    out["ended_monotonic_s"] = ended
    out["log"] = logged
    if hasattr(link, "faults"):
        out["faults_injected"] = link.faults.as_dict()
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        lat, comp = out["lateness_us"], out["compute_us"]
        print(f"control: {out['reason']} after {out['cycles']} cycles ({out['missed_cycles']} missed, "
              f"{out['stale_cycles']} without a new sample); lateness p50/p99/max {lat['p50']}/{lat['p99']}/{lat['max']} us; "
              f"compute p50/p99 {comp['p50']}/{comp['p99']} us; busy p50 {out['busy_us']['p50']} us; "
              f"clamped {out['clamped_samples']}; max sent {out['max_sent_v']:.1f} V of {max(out['clamp_v']):.0f} V; "
              f"core {out['core']}")
    if logged and logged.get("error"):  # e.g. a full disk: the run was unaffected, the recording is not whole
        print(f"piezohil control: warning: the recording failed: {logged['error']}", file=sys.stderr)
    if out["fault"]:
        why = "; ".join(out["faults"]) or "no detail"
        print(f"control: fault {out['reason']}: {why}", file=sys.stderr)
    return 3 if out["fault"] else 0
