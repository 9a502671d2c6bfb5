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
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np

RIG = "steel-cantilever"


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job: emulator + controller, impulse with control off then on")
    p.add_argument("--link", default="auto", help="auto (SocketCAN vcan0 if up, else a pty), pty, or a CAN URL")
    p.add_argument("--duration", type=float, default=0.6, metavar="S",
                   help="seconds recorded after each impulse (default 0.6)")
    p.add_argument("--settle", type=float, default=1.0, metavar="S",
                   help="seconds of control between the two impulses, to calm the beam (default 1)")
    p.add_argument("--rig", default=RIG, help=f"rig (default the built-in {RIG})")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def resolve_link(link: str) -> tuple[str, str]:
    """(emulator URL, kind) for the demo's ``--link``."""
    if link == "auto":
        up = Path("/sys/class/net/vcan0/operstate")
        if up.exists() and up.read_text().strip() in ("up", "unknown"):
            return "can://socketcan/vcan0", "socketcan vcan0"
        return "pty", "pty (serial, COBS + CRC-32)"
    if link == "pty":
        return "pty", "pty (serial, COBS + CRC-32)"
    return link, link


def metrics(t: np.ndarray, tip_u: np.ndarray, tip_c: np.ndarray, window: float) -> dict:
    """Attenuation (RMS ratio over ``window`` s after each impulse) and the controlled settling
    time (last time |tip| exceeds 10 % of its peak)."""
    su, sc = t < window, t < window
    rms_u = float(np.sqrt(np.mean(tip_u[su] ** 2)))
    rms_c = float(np.sqrt(np.mean(tip_c[sc] ** 2)))
    peak = float(np.max(np.abs(tip_c[sc])))
    above = np.flatnonzero(np.abs(tip_c[sc]) > 0.1 * peak)
    settle = float(t[sc][above[-1]]) if above.size else 0.0
    late = (t >= 0.2) & (t < window)
    late_ratio = (float(np.max(np.abs(tip_c[late])) / np.max(np.abs(tip_u[late])))
                  if late.any() and np.max(np.abs(tip_u[late])) > 0 else None)
    return {"tip_rms_uncontrolled_m": rms_u, "tip_rms_controlled_m": rms_c,
            "tip_peak_ratio_after_0_2s": late_ratio,
            "tip_attenuation": rms_u / rms_c if rms_c > 0 else float("inf"),
            "tip_attenuation_db": 20 * np.log10(rms_u / rms_c) if rms_c > 0 else float("inf"),
            "settling_time_s": settle, "tip_peak_controlled_m": peak}


