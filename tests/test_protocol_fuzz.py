"""Fuzzing the decoders: random and corrupted input never raises and is never accepted as valid.

Serial: every frame carries a CRC-32, so a corrupted frame must never reach the payload decoder.
CAN: frames carry no CRC of ours (the bus has its own CRC-15/17/21); the decoder's job is to reject
every structurally invalid frame (length, ID, enum, channel index) and never raise, and every message
it does accept must be well formed. Input counts are stated per test.
"""
from __future__ import annotations

import math
import random

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import layout as L
from firmware_protocol.can_codec import CanCodec
from firmware_protocol.messages import (Command, CommandCode, Handshake, InputChannel, InputKind,
                                        OutputChannel, Sample, Setpoint, State, Status)
from firmware_protocol.scaling import ChannelScales
from firmware_protocol.serial_codec import SerialCodec

HYP_EXAMPLES = 300


def recording(codec):
    """Wrap the codec's payload decoder to record every (id, payload) that passed the framing layer."""
    seen = []
    inner = codec._decode

    def rec(cid, data, t):
        seen.append((cid, bytes(data)))
        return inner(cid, data, t)

    codec._decode = rec
    return seen


@settings(max_examples=HYP_EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chunks=st.lists(st.binary(max_size=300), max_size=20),
       role=st.sampled_from(["controller", "amplifier"]))
def test_serial_random_bytes_hypothesis(chunks, role):
    """300 hypothesis examples, each up to 20 chunks of up to 300 random bytes, fed piecewise."""
    rx = SerialCodec(role)
    seen = recording(rx)
    for ch in chunks:
        assert rx.feed(ch) == []
    assert seen == []  # nothing passed COBS + CRC-32


def valid_messages(rng: random.Random):
    """A mixed stream of valid messages for both roles with random content."""
    n = rng.randint(1, 40)
    return {
        "controller": [
            Setpoint(rng.randrange(65536), tuple(rng.uniform(-250, 250) for _ in range(n))),
            Command(rng.choice(list(CommandCode)), rng.randrange(256), rng.uniform(-10, 10),
                    rng.uniform(0, 6000), rng.uniform(0, 60)),
            Status(rng.randrange(256), rng.choice(list(State)), rng.randrange(2**32)),
        ],
        "amplifier": [
            Sample(rng.randrange(65536), rng.randrange(2**32), tuple(rng.uniform(-1e-3, 1e-3) for _ in range(n))),
            Status(rng.randrange(256), rng.choice(list(State)), rng.randrange(2**32), 5, 6, 7),
            Handshake(tuple(OutputChannel(200.0, 100.0) for _ in range(rng.randint(0, 3))),
                      tuple(InputChannel(InputKind.STRAIN, 0.5) for _ in range(rng.randint(0, 3))),
                      5000, 1, rng.randrange(256)),
        ],
    }


def corrupt(rng: random.Random, frame: bytes) -> bytes:
    """A frame (without its delimiter) damaged one of several ways; never identical to the input."""
    b = bytearray(frame)
    kind = rng.randrange(5)
    if kind == 0:  # 1-8 bit flips
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # random byte substitutions
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(1, 256)
    elif kind == 2:  # truncated
        del b[rng.randrange(1, len(b)):]
    elif kind == 3:  # bytes inserted
        for _ in range(rng.randint(1, 4)):
            b.insert(rng.randrange(len(b) + 1), rng.randrange(1, 256))
    else:  # a burst of random bytes over a slice
        i = rng.randrange(len(b))
        for j in range(i, min(len(b), i + rng.randint(2, 12))):
            b[j] = rng.randrange(1, 256)
    out = bytes(b).replace(b"\x00", b"\x01")  # corruption stays within one frame
    return out if out != frame else corrupt(rng, frame)


def test_serial_seeded_long_run_corrupted_frames():
    """Seeded run: 120 000 corrupted frames and 1 MiB of random bytes; no exception, no false accept.

    A frame is falsely accepted if a damaged frame reaches the payload decoder (i.e. passes COBS and
    CRC-32 with content that was not sent). With CRC-32 the expected number is ~120000 / 2**32.
    """
    rng = random.Random(20261213)
    n_corrupt = 0
    for role in ("controller", "amplifier"):
        tx = SerialCodec(role)
        rx = SerialCodec("amplifier" if role == "controller" else "controller")
        seen = recording(rx)
        sent = set()
        n_intact = 0
        while n_corrupt < (60_000 if role == "controller" else 120_000):
            msgs = valid_messages(rng)[role]
            frames = [f for m in msgs for f in tx.frames_of(m)]
            for f in frames:
                body = f[:-1]
                for _ in range(3):
                    rx.feed(corrupt(rng, body) + b"\x00")
                    n_corrupt += 1
                rx.feed(f)  # the intact frame right after: the decoder has resynchronised
                n_intact += 1
                sent.add(body)
        # only intact frames passed CRC-32
        from cobs import cobs
        intact = set()
        for body in sent:
            raw = cobs.decode(body)
            intact.add((raw[0] | raw[1] << 8, raw[2:-4]))
        assert set(seen) <= intact
        assert len(seen) == n_intact  # every intact frame got through, nothing else did
        c = rx.counters
        assert c.bad_crc + c.bad_cobs + c.truncated + c.oversize > 0
    assert n_corrupt >= 120_000
    # pure random bytes, random chunking
    rx = SerialCodec("controller")
    seen = recording(rx)
    data = rng.randbytes(1 << 20)
    i = 0
    while i < len(data):
        j = i + rng.randint(1, 4096)
        rx.feed(data[i:j])
        i = j
    assert seen == []
    c = rx.counters
    assert c.frames_received > 3000  # random bytes hold a 0x00 every ~256 bytes


