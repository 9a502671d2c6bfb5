"""``piezohil demo``: the main job. The plant emulator and the controller run as two processes
on the paper's steel cantilever with one 4.2 mm PZT actuator on element 1 (the paper's best single
placement, and ours); the tip is hit with the paper's impulse (0.1 N for 1 ms) with control off,
the beam is then calmed with control on, and hit again with control on.

Writes ``DIR/demo.rrd`` (controller and ground truth in one recording), ``DIR/demo.png``
(uncontrolled beside controlled tip response and voltage) and prints a summary; ``--json`` gives
``tip_attenuation`` (uncontrolled over controlled tip RMS over the same window after each
impulse), ``settling_time_s``, ``peak_voltage_v``, ``clamp_v``, ``cycles``, ``missed_cycles``,
``lateness_p99_us``, ``link`` and more.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np

from controller import argtypes

RIG = "steel-cantilever"


#: missed periods above this share of the run make the demo warn: the numbers then describe a loop
#: that held its voltage over many samples, not the design
MISSED_WARN_PERCENT = 5.0


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job: emulator + controller, impulse with control off then on")
    p.add_argument("--link", default="auto", help="auto (SocketCAN vcan0 if up, else a pty), pty, or a CAN URL")
    p.add_argument("--duration", type=argtypes.seconds(600.0), default=0.6, metavar="S",
                   help="seconds recorded after each impulse (default 0.6)")
    p.add_argument("--settle", type=argtypes.seconds(600.0), default=1.0, metavar="S",
                   help="seconds of control between the two impulses, to calm the beam (default 1)")
    p.add_argument("--rig", default=RIG, help=f"the controller's rig (default the built-in {RIG})")
    p.add_argument("--plant", metavar="PLANT.toml", default=None,
                   help="a rig file standing for the bench (with its [emulator] table) that the emulator runs "
                        "instead of --rig: the controller is designed for --rig (or --design), the plant differs")
    p.add_argument("--design", metavar="FILE.npz", default=None,
                   help="run the controller on this saved design instead of designing from --rig")
    p.add_argument("--rate", type=argtypes.rate_hz(), default=None, metavar="HZ",
                   help="loop rate (default the rig's [control] rate); the emulator steps at it too")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def resolve_link(link: str) -> tuple[str, str]:
    """(emulator URL, kind) for the demo's ``--link``."""
    if link == "auto":
        from firmware_protocol.links import vcan0_up
        if vcan0_up():
            return "can://socketcan/vcan0", "socketcan vcan0"
        return "pty", "pty (serial, COBS + CRC-32)"
    if link == "pty":
        return "pty", "pty (serial, COBS + CRC-32)"
    return link, link


def _window(t: np.ndarray, x: np.ndarray, window: float) -> tuple[np.ndarray, np.ndarray]:
    keep = t < window
    return t[keep], x[keep]


def metrics(t_off: np.ndarray, tip_off: np.ndarray, t_on: np.ndarray, tip_on: np.ndarray, window: float) -> dict:
    """Attenuation (RMS ratio over the ``window`` s after each impulse, each phase over its own
    samples: missed cycles leave different gaps in each) and the controlled settling time (the
    last time |tip| exceeds 10 % of its peak). The figure's legend prints these same numbers."""
    tu, xu = _window(t_off, tip_off, window)
    tc, xc = _window(t_on, tip_on, window)
    rms_u = float(np.sqrt(np.mean(xu ** 2))) if xu.size else float("nan")
    rms_c = float(np.sqrt(np.mean(xc ** 2))) if xc.size else float("nan")
    peak = float(np.max(np.abs(xc))) if xc.size else 0.0
    above = np.flatnonzero(np.abs(xc) > 0.1 * peak)
    settle = float(tc[above[-1]]) if above.size else 0.0
    lu, lc = xu[tu >= 0.2], xc[tc >= 0.2]
    late_ratio = (float(np.max(np.abs(lc)) / np.max(np.abs(lu)))
                  if lu.size and lc.size and np.max(np.abs(lu)) > 0 else None)
    return {"tip_rms_uncontrolled_m": rms_u, "tip_rms_controlled_m": rms_c,
            "tip_peak_ratio_after_0_2s": late_ratio,
            "tip_attenuation": rms_u / rms_c if rms_c > 0 else float("inf"),
            "tip_attenuation_db": 20 * np.log10(rms_u / rms_c) if rms_c > 0 else float("inf"),
            "settling_time_s": settle, "tip_peak_controlled_m": peak}