def plot(path: Path, phases: dict, clamp: float, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for name, color in (("off", "tab:gray"), ("on", "tab:blue")):
        ph = phases[name]
        ax[0].plot(ph["t"] * 1e3, ph["tip"] * 1e6, lw=0.8, color=color,
                   label=f"control {name}: tip RMS {np.sqrt(np.mean(ph['tip'] ** 2)) * 1e6:.2f} um")
    ax[0].set_ylabel("tip deflection [um]")
    ax[0].legend(fontsize=8)
    ax[0].grid(alpha=0.3)
    on = phases["on"]
    ax[1].plot(on["t"] * 1e3, on["v"], lw=0.8, color="tab:red", label="voltage sent (control on)")
    peak = float(np.max(np.abs(on["v"]))) if on["v"].size else 0.0
    if peak > 0.3 * clamp:
        ax[1].axhline(clamp, ls="--", color="k", lw=0.7)
        ax[1].axhline(-clamp, ls="--", color="k", lw=0.7)
    ax[1].set_ylabel("voltage [V]")
    ax[1].set_xlabel("time after the impulse [ms]")
    ax[1].set_title(f"peak {peak:.1f} V of the {clamp:.0f} V depolarisation clamp", fontsize=9)
    ax[1].legend(fontsize=8)
    ax[1].grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.9, bottom=0.09, hspace=0.25)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    from controller import runtime, runtime_design as rd
    from controller.cli import UsageError
    from controller.rerun_log import RingLog
    from firmware_protocol.links import open_link
    from firmware_protocol.messages import CommandCode
    from plant_emulator import rig as rigmod

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    r = rigmod.load(args.rig)
    d = rd.build(r)
    st = d.meta["stability"]["design"]
    if not st["stable"]:
        raise UsageError(f"the demo rig's design is unstable (radius {st['radius']:.6f})")
    tips = [i for i, k in enumerate(d.meta["sensor_kinds"]) if k == "displacement"]
    if not tips:
        raise UsageError("the demo needs a displacement sensor (the tip)")
    tip = tips[-1]
    emu_url, kind = resolve_link(args.link)
    rid = str(uuid.uuid4())
    ctl_rrd, plant_rrd = out / "controller.rrd", out / "plant.rrd"
    cmd = [sys.executable, "-m", "controller.cli", "emulate", args.rig, "--link", emu_url, "--no-schedule"]
    if not args.no_rrd:
        cmd += ["--rrd", str(plant_rrd), "--recording-id", rid]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = emu.stdout.readline()
        if not line:
            raise UsageError(f"the emulator did not start: {emu.stderr.read().strip()[-400:]}")
        ready = json.loads(line)
        peer = ready.get("peer_url") or emu_url
        link = open_link(peer, role="controller", node=int(d.meta.get("node_id", 1)))
        log = RingLog(d.n_inputs, d.n_states, d.n_outputs, rrd=None if args.no_rrd else ctl_rrd,
                      recording_id=rid, capacity=1 << 17,
                      sensor_names=[f"{k} {p}" for k, p in zip(d.meta["sensor_kinds"], d.meta["sensor_places"])],
                      output_names=[f"actuator on element {e}" for e in d.meta["actuator_elements"]])
        ex = d.meta["excitation"]
        ctl = runtime.Controller(d, link, log)
        ctl.connect()

        def hit():
            ctl.command(CommandCode.IMPULSE, node=ex["node"], amplitude=ex["amplitude"], duration=ex["duration"])

        phases, stats = {}, []
        for name, control, duration, impulse in (("off", False, args.duration, True),
                                                 ("settle", True, args.settle, False),
                                                 ("on", True, args.duration, True)):
            ctl.o = runtime.Options(duration=duration, control=control)
            first = log.written
            reason = ctl.run(on_start=hit if impulse else None)
            rows = np.arange(first, log.written) % log.cap
            t = log.t_us[rows] * 1e-6
            phases[name] = {"t": t - t[0] if t.size else t, "tip": log.sensors[rows, tip].copy(),
                            "v": log.v_sent[rows, 0].copy(), "reason": reason}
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
    res = {"rig": r.name, "link": kind, "phases": {k: v["reason"] for k, v in phases.items()}}
    if "on" in phases and "off" in phases:
        n = min(len(phases["off"]["t"]), len(phases["on"]["t"]))
        res.update(metrics(phases["on"]["t"][:n], phases["off"]["tip"][:n], phases["on"]["tip"][:n], args.duration))
        plot(out / "demo.png", phases, float(d.clamp[0]),
             f"{r.name}: 0.1 N x 1 ms impulse at the tip, control off and on ({kind}, {d.meta['rate_hz']:g} Hz)")
        res["plot"] = str(out / "demo.png")
    res.update({
        "peak_voltage_v": max(s["max_sent_v"] for s in stats),
        "clamp_v": float(d.clamp[0]),
        "clamped_samples": sum(s["clamped_samples"] for s in stats),
        "cycles": sum(s["cycles"] for s in stats),
        "missed_cycles": sum(s["missed_cycles"] for s in stats),
        "lateness_p99_us": max((s["lateness_us"]["p99"] or 0) for s in stats),
        "compute_p50_us": final["compute_us"]["p50"],
        "busy_p50_us": final["busy_us"]["p50"],
        "faults": [f for s in stats for f in s["faults"]],
        "log": logged,
        "emulator": {k: emu_summary.get(k) for k in ("steps", "missed_steps", "watchdog_trips", "max_abs_voltage_v",
                                                     "setpoints_accepted", "setpoints_rejected")} if emu_summary else None,
    })
    if not args.no_rrd:
        merged = out / "demo.rrd"
        rerun = shutil.which("rerun")
        ok = False
        if rerun and plant_rrd.exists():
            with open(merged, "wb") as fh:
                ok = subprocess.run([rerun, "rrd", "merge", str(ctl_rrd), str(plant_rrd)], stdout=fh,
                                    stderr=subprocess.PIPE).returncode == 0
        if not ok:
            shutil.copyfile(ctl_rrd, merged)
        res["rrd"] = str(merged)
    ended_ok = all(not runtime.ExitReason(v["reason"]).fault for v in phases.values())
    if args.json:
        print(json.dumps(res, indent=2, default=float))
    else:
        print(f"demo on {res['rig']} over {kind}:")
        if "tip_attenuation" in res:
            print(f"  tip RMS over {args.duration:g} s after the impulse: {res['tip_rms_uncontrolled_m'] * 1e6:.3f} um "
                  f"uncontrolled, {res['tip_rms_controlled_m'] * 1e6:.3f} um controlled: attenuation "
                  f"{res['tip_attenuation']:.1f}x ({res['tip_attenuation_db']:.1f} dB); settling (10 %) "
                  f"{res['settling_time_s'] * 1e3:.0f} ms")
        print(f"  peak voltage {res['peak_voltage_v']:.1f} V of the {res['clamp_v']:.0f} V clamp; "
              f"clamped samples {res['clamped_samples']}")
        print(f"  loop: {res['cycles']} cycles, {res['missed_cycles']} missed, lateness p99 {res['lateness_p99_us']} us, "
              f"compute p50 {res['compute_p50_us']} us (busy {res['busy_p50_us']} us)")
        for k in ("plot", "rrd"):
            if k in res:
                print(f"  {k}: {res[k]}")
        for f in res["faults"]:
            print(f"  fault: {f}")
    return 0 if ended_ok else 3
