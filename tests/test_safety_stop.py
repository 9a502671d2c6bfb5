"""Every way the controller can stop leaves the amplifier at 0 V within a stated time, measured over a
real pty link with the emulator in a second OS process and the controller in a third (``piezohil
control``) or in this one.

The emulator runs with ``--trace``: every change of its safety state and of its outputs between
exactly 0 V and energised, stamped with CLOCK_MONOTONIC (system-wide, so this process's
``time.monotonic()`` at a signal, the controller's ``ended_monotonic_s`` and a fault wrapper's
``died_monotonic_s`` are on the same clock). Time to 0 V is from the stop event to the first trace
event at 0 V and not ARMED.

Stated bounds (generous for a shared 2-core VM whose processes stall for tens of ms; typical
figures are in docs/RELIABILITY.md):
- controller-initiated stops (duration, SIGINT, SIGTERM, exception in the law): 0 V and IDLE
  (DISARM received) within ``STOP_BOUND`` = 0.1 s. The expected figure is one emulator step
  (0.2 ms) plus the pty.
- stops where the controller cannot speak (link dies, SIGKILL): the amplifier's watchdog
  (``WATCHDOG`` = 0.2 s in the test rig) drives 0 V and FAULT: time to 0 V in
  [WATCHDOG - 0.05 s, WATCHDOG + 0.1 s] from the death or the kill. The watchdog counts from the
  last setpoint, which is up to a period before the event, or longer when the controller process
  stalled just before it (the lower margin).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller.runtime import loop as runtime

from controller.method import runtime_design as rd
from firmware_protocol.links import open_link
from plant_emulator.model import rig as rigmod

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
       "PYTHONUNBUFFERED": "1"}
WATCHDOG = 0.2  # s: long beside this VM's stalls, short enough to measure in a fast test
STOP_BOUND = 0.1  # s
RIG_TEXT = (ROOT / "plant_emulator" / "rigs" / "steel-cantilever.toml").read_text().replace(
    '[link]\nurl = "auto"', f'[link]\nurl = "pty"\nwatchdog = {WATCHDOG}')
MEASURED: dict[str, float] = {}


@pytest.fixture(scope="module")
def rig_and_design(tmp_path_factory):
    d = tmp_path_factory.mktemp("safety")
    rig = d / "watchdog-rig.toml"
    rig.write_text(RIG_TEXT)
    design = rd.build(rigmod.load(rig))
    path = design.save(d / "design.npz")
    return str(rig), str(path), design


class Emulator:
    """``piezohil emulate --trace`` in its own process."""

    def __init__(self, rig: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", rig, "--link", "pty",
                                      "--no-schedule", "--trace"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=ENV, cwd=ROOT)
        line = self.proc.stdout.readline()
        assert line, self.proc.stderr.read()
        self.peer = json.loads(line)["peer_url"]

    def finish(self) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=20)
        assert self.proc.returncode == 0 and "Traceback" not in err, err
        return json.loads(out.strip().splitlines()[-1])


def controller_proc(design: str, peer: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "controller.cli", "control", design, "--link", peer, "--json",
                             "--impulse", "0.1", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=ENV, cwd=ROOT)


def wait_energised(emu: Emulator, ctl: subprocess.Popen, seconds: float = 1.5) -> None:
    """Let the controller arm and drive the beam (it rings from the impulse) for a while."""
    time.sleep(seconds)
    assert ctl.poll() is None, ctl.communicate()


def time_to_zero(summary: dict, t_event: float, earliest: float = 0.01) -> tuple[float, dict]:
    """(s from ``t_event`` to the first trace event at 0 V and not ARMED, that event). The
    trace must show the outputs energised while ARMED before the event."""
    trace = summary["trace"]
    assert any(e["state"] == "ARMED" and e["v"] > 0 and e["mono_s"] < t_event for e in trace), trace[:10]
    zero = [e for e in trace if e["mono_s"] >= t_event - earliest and e["v"] == 0.0 and e["state"] != "ARMED"]
    assert zero, trace[-10:]
    last = trace[-1]
    assert last["v"] == 0.0 and last["state"] != "ARMED"  # and it stayed there
    return zero[0]["mono_s"] - t_event, zero[0]


def record(name: str, dt: float, record_property) -> None:
    MEASURED[name] = dt
    record_property("time_to_0v_s", dt)
    print(f"\nSAFETY time to 0 V, {name}: {dt * 1e3:.2f} ms")


def finish_controller(ctl: subprocess.Popen, code: int) -> dict:
    out, err = ctl.communicate(timeout=20)
    assert ctl.returncode == code, err
    assert "Traceback" not in err, err
    return json.loads(out)


@pytest.mark.parametrize("how", ["duration", "sigint", "sigterm"])
def test_controller_stops_drive_0v_and_disarm(rig_and_design, how, loop_core, record_property):
    rig, design, _ = rig_and_design
    emu = Emulator(rig)
    try:
        if how == "duration":
            ctl = controller_proc(design, emu.peer, "--duration", "1.5", "--core", loop_core)
            out = finish_controller(ctl, 0)
            assert out["reason"] == "duration"
            t_stop = out["ended_monotonic_s"]  # after 0 V + DISARM went out
        else:
            ctl = controller_proc(design, emu.peer, "--core", loop_core)
            wait_energised(emu, ctl)
            t_stop = time.monotonic()
            ctl.send_signal(signal.SIGINT if how == "sigint" else signal.SIGTERM)
            out = finish_controller(ctl, 0)
            assert out["reason"] == "stopped"
        time.sleep(0.1)
    finally:
        summary = emu.finish()
    assert out["core"] == loop_core
    dt, ev = time_to_zero(summary, t_stop)
    record(f"{how} (core {loop_core})", dt, record_property)
    assert dt <= STOP_BOUND and ev["state"] == "IDLE"  # DISARM arrived: not a watchdog fault
    assert summary["watchdog_trips"] == 0
    assert out["max_sent_v"] <= out["clamp_v"][0] and summary["max_abs_voltage_v"] <= summary["clamp_v"][0]


def test_exception_in_the_law_drives_0v_and_disarms(rig_and_design, loop_core, record_property):
    """The controller in this process; its law raises after 2000 updates."""
    rig, _, design = rig_and_design
    emu = Emulator(rig)
    t_raise = []
    try:
        link = open_link(emu.peer, role="controller")
        ctl = runtime.Controller(design, link, None, runtime.Options(duration=10.0, core=loop_core))
        assert ctl.core == loop_core
        update, calls = ctl.update, [0]

        def failing_update(sample):
            calls[0] += 1
            if calls[0] > 2000:
                t_raise.append(time.monotonic())
                raise FloatingPointError("injected failure in the law")
            return update(sample)

        ctl.update = failing_update
        ctl.connect()
        reason = ctl.run(on_start=lambda: ctl.command(runtime.CommandCode.IMPULSE, node=4, amplitude=0.1,
                                                      duration=0.001))
        link.close()
        time.sleep(0.1)
    finally:
        summary = emu.finish()
    assert reason == "law_error" and "injected failure" in ctl.stats.faults[0]
    dt, ev = time_to_zero(summary, t_raise[0])
    record(f"exception in the law (core {loop_core})", dt, record_property)
    assert dt <= STOP_BOUND and ev["state"] == "IDLE"


@pytest.mark.parametrize("mode", ["silent", "close"])
def test_link_death_ends_in_0v_by_the_watchdog(rig_and_design, mode, loop_core, record_property):
    """The controller's link dies 1 s in (fault wrapper: silent = a cut cable, close = the port
    vanishes). The controller's 0 V + DISARM cannot get through, so the amplifier's watchdog acts
    from its last setpoint: 0 V and FAULT about WATCHDOG after the death."""
    rig, design, _ = rig_and_design
    emu = Emulator(rig)
    try:
        ctl = controller_proc(design, emu.peer, "--faults", f"die=1.0,die_mode={mode}", "--core", loop_core)
        out = finish_controller(ctl, 3)
        assert out["core"] == loop_core
        assert out["reason"] == ("link_loss" if mode == "silent" else "link_closed")
        t_death = out["faults_injected"]["died_monotonic_s"]
        time.sleep(WATCHDOG + 0.2)
    finally:
        summary = emu.finish()
    dt, ev = time_to_zero(summary, t_death)
    record(f"link dies ({mode}, core {loop_core})", dt, record_property)
    assert WATCHDOG - 0.05 <= dt <= WATCHDOG + 0.1 and ev["state"] == "FAULT"
    assert summary["watchdog_trips"] == 1


def test_sigkill_ends_in_0v_by_the_watchdog(rig_and_design, record_property):
    rig, design, _ = rig_and_design
    emu = Emulator(rig)
    try:
        ctl = controller_proc(design, emu.peer)
        wait_energised(emu, ctl)
        t_kill = time.monotonic()
        ctl.kill()
        ctl.communicate(timeout=20)
        assert ctl.returncode == -signal.SIGKILL
        time.sleep(WATCHDOG + 0.2)
    finally:
        summary = emu.finish()
    dt, ev = time_to_zero(summary, t_kill)
    record("SIGKILL", dt, record_property)
    assert WATCHDOG - 0.05 <= dt <= WATCHDOG + 0.1 and ev["state"] == "FAULT"
    assert summary["watchdog_trips"] == 1


def test_exception_at_start_up_after_arming_disarms(rig_and_design, record_property):
    """Bug found and fixed here: an exception in ``on_start`` (after ARM went out, e.g. an
    excitation command that cannot be built) escaped ``Controller.run`` without 0 V + DISARM, so
    the amplifier stayed ARMED until its watchdog faulted it. Now it is disarmed at once."""
    rig, _, design = rig_and_design
    emu = Emulator(rig)
    t_raise = []
    try:
        link = open_link(emu.peer, role="controller")
        ctl = runtime.Controller(design, link, None, runtime.Options(duration=10.0))
        ctl.connect()

        def failing_start():
            t_raise.append(time.monotonic())
            raise KeyError("excitation node")

        reason = ctl.run(on_start=failing_start)
        link.close()
        time.sleep(WATCHDOG + 0.1)  # long enough for the watchdog to show if DISARM had not come
    finally:
        summary = emu.finish()
    assert reason == "law_error" and "start-up" in ctl.stats.faults[0]
    trace = summary["trace"]
    assert any(e["state"] == "ARMED" for e in trace)
    zero = [e for e in trace if e["mono_s"] >= t_raise[0] - 0.01 and e["state"] != "ARMED"]
    dt = zero[0]["mono_s"] - t_raise[0]
    record("exception at start-up", dt, record_property)
    assert zero[0]["state"] == "IDLE" and dt <= STOP_BOUND and summary["watchdog_trips"] == 0
