"""The controller against the emulator, two real OS processes over a pty (issue 6)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def start_emulator(rig: str, *extra: str) -> tuple[subprocess.Popen, dict]:
    p = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", rig, "--link", "pty", "--no-schedule",
                          "--duration", "60", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=ROOT, env=ENV)
    line = p.stdout.readline()
    assert line, p.stderr.read()
    return p, json.loads(line)


def stop_emulator(p: subprocess.Popen) -> dict | None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=20)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else None


#: Missed periods [%] above which the demo's attenuation says more about the host than the design
#: (measured 4.7-5.1x at 6-14 % on a quiet guest; 0.26x at 36 % in a CI run of the 10 kHz demo).
LOADED_PERCENT = 20.0


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One demo run; run again once if the host missed more than LOADED_PERCENT of the periods.
    Exit 0, or exit 3 on such a host with the demo saying that control made things worse."""
    out = tmp_path_factory.mktemp("demo")
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-m", "controller.cli", "demo", "--link", "pty", "--out", str(out),
                               "--json"], capture_output=True, text=True, timeout=180, cwd=ROOT, env=ENV)
        assert proc.returncode in (0, 3), proc.stderr + proc.stdout
        d = json.loads(proc.stdout)
        if d["missed_percent_of_periods"] <= LOADED_PERCENT:
            break
    loaded = d["missed_percent_of_periods"] > LOADED_PERCENT
    assert proc.returncode == 0 or (loaded and "control made the tip response worse" in proc.stderr), proc.stderr
    return out, d


def test_demo_controls_the_beam(demo):
    """With control on, the tip RMS over 0.6 s after the impulse is several times smaller than
    without. Prediction: the uncontrolled undamped tip keeps its amplitude A (RMS A/sqrt 2) while the
    controlled one decays at the design's rate s, so the RMS ratio is about sqrt(2 s T) over
    T = 0.6 s: with the model-robust default at 5 kHz s = 20.3/s (mode 1 at a quarter of the LQR's
    authority), sqrt(24.4) = 4.9, measured 4.7-5.1x on a quiet host (the old discrete gains: about
    30/s, 6, measured 5 to 6.3). A loaded 2-core host skips
    cycles and emulator steps (the amplifier then holds its voltage), which slows the decay: with
    two other loop processes running we measured 2.4 to 5. We assert 2 (6 dB), and that after 0.2 s
    the controlled tip's peak is below 0.3 of the uncontrolled one's (measured 0.035 quiet, 0.14
    loaded): far below, with margin for the host. Judged when the host missed at most LOADED_PERCENT of
    the periods (the fixture runs the demo a second time otherwise); clamp and faults always."""
    _, d = demo
    assert d["peak_voltage_v"] <= d["clamp_v"]
    assert d["emulator"]["max_abs_voltage_v"] <= d["clamp_v"]
    for k in ("settling_time_s", "cycles", "missed_cycles", "lateness_p99_us", "link"):
        assert k in d
    assert d["faults"] == []
    if d["missed_percent_of_periods"] > LOADED_PERCENT:
        pytest.skip(f"the host missed {d['missed_percent_of_periods']:.1f} % of the periods twice: attenuation "
                    f"{d['tip_attenuation']:.2f}x not judged")
    assert d["tip_attenuation"] > 2.0, d
    assert d["tip_peak_ratio_after_0_2s"] < 0.3, d
    assert d["settling_time_s"] < 0.3


