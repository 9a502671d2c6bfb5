"""The loop stops itself when it goes wrong, measured between processes (issue 10).

The emulator runs in its own process with ``--trace`` (its safety state and outputs stamped with
CLOCK_MONOTONIC, and how long its outputs were at the clamp or above a quarter of it), the
controller in another (``piezohil control DESIGN.npz``), over a pty; the amplifier-state cases run
over udp_multicast in a private network namespace with a third process on the bus. The design is
always the nominal one; the plant or the link misbehaves:

- the piezo wired backwards (``emulate --actuator-gain -1``);
- setpoints 3, 5, 10 samples late (``emulate --faults delay=k dt``: what the emulator receives is
  held that long);
- a plant whose frequencies are 30 % low or high (``[emulator] stiffness_error`` -0.51 / +0.69).

Each must end with exit 3, one ``control: fault REASON: why`` line on stderr, 0 V and not ARMED
at the amplifier, and less than ``CLAMPED_BOUND`` of output at the clamp (the design notes'
target: 50 ms). ``STOP_BOUND`` bounds the time from the first large output (above a quarter of
the clamp) to 0 V. Measured figures are printed (``SUPERVISION ...``) and collected in
docs/RELIABILITY.md.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.method import runtime_design as rd
from plant_emulator.model import rig as rigmod

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
       "PYTHONUNBUFFERED": "1"}
WATCHDOG = 0.2
CLAMPED_BOUND = 0.05  # s of output at the clamp (target of NOTES.md section 3)
STOP_BOUND = 1.0  # s from the first output above a quarter of the clamp to 0 V (growth takes time to show)
BASE = (ROOT / "plant_emulator" / "rigs" / "steel-cantilever.toml").read_text().replace(
    '[link]\nurl = "auto"', f'[link]\nurl = "pty"\nwatchdog = {WATCHDOG}')
DT = 1.0 / 5000


@pytest.fixture(scope="module")
def design(tmp_path_factory):
    d = tmp_path_factory.mktemp("sup")
    rig = d / "rig.toml"
    rig.write_text(BASE)
    return str(rig), str(rd.build(rigmod.load(rig)).save(d / "design.npz"))


def run_pair(rig: str, design: str, emu_args=(), ctl_args=(), duration: float = 3.0, core: str | None = None):
    """Emulator (pty, --trace) and ``control`` (``--core core`` if given) to the end; (controller
    summary, stderr, exit code, emulator summary)."""
    ctl_args = [*ctl_args, "--core", core] if core else list(ctl_args)
    emu = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", rig, "--link", "pty", "--no-schedule",
                            "--trace", *emu_args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=ENV, cwd=ROOT)
    try:
        line = emu.stdout.readline()
        assert line, emu.stderr.read()
        peer = json.loads(line)["peer_url"]
        ctl = subprocess.run([sys.executable, "-m", "controller.cli", "control", design, "--link", peer, "--json",
                              "--impulse", "0.1", "--duration", str(duration), *ctl_args],
                             capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
        time.sleep(0.1)
    finally:
        emu.send_signal(signal.SIGTERM)
        out, err = emu.communicate(timeout=20)
    assert emu.returncode == 0 and "Traceback" not in err, err
    assert "Traceback" not in ctl.stderr, ctl.stderr
    s = json.loads(ctl.stdout)
    assert core is None or s["core"] == core, s["core"]  # the core asked for is the one that ran
    return s, ctl.stderr, ctl.returncode, json.loads(out.strip().splitlines()[-1])


def measure(es: dict) -> dict:
    """From the emulator's trace: time at the clamp, time from the first large output (or the first
    clamped one) to the first 0 V not ARMED after it, and the peak applied voltage."""
    trace, ac = es["trace"], es["at_clamp"]
    first = ac["large"]["first_mono_s"]
    out = {"peak_v": es["max_abs_voltage_v"], "clamped_s": ac["time_s"], "large_s": ac["large"]["time_s"],
           "large_to_0v_s": None, "clamp_to_0v_s": None}
    last = trace[-1]
    assert last["v"] == 0.0 and last["state"] != "ARMED"
    for key, t in (("large_to_0v_s", first), ("clamp_to_0v_s", ac["first_mono_s"])):
        if t is not None:
            zero = [e for e in trace if e["mono_s"] >= t and e["v"] == 0.0 and e["state"] != "ARMED"]
            out[key] = zero[0]["mono_s"] - t
    return out


CASES = {
    "reversed polarity": ("", ["--actuator-gain", "-1"]),
    "setpoints 3 samples late": ("", ["--faults", f"delay={3 * DT}"]),
    "setpoints 5 samples late": ("", ["--faults", f"delay={5 * DT}"]),
    "setpoints 10 samples late": ("", ["--faults", f"delay={10 * DT}"]),
    "frequencies 30 % low": ("\n[emulator]\nstiffness_error = -0.51\n", []),
    "frequencies 30 % high": ("\n[emulator]\nstiffness_error = 0.69\n", []),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_diverging_loop_is_stopped(design, case, loop_core, tmp_path):
    rig, npz = design
    extra_rig, emu_args = CASES[case]
    if extra_rig:
        rig = tmp_path / "truth.toml"
        rig.write_text(BASE + extra_rig)
    s, err, code, es = run_pair(str(rig), npz, emu_args, core=loop_core)
    m = measure(es)
    print(f"\nSUPERVISION {case} (core {loop_core}): exit {code}, reason {s['reason']}, peak applied {m['peak_v']:.0f} V, "
          f"at the clamp {m['clamped_s'] * 1e3:.1f} ms, above 1/4 clamp {m['large_s'] * 1e3:.1f} ms, "
          f"first large -> 0 V {m['large_to_0v_s']}, first clamp -> 0 V {m['clamp_to_0v_s']}; "
          f"missed {s['missed_fraction']:.0%}; {s['faults']}")
    if s["reason"] == "duration":
        # Not diverging on this run (possible only where the loop's growth is slow): then nothing
        # may have been large either.
        assert code == 0 and m["large_s"] == 0.0, (s, m)
        return
    assert code == 3 and s["fault"], s
    assert s["reason"] in ("diverging", "saturated", "adc_saturated", "overrun"), s
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"control: fault {s['reason']}: "), err
    assert m["clamped_s"] < CLAMPED_BOUND, m
    assert m["large_to_0v_s"] is None or m["large_to_0v_s"] < STOP_BOUND, m
    assert s["max_sent_v"] <= s["clamp_v"][0] and es["max_abs_voltage_v"] <= es["clamp_v"][0]
    assert es["state"] == "IDLE"  # DISARM arrived: the controller stopped, not the watchdog


def test_a_status_that_stops_is_a_fault(design, tmp_path):
    """An amplifier whose heartbeat stops (0.5 Hz here: none for 2 s) while samples still come:
    the controller stops with status_lost after the design's loss time (0.2 s)."""
    rig = tmp_path / "quiet.toml"
    rig.write_text(BASE + "\n[emulator]\nheartbeat = 0.5\n")
    s, err, code, es = run_pair(str(rig), design[1])
    assert code == 3 and s["reason"] == "status_lost", s
    assert "no status from the amplifier" in err
    assert es["state"] == "IDLE" and s["cycles"] < 5000 * 2.0


