"""Protocol version 2 as the amplifier lives it: sessions (a replayed frame of an older session is
refused), what feeds the watchdog, the ESTOP release step, version negotiation, COMM and
OVERVOLTAGE, rx_bad; and the bench engineer's CLI (`piezohil amp`, `control` on a faulted
amplifier). Two processes over a pty where the wire matters; the emulator's summary is the
physical outcome (what it applied, and why it refused)."""
from __future__ import annotations

import json
import time

import pytest

from firmware_protocol.counters import Counters
from firmware_protocol.messages import (PROTOCOL_VERSION, CommandCode, Fault, Handshake, OutputChannel, Setpoint,
                                        State, Status)
from plant_emulator.model import rig as rigmod
from plant_emulator.emulator import Emulator, Options
from plant_emulator.safety import ESTOP_RELEASE_KEY, Safety

from test_emulator_twoproc import WATCHDOG, Emu, damped_rig  # noqa: F401  (fixture)


def test_a_replayed_older_session_is_refused_and_the_live_one_keeps_control(damped_rig):
    """The issue's attack: frames recorded in a longer, earlier session (4000 V, seq far ahead)
    replayed into a live one. v1 accepted them as newer, held 4000 V and locked the live controller
    out; v2 refuses every one (another session) and the live setpoints go on being applied."""
    emu = Emu(damped_rig, "--no-schedule")
    try:
        assert emu.command(CommandCode.ARM).state is State.ARMED
        old = emu.session
        emu.stream([100.0], 0.2)
        recorded = [Setpoint(20000 + i, (4000.0,), old) for i in range(50)]  # what a recorder kept
        assert emu.command(CommandCode.DISARM).state is State.IDLE
        assert emu.session != old  # every way out of ARMED starts a new session
        assert emu.command(CommandCode.ARM).state is State.ARMED
        emu.stream([50.0], 0.1)
        for m in recorded:
            emu.send(m)
        emu.stream([50.0], 0.2)
        st = emu.wait(Status, 1.0)
        # the newest accepted setpoint is a live one (a replayed seq 200xx would have locked them out)
        assert st.state is State.ARMED and (emu.seq - st.ack_seq) & 0xFFFF < 50, (st, emu.seq)
        # An old ARM replayed after a DISARM does not arm the amplifier either.
        assert emu.command(CommandCode.DISARM).state is State.IDLE
        assert emu.command(CommandCode.ARM, session=old).state is State.IDLE
    finally:
        summary = emu.finish()
    assert summary["setpoints_rejected"]["session"] >= 45  # pty: nothing is lost, but allow a few
    assert summary["max_abs_voltage_v"] == pytest.approx(100.0, abs=5250 / 32767)  # never 4000 V
    assert summary["command_refusals"]["ARM:session"] == 1


def test_heartbeats_do_not_feed_the_watchdog(damped_rig):
    """The spec: only accepted setpoints feed the output watchdog; STATUS_CTRL at 50 Hz alone
    faults WATCHDOG after the period the handshake announces."""
    emu = Emu(damped_rig, "--no-schedule")
    try:
        assert emu.handshake.watchdog_ms == round(WATCHDOG * 1000) and emu.handshake.version == PROTOCOL_VERSION
        assert emu.command(CommandCode.ARM).state is State.ARMED
        faulted, i = None, 0
        end = time.monotonic() + 10 * WATCHDOG  # generous: a loaded host delays both processes
        while faulted is None and time.monotonic() < end:
            i += 1
            emu.send(Status(i & 0xFF, State.ARMED, session=emu.session))
            faulted = emu.pump(0.02, until=lambda m: type(m) is Status and m.state is State.FAULT)
        assert faulted is not None and faulted.faults == Fault.WATCHDOG
    finally:
        summary = emu.finish()
    assert summary["controller_heartbeats"] >= 5 and summary["watchdog_trips"] == 1


def test_a_controller_of_another_version_faults_protocol(damped_rig):
    emu = Emu(damped_rig, "--no-schedule")
    try:
        emu.send(Status(7, State.IDLE, version=1))
        st = emu.wait(Status, 2.0, lambda m: m.state is State.FAULT)
        assert st.faults & Fault.PROTOCOL
        assert emu.command(CommandCode.ARM).state is State.FAULT  # refused until cleared
        assert emu.command(CommandCode.CLEAR_FAULT).state is State.IDLE
    finally:
        summary = emu.finish()
    assert summary["protocol_mismatches"] == 1


def test_controller_refuses_an_amplifier_of_another_version_by_name():
    from controller.runtime.loop import check_handshake

    class D:  # only what check_handshake reads
        n_outputs, n_inputs, dt = 1, 0, 2e-4
        clamp = [100.0]
        sensor_kinds, sensor_full_scale, rate_hz = [], [], 5000

    hs = Handshake((OutputChannel(125.0, 100.0),), (), version=1)
    (problem,) = check_handshake(D, hs)
    assert "protocol version 1" in problem and f"version {PROTOCOL_VERSION}" in problem
    assert check_handshake(D, Handshake((OutputChannel(125.0, 100.0),), (), watchdog_ms=200)) == []
    # a watchdog shorter than 5 loop periods, a limit below the clamp: refused, each named
    probs = check_handshake(D, Handshake((OutputChannel(125.0, 90.0),), (), watchdog_ms=0))
    assert len(probs) == 2 and "limit 90 V" in probs[0] and "watchdog" in probs[1]


