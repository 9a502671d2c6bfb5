"""`piezohil dbc RIG` against the emulator, as a CAN engineer meets it: cantools and the DBC alone
(plus the spec's serial framing, COBS + CRC-32, written out here with `cobs` and `zlib`), no
piezohil codec on the sending or decoding side, the emulator a second OS process on a pty.

A setpoint of X V encoded with the rig's DBC is applied as X V (within half a count of its full
scale: the int16 rounding), and every SAMPLE decodes to the emulator's reading within one count
(the reference is the reading as the handshake's scales decode it, and the static strain under
the held voltage, from beam theory, to 1 %)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cantools
import numpy as np
import pytest
import serial
from cobs import cobs

from firmware_protocol.dbc import generate_dbc
from firmware_protocol.messages import PROTOCOL_VERSION
from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.wire import describe

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "PYTHONUNBUFFERED": "1"}
RIG_TEXT = (ROOT / "plant_emulator" / "rigs" / "steel-cantilever.toml").read_text()


@pytest.fixture
def rig_path(tmp_path):
    p = tmp_path / "damped.toml"
    p.write_text(RIG_TEXT.replace('[link]\nurl = "auto"', '[link]\nurl = "pty"\nwatchdog = 0.25')
                 + "\n[emulator]\ndamping = 0.05\nrate = 2000.0\n")
    return str(p)


def dbc_text(rig: str, fd: bool) -> str:
    r = subprocess.run([sys.executable, "-m", "controller.cli", "dbc", rig] + (["--fd"] if fd else []),
                       capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_rig_dbc_scales_name_and_lengths_follow_the_handshake(rig_path):
    """The DBC's factors are the handshake's full scales / 32767 (not the 200 V / 1e-3 defaults),
    each signal is named for its sensor, the lengths are the wire's and the cycle time the rate's."""
    spec = describe(rigmod.load(rig_path))
    hs = spec.handshake()
    for fd in (False, True):
        db = cantools.database.load_string(dbc_text(rig_path, fd), database_format="dbc")
        sp, sa = db.get_message_by_name("SETPOINT"), db.get_message_by_name("SAMPLE")
        (v0,) = [s for s in sp.signals if s.name.startswith("V")]
        assert v0.name == "V0_act_e1" and v0.scale == hs.outputs[0].full_scale / 32767 and v0.unit == "V"
        assert "PZT actuator on element 1" in v0.comment
        names = [s.name for s in sa.signals if s.name.startswith("R")]
        assert sorted(names) == ["R0_strain_e1", "R1_strain_e2", "R2_strain_e3", "R3_disp_n4"]
        for name, ch in zip(sorted(names), hs.inputs):
            assert sa.get_signal_by_name(name).scale == ch.full_scale / 32767
        assert sa.get_signal_by_name("R3_disp_n4").unit == "m" and sa.get_signal_by_name("R1_strain_e2").unit == "m/m"
        assert "displacement at node 4" in sa.get_signal_by_name("R3_disp_n4").comment
        # the lengths the wire carries: classic 8; FD: 6 + 2 = 8 setpoint bytes, 4 + 4 * 2 = 12 sample bytes
        assert (sp.length, sa.length) == ((8, 12) if fd else (8, 8))
        assert sp.cycle_time == sa.cycle_time == 1000.0 / 2000
        assert db.get_message_by_name("STATUS_AMP").cycle_time == spec.heartbeat_ms
    assert "PRE-HANDSHAKE DEFAULTS" in generate_dbc() and "PRE-HANDSHAKE" not in dbc_text(rig_path, False)
    default = cantools.database.load_string(generate_dbc(), database_format="dbc")
    # the 26x error of the issue: the default DBC's 200 V full scale against this rig's 5250 V
    assert default.get_message_by_name("SETPOINT").get_signal_by_name("V0").scale * 26 < v0.scale


class RawPty:
    """The spec's serial framing over a raw pty, nothing of piezohil's codecs."""

    def __init__(self, path: str):
        self.port = serial.Serial(path, timeout=0)
        self.buf = b""
        self.port.write(b"\x00")

    def send(self, cid: int, payload: bytes) -> None:
        raw = bytes((cid & 0xFF, cid >> 8)) + payload
        self.port.write(cobs.encode(raw + zlib.crc32(raw).to_bytes(4, "little")) + b"\x00")

    def frames(self, seconds: float):
        end = time.monotonic() + seconds
        while True:
            self.buf += self.port.read(65536)
            *done, self.buf = self.buf.split(b"\x00")
            for p in done:
                if p:
                    raw = cobs.decode(p)
                    assert zlib.crc32(raw[:-4]) == int.from_bytes(raw[-4:], "little")
                    yield raw[0] | raw[1] << 8, raw[2:-4]
            if time.monotonic() > end:
                return
            time.sleep(0.0005)


def test_cantools_setpoint_applied_and_samples_decode_within_one_count(rig_path):
    # Serial carries the CAN FD payloads without padding: the FD DBC describes them (padded to its length).
    db = cantools.database.load_string(dbc_text(rig_path, fd=True), database_format="dbc")
    ids = {m.name: m.frame_id for m in db.messages}
    lengths = {m.frame_id: m.length for m in db.messages}
    spec = describe(rigmod.load(rig_path))
    fs_out = spec.output_full_scale[0]
    X = 1000.0
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", rig_path, "--link", "pty",
                             "--no-schedule"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV, cwd=ROOT)
    try:
        ready = json.loads(proc.stdout.readline())
        pty = RawPty(ready["peer_url"][len("serial://"):])

        def decode(cid, payload):
            return db.decode_message(cid, payload + bytes(lengths[cid] - len(payload)), decode_choices=False)

        def status_ctrl(seq):
            for page, sig in ((0, {"version": PROTOCOL_VERSION, "state": 0, "faults": 0}),
                              (1, {"rx_ok": 0, "rx_bad": 0, "rejected": 0}), (2, {"session": 0, "ack_seq": 0})):
                pty.send(ids["STATUS_CTRL"], db.encode_message("STATUS_CTRL", {"page": page, "seq": seq, **sig}))

        session, state, hs_seen = None, None, False
        status_ctrl(1)  # speak first: the amplifier streams nothing until the controller talks
        for cid, p in pty.frames(3.0):
            d = decode(cid, p)
            if cid == ids["HANDSHAKE"] and d["page"] == 1:
                hs_seen = True
            if cid == ids["STATUS_AMP"] and d["page"] == 2:
                session = d["session"]
                break
        assert session and hs_seen
        pty.send(ids["COMMAND"], db.encode_message("COMMAND", {"code": 1, "node": 0, "session": session, "key": 0}))
        seq, readings = 0, []
        part = {}
        end = time.monotonic() + 0.8
        for cid, p in pty.frames(0.8):
            if cid == ids["STATUS_AMP"]:
                d = decode(cid, p)
                if d["page"] == 0:
                    state = d["state"]
            elif cid == ids["SAMPLE"]:
                d = decode(cid, p)
                if d["first_channel"] == 255:
                    part = {"seq": d["seq"], "t": d["device_time_us"]}
                    continue
                if part.get("seq") != d["seq"]:
                    continue
                readings.append((p, [d[n] for n in ("R0_strain_e1", "R1_strain_e2", "R2_strain_e3", "R3_disp_n4")]))
                seq = (seq + 1) & 0xFFFF
                pty.send(ids["SETPOINT"], db.encode_message("SETPOINT", {
                    "seq": seq, "session": session, "first_channel": 0, "n_channels": 1, "V0_act_e1": X}))
            if time.monotonic() > end:
                break
        assert state == 1  # ARMED
        pty.send(ids["COMMAND"], db.encode_message("COMMAND", {"code": 2, "node": 0, "session": session, "key": 0}))
        time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["setpoints_accepted"] > 200, summary
    assert summary["setpoints_rejected"]["session"] == 0
    # Applied as X V: the int16 rounding of X on the handshake's full scale, nothing else.
    assert abs(summary["max_abs_voltage_v"] - X) <= fs_out / 32767 / 2 * (1 + 1e-9)
    # Every sample within one count of the reading the handshake's scales give the same bytes.
    fs_in = spec.input_full_scale
    for p, vals in readings:
        raw = np.frombuffer(p[4:12], "<i2")
        assert np.all(np.abs(np.array(vals) - raw * np.array(fs_in) / 32767) <= np.array(fs_in) / 32767)
    # ... and the readings are physical: the 5 %-damped beam settled under X V bends element 1 only.
    late = np.array([v for _, v in readings[-100:]])
    sec = truthmod.build(rigmod.load(rig_path)).beam.sections[0]
    kappa = -sec.moment_per_volt * X / sec.rigidity
    assert np.mean(late[:, 0]) == pytest.approx(sec.neutral_axis * kappa, rel=0.01)


def test_dbc_of_a_design_file_is_the_dbc_of_its_rig(tmp_path, cli):
    """The design file records the amplifier description (one function, plant_emulator.wire), so
    `dbc DESIGN.npz` on a bench without the rig file gives the same DBC as `dbc RIG`."""
    out = tmp_path / "d.npz"
    assert cli("design", "steel-cantilever", "-o", str(out)).returncode == 0
    a = cli("dbc", str(out), "--fd")
    b = cli("dbc", "steel-cantilever", "--fd")
    assert a.returncode == 0 and a.stdout == b.stdout
    r = cli("dbc", "--node", "16")
    assert r.returncode == 2 and "--node" in r.stderr and "Traceback" not in r.stderr


CANTOOLS_CLIENT = r"""
import json, sys, time
import can, cantools
db = cantools.database.load_file(sys.argv[2])
ids = {m.name: m.frame_id for m in db.messages}
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1])
X = float(sys.argv[3])
def send(name, sig):
    bus.send(can.Message(arbitration_id=ids[name], is_extended_id=False, data=db.encode_message(name, sig)))
