"""The generated DBC loads in cantools, and cantools decodes our frames to our decoder's values."""
from __future__ import annotations

import random

import cantools
import pytest

from firmware_protocol.can_codec import CanCodec
from firmware_protocol.dbc import generate_dbc
from firmware_protocol.messages import (Command, CommandCode, Handshake, InputChannel, InputKind,
                                        OutputChannel, Sample, Setpoint, State, Status)
from firmware_protocol.payload import float32

HS = Handshake(tuple(OutputChannel(float32(fs), lim) for fs, lim in [(200.0, 150.0), (100.0, 80.0), (60.0, 60.0)] * 12),
               tuple(InputChannel(k, float32(fs)) for k, fs in [(InputKind.STRAIN, 1e-3), (InputKind.DISPLACEMENT, 2e-3)] * 20),
               rate_hz=5000, node_id=3, seq=9)


def decode_all(db, frames, strict=True):
    """cantools' per-frame signal dicts: a plain decode (protocol v2: the DBC lengths are the wire's);
    ``strict=False`` for sets of fewer channels than the handshake declares (shorter FD frames)."""
    return [db.decode_message(f.arbitration_id, bytes(f.data), decode_choices=False, allow_truncated=not strict)
            for f in frames]


def merged(dicts):
    out = {}
    for d in dicts:
        out.update(d)
    return out


@pytest.mark.parametrize("fd", [False, True])
def test_cantools_decodes_every_message_like_we_do(fd):
    db = cantools.database.load_string(generate_dbc(fd=fd, node=3, handshake=HS), database_format="dbc")
    assert {m.name for m in db.messages} == {"COMMAND", "SETPOINT", "SAMPLE", "STATUS_CTRL", "STATUS_AMP", "HANDSHAKE"}
    assert all(m.is_fd == fd for m in db.messages)
    amp, ctl = CanCodec("amplifier", node=3, fd=fd), CanCodec("controller", node=3, fd=fd)
    rng = random.Random(1)

    def ours(tx, rx, msg):
        frames = tx.encode(msg)
        got = [m for m in (rx.decode(f) for f in frames) if m is not None]
        assert len(got) == 1
        return frames, got[0]

    frames, hs = ours(amp, ctl, HS)  # also sets both codecs' full scales
    d = decode_all(db, frames)
    head = d[0]
    assert (head["version"], head["node_id"], head["n_outputs"], head["n_inputs"], head["rate"], head["seq"]) == \
        (hs.version, 3, 36, 40, 5000, 9)
    link = d[1]  # protocol v2: the link page
    assert (link["page"], link["session"], link["watchdog_ms"], link["heartbeat_ms"]) == \
        (1, hs.session, hs.watchdog_ms, hs.heartbeat_ms)
    m = merged(d)
    for i, o in enumerate(hs.outputs):
        assert m[f"out{i}_full_scale"] == o.full_scale
        assert m[f"out{i}_limit"] * m[f"out{i}_full_scale"] == pytest.approx(o.limit, rel=1e-12)
    for i, ch in enumerate(hs.inputs):
        assert m[f"in{i}_kind"] == int(ch.kind) and m[f"in{i}_full_scale"] == ch.full_scale

    for _ in range(30):
        sp = Setpoint(rng.randrange(65536), tuple(rng.uniform(-220, 220) for _ in range(rng.choice([36, rng.randint(1, 36)]))),
                      rng.randrange(65536))
        frames, got = ours(ctl, amp, sp)
        d = decode_all(db, frames, strict=len(sp.voltages) == len(HS.outputs))
        assert all(x["seq"] == got.seq and x["session"] == got.session and x["n_channels"] == len(got.voltages)
                   for x in d)
        m = merged(d)
        assert [m[f"V{i}"] for i in range(len(got.voltages))] == pytest.approx(got.voltages, rel=1e-12, abs=1e-12)

        sa = Sample(rng.randrange(65536), rng.randrange(2**32),
                    tuple(rng.uniform(-2.5e-3, 2.5e-3) for _ in range(rng.choice([40, rng.randint(1, 40)]))))
        frames, got = ours(amp, ctl, sa)
        m = merged(decode_all(db, frames, strict=len(sa.readings) == len(HS.inputs)))
        assert m["device_time_us"] == got.device_time_us and m["seq"] == got.seq
        assert [m[f"R{i}"] for i in range(len(got.readings))] == pytest.approx(got.readings, rel=1e-12, abs=1e-15)

        cmd = Command(rng.choice(list(CommandCode)), rng.randrange(256), rng.uniform(-12, 12),
                      rng.uniform(0, 7000), rng.uniform(0, 70), rng.randrange(65536), rng.randrange(65536))
        frames, got = ours(ctl, amp, cmd)
        (x,) = decode_all(db, frames)
        assert x["code"] == int(got.code) and x["node"] == got.node
        if got.code < 16:  # protocol v2: state commands carry session and key (multiplexed on code)
            assert (x["session"], x["key"]) == (got.session, got.key) and "amplitude" not in x
        else:
            assert (x["amplitude"], x["frequency"], x["duration"]) == pytest.approx(
                (got.amplitude, got.frequency, got.duration), rel=1e-12)

        for tx, rx, name in ((ctl, amp, "STATUS_CTRL"), (amp, ctl, "STATUS_AMP")):
            st = Status(rng.randrange(256), rng.choice(list(State)), rng.randrange(2**32),
                        rng.randrange(65536), rng.randrange(65536), rng.randrange(65536),
                        session=rng.randrange(65536), ack_seq=rng.randrange(65536))
            frames, got = ours(tx, rx, st)
            assert {db.get_message_by_frame_id(f.arbitration_id).name for f in frames} == {name}
            m = merged(decode_all(db, frames))
            assert (m["seq"], m["version"], m["state"], m["faults"], m["rx_ok"], m["rx_bad"], m["rejected"],
                    m["session"], m["ack_seq"]) == (got.seq, got.version, int(got.state), got.faults, got.rx_ok,
                                                    got.rx_bad, got.rejected, got.session, got.ack_seq)


def test_piezohil_dbc_subcommand(capsys):
    from controller.cli import build_parser

    args = build_parser("dbc").parse_args(["dbc", "--fd", "--outputs", "4", "--inputs", "2"])
    assert args.func(args) == 0
    db = cantools.database.load_string(capsys.readouterr().out, database_format="dbc")
    sp = db.get_message_by_name("SETPOINT")
    # the real frame length: 6-byte header + 4 channels = 14, padded to FD's 16 (was a fixed 64)
    assert sp.is_fd and sp.length == 16 and {s.name for s in sp.signals} >= {"V0", "V1", "V2", "V3"}
    args = build_parser("dbc").parse_args(["dbc"])
    assert args.func(args) == 0
    db = cantools.database.load_string(capsys.readouterr().out, database_format="dbc")
    assert db.get_message_by_name("SAMPLE").length == 8 and not db.get_message_by_name("SAMPLE").is_fd
