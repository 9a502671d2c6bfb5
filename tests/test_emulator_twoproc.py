"""The emulator as a second OS process on a pty; this process is the controller, opening the
peer end with the protocol's serial link. No mocks, no timing assertions: waits are generous
and only behaviour is checked (states, counts, values against closed forms)."""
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

from firmware_protocol.links import open_link
from firmware_protocol.messages import Command, CommandCode, Handshake, InputKind, Sample, Setpoint, State, Status
from plant_emulator.model import rig as rigmod, truth as truthmod

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
       "PYTHONUNBUFFERED": "1"}
# The built-in rig without its [link] timing lines, which each test sets itself.
RIG_TEXT = "\n".join(ln for ln in (ROOT / "plant_emulator" / "rigs" / "steel-cantilever.toml").read_text().splitlines()
                     if not ln.startswith(("watchdog =", "loss_periods =")))
# Long enough that this test process, on a shared 2-core VM that stalls for tens of ms at times,
# never trips it while streaming; short enough that a deliberate silence does within the waits.
WATCHDOG = 0.25


class Emu:
    """``piezohil emulate`` in a subprocess plus a controller link to it."""

    def __init__(self, rig: str, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", rig, "--link", "pty",
                                      *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=ENV, cwd=ROOT)
        line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"emulator did not start: {self.proc.stderr.read()}")
        self.ready = json.loads(line)
        assert self.ready["event"] == "ready"
        self.link = open_link(self.ready["peer_url"], role="controller")
        self.status: Status | None = None
        self.samples: list[Sample] = []
        self.handshake = self.wait(Handshake, 5.0)
        self.sent = 0
        self.send(Status(1))  # be heard: samples and heartbeats start
        self.seq = 0

    def send(self, msg) -> None:
        self.link.send(msg)
        self.sent += 1

    @property
    def session(self) -> int:
        """The amplifier's current session (protocol v2): its newest Status, else the handshake."""
        return self.status.session if self.status is not None else self.handshake.session

    def pump(self, seconds: float, until=None):
        """Receive for up to ``seconds``, keeping the newest Status and every Sample."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.link.recv(0.01)
            if m is None:
                continue
            if type(m) is Status:
                self.status = m
            elif type(m) is Sample:
                self.samples.append(m)
            if until is not None and until(m):
                return m
        return None

    def wait(self, kind, seconds: float, pred=lambda m: True):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.link.recv(0.05)
            if type(m) is Status:
                self.status = m
            elif type(m) is Sample:
                self.samples.append(m)
            if type(m) is kind and pred(m):
                return m
        raise AssertionError(f"no {kind.__name__} within {seconds} s (status {self.status})")

    def command(self, code, **kw) -> Status:
        """Send a command; the first Status that counts it as received (rx_ok) answers it."""
        if code < 16:  # state commands carry the session (protocol v2)
            kw.setdefault("session", self.session)
        self.send(Command(code, **kw))
        return self.wait(Status, 2.0, lambda m: m.rx_ok == self.sent & 0xFFFF)

    def stream(self, volts, seconds: float):
        """Answer every sample with a setpoint (as a controller does) for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.link.recv(0.01)
            if type(m) is Sample:
                self.samples.append(m)
                self.seq = (self.seq + 1) & 0xFFFF
                self.send(Setpoint(self.seq, tuple(volts), self.session))
            elif type(m) is Status:
                self.status = m

    def finish(self) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=20)
        self.link.close()
        assert self.proc.returncode == 0, err
        lines = [json.loads(x) for x in out.strip().splitlines()]
        assert lines[-1]["event"] == "summary"
        return lines[-1]


@pytest.fixture
def damped_rig(tmp_path):
    p = tmp_path / "damped.toml"
    p.write_text(RIG_TEXT.replace('[link]\nurl = "auto"', f'[link]\nurl = "pty"\nwatchdog = {WATCHDOG}')
                 + "\n[emulator]\ndamping = 0.05\nrate = 2000.0\n")
    return str(p)