def status(seq):
    for page, sig in ((0, {"version": 2, "state": 0, "faults": 0}), (1, {"rx_ok": 0, "rx_bad": 0, "rejected": 0}),
                      (2, {"session": 0, "ack_seq": 0})):
        send("STATUS_CTRL", {"page": page, "seq": seq, **sig})
amp_ids = {ids["SAMPLE"], ids["STATUS_AMP"], ids["HANDSHAKE"]}
session, state, worst, samples, seq = None, None, 0.0, 0, 0
end = time.monotonic() + 10
status(1)
while session is None and time.monotonic() < end:
    f = bus.recv(0.1)
    if f is not None and f.arbitration_id == ids["STATUS_AMP"] and f.data[0] == 2:
        session = db.decode_message(f.arbitration_id, bytes(f.data))["session"]
    elif f is None:
        status(2)
send("COMMAND", {"code": 1, "node": 0, "session": session, "key": 0})
end = time.monotonic() + 1.5
scales = {s.name: s.scale for s in db.get_message_by_name("SAMPLE").signals if s.name.startswith("R")}
while time.monotonic() < end:
    f = bus.recv(0.05)
    if f is None or f.arbitration_id not in amp_ids:
        continue  # our own echoes on multicast
    d = db.decode_message(f.arbitration_id, bytes(f.data), decode_choices=False)  # a plain decode: real lengths
    if f.arbitration_id == ids["STATUS_AMP"] and d["page"] == 0:
        state = d["state"]
    elif f.arbitration_id == ids["SAMPLE"] and d["first_channel"] != 255:
        raw = [int.from_bytes(f.data[4 + 2 * j:6 + 2 * j], "little", signed=True) for j in range(2)]
        for j, (name, v) in enumerate((k, v) for k, v in d.items() if k.startswith("R")):
            worst = max(worst, abs(v - raw[j] * scales[name]) / scales[name])
        samples += 1
        if d["first_channel"] == 0:
            seq = (seq + 1) & 0xFFFF
            send("SETPOINT", {"seq": seq, "session": session, "first_channel": 0, "n_channels": 1, "V0_act_e1": X})
