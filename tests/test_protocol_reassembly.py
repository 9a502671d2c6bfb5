"""Multi-frame sets, role/node filtering and drop counting on the CAN and serial codecs."""
from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import layout as L
from firmware_protocol.can_codec import CanCodec
from firmware_protocol.messages import (Handshake, InputChannel, InputKind, OutputChannel, Sample,
                                        Setpoint, State, Status)
from firmware_protocol.scaling import ChannelScales
from firmware_protocol.serial_codec import SerialCodec


from codec_helpers import pair, transfer


def feed(rx, frames):
    out = []
    for f in frames:
        m = rx.decode(f)
        if m is not None:
            out.append(m)
    return out


def test_setpoint_split_over_classic_frames_delivered_only_when_complete():
    tx, rx = pair("can", "controller", out_fs=[100.0] * 5)
    frames = tx.encode(Setpoint(3, (1.0, 2.0, 3.0, 4.0, 5.0), session=7))
    # protocol v2: the 6-byte setpoint header (seq, session, first, n) leaves one channel a classic frame
    assert len(frames) == 5 and all(f.dlc == 8 and not f.is_extended_id for f in frames)
    assert feed(rx, frames[:4]) == []
    (m,) = feed(rx, frames[4:])
    assert m.session == 7
    assert m.seq == 3 and m.voltages == pytest.approx((1, 2, 3, 4, 5), abs=100 / 32767)


def test_missing_part_drops_the_set_and_the_next_set_arrives():
    tx, rx = pair("can", "controller")
    a = tx.encode(Setpoint(1, (1.0,) * 5))
    b = tx.encode(Setpoint(2, (2.0,) * 5))
    assert feed(rx, [a[0], a[2]]) == []
    (m,) = feed(rx, b)
    assert m.seq == 2
    assert rx.counters.incomplete_dropped == 1


def test_parts_of_different_sequences_never_mix():
    tx, rx = pair("can", "controller")
    a = tx.encode(Setpoint(1, (1.0,) * 6))
    b = tx.encode(Setpoint(2, (2.0,) * 6))
    got = feed(rx, [a[0], b[1], a[2], b[0], a[1], b[2]])
    # every complete set is homogeneous: one sequence number, one value
    for m in got:
        assert set(m.voltages) == {pytest.approx(float(m.seq), abs=1e-2)}
    assert rx.counters.incomplete_dropped >= 3


def test_out_of_order_parts_of_one_set_are_reassembled():
    tx, rx = pair("canfd", "amplifier")
    frames = tx.encode(Sample(9, 1234, tuple(i * 1e-5 for i in range(70))))
    assert len(frames) == 4  # time part + 30 + 30 + 10 channels
    (m,) = feed(rx, list(reversed(frames)))
    assert m.seq == 9 and m.device_time_us == 1234 and len(m.readings) == 70


def test_sample_needs_its_time_part():
    tx, rx = pair("can", "amplifier")
    frames = tx.encode(Sample(4, 99, (1e-4, 2e-4)))
    assert len(frames) == 2 and frames[0].data[2] == L.TIME_PART
    assert feed(rx, frames[1:]) == []
    (m,) = feed(rx, frames[:1])
    assert m.device_time_us == 99


def test_fd_frames_are_padded_to_valid_lengths():
    tx, rx = pair("canfd", "controller")
    for n in range(1, 70):
        for f in tx.encode(Setpoint(n, (0.5,) * n)):
            assert f.is_fd and f.dlc in L.FD_LENGTHS and len(f.data) == f.dlc
        assert feed(rx, tx.encode(Setpoint(n, (0.5,) * n)))[0].voltages == pytest.approx((0.5,) * n, abs=1e-2)


def test_status_pages_must_share_a_sequence_number():
    tx, rx = pair("can", "amplifier")
    a = tx.encode(Status(1, State.ARMED))
    b = tx.encode(Status(2, State.FAULT, faults=8))
    assert feed(rx, [a[0], b[1], a[2]]) == []
    assert feed(rx, [b[0], b[1]]) == []  # protocol v2: three pages, the third carries the session
    (m,) = feed(rx, [b[2]])
    assert m.seq == 2 and m.state is State.FAULT and m.faults == 8


def test_handshake_with_a_missing_page_is_not_delivered():
    tx, rx = pair("can", "amplifier")
    hs = Handshake((OutputChannel(200.0, 150.0),) * 3, (InputChannel(InputKind.STRAIN, 0.5),) * 2, 5000, 1, 7)
    frames = tx.encode(hs)
    assert len(frames) == 7  # header, link page (protocol v2), 3 outputs, 2 inputs
    assert feed(rx, frames[:3] + frames[4:]) == []
    assert rx.scales.output_fs == ()  # nothing applied from an incomplete handshake
    (m,) = feed(rx, frames[3:4])
    assert m.seq == 7 and rx.scales.output_fs == (200.0,) * 3