def test_demo_runs_at_the_rate_asked(tmp_path):
    """--rate designs the controller and steps the emulator at that rate (both ends agree: the
    handshake would refuse otherwise), and a saved design at another rate is refused by name. The
    attenuation is not judged here: at 10 kHz a loaded host misses a third of the periods (a CI run:
    35.6 %, attenuation 0.26x), and then the demo must say so and exit 3, never 0."""
    out = tmp_path / "demo10k"
    p = subprocess.run([sys.executable, "-m", "controller.cli", "demo", "--rate", "10000", "--duration", "0.2",
                        "--settle", "0.2", "--no-rrd", "--json", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode in (0, 3), p.stderr[-2000:]
    d = json.loads(p.stdout)
    if p.returncode == 3:  # a run that went wrong says why
        assert d["tip_attenuation"] < 1.0 or d["faults"], d
        assert "control made the tip response worse" in p.stderr or d["faults"], p.stderr
    assert d["rate_hz"] == 10000 and d["emulator_rate_hz"] == 10000, d
    assert d["peak_voltage_v"] <= d["clamp_v"]
    assert d["emulator"]["max_abs_voltage_v"] <= d["clamp_v"]
    design = tmp_path / "d5k.npz"
    assert subprocess.run([sys.executable, "-m", "controller.cli", "design", "steel-cantilever", "-o", str(design)],
                          capture_output=True, timeout=300, cwd=ROOT).returncode == 0
    p = subprocess.run([sys.executable, "-m", "controller.cli", "demo", "--design", str(design), "--rate", "10000",
                        "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 2 and "runs at 5000 Hz" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_demo_writes_plot_and_a_readable_recording(demo):
    """One merged recording (controller and plant) made without a `rerun` on PATH, verified by
    rerun's own CLI (shipped inside rerun-sdk), holding every entity the README lists."""
    from controller.runtime.rrd_read import read, rerun_cli

    out, d = demo
    assert (out / "demo.png").stat().st_size > 20_000
    rrd = out / "demo.rrd"
    assert d["rrd"] == str(rrd)
    v = subprocess.run([*rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr
    series, events = read(rrd)
    for path in ("/controller/sensors/strain_ue", "/controller/sensors/displacement_um", "/controller/modal/q",
                 "/controller/modal/qdot", "/controller/voltage/commanded", "/controller/voltage/sent",
                 "/controller/window", "/controller/timing/lateness_us", "/controller/timing/compute_us",
                 "/controller/timing/period_us", "/plant/deflection_um", "/plant/modal/q", "/plant/modal/qdot",
                 "/plant/voltage/applied", "/plant/excitation/force_n"):
        assert path in series, path
    # Named by what they are: commanded, sent and applied volts are three distinct series.
    assert series["/controller/voltage/commanded"].names == ["commanded (el. 1)"]
    assert series["/controller/voltage/sent"].names == ["sent (el. 1)"]
    assert series["/plant/voltage/applied"].names == ["applied (el. 1)"]
    assert series["/controller/modal/q"].names[0] == "q1 estimated" and series["/plant/modal/q"].names[0] == "q1 true"
    texts = [e[2] for e in events]
    assert sum(t.startswith("impulse:") for t in texts) == 2
    assert any(t.startswith("arm; control off") for t in texts) and any(t.startswith("arm; control on") for t in texts)
    assert "/plant/safety/state: ARMED" in texts
    # The plant's truth is at full rate: one row per emulator step served.
    assert len(series["/plant/deflection_um"].t) == d["emulator"]["steps"]
    # The summary's numbers are the figure's: the missed share is of periods, not of cycles run.
    assert d["missed_percent_of_periods"] == pytest.approx(100 * d["missed_cycles"] / (d["cycles"] + d["missed_cycles"]))


def test_demo_runs_a_plant_that_differs_from_the_design(tmp_path):
    """``demo --plant``: the emulator runs the plant rig (here 5 % stiffer and damped 0.5 %), the
    controller its own design; the summary names both and the loop still calms the beam."""
    plant = tmp_path / "bench.toml"
    from plant_emulator.model import rig as rigmod

    head, emu = rigmod.to_toml(rigmod.load("steel-cantilever")).split("[emulator]")
    emu = emu.replace("stiffness_error = 0.0", "stiffness_error = 0.05").replace("damping = 0.0", "damping = 0.005")
    plant.write_text(head.replace('name = "steel-cantilever"', 'name = "bench"') + "[emulator]" + emu)
    proc = subprocess.run([sys.executable, "-m", "controller.cli", "demo", "--link", "pty", "--plant", str(plant),
                           "--out", str(tmp_path / "o"), "--json", "--no-rrd", "--settle", "0.5"],
                          capture_output=True, text=True, timeout=180, cwd=ROOT, env=ENV)
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["rig"] == "steel-cantilever" and d["plant"] == "bench"
    # The plant's own damping shrinks the uncontrolled RMS, so the ratio is lower than the plain
    # demo's: measured 2.4 with 23 % of periods missed (load 2.2). 1.5 leaves room for the host.
    assert d["tip_attenuation"] > 1.5, d


def test_killed_emulator_ends_in_a_clean_fault_exit():
    emu, ready = start_emulator("steel-cantilever")
    ctl = subprocess.Popen([sys.executable, "-m", "controller.cli", "control", "steel-cantilever", "--link",
                            ready["peer_url"], "--duration", "30", "--json"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
    try:
        time.sleep(2.0)  # design, handshake, arm, run a while
        assert ctl.poll() is None, ctl.stderr.read()
        emu.kill()
        t0 = time.monotonic()
        out, err = ctl.communicate(timeout=15)
        took = time.monotonic() - t0
    finally:
        if ctl.poll() is None:
            ctl.kill()
        emu.wait()
    assert ctl.returncode == 3, err
    s = json.loads(out)
    assert s["reason"] in ("link_loss", "link_closed") and s["fault"]
    assert "Traceback" not in err
    # Link loss is declared after [link] loss_periods = 1000 periods = 0.2 s without a sample.
    assert took < 5.0


AGGRESSIVE = """
[rig]
name = "aggressive"
[beam]
width = 0.0125
mass_matrix = "lumped"
[[beam.segment]]
length = 0.15
thickness = 0.0021
material = "steel"
elements = 3
[[support]]
node = 1
[[actuator]]
element = 1
material = "PZT"
thickness = 0.0042
[[sensor]]
kind = "strain"
element = 1
full_scale = 1e-4
resolution = 3e-9
noise = 1e-8
[[sensor]]
kind = "displacement"
node = 4
full_scale = 1e-3
resolution = 3e-8
noise = 5e-8
[control]
weighting = 1e-4
rate = 5000.0
[limits]
voltage = 20.0
[link]
url = "pty"
watchdog = 0.2
loss_periods = 1000
"""


def test_clamp_holds_with_an_aggressive_weighting(tmp_path, loop_core):
    """R = 1e-4 asks for hundreds of volts after the impulse; the rig caps the amplifier at 20 V.
    Neither the controller's sent voltages nor the emulator's applied ones ever exceed 20 V."""
    rig = tmp_path / "aggressive.toml"
    rig.write_text(AGGRESSIVE)
    emu, ready = start_emulator(str(rig))
    try:
        proc = subprocess.run([sys.executable, "-m", "controller.cli", "control", str(rig), "--link", ready["peer_url"],
                               "--duration", "0.6", "--impulse", "0.1", "--json", "--force", "--core", loop_core],
                              capture_output=True, text=True, timeout=60, cwd=ROOT, env=ENV)
    finally:
        es = stop_emulator(emu)
    assert proc.returncode in (0, 3), proc.stderr
    s = json.loads(proc.stdout)
    assert s["core"] == loop_core
    # A loop this aggressive may saturate long enough for the saturation guard to stop it (exit 3).
    assert s["reason"] in ("duration", "saturated"), s
    assert s["clamped_samples"] > 0, s
    assert s["max_command_v"] > 20.0
    assert s["max_sent_v"] <= 20.0
    assert es is not None and es["max_abs_voltage_v"] <= 20.0
    assert es["setpoints_rejected"]["beyond_limit"] == 0


def test_silent_link_ends_in_link_loss(loop_core):
    """The emulator frozen (SIGSTOP) sends nothing: after [link] loss_periods = 1000 periods (0.2 s)
    without a sample the controller stops with reason link_loss, exit code 3, 0 V sent."""
    emu, ready = start_emulator("steel-cantilever")
    ctl = subprocess.Popen([sys.executable, "-m", "controller.cli", "control", "steel-cantilever", "--link",
                            ready["peer_url"], "--duration", "30", "--json", "--core", loop_core], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
    try:
        time.sleep(2.0)
        assert ctl.poll() is None, ctl.stderr.read()
        emu.send_signal(signal.SIGSTOP)
        out, err = ctl.communicate(timeout=15)
    finally:
        emu.send_signal(signal.SIGCONT)
        if ctl.poll() is None:
            ctl.kill()
        stop_emulator(emu)
    assert ctl.returncode == 3, err
    s = json.loads(out)
    assert s["reason"] == "link_loss" and s["fault"] and s["stale_cycles"] >= 1000 and s["core"] == loop_core


def test_mismatched_amplifier_is_refused(tmp_path):
    """The emulator serves the built-in rig (4200 V clamp); a controller whose rig says 20 V must
    refuse it at the handshake (exit 2, both values named) and leave it disarmed."""
    rig = tmp_path / "aggressive.toml"
    rig.write_text(AGGRESSIVE.replace("weighting = 1e-4", "weighting = 50.0"))
    emu, ready = start_emulator("steel-cantilever")
    try:
        proc = subprocess.run([sys.executable, "-m", "controller.cli", "control", str(rig), "--link", ready["peer_url"],
                               "--duration", "1"], capture_output=True, text=True, timeout=60, cwd=ROOT, env=ENV)
    finally:
        es = stop_emulator(emu)
    assert proc.returncode == 2, proc.stderr
    assert "does not match" in proc.stderr and "4200 V" in proc.stderr and "20 V" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert es["commands"].get("ARM", 0) == 0 and es["max_abs_voltage_v"] == 0.0


def test_a_loop_that_only_saturates_is_stopped(loop_core):
    """A law scaled up a million times clamps every command; after 0.1 s of nothing but clamped
    commands the controller stops on its own (reason "saturated", a fault) and leaves 0 V."""
    import dataclasses

    from controller.runtime import loop as runtime

    from controller.method import runtime_design as rd
    from firmware_protocol.links import open_link
    from firmware_protocol.messages import CommandCode
    from plant_emulator.model import rig as rigmod

    d = rd.build(rigmod.load("steel-cantilever"))
    wild = dataclasses.replace(d, K=d.K * 1e6)
    emu, ready = start_emulator("steel-cantilever")
    try:
        link = open_link(ready["peer_url"], role="controller")
        ctl = runtime.Controller(wild, link, options=runtime.Options(duration=10.0, core=loop_core))
        ctl.connect()
        t0 = time.monotonic()
        reason = ctl.run(on_start=lambda: ctl.command(CommandCode.IMPULSE, node=4, amplitude=0.1, duration=1e-3))
        took = time.monotonic() - t0
        link.close()
    finally:
        es = stop_emulator(emu)
    s = ctl.summary()
    # The clamped-command guard, or the ADC guard when the sensors reach full scale first: both
    # are supervision stops of a loop that only saturates (issue 10 added the second).
    assert reason in ("saturated", "adc_saturated") and s["fault"] and s["core"] == loop_core, s
    assert took < 5.0
    assert s["max_sent_v"] <= d.clamp[0] and es["max_abs_voltage_v"] <= d.clamp[0]
    assert es["state"] == "IDLE"