def test_handshake_samples_and_static_strain_under_voltage(damped_rig):
    """Handshake as the rig says; a held 1000 V settles (5 % damping) to the static strains of
    beam theory: element 1 hogs with curvature -Mf V / EI1, the others stay straight."""
    emu = Emu(damped_rig, "--no-schedule")
    try:
        hs = emu.handshake
        assert hs.rate_hz == 2000 and len(hs.outputs) == 1
        assert hs.outputs[0].limit == pytest.approx(4200.0, abs=hs.outputs[0].full_scale / 65535)
        assert hs.outputs[0].full_scale > 4200.0
        assert [i.kind for i in hs.inputs] == [InputKind.STRAIN] * 3 + [InputKind.DISPLACEMENT]
        emu.pump(0.2)
        seqs = [s.seq for s in emu.samples]
        assert len(seqs) > 50 and all(b > a for a, b in zip(seqs, seqs[1:]))
        # Device time is the step index times 500 us (2 kHz), the seq that index modulo 2^16.
        assert all(s.device_time_us % 500 == 0 and (s.device_time_us // 500) & 0xFFFF == s.seq
                   for s in emu.samples)
        assert all(abs(s.readings[0]) < 1e-7 for s in emu.samples)  # at rest, 0 V: noise only
        assert emu.command(CommandCode.ARM).state is State.ARMED
        emu.samples.clear()
        emu.stream([1000.0], 0.6)
        assert emu.status.state is State.ARMED
        late = np.array([s.readings for s in emu.samples[-100:]])
        assert emu.command(CommandCode.DISARM).state is State.IDLE
    finally:
        summary = emu.finish()
    r = rigmod.load(damped_rig)
    sec = truthmod.build(r).beam.sections[0]
    kappa = -sec.moment_per_volt * 1000.0 / sec.rigidity
    expect0 = sec.neutral_axis * kappa  # lower surface of the host
    # Settled to 1 %: exp(-zeta w1 t) after 0.4 s is ~1e-7; tolerance = noise (1e-8) and ADC steps.
    assert np.mean(late[:, 0]) == pytest.approx(expect0, rel=0.01)
    assert np.abs(np.mean(late[:, 1:3], axis=0)).max() < 3e-8
    L1, L = 0.05, 0.15
    assert np.mean(late[:, 3]) == pytest.approx(kappa * L1**2 / 2 + kappa * L1 * (L - L1), rel=0.01)
    assert summary["setpoints_accepted"] > 100 and summary["max_abs_voltage_v"] == pytest.approx(1000.0, abs=5250 / 32767)
    assert summary["reason"] == "stopped" and summary["state"] == "IDLE"


def test_arming_watchdog_and_rejections(damped_rig):
    emu = Emu(damped_rig, "--no-schedule")
    try:
        # Not armed: setpoints are refused and the outputs stay at 0 V.
        emu.stream([500.0], 0.1)
        assert emu.status.state is State.IDLE and emu.status.rejected > 0
        assert all(abs(s.readings[3]) < 1e-6 for s in emu.samples)
        assert emu.command(CommandCode.ARM).state is State.ARMED
        emu.stream([100.0], 0.1)
        # Beyond the clamp (representable: full scale is 1.25 x clamp), then out of sequence, then stale seq.
        assert emu.status.state is State.ARMED
        emu.send(Setpoint(emu.seq + 1, (5000.0,), emu.session))
        emu.send(Setpoint(emu.seq, (50.0,), emu.session))
        emu.stream([100.0], 0.05)
        assert emu.status.state is State.ARMED
        # Silence: the watchdog trips within its time and reports the fault.
        st = emu.wait(Status, 2.0, lambda m: m.state is State.FAULT)
        assert st.faults & 0x08  # WATCHDOG
        emu.stream([100.0], 0.05)  # refused while faulted
        assert emu.command(CommandCode.ARM).state is State.FAULT  # arming refused until cleared
        assert emu.command(CommandCode.CLEAR_FAULT).state is State.IDLE
        assert emu.command(CommandCode.ARM).state is State.ARMED
        emu.stream([0.0], 0.05)
    finally:
        summary = emu.finish()
    rej = summary["setpoints_rejected"]
    assert rej["beyond_limit"] == 1 and rej["out_of_sequence"] == 1
    assert rej["not_armed"] > 0
    assert summary["watchdog_trips"] == 1 and summary["faults_seen"] & 0x08 and summary["faults"] == 0
    assert summary["max_abs_voltage_v"] <= 4200.0 and summary["max_abs_voltage_v"] == pytest.approx(100.0, abs=5250 / 32767)


def test_estop_latches_until_cleared(damped_rig):
    emu = Emu(damped_rig, "--no-schedule")
    try:
        assert emu.command(CommandCode.ARM).state is State.ARMED
        emu.stream([2000.0], 0.1)
        st = emu.command(CommandCode.ESTOP)
        assert st.state is State.ESTOP and st.faults & 0x20
        emu.stream([2000.0], 0.1)  # ignored
        assert emu.command(CommandCode.ARM).state is State.ESTOP
        assert emu.command(CommandCode.DISARM).state is State.ESTOP
        emu.samples.clear()
        emu.pump(0.3)
        # 0 V since the e-stop: the 5 %-damped beam has rung down towards rest (1000x below 2000 V's).
        r = rigmod.load(damped_rig)
        sec = truthmod.build(r).beam.sections[0]
        at_2000 = abs(sec.neutral_axis * sec.moment_per_volt * 2000.0 / sec.rigidity)
        assert max(abs(s.readings[0]) for s in emu.samples[-50:]) < 1e-2 * at_2000
        # protocol v2: the latch needs the deliberate step, CLEAR_FAULT with the release key
        assert emu.command(CommandCode.CLEAR_FAULT).state is State.ESTOP
        assert emu.command(CommandCode.CLEAR_FAULT, key=0x5AFE).state is State.IDLE
        assert emu.command(CommandCode.ARM).state is State.ARMED
    finally:
        summary = emu.finish()
    assert summary["command_refusals"]["CLEAR_FAULT:estop_key"] == 1
    assert summary["estops"] == 1 and summary["setpoints_rejected"]["not_armed"] > 0


def test_impulse_command_rings_the_tip_as_the_modes_say(tmp_path):
    """IMPULSE 0.1 N for 1 ms at the tip of the undamped beam: the tip's peak deflection equals
    the modal closed-form response's (ADC resolution 3e-8 m, noise 5e-8 m)."""
    emu = Emu("steel-cantilever", "--no-schedule", "--rate", "5000")
    try:
        emu.pump(0.05)
        emu.command(CommandCode.IMPULSE, node=4, amplitude=0.1, duration=0.001)
        emu.samples.clear()
        emu.pump(0.3)
    finally:
        summary = emu.finish()
    tip = np.array([s.readings[3] for s in emu.samples])
    T = truthmod.build(rigmod.load("steel-cantilever"))
    t = np.arange(0, 0.25, 1e-5)
    w, phi = T.omega, T.Y[3]
    F, Tp = 0.1, 1e-3
    # Rectangular pulse on an undamped mode: (phi F / w^2) [(1 - cos w t) - (1 - cos w (t - Tp)) H(t - Tp)].
    resp = sum(phi[i] ** 2 * F / w[i] ** 2 * ((1 - np.cos(w[i] * t))
               - np.where(t > Tp, 1 - np.cos(w[i] * (t - Tp)), 0.0)) for i in range(T.n_modes))
    # Sampling at 5 kHz sees the peak of the dominant 138 Hz mode within cos(pi 138 / 5000) ~ 0.4 %.
    assert np.max(np.abs(tip)) == pytest.approx(np.max(np.abs(resp)), rel=0.03), summary
    assert summary["excitations"] == 1


def test_bad_emulator_table_exits_2_naming_file_and_field(tmp_path, cli):
    p = tmp_path / "bad.toml"
    p.write_text(RIG_TEXT + "\n[emulator]\nrefine = -2\n")
    r = cli("emulate", str(p), "--link", "pty", "--duration", "0.1")
    assert r.returncode == 2
    assert str(p) in r.stderr and "emulator.refine" in r.stderr


def test_sigint_and_duration_end_cleanly(damped_rig):
    emu = Emu(damped_rig, "--no-schedule")
    assert emu.command(CommandCode.ARM).state is State.ARMED
    emu.stream([300.0], 0.1)
    emu.proc.send_signal(signal.SIGINT)
    # The last word on the link is a Status at 0 V, disarmed.
    st = emu.wait(Status, 5.0, lambda m: m.state is State.IDLE)
    assert st.faults == 0
    out, err = emu.proc.communicate(timeout=20)
    emu.link.close()
    assert emu.proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["event"] == "summary" and summary["reason"] == "stopped" and summary["state"] == "IDLE"
    # --duration: device time, then a clean exit with the summary.
    r = subprocess.run([sys.executable, "-m", "controller.cli", "emulate", damped_rig, "--link", "pty",
                        "--duration", "0.2"], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["reason"] == "duration" and summary["device_time_s"] == pytest.approx(0.2)
    assert summary["steps"] + summary["missed_steps"] == 400


CAN_CONTROLLER = r"""
import json, sys, time
from firmware_protocol.links import open_link
from firmware_protocol.messages import Command, CommandCode, Handshake, Sample, Setpoint, Status
link = open_link(sys.argv[1], role="controller")
hs, st, n, seq = None, None, 0, 0
end = time.monotonic() + 10
while hs is None and time.monotonic() < end:
    m = link.recv(0.1)
    hs = m if type(m) is Handshake else None
link.send(Status(1))
link.send(Command(CommandCode.ARM, session=hs.session))
end = time.monotonic() + 1.0
while time.monotonic() < end:
    m = link.recv(0.05)
    if type(m) is Status:
        st = m
    elif type(m) is Sample:
        n += 1
        seq = (seq + 1) & 0xFFFF
        link.send(Setpoint(seq, (50.0,), hs.session))
armed = st is not None and st.state.name == "ARMED"
link.send(Command(CommandCode.DISARM))
link.close()
print(json.dumps({"handshake": hs is not None, "outputs": len(hs.outputs) if hs else 0, "armed": armed, "samples": n}))
"""


def test_udp_multicast_can_in_a_network_namespace(damped_rig, in_netns):
    """The same emulator on a python-can bus (udp_multicast, both processes in a private
    namespace whose only interface is lo). Frames may be lost on it: only behaviour is checked."""
    url = "can://udp_multicast/239.74.163.2"
    ns = in_netns
    emu = subprocess.Popen([*ns, sys.executable, "-m", "controller.cli", "emulate", damped_rig, "--link", url,
                            "--duration", "4", "--no-schedule"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, env=ENV, cwd=ROOT)
    ready = json.loads(emu.stdout.readline())
    assert ready["event"] == "ready" and ready["peer_url"] is None
    ctl = subprocess.run([*ns, sys.executable, "-c", CAN_CONTROLLER, url], capture_output=True, text=True,
                         env=ENV, cwd=ROOT, timeout=60)
    assert ctl.returncode == 0, ctl.stderr
    seen = json.loads(ctl.stdout.strip().splitlines()[-1])
    out, err = emu.communicate(timeout=30)
    assert emu.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert seen["handshake"] and seen["outputs"] == 1 and seen["armed"] and seen["samples"] > 100
    assert summary["reason"] == "duration" and summary["setpoints_accepted"] > 100
    assert summary["max_abs_voltage_v"] == pytest.approx(50.0, abs=5250 / 32767)
    assert summary["link"]["own_dropped"] > 0  # multicast echoes our own frames; the link drops them