def check_well_formed(m):
    """Invariants every accepted message satisfies (values within the int16 range of full scale...)."""
    if isinstance(m, Setpoint):
        assert 1 <= len(m.voltages) <= 255 and all(abs(v) <= 200.0 * 32768 / 32767 for v in m.voltages)
        assert 0 <= m.seq < 65536
    elif isinstance(m, Sample):
        assert 1 <= len(m.readings) <= 255 and 0 <= m.device_time_us < 2**32
        assert all(abs(v) <= 1e-3 * 32768 / 32767 for v in m.readings)
    elif isinstance(m, Status):
        assert isinstance(m.state, State) and 0 <= m.faults < 2**32
    elif isinstance(m, Command):
        assert isinstance(m.code, CommandCode) and math.isfinite(m.amplitude)
    elif isinstance(m, Handshake):
        assert len(m.outputs) <= 64 and len(m.inputs) <= 64
        assert all(math.isfinite(o.full_scale) and o.full_scale > 0 for o in m.outputs)
        assert all(isinstance(i.kind, InputKind) for i in m.inputs)
    else:  # pragma: no cover
        raise AssertionError(m)


our_ids = st.sampled_from([L.can_id(f, n) for f in L.Function for n in (0, 1, 2)])


@settings(max_examples=HYP_EXAMPLES, deadline=None)
@given(frames=st.lists(st.tuples(st.one_of(our_ids, st.integers(0, 0x1FFFFFFF)), st.binary(max_size=64),
                                 st.booleans(), st.booleans()), max_size=40),
       role=st.sampled_from(["controller", "amplifier"]))
def test_can_random_frames_hypothesis(frames, role):
    """300 hypothesis examples of up to 40 random frames (IDs biased to ours, any length 0-64)."""
    rx = CanCodec(role, node=1)
    for cid, data, ext, fd in frames:
        msg = can.Message(arbitration_id=cid, data=data, is_extended_id=ext or cid > 0x7FF, is_fd=fd)
        m = rx.decode(msg)
        if m is not None:
            check_well_formed(m)
    c = rx.counters
    assert c.frames_received == len(frames)


def test_can_seeded_long_run():
    """Seeded run: 300 000 random CAN frames (70 % on our IDs) for each role; no exception, every
    accepted message well formed, and every structurally invalid frame rejected and counted."""
    rng = random.Random(7)
    ids = [L.can_id(f, n) for f in L.Function for n in (0, 1)]
    for role in ("controller", "amplifier"):
        rx = CanCodec(role, node=1, scales=ChannelScales())
        accepted = 0
        for _ in range(300_000):
            cid = rng.choice(ids) if rng.random() < 0.7 else rng.randrange(0x800)
            size = rng.choice((0, 1, 3, 5, 7, 8, 8, 8, 12, 24, 64))
            data = bytearray(rng.randbytes(size))
            if size >= 4 and rng.random() < 0.5:  # plausible headers reach the deeper checks
                data[2] = rng.choice((0, 1, 2, 0xFF, rng.randrange(256)))
                data[3] = rng.randrange(1, 6)
            if size >= 2 and rng.random() < 0.3:
                data[0] = rng.randrange(2)
            m = rx.decode(can.Message(arbitration_id=cid, data=data, is_extended_id=False, is_fd=size > 8))
            if m is not None:
                accepted += 1
                check_well_formed(m)
        c = rx.counters
        assert c.frames_received == 300_000
        assert c.truncated > 0 and c.bad_field > 0 and c.unknown_id > 0 and c.own_dropped > 0
        assert accepted == c.messages_received


def test_can_structurally_invalid_frames_never_accepted():
    """Every truncation of valid frames of every message (17 702 truncated frames) is rejected."""
    rng = random.Random(3)
    n = 0
    for role, peer in (("controller", "amplifier"), ("amplifier", "controller")):
        for fd in (False, True):
            tx, rx = CanCodec(role, fd=fd), CanCodec(peer, fd=fd)
            for _ in range(60):
                for msg in valid_messages(rng)[role]:
                    for f in tx.encode(msg):
                        need = 8 if f.data[2] == 0xFF or f.arbitration_id >> 4 not in (2, 3) else 6
                        for cut in range(0, min(need, len(f.data))):
                            short = can.Message(arbitration_id=f.arbitration_id, is_extended_id=False,
                                                data=f.data[:cut], is_fd=fd)
                            before = rx.counters.messages_received
                            assert rx.decode(short) is None
                            assert rx.counters.messages_received == before
                            n += 1
    assert n > 15_000, n