def _emulator_limited_to(limit_v: float, tmp_path):
    rig = tmp_path / "lower.toml"
    rig.write_text(BASE.replace("[link]", f"[limits]\nvoltage = {limit_v!r}\n[link]", 1) if "[limits]" not in BASE
                   else BASE.replace("[limits]", f"[limits]\nvoltage = {limit_v!r}", 1))
    emu = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", str(rig), "--link", "pty",
                            "--no-schedule"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    return emu, json.loads(emu.stdout.readline())["peer_url"]


def test_the_controller_never_sends_more_than_the_amplifiers_limit(design, loop_core, tmp_path):
    """An amplifier whose limit is half an LSB of its 5250 V full scale below the design's 4200 V
    clamp (the lowest limit protocol v2's acceptance rule takes) and a wild law with the
    clamped-command guard off: every setpoint at most the amplifier's limit, none rejected beyond
    it. An amplifier limited 1 % below the clamp (4158 V) is refused at the handshake, never armed."""
    import dataclasses

    from controller.runtime import loop as runtime
    from firmware_protocol.links import open_link
    from firmware_protocol.messages import CommandCode

    d = runtime.RuntimeDesign.load(design[1])
    wild = dataclasses.replace(d, K=d.K * 1e6)
    limit = float(d.clamp[0]) - 0.5 * 1.25 * float(d.clamp[0]) / 32767
    limit = float(np.float32(limit))  # the handshake carries it as float32
    emu, peer = _emulator_limited_to(limit, tmp_path)
    try:
        link = open_link(peer, role="controller")
        ctl = runtime.Controller(wild, link, options=runtime.Options(duration=0.3, saturation_time=0, supervise=False,
                                                                     core=loop_core))
        ctl.connect()
        reason = ctl.run(on_start=lambda: ctl.command(CommandCode.IMPULSE, node=4, amplitude=0.1, duration=1e-3))
        link.close()
    finally:
        emu.send_signal(signal.SIGTERM)
        out, _ = emu.communicate(timeout=20)
    es = json.loads(out.strip().splitlines()[-1])
    s = ctl.summary()
    assert s["core"] == loop_core
    # (a stall of this loaded VM longer than the 0.2 s watchdog may end it early: the limit is the claim)
    assert reason in ("duration", "amplifier_fault", "link_loss") and s["clamped_samples"] > 0, s
    assert s["effective_clamp_v"][0] == pytest.approx(limit, abs=1e-3) and s["max_sent_v"] <= limit + 1e-9
    assert limit < float(d.clamp[0])
    assert es["setpoints_rejected"]["beyond_limit"] == 0 and es["max_abs_voltage_v"] <= limit + 1e-3

    emu, peer = _emulator_limited_to(4158.0, tmp_path)
    try:
        link = open_link(peer, role="controller")
        ctl = runtime.Controller(d, link)
        with pytest.raises(runtime.ControlError, match="amplifier limit 4158 V"):
            ctl.connect()
        link.close()
    finally:
        emu.send_signal(signal.SIGTERM)
        out, _ = emu.communicate(timeout=20)
    es = json.loads(out.strip().splitlines()[-1])
    assert es["max_abs_voltage_v"] == 0.0 and es["state"] == "IDLE"