def test_role_filter_node_filter_and_unknown_ids():
    ctrl = CanCodec("controller", node=1)
    other = CanCodec("amplifier", node=2)
    # the controller hears its own setpoint (udp_multicast echoes it): dropped as own
    for f in ctrl.encode(Setpoint(1, (1.0,))):
        assert ctrl.decode(f) is None
    assert ctrl.counters.own_dropped == 1
    for f in other.encode(Status(1)):
        assert ctrl.decode(f) is None
    assert ctrl.counters.other_node == 3  # protocol v2: a Status is three frames
    assert ctrl.decode(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8))) is None
    assert ctrl.decode(can.Message(arbitration_id=0x31, is_extended_id=True, data=bytes(8))) is None
    assert ctrl.decode(can.Message(arbitration_id=0x31, is_extended_id=False, is_remote_frame=True)) is None
    assert ctrl.counters.unknown_id == 3
    assert ctrl.counters.messages_received == 0


def test_truncated_and_bad_fields_are_counted():
    ctrl = CanCodec("controller")
    sid = L.can_id(L.Function.SAMPLE, 1)
    sts = L.can_id(L.Function.STATUS_AMP, 1)
    bad = [
        (sid, b"\x01\x00\x00"),  # shorter than a header + one channel
        (sid, b"\x01\x00\xff\x02\x00\x00"),  # time part cut short
        (sts, b"\x00\x01\x01"),  # status page cut short
    ]
    for cid, data in bad:
        assert ctrl.decode(can.Message(arbitration_id=cid, is_extended_id=False, data=data)) is None
    assert ctrl.counters.truncated == 3
    fields = [
        (sid, b"\x01\x00\x05\x05\x00\x00\x00\x00"),  # first channel >= channel count
        (sid, b"\x01\x00\xff\x00\x00\x00\x00\x00"),  # time part of a zero-channel set
        (sts, b"\x00\x01\x01\x09\x00\x00\x00\x00"),  # state 9 does not exist
        (sts, b"\x07\x01\x01\x00\x00\x00\x00\x00"),  # page 7 does not exist
    ]
    for cid, data in fields:
        assert ctrl.decode(can.Message(arbitration_id=cid, is_extended_id=False, data=data)) is None
    assert ctrl.counters.bad_field == 4


def test_serial_partial_reads_byte_by_byte():
    tx = SerialCodec("amplifier", scales=ChannelScales((), (1.0,) * 40))
    rx = SerialCodec("controller", scales=ChannelScales((), (1.0,) * 40))
    stream = b"".join(tx.encode(Sample(i, i * 200, tuple(0.01 * i for _ in range(40)))) for i in range(5))
    got = []
    for i in range(len(stream)):
        got += rx.feed(stream[i:i + 1])
    assert [m.seq for m in got] == [0, 1, 2, 3, 4]
    assert rx.counters.frames_dropped == 0


def test_serial_resynchronises_after_garbage_and_counts_by_kind():
    tx, rx = pair("serial", "controller")
    good = tx.encode(Setpoint(5, (1.0, 2.0)))
    frame = good[:-1]
    flipped = bytearray(frame)
    flipped[3] ^= 0x10
    stream = (
        b"\x17" * 500  # oversize run without a delimiter
        + b"\x00" + bytes(flipped) + b"\x00"  # bad CRC (or bad COBS)
        + frame[: len(frame) // 2] + b"\x00"  # truncated frame: CRC fails
        + b"\x02\x01\x00"  # COBS-valid but too short to hold id + CRC
        + b"\x05\x01\x00"  # COBS code byte pointing past the packet end
        + good
    )
    got = rx.feed(stream)
    assert len(got) == 1 and got[0].seq == 5
    c = rx.counters
    assert c.oversize == 1 and c.truncated == 1 and c.bad_cobs >= 1
    assert c.bad_crc + c.bad_cobs == 3


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(["can", "canfd", "serial"]), role=st.sampled_from(["controller", "amplifier"]),
       data=st.data())
def test_random_loss_and_reordering_never_deliver_a_mixed_or_partial_set(kind, role, data):
    """200 hypothesis examples: 2-5 channel sets (1-70 channels, distinct seq and values); frames are
    dropped at random and the survivors shuffled. Every delivered set equals its clean decode exactly;
    sets that lost a frame are never delivered."""
    sizes = data.draw(st.lists(st.integers(1, 70), min_size=2, max_size=5))
    tx, rx = pair(kind, role)
    _, ref_rx = pair(kind, role)
    msgs = []
    for seq, n in enumerate(sizes):
        vals = tuple(((seq * 131 + 7 * j) % 199 - 99) * (1.0 if role == "controller" else 1e-5) for j in range(n))
        msgs.append(Setpoint(seq, vals) if role == "controller" else Sample(seq, 1000 + seq, vals))
    ref = {m.seq: transfer(kind, tx, ref_rx, m)[0] for m in msgs}
    frames = []
    for m in msgs:
        fs = tx.frames_of(m) if kind == "serial" else tx.encode(m)
        frames += [(m.seq, f) for f in fs]
    keep = data.draw(st.lists(st.booleans(), min_size=len(frames), max_size=len(frames)))
    lost = {seq for (seq, _), k in zip(frames, keep) if not k}
    survivors = data.draw(st.permutations([f for f, k in zip(frames, keep) if k]))
    got = []
    for _, f in survivors:
        if kind == "serial":
            got += rx.feed(f)
        else:
            m = rx.decode(f)
            if m is not None:
                got.append(m)
    for m in got:
        assert m.seq not in lost
        assert m == ref[m.seq]
    assert len({m.seq for m in got}) == len(got)
