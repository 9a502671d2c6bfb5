"""Round-trip properties (hypothesis) for every message on every codec: classic CAN, CAN FD, serial.

Within full scale a value comes back within half an LSB; beyond full scale it saturates to +-full scale.
"""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import layout as L
from firmware_protocol.messages import (PROTOCOL_VERSION, Command, CommandCode, Handshake, InputChannel, InputKind,
                                        OutputChannel, Sample, Setpoint, State, Status)
from firmware_protocol.payload import float32


from codec_helpers import KINDS, pair, transfer

EXAMPLES = 60
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
full_scales = st.floats(min_value=1e-6, max_value=1e4, allow_nan=False)
kinds = st.sampled_from(KINDS)


def check_scaled(got: float, sent: float, fs: float) -> None:
    lsb = fs / L.Q15
    if abs(sent) <= fs:
        assert abs(got - sent) <= lsb / 2 * (1 + 1e-9), (got, sent, fs)
    else:
        assert got == pytest.approx(math.copysign(fs, sent), rel=1e-12), (got, sent, fs)


@st.composite
def channel_sets(draw, max_n=80):
    n = draw(st.integers(1, max_n))
    fs = draw(st.lists(full_scales, min_size=n, max_size=n))
    # mostly within full scale, sometimes far beyond it
    vals = [draw(st.one_of(st.floats(-f, f), finite, st.sampled_from([f, -f, 2 * f, -1e300, 1e300])))
            for f in fs]
    return fs, vals


@settings(max_examples=EXAMPLES, deadline=None)
@given(kind=kinds, cs=channel_sets(), seq=st.integers(0, 2**20))
def test_setpoint_roundtrip(kind, cs, seq):
    fs, volts = cs
    tx, rx = pair(kind, "controller", out_fs=fs)
    got = transfer(kind, tx, rx, Setpoint(seq, tuple(volts)))
    assert len(got) == 1
    m = got[0]
    assert m.seq == seq % 65536 and len(m.voltages) == len(volts)
    for g, v, f in zip(m.voltages, volts, fs):
        check_scaled(g, v, f)
    assert rx.counters.frames_dropped == 0 and rx.counters.incomplete_dropped == 0


@settings(max_examples=EXAMPLES, deadline=None)
@given(kind=kinds, cs=channel_sets(), seq=st.integers(0, 2**16 - 1), t=st.integers(0, 2**40))
def test_sample_roundtrip(kind, cs, seq, t):
    fs, vals = cs
    tx, rx = pair(kind, "amplifier", in_fs=fs)
    got = transfer(kind, tx, rx, Sample(seq, t, tuple(vals)))
    assert len(got) == 1
    m = got[0]
    assert m.seq == seq and m.device_time_us == t % 2**32
    for g, v, f in zip(m.readings, vals, fs):
        check_scaled(g, v, f)


def test_nan_voltage_encodes_as_zero():
    tx, rx = pair("can", "controller", out_fs=[100.0, 100.0])
    (m,) = transfer("can", tx, rx, Setpoint(1, (math.nan, math.inf)))
    assert m.voltages == (0.0, 100.0)


@settings(max_examples=EXAMPLES, deadline=None)
@given(kind=kinds, role=st.sampled_from(["controller", "amplifier"]), seq=st.integers(0, 1000),
       state=st.sampled_from(list(State)), faults=st.integers(0, 2**32 - 1),
       ok=st.integers(0, 2**20), bad=st.integers(0, 2**20), rej=st.integers(0, 2**20),
       session=st.integers(0, 2**20), ack=st.integers(0, 2**20))
def test_status_roundtrip(kind, role, seq, state, faults, ok, bad, rej, session, ack):
    tx, rx = pair(kind, role)
    (m,) = transfer(kind, tx, rx, Status(seq, state, faults, ok, bad, rej, PROTOCOL_VERSION, session, ack))
    # counters and sequence numbers are modular by design
    assert m == Status(seq % 256, state, faults, ok % 65536, bad % 65536, rej % 65536, PROTOCOL_VERSION,
                       session % 65536, ack % 65536)
    assert isinstance(m.state, State)


@settings(max_examples=EXAMPLES, deadline=None)
@given(kind=kinds, role=st.sampled_from(["controller", "amplifier"]), state=st.sampled_from(list(State)),
       faults=st.integers(0, 2**32 - 1), version=st.integers(0, 255).filter(lambda v: v != PROTOCOL_VERSION))
def test_status_of_another_version_is_reported_from_page_0(kind, role, state, faults, version):
    """Negotiation (protocol v2): page 0 keeps its layout in every version, so a Status of any other
    version is delivered from page 0 alone, version, state and faults intact, counters zero."""
    tx, rx = pair(kind, role)
    got = transfer(kind, tx, rx, Status(5, state, faults, 1, 2, 3, version, 9, 9))
    assert len(got) == 1  # pages 1 and 2 wait, incomplete, for a page 0 of our version
    assert got[0] == Status(5, state, faults, version=version)


@settings(max_examples=EXAMPLES, deadline=None)
@given(kind=kinds, code=st.sampled_from(list(CommandCode)), node=st.integers(0, 255),
       amp=st.one_of(st.floats(-10, 10), finite), freq=st.one_of(st.floats(0, 6553.5), finite),
       dur=st.one_of(st.floats(0, 65.535), finite))