def with_gaps(t: np.ndarray, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``t``, ``x`` with a NaN after every step longer than 2.5 ``dt`` (two or more samples missing,
    the recording's rule), so a plot breaks the line there instead of drawing a ramp across."""
    if t.size < 2:
        return t, x
    cut = np.flatnonzero(np.diff(t) > 2.5 * dt) + 1
    return np.insert(t, cut, t[cut - 1] + dt), np.insert(x.astype(float), cut, np.nan, axis=0)


def plot(path: Path, phases: dict, m: dict, labels: dict, dt: float, truth: dict | None, title: str) -> None:
    """The figure, from the same arrays and numbers as the summary: ``m`` (from :func:`metrics`),
    the measured tip and sent voltage of each phase, and the plant's truth at full rate if read."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    window = labels["window_s"]
    fig, ax = plt.subplots(2, 1, figsize=(9.5, 6.5), sharex=True)
    rms = {"off": m["tip_rms_uncontrolled_m"], "on": m["tip_rms_controlled_m"]}
    for name, color, tcol in (("off", "0.6", "black"), ("on", "tab:blue", "navy")):
        ph = phases[name]
        t, x = with_gaps(*_window(ph["t"], ph["tip"], window), dt)
        ax[0].plot(t * 1e3, x * 1e6, lw=0.9, color=color,
                   label=f"control {name}, measured ({labels['sensor']}): RMS {rms[name] * 1e6:.3f} um")
        if truth and name in truth:
            tt, xt = with_gaps(*_window(truth[name]["t"], truth[name]["tip"], window), truth["dt"])
            ax[0].plot(tt * 1e3, xt * 1e6, lw=0.5, color=tcol, alpha=0.8, zorder=3,
                       label=f"control {name}, true (plant, full rate): RMS {np.sqrt(np.nanmean(xt ** 2)) * 1e6:.3f} um")
    ax[0].set_ylabel(f"deflection at node {labels['node']} [um]")
    ax[0].legend(fontsize=7, loc="upper right")
    ax[0].grid(alpha=0.3)
    on = phases["on"]
    t, v = with_gaps(*_window(on["t"], on["v"], window), dt)
    ax[1].plot(t * 1e3, v, lw=0.9, color="tab:red", label=f"sent by the controller ({labels['actuator']})")
    if truth and "on" in truth and truth["on"]["v"] is not None:
        tt, va = with_gaps(*_window(truth["on"]["t"], truth["on"]["v"], window), truth["dt"])
        ax[1].plot(tt * 1e3, va, lw=0.5, color="black", alpha=0.8, zorder=3,
                   label="applied by the amplifier (plant, full rate)")
    clamp = labels["clamp_v"]
    peak_on = labels["peak_on_v"]
    if peak_on > 0.3 * clamp:
        ax[1].axhline(clamp, ls="--", color="k", lw=0.7, label=f"clamp {clamp:.0f} V ({labels['clamp_kind']})")
        ax[1].axhline(-clamp, ls="--", color="k", lw=0.7)
    ax[1].set_ylabel("voltage [V]")
    ax[1].set_xlabel("time after the impulse [ms]")
    ax[1].set_title(f"control on: peak {peak_on:.1f} V after this impulse, {labels['peak_run_v']:.1f} V over the whole "
                    f"run (settle phase included), of the {clamp:.0f} V clamp ({labels['clamp_kind']})", fontsize=8)
    ax[1].legend(fontsize=7, loc="upper right")
    ax[1].grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.91, bottom=0.09, hspace=0.28)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _clamp_kind(rig, j: int) -> str:
    """Which limit is actuator ``j``'s clamp: the material's depolarisation or strength limit, or
    the rig's ``[limits] voltage``."""
    from plant_emulator.model.beam import build

    model = build(rig.beam)
    cap = rig.limits.voltage
    if cap > 0 and cap < float(model.material_clamp[j]):
        return "[limits] voltage"
    return f"{model.actuator_sections[j].voltage_limit_kind} limit"


def _truth(plant_rrd: Path, windows: dict, node: int, dt: float) -> dict | None:
    """The plant's true deflection at ``node`` and applied voltage, at full rate, per phase
    (device-time windows ``{name: (t0, t1)}``), read back from the plant's recording."""
    from controller.runtime.rrd_read import read

    try:
        series, _ = read(plant_rrd)
    except Exception:
        return None
    y = series.get("/plant/deflection_um")
    v = series.get("/plant/voltage/applied")
    if y is None or node - 1 >= y.values.shape[1]:
        return None
    out: dict = {"dt": dt}
    for name, (t0, t1) in windows.items():
        keep = (y.t >= t0) & (y.t < t1)
        keep_v = (v.t >= t0) & (v.t < t1) if v is not None else None
        out[name] = {"t": y.t[keep] - t0, "tip": y.values[keep, node - 1] * 1e-6,
                     "v": v.values[keep_v, 0] if v is not None and keep_v.sum() == keep.sum() else None}
    return out


def run(args) -> int:
    from controller.runtime import loop as runtime
    from controller.cli import UsageError
    from controller.runtime.rerun_log import RingLog
    from controller.runtime.rrd_read import rerun_cli
    from firmware_protocol.links import LinkClosed, open_link
    from firmware_protocol.messages import CommandCode
    from plant_emulator.model import rig as rigmod

    out = argtypes.check_output(args.out, "--out", directory=True)  # before the designs and the runs
    r = rigmod.load(args.rig)
    plant_ref = args.plant or args.rig
    plant = rigmod.load(plant_ref) if args.plant else r
    if args.design:
        from controller.runtime.design_file import RuntimeDesign
        from controller.errors import DesignFileError

        try:
            d = RuntimeDesign.load(args.design)
        except DesignFileError as exc:
            raise UsageError(str(exc)) from None
    else:
        from controller.method import runtime_design as rd

        d = rd.build(r, args.rate)
    if args.design and args.rate is not None and args.rate != d.rate_hz:
        raise UsageError(f"--rate {args.rate:g} Hz: the design {args.design} runs at {d.rate_hz:g} Hz (design it at that rate)")
    st = d.meta["stability"]["design"]
    if not st["stable"]:
        raise UsageError(f"the demo rig's design is unstable (radius {st['radius']:.6f})")
    tips = [i for i, k in enumerate(d.meta["sensor_kinds"]) if k == "displacement"]
    if not tips:
        raise UsageError("the demo needs a displacement sensor (the tip)")
    tip = tips[-1]
    tip_node = int(d.meta["sensor_places"][tip])
    ex = d.meta["excitation"]
    if not abs(ex["amplitude"]) <= 10.0:
        raise UsageError(f"the demo's impulse is {ex['amplitude']:g} N: the command carries at most 10 N")
    emu_url, kind = resolve_link(args.link)
    rid = str(uuid.uuid4())
    ctl_rrd, plant_rrd = out / "controller.rrd", out / "plant.rrd"
    cmd = [sys.executable, "-m", "controller.cli", "emulate", plant_ref, "--link", emu_url, "--no-schedule"]
    if args.rate is not None:
        cmd += ["--rate", f"{d.rate_hz:g}"]
    if not args.no_rrd:
        cmd += ["--rrd", str(plant_rrd), "--recording-id", rid]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env={**os.environ, "PYTHONUNBUFFERED": "1"})
    phases, stats, windows = {}, [], {}
    logged = None
    try:
        line = emu.stdout.readline()
        if not line:
            raise UsageError(f"the emulator did not start: {' '.join(emu.stderr.read().split())[-400:]}")
        ready = json.loads(line)
        peer = ready.get("peer_url") or emu_url
        link = open_link(peer, role="controller", node=int(d.meta.get("node_id", 1)))
        log = RingLog.for_design(d, rrd=None if args.no_rrd else ctl_rrd, recording_id=rid, capacity=1 << 17)
        ctl = runtime.Controller(d, link, log)
        try:
            ctl.connect()
        except (runtime.ControlError, LinkClosed) as exc:
            raise UsageError(f"handshake with the emulator failed: {exc}") from None
        load = f"{ex['amplitude']:g} N x {ex['duration'] * 1e3:g} ms impulse at node {ex['node']}"

        def hit():
            log.event(f"impulse: {load}")
            ctl.command(CommandCode.IMPULSE, node=ex["node"], amplitude=ex["amplitude"], duration=ex["duration"])

        for name, control, duration, impulse in (("off", False, args.duration, True),
                                                 ("settle", True, args.settle, False),
                                                 ("on", True, args.duration, True)):
            ctl.o = runtime.Options(duration=duration, control=control)
            log.event(f"arm; control {'on' if control else 'off'} ({name} phase, {duration:g} s)")
            first = log.written
            reason = ctl.run(on_start=hit if impulse else None)
            log.event(f"disarm: {name} phase ended ({reason})", "INFO" if reason in ("duration", "stopped") else "ERROR")
            for f in ctl.summary()["faults"]:
                log.event(f"fault: {f}", "ERROR")
            rows = np.arange(first, log.written) % log.cap
            t = log.t_us[rows] * 1e-6
            phases[name] = {"t": t - t[0] if t.size else t, "tip": log.sensors[rows, tip].copy(),
                            "v": log.v_sent[rows, 0].copy(), "reason": reason}
            if t.size:
                windows[name] = (float(t[0]), float(t[0]) + duration)
            stats.append(ctl.summary())
            if runtime.ExitReason(reason).fault:
                break
        logged = log.close()
        link.close()
    finally:
        emu.terminate()
        try:
            emu_out, emu_err = emu.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            emu.kill()
            emu_out, emu_err = emu.communicate()
    emu_summary = None
    for ln in emu_out.splitlines()[::-1]:
        try:
            emu_summary = json.loads(ln)
            break
        except json.JSONDecodeError:
            continue
    final = stats[-1]
    cycles = sum(s["cycles"] for s in stats)
    missed = sum(s["missed_cycles"] for s in stats)
    missed_pct = 100.0 * missed / max(1, cycles + missed)
    clamp_kind = _clamp_kind(r, 0) if not args.design else "clamp"
    res = {"rig": r.name, "plant": plant.name, "link": kind, "phases": {k: v["reason"] for k, v in phases.items()},
           "rate_hz": d.rate_hz, "emulator_rate_hz": ready.get("rate_hz")}
    warnings = []
    if "on" in phases and "off" in phases:
        m = metrics(phases["off"]["t"], phases["off"]["tip"], phases["on"]["t"], phases["on"]["tip"], args.duration)
        res.update(m)
        truth = None if args.no_rrd else _truth(plant_rrd, windows, tip_node, 1.0 / float(ready.get("rate_hz") or d.meta["rate_hz"]))
        if truth:
            for name, key in (("off", "tip_rms_true_uncontrolled_m"), ("on", "tip_rms_true_controlled_m")):
                x = _window(truth[name]["t"], truth[name]["tip"], args.duration)[1]
                res[key] = float(np.sqrt(np.mean(x ** 2))) if x.size else None
        v_on = _window(phases["on"]["t"], phases["on"]["v"], args.duration)[1]
        res["peak_voltage_on_v"] = float(np.max(np.abs(v_on))) if v_on.size else 0.0
        labels = {"sensor": f"displacement sensor {tip + 1}", "node": tip_node,
                  "actuator": f"actuator on element {d.meta['actuator_elements'][0]}",
                  "clamp_v": float(d.clamp[0]), "clamp_kind": clamp_kind, "window_s": args.duration,
                  "peak_on_v": res["peak_voltage_on_v"], "peak_run_v": max(s["max_sent_v"] for s in stats)}
        plant_note = f"plant {plant.name}, " if args.plant else ""
        plot(out / "demo.png", phases, m, labels, d.dt, truth,
             f"{r.name}: {load}, control off then on ({plant_note}{kind}, {d.meta['rate_hz']:g} Hz; "
             f"{missed_pct:.1f} % of periods missed)")
        res["plot"] = str(out / "demo.png")
    worse = res.get("tip_attenuation", 1.0) < 1.0
    if worse:
        why = ("the host missed too many periods" if missed_pct > MISSED_WARN_PERCENT else
               "the design does not suit this plant")
        warnings.append(f"control made the tip response worse (attenuation {res['tip_attenuation']:.2f}x): {why}")
    if missed_pct > MISSED_WARN_PERCENT:
        warnings.append(f"{missed_pct:.1f} % of the loop's periods were missed (above {MISSED_WARN_PERCENT:g} %): the "
                        "host is too loaded for these numbers to stand for the design")
    res.update({
        "peak_voltage_v": max(s["max_sent_v"] for s in stats),
        "clamp_v": float(d.clamp[0]),
        "clamp_kind": clamp_kind,
        "clamped_samples": sum(s["clamped_samples"] for s in stats),
        "cycles": cycles,
        "missed_cycles": missed,
        "missed_percent_of_periods": missed_pct,
        "lateness_p99_us": max((s["lateness_us"]["p99"] or 0) for s in stats),
        "compute_p50_us": final["compute_us"]["p50"],
        "busy_p50_us": final["busy_us"]["p50"],
        "core": final.get("core"),  # which update core ran (controller.runtime.loop, auto)
        "faults": [f for s in stats for f in s["faults"]],
        "log": logged,
        "warnings": warnings,
        "emulator": {k: emu_summary.get(k) for k in ("steps", "missed_steps", "watchdog_trips", "max_abs_voltage_v",
                                                     "setpoints_accepted", "setpoints_rejected")} if emu_summary else None,
    })
    if not args.no_rrd:
        merged = out / "demo.rrd"
        # The rerun CLI inside the rerun-sdk package: no `rerun` on PATH needed. Both files are
        # complete here (the emulator has exited, the controller's log is closed).
        pr = subprocess.run([*rerun_cli(), "rrd", "merge", str(ctl_rrd), str(plant_rrd), "-o", str(merged)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if pr.returncode == 0:
            res["rrd"] = str(merged)
        else:
            warnings.append(f"could not merge the recordings ({' '.join(pr.stderr.split())[-200:]}); open both: "
                            f"rerun {ctl_rrd} {plant_rrd}")
            res["rrd"] = [str(ctl_rrd), str(plant_rrd)]
    ended_ok = all(not runtime.ExitReason(v["reason"]).fault for v in phases.values())
    if args.json:
        print(json.dumps(res, indent=2, default=float))
    else:
        print(f"demo on {res['rig']}{' (plant ' + plant.name + ')' if args.plant else ''} over {kind}:")
        if "tip_attenuation" in res:
            print(f"  tip RMS over {args.duration:g} s after the impulse: {res['tip_rms_uncontrolled_m'] * 1e6:.3f} um "
                  f"uncontrolled, {res['tip_rms_controlled_m'] * 1e6:.3f} um controlled: attenuation "
                  f"{res['tip_attenuation']:.1f}x ({res['tip_attenuation_db']:.1f} dB); settling (10 %) "
                  f"{res['settling_time_s'] * 1e3:.0f} ms")
        print(f"  peak voltage {res['peak_voltage_v']:.1f} V of the {res['clamp_v']:.0f} V clamp ({clamp_kind}); "
              f"clamped samples {res['clamped_samples']}")
        print(f"  loop: {res['cycles']} cycles run, {res['missed_cycles']} periods missed ({missed_pct:.1f} % of "
              f"periods), lateness p99 {res['lateness_p99_us']} us, compute p50 {res['compute_p50_us']} us "
              f"(busy {res['busy_p50_us']} us)")
        for k in ("plot", "rrd"):
            if k in res:
                print(f"  {k}: {res[k]}")
        for f in res["faults"]:
            print(f"  fault: {f}")
    for w in warnings:
        print(f"piezohil demo: warning: {w}", file=sys.stderr)
    return 0 if ended_ok and not worse else 3