def test_safety_state_table_for_commands():
    """Every command in every state (README's table), on the safety logic alone."""
    def make(state):
        s = Safety([100.0], watchdog=0.1, session=7)
        if state in ("ARMED", "FAULT", "ESTOP_A"):
            assert s.arm(0.0, 7)
        if state == "FAULT":
            s.tick(1.0)  # watchdog
        if state in ("ESTOP", "ESTOP_A"):
            s.estop()
        return s

    names = {0: "IDLE", 1: "ARMED", 2: "FAULT", 3: "ESTOP"}
    for start in ("IDLE", "ARMED", "FAULT", "ESTOP"):
        s = make(start)
        ses = s.session
        s.arm(0.0, ses)
        assert names[s.state] == {"IDLE": "ARMED", "ARMED": "ARMED", "FAULT": "FAULT", "ESTOP": "ESTOP"}[start]
        s = make(start)
        s.arm(0.0, ses ^ 0x100)
        assert names[s.state] == start  # a wrong session never arms
        s = make(start)
        s.disarm()
        assert names[s.state] == {"IDLE": "IDLE", "ARMED": "IDLE", "FAULT": "FAULT", "ESTOP": "ESTOP"}[start]
        s = make(start)
        s.clear_fault(s.session)
        assert names[s.state] == {"IDLE": "IDLE", "ARMED": "ARMED", "FAULT": "IDLE", "ESTOP": "ESTOP"}[start]
        s = make(start)
        s.clear_fault(s.session, ESTOP_RELEASE_KEY)
        assert names[s.state] == {"IDLE": "IDLE", "ARMED": "ARMED", "FAULT": "IDLE", "ESTOP": "IDLE"}[start]
        s = make(start)
        s.estop()
        assert names[s.state] == "ESTOP"
    # sessions: a new one on every way out of ARMED, none otherwise
    s = Safety([100.0], 0.1, session=65535)
    s.arm(0.0, 65535)
    s.disarm()
    assert s.session == 1  # wraps, never 0
    s.clear_fault(1)
    assert s.session == 1


def test_overvoltage_is_a_warning_and_comm_a_fault():
    s = Safety([100.0], 0.1, session=3)
    s.arm(0.0, 3)
    assert s.setpoint(1, (150.0,), 0.0, 3) == "beyond_limit"
    assert s.state == 1 and s.faults == Fault.OVERVOLTAGE  # warning: still ARMED, not applied
    assert s.tick(0.01) == [0.0]
    s.clear_fault(3)
    assert s.faults == 0 and s.state == 1
    emu = Emulator(rigmod.load("steel-cantilever"), Options(rate=2000, schedule=False), session=9)
    emu.command(CommandCode.ARM, session=9)
    c = Counters()
    for k in range(5):
        c.bad_crc += 4  # 20 within one 100 ms window
        emu.watch_link(c)
        emu.step()
    assert emu.safety.state == 2 and emu.safety.faults & Fault.COMM


def test_rx_bad_counts_damage_not_own_echoes():
    emu = Emulator(rigmod.load("steel-cantilever"), Options(rate=2000, schedule=False), session=9)
    c = Counters(own_dropped=500, other_node=7, bad_crc=2, truncated=1)
    st = emu.status(1, c)
    assert st.rx_bad == 3 and st.session == 9


def test_cli_amp_and_control_on_a_faulted_amplifier(damped_rig, cli, tmp_path):
    """A watchdog fault left by a dead controller: `control` says what and how to clear it (exit 3,
    not silence), `amp clear` clears it, `amp status --json` reads it by name; an ESTOP needs
    `amp clear --estop`."""
    emu = Emu(damped_rig, "--no-schedule")
    url = emu.ready["peer_url"]
    try:
        emu.link.close()  # the CLI is the controller now
        r = cli("amp", "arm", "--link", url, "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["state"] == "ARMED", r.stderr
        time.sleep(WATCHDOG + 0.3)  # no setpoints: the watchdog faults it
        r = cli("amp", "status", "--link", url, "--json")
        out = json.loads(r.stdout)
        assert r.returncode == 3 and out["state"] == "FAULT" and out["faults"] == ["WATCHDOG"]
        assert "piezohil amp clear" in out["note"]
        r = cli("control", damped_rig, "--link", url, "--rate", "2000", "--duration", "0.5")
        assert r.returncode == 3
        assert "amplifier is in FAULT (WATCHDOG)" in r.stderr and f"piezohil amp clear --link {url}" in r.stderr
        r = cli("amp", "clear", "--link", url)
        assert r.returncode == 0 and "amplifier IDLE" in r.stdout
        r = cli("amp", "estop", "--link", url, "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["faults"] == ["ESTOP"]
        r = cli("amp", "clear", "--link", url, "--json")
        assert r.returncode == 3 and json.loads(r.stdout)["state"] == "ESTOP"
        r = cli("amp", "clear", "--estop", "--link", url, "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["state"] == "IDLE"
        r = cli("control", damped_rig, "--link", url, "--rate", "2000", "--duration", "0.3", "--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["reason"] == "duration"
    finally:
        emu.proc.terminate()
        emu.proc.communicate(timeout=20)


def test_mirrored_constants_agree():
    """safety.py and emulator.py take the wire constants from firmware_protocol; heartbeat = DBC."""
    from controller.runtime import loop as runtime
    from firmware_protocol import capacity, dbc, layout, messages
    from plant_emulator import emulator, safety

    assert safety.ESTOP_RELEASE_KEY == layout.ESTOP_RELEASE_KEY
    assert (emulator.COMM_BAD_FRAMES, emulator.COMM_WINDOW) == (messages.COMM_BAD_FRAMES, messages.COMM_WINDOW)
    assert dbc.CONTROLLER_HEARTBEAT_MS == runtime.HEARTBEAT_PERIOD * 1000 == 1000 / capacity.CTRL_HEARTBEAT_HZ
    assert (safety.IDLE, safety.ARMED, safety.FAULT, safety.ESTOP) == tuple(messages.State)