def test_command_roundtrip(kind, code, node, amp, freq, dur):
    tx, rx = pair(kind, "controller")
    (m,) = transfer(kind, tx, rx, Command(code, node, amp, freq, dur, session=node * 7, key=node * 11))
    assert m.code is code and m.node == node
    if code < L.FIRST_EXCITATION_CODE:  # protocol v2: state commands carry session and key instead
        assert (m.session, m.key, m.amplitude, m.frequency, m.duration) == (node * 7, node * 11, 0, 0, 0)
        return
    assert (m.session, m.key) == (0, 0)
    check_scaled(m.amplitude, amp, L.COMMAND_AMPLITUDE_FS)
    for got, sent, lsb, top in ((m.frequency, freq, 0.1, 6553.5), (m.duration, dur, 1e-3, 65.535)):
        if 0 <= sent <= top:
            assert abs(got - sent) <= lsb / 2 * (1 + 1e-9)
        else:
            assert got == pytest.approx(top if sent > top else 0.0)


f32_scales = full_scales.map(float32)


@st.composite
def handshakes(draw):
    n_out = draw(st.integers(0, 64))
    n_in = draw(st.integers(0, 64))
    outs = []
    for _ in range(n_out):
        fs = draw(f32_scales)
        outs.append(OutputChannel(fs, draw(st.floats(0, fs))))
    ins = [InputChannel(draw(st.sampled_from(list(InputKind))), draw(f32_scales)) for _ in range(n_in)]
    return Handshake(tuple(outs), tuple(ins), draw(st.integers(0, 65535)), draw(st.integers(0, 15)),
                     draw(st.integers(0, 255)), PROTOCOL_VERSION, draw(st.integers(1, 65535)),
                     draw(st.integers(1, 65535)), draw(st.integers(0, 65535)))


@settings(max_examples=EXAMPLES, deadline=None)
@given(kind=kinds, hs=handshakes())
def test_handshake_roundtrip_and_sets_scales(kind, hs):
    tx, rx = pair(kind, "amplifier")
    (m,) = transfer(kind, tx, rx, hs)
    assert (m.rate_hz, m.node_id, m.seq, m.version) == (hs.rate_hz, hs.node_id, hs.seq, hs.version)
    assert (m.session, m.watchdog_ms, m.heartbeat_ms) == (hs.session, hs.watchdog_ms, hs.heartbeat_ms)
    assert [i for i in m.inputs] == list(hs.inputs)
    assert len(m.outputs) == len(hs.outputs)
    for g, s in zip(m.outputs, hs.outputs):
        assert g.full_scale == s.full_scale
        assert abs(g.limit - s.limit) <= s.full_scale / 65535 / 2 * (1 + 1e-9)
    # both ends now scale with the declared full scales
    assert rx.scales.output_fs == tx.scales.output_fs == tuple(o.full_scale for o in hs.outputs)
    assert rx.scales.input_fs == tx.scales.input_fs == tuple(i.full_scale for i in hs.inputs)


def test_handshake_limit_saturates_at_full_scale():
    tx, rx = pair("can", "amplifier")
    hs = Handshake((OutputChannel(100.0, 250.0),), (), 5000, 1)
    (m,) = transfer("can", tx, rx, hs)
    assert m.outputs[0].limit == 100.0


def test_resolution_better_than_0p1_percent():
    """Worst-case voltage error over a dense sweep is far below 0.1 % of full scale."""
    fs = 150.0
    tx, rx = pair("serial", "controller", out_fs=[fs] * 30)
    worst = 0.0
    for i in range(200):
        volts = tuple(-fs + (2 * fs) * (i * 30 + j) / 6000 for j in range(30))
        (m,) = transfer("serial", tx, rx, Setpoint(i, volts))
        worst = max(worst, max(abs(a - b) for a, b in zip(m.voltages, volts)))
    assert worst <= fs / 32767 / 2 * (1 + 1e-9)
    assert worst / fs < 1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_encoder_refuses_misuse(kind):
    tx, _ = pair(kind, "controller")
    with pytest.raises(ValueError):
        tx.encode(Sample(0, 0, (0.0,)))
    with pytest.raises(ValueError):
        tx.encode(Setpoint(0, ()))
    with pytest.raises(ValueError):
        tx.encode(Setpoint(0, (0.0,) * 256))
    amp, _ = pair(kind, "amplifier")
    with pytest.raises(ValueError):
        amp.encode(Setpoint(0, (0.0,)))
    with pytest.raises(ValueError):
        amp.encode(Handshake((OutputChannel(float("nan"), 1.0),), ()))


@pytest.mark.parametrize("kind", KINDS)
def test_numpy_arrays_and_scalars_encode(kind):
    """The controller hands numpy arrays (float32 or float64) and numpy integer sequence numbers."""
    np = pytest.importorskip("numpy")
    tx, rx = pair(kind, "controller", out_fs=[100.0] * 3)
    (m,) = transfer(kind, tx, rx, Setpoint(np.int64(70000), np.array([1.0, -250.0, np.nan], dtype=np.float32)))
    assert m.seq == 70000 % 65536 and m.voltages == pytest.approx((1.0, -100.0, 0.0), abs=100 / 32767)
    tx, rx = pair(kind, "amplifier", in_fs=[1e-3] * 4)
    (m,) = transfer(kind, tx, rx, Sample(np.uint16(3), np.int64(2**33 + 5), np.linspace(-1e-3, 1e-3, 4)))
    assert m.device_time_us == 5 and m.readings == pytest.approx(np.linspace(-1e-3, 1e-3, 4), abs=1e-3 / 32767)