def test_nan_commands_are_sent_as_0v(design, loop_core, tmp_path):
    """A law that yields NaN (gains of NaN: what an overflow in a design would leave) after an
    impulse: every command goes out as 0 V (none reaches the amplifier as NaN, none is rejected),
    each counts as clamped, and the clamped-command guard stops the run (saturated, a fault)."""
    import dataclasses

    from controller.runtime import loop as runtime
    from firmware_protocol.links import open_link
    from firmware_protocol.messages import CommandCode

    d = runtime.RuntimeDesign.load(design[1])
    nan = dataclasses.replace(d, K=d.K * np.nan)
    emu, peer = _emulator_limited_to(float(d.clamp[0]), tmp_path)
    try:
        link = open_link(peer, role="controller")
        ctl = runtime.Controller(nan, link, options=runtime.Options(duration=3.0, core=loop_core))
        ctl.connect()
        reason = ctl.run(on_start=lambda: ctl.command(CommandCode.IMPULSE, node=4, amplitude=0.1, duration=1e-3))
        link.close()
    finally:
        emu.send_signal(signal.SIGTERM)
        out, _ = emu.communicate(timeout=20)
    es, s = json.loads(out.strip().splitlines()[-1]), ctl.summary()
    assert s["core"] == loop_core
    # every command clamped; the one that trips the guard is not sent
    assert reason == "saturated" and s["fault"] and s["clamped_samples"] == s["setpoints"] + 1 > 1, s
    assert s["max_sent_v"] == 0.0 and s["max_command_v"] == 0.0  # abs(NaN) never counts as a peak
    assert es["max_abs_voltage_v"] == 0.0 and es["setpoints_rejected"]["not_finite"] == 0
    assert es["state"] == "IDLE"