send("COMMAND", {"code": 2, "node": 0, "session": session, "key": 0})
print(json.dumps({"session": session, "armed": state == 1, "samples": samples, "worst_counts": worst}))
"""


def test_classic_can_dbc_over_udp_multicast_in_a_network_namespace(rig_path, tmp_path, in_netns):
    """The same with the classic-CAN DBC on a python-can bus (udp_multicast in a private namespace):
    cantools encodes the setpoint and plainly decodes every frame (8 bytes, as the DBC says)."""
    dbc = tmp_path / "rig.dbc"
    dbc.write_text(dbc_text(rig_path, fd=False))
    X = 700.0
    url = "can://udp_multicast/239.74.163.2"
    ns = in_netns
    emu = subprocess.Popen([*ns, sys.executable, "-m", "controller.cli", "emulate", rig_path, "--link", url,
                            "--duration", "5", "--no-schedule"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, env=ENV, cwd=ROOT)
    assert json.loads(emu.stdout.readline())["event"] == "ready"
    ctl = subprocess.run([*ns, sys.executable, "-c", CANTOOLS_CLIENT, "239.74.163.2", str(dbc), str(X)],
                         capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
    assert ctl.returncode == 0, ctl.stderr
    seen = json.loads(ctl.stdout.strip().splitlines()[-1])
    out, err = emu.communicate(timeout=30)
    assert emu.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert seen["session"] and seen["armed"] and seen["samples"] > 200
    assert seen["worst_counts"] <= 1.0
    assert summary["setpoints_accepted"] > 100 and summary["setpoints_rejected"]["session"] == 0
    fs = describe(rigmod.load(rig_path)).output_full_scale[0]
    assert abs(summary["max_abs_voltage_v"] - X) <= fs / 32767 / 2 * (1 + 1e-9)
    assert summary["link"]["own_dropped"] > 0 and summary["link"]["frames_bad"] == 0


def test_odd_channel_counts_have_no_phantom_channel():
    """3 inputs on classic CAN: frames with first_channel 0 (R0, R1) and 2 (R2 alone): no R3 for
    the padding; 29 + 1 outputs on CAN FD: two 64-byte frames, V29 alone in the second."""
    from firmware_protocol.messages import Handshake, InputChannel, InputKind, OutputChannel

    hs = Handshake((OutputChannel(125.0, 100.0),) * 30, (InputChannel(InputKind.STRAIN, 1e-3),) * 3)
    db = cantools.database.load_string(generate_dbc(handshake=hs), database_format="dbc")
    sa = db.get_message_by_name("SAMPLE")
    assert sorted(s.name for s in sa.signals if s.name.startswith("R")) == ["R0", "R1", "R2"]
    assert [s.multiplexer_ids for s in sa.signals if s.name == "R2"] == [[2]]
    fd = cantools.database.load_string(generate_dbc(fd=True, handshake=hs), database_format="dbc")
    sp = fd.get_message_by_name("SETPOINT")
    assert sp.length == 64 and len([s for s in sp.signals if s.name.startswith("V")]) == 30
    assert [s.multiplexer_ids for s in sp.signals if s.name == "V29"] == [[29]]