def test_sighup_stops_like_sigterm(design):
    rig, npz = design
    emu = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", rig, "--link", "pty", "--no-schedule",
                            "--trace"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        peer = json.loads(emu.stdout.readline())["peer_url"]
        ctl = subprocess.Popen([sys.executable, "-m", "controller.cli", "control", npz, "--link", peer, "--json",
                                "--impulse", "0.1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=ENV, cwd=ROOT)
        time.sleep(1.5)
        assert ctl.poll() is None
        t_hup = time.monotonic()
        ctl.send_signal(signal.SIGHUP)
        out, err = ctl.communicate(timeout=20)
        time.sleep(0.1)
    finally:
        emu.send_signal(signal.SIGTERM)
        eout, _ = emu.communicate(timeout=20)
    assert ctl.returncode == 0 and json.loads(out)["reason"] == "stopped", err
    trace = json.loads(eout.strip().splitlines()[-1])["trace"]
    zero = [e for e in trace if e["mono_s"] >= t_hup - 0.01 and e["v"] == 0.0 and e["state"] == "IDLE"]
    assert zero and zero[0]["mono_s"] - t_hup < 0.1


def test_ctrl_c_during_connect_never_arms(design):
    """A controller waiting for a handshake that never comes gets SIGINT: it exits 0 (stopped) and
    the amplifier side received handshake requests only, never ARM."""
    from firmware_protocol.links import open_link
    from firmware_protocol.messages import Command, CommandCode

    amp = open_link("pty", role="amplifier")
    try:
        ctl = subprocess.Popen([sys.executable, "-m", "controller.cli", "control", design[1], "--link", amp.peer_url,
                                "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
        got, t_end, sent = [], time.monotonic() + 30, False
        while time.monotonic() < t_end and ctl.poll() is None:
            m = amp.recv(0.05)
            if m is not None:
                got.append(m)
            if not sent and any(isinstance(x, Command) for x in got):
                time.sleep(0.3)
                ctl.send_signal(signal.SIGINT)
                sent = True
        out, err = ctl.communicate(timeout=20)
        got += amp.recv_all()
    finally:
        amp.close()
    assert sent and ctl.returncode == 0 and json.loads(out)["reason"] == "stopped", err
    codes = {int(m.code) for m in got if isinstance(m, Command)}
    assert int(CommandCode.REQUEST_HANDSHAKE) in codes and int(CommandCode.ARM) not in codes, codes


# ---------------------------------------------------------------- amplifier state, over CAN

INTRUDER = r"""
import sys, time
from firmware_protocol.links import open_link
from firmware_protocol.messages import (Command, CommandCode, Handshake, InputChannel, InputKind, OutputChannel,
                                        Setpoint, State, Status)
url, what, role = sys.argv[1], sys.argv[2], sys.argv[3]
link = open_link(url, role=role, node=1)
print("ready", flush=True)
sys.stdin.readline()  # go: imports and set-up are done, so this process takes no CPU from the loop now
# Act 0.3 s into the controlled run: after the amplifier reports ARMED (as a controller-side node
# hears it) or the controller's setpoints flow (as an amplifier-side node hears them).
end = time.monotonic() + 30
while time.monotonic() < end:
    m = link.recv(0.05)
    if (type(m) is Status and m.state == State.ARMED) or type(m) is Setpoint:
        break
time.sleep(0.3)
link.recv_all()
t = time.monotonic()
for _ in range(3):
    if what == "disarm":
        link.send(Command(CommandCode.DISARM))
    else:  # an amplifier rebooted with another configuration: 1000 V full scale and limit
        link.send(Handshake((OutputChannel(1000.0, 1000.0),), (InputChannel(InputKind.STRAIN, 1e-4),
                            InputChannel(InputKind.DISPLACEMENT, 1e-3)), rate_hz=5000, node_id=1, seq=7))
    time.sleep(0.002)
print(t)
link.close()
"""


@pytest.mark.parametrize("what", ["disarm", "handshake"])
def test_the_amplifiers_state_is_supervised_over_can(design, in_netns, what, loop_core, tmp_path):
    """Over udp_multicast: a third node sends DISARM (as a second controller would) or a HANDSHAKE
    that does not match the design (an amplifier rebooted with another configuration, or a
    duplicate node) 1.5 s into the run. The controller ends with exit 3 and says why."""
    rig = tmp_path / "can.toml"
    url = "can://udp_multicast/239.74.163.2"
    rig.write_text(BASE.replace('url = "pty"', f'url = "{url}"'))
    emu = subprocess.Popen([*in_netns, sys.executable, "-m", "controller.cli", "emulate", str(rig), "--link", url,
                            "--no-schedule", "--trace"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=ENV, cwd=ROOT)
    try:
        json.loads(emu.stdout.readline())
        intr = subprocess.Popen([*in_netns, sys.executable, "-c", INTRUDER, url, what,
                                 "controller" if what == "disarm" else "amplifier"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
        assert intr.stdout.readline().strip() == "ready", intr.stderr.read()
        ctl = subprocess.Popen([*in_netns, sys.executable, "-m", "controller.cli", "control", design[1], "--link", url,
                                "--json", "--impulse", "0.1", "--duration", "10", "--core", loop_core], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
        iout, ierr = intr.communicate("go\n", timeout=60)
        assert intr.returncode == 0, ierr
        t_event = float(iout.split()[-1])
        out, err = ctl.communicate(timeout=30)
        t_end = time.monotonic()
    finally:
        emu.send_signal(signal.SIGTERM)
        eout, _ = emu.communicate(timeout=20)
    s = json.loads(out)
    want = "amplifier_disarmed" if what == "disarm" else "handshake_changed"
    assert ctl.returncode == 3 and s["reason"] == want and s["core"] == loop_core, (s, err)
    assert err.strip().startswith(f"control: fault {want}: ")
    es = json.loads(eout.strip().splitlines()[-1])
    assert es["max_abs_voltage_v"] <= es["clamp_v"][0] and es["trace"][-1]["v"] == 0.0
    zero = [e for e in es["trace"] if e["mono_s"] >= t_event and e["v"] == 0.0 and e["state"] != "ARMED"]
    assert zero and es["trace"][-1]["state"] != "ARMED"
    print(f"\nSUPERVISION {what} over CAN: reason {s['reason']}, 0 V {(zero[0]['mono_s'] - t_event) * 1e3:.1f} ms "
          f"after the intruder's first frame, controller process ended {(t_end - t_event) * 1e3:.0f} ms after it; "
          f"{s['faults']}")
    assert t_end - t_event < 5.0


def test_a_diverging_loop_is_stopped_over_can(design, in_netns, loop_core, tmp_path):
    """The piezo wired backwards, over udp_multicast in a private namespace: stopped as over the pty."""
    url = "can://udp_multicast/239.74.163.2"
    rig = tmp_path / "can.toml"
    rig.write_text(BASE.replace('url = "pty"', f'url = "{url}"'))
    emu = subprocess.Popen([*in_netns, sys.executable, "-m", "controller.cli", "emulate", str(rig), "--link", url,
                            "--no-schedule", "--trace", "--actuator-gain", "-1"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        json.loads(emu.stdout.readline())
        ctl = subprocess.run([*in_netns, sys.executable, "-m", "controller.cli", "control", design[1], "--link", url,
                              "--json", "--impulse", "0.1", "--duration", "3", "--core", loop_core], capture_output=True,
                             text=True,
                             env=ENV, cwd=ROOT, timeout=60)
        time.sleep(0.1)
    finally:
        emu.send_signal(signal.SIGTERM)
        eout, _ = emu.communicate(timeout=20)
    s, es = json.loads(ctl.stdout), json.loads(eout.strip().splitlines()[-1])
    m = measure(es)
    print(f"\nSUPERVISION reversed polarity over CAN: exit {ctl.returncode}, reason {s['reason']}, peak applied "
          f"{m['peak_v']:.0f} V, at the clamp {m['clamped_s'] * 1e3:.1f} ms, first large -> 0 V {m['large_to_0v_s']}; "
          f"missed {s['missed_fraction']:.0%}; {s['faults']}")
    assert ctl.returncode == 3 and s["reason"] in ("diverging", "saturated", "adc_saturated", "overrun"), s
    assert s["core"] == loop_core
    assert m["clamped_s"] < CLAMPED_BOUND and es["state"] == "IDLE", m
    assert ctl.stderr.strip().startswith(f"control: fault {s['reason']}: ")
