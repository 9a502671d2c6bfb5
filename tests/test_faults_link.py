"""The fault-injection wrapper does what each fault says, at the stated rate.

Each test sends N one-frame Setpoints (seq = index) through a real pty pair (the wrapper on the
sending side, the plain link receiving) or a python-can ``virtual`` bus, with a fixed seed. Rates are
checked against the binomial: the count of a fault with probability p over n trials must be within
5 standard deviations, sqrt(n p (1 - p)), of n p (for another seed the chance of a false failure is
below 1e-6; with the fixed seed the test is deterministic). Structural claims (which seqs arrive, in
what order, what is rejected) are checked exactly.
"""
from __future__ import annotations

import math
import time

import can
import pytest

from firmware_protocol import faults
from firmware_protocol.links import LinkClosed, open_link
from firmware_protocol.links.can_link import CanLink
from firmware_protocol.messages import Sample, Setpoint

N = 20000


def as_received(msg, can_bus: bool = False):
    """``msg`` as a fault-free wire delivers it (voltages quantised to the int16 scaling)."""
    from firmware_protocol.can_codec import CanCodec
    from firmware_protocol.serial_codec import SerialCodec

    if can_bus:
        tx, rx = CanCodec("controller"), CanCodec("amplifier")
        out = [rx.decode(f) for f in tx.encode(msg)]
        return [m for m in out if m is not None][0]
    return SerialCodec("amplifier").feed(SerialCodec("controller").encode(msg))[0]


def within_binomial(count: int, n: int, p: float, k: float = 5.0) -> bool:
    mean, sd = n * p, math.sqrt(n * p * (1 - p))
    return abs(count - mean) <= k * sd + 1  # +1: a rate so small that the sd is below one count


@pytest.fixture
def pty_pair():
    amp = open_link("pty", role="amplifier")
    ctl = open_link(amp.peer_url, role="controller")
    yield ctl, amp
    ctl.close()
    amp.close()


def pump(tx, rx, n: int = N, every: int = 200, msg=lambda i: Setpoint(i & 0xFFFF, (float(i % 1000),))):
    """Send ``n`` messages through ``tx``, draining ``rx`` as we go (a pty buffers only ~4 kB);
    returns every message received."""
    got = []
    for i in range(n):
        tx.send(msg(i))
        if i % every == every - 1:
            got += rx.recv_all()
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        m = rx.recv(0.05)
        if m is None:
            break
        got.append(m)
    return got


def test_spec_parses_the_cli_example_and_names_bad_items():
    s = faults.parse_spec("loss=0.01,burst=0.001:20,delay=0.0002,jitter=0.0001,dup=0.001,reorder=0.001,"
                          "flip=1e-4,die=5.0,seed=7")
    assert (s.loss, s.burst, s.burst_len, s.delay, s.jitter, s.dup, s.reorder, s.flip, s.die, s.seed) == (
        0.01, 0.001, 20, 0.0002, 0.0001, 0.001, 0.001, 1e-4, 5.0, 7)
    assert faults.parse_spec(str(s)) == s  # str() is a spec again
    assert not faults.parse_spec("").active
    for bad, word in (("loss=2", "loss=2"), ("loss", "KEY=VALUE"), ("blip=0.1", "unknown"),
                      ("burst=0.1:0", "burst"), ("die=-1", "die"), ("die_mode=maybe", "die_mode")):
        with pytest.raises(ValueError, match=word):
            faults.parse_spec(bad)


def test_no_faults_is_the_link_itself(pty_pair):
    ctl, _ = pty_pair
    assert faults.wrap(ctl, "") is ctl and faults.wrap(ctl, None) is ctl


def test_loss_at_its_rate_and_only_lost_frames_missing(pty_pair):
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "loss=0.02,seed=1")
    got = pump(f, amp)
    c = f.faults
    assert c.frames == N and within_binomial(c.lost, N, 0.02)
    seqs = [m.seq for m in got]
    assert len(seqs) == N - c.lost and seqs == sorted(seqs)  # nothing else lost, order kept
    assert amp.counters.frames_dropped == 0


def test_bursts_start_at_their_rate_and_drop_exactly_n_frames(pty_pair):
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "burst=0.002:20,seed=2")
    got = pump(f, amp)
    c = f.faults
    # Trials are the frames not already inside a burst.
    assert within_binomial(c.bursts, N - c.burst_lost + c.bursts, 0.002)
    assert c.burst_lost == 20 * c.bursts
    have = {m.seq for m in got}
    missing = [i for i in range(N) if i not in have]
    assert len(missing) == c.burst_lost
    runs = []  # lengths of runs of consecutive missing seqs: multiples of 20 (bursts may abut)
    run = 1
    for a, b in zip(missing, missing[1:]):
        if b == a + 1:
            run += 1
        else:
            runs.append(run)
            run = 1
    runs.append(run)
    assert all(r % 20 == 0 for r in runs) and sum(runs) == c.burst_lost


def test_duplicates_at_their_rate_arrive_back_to_back(pty_pair):
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "dup=0.01,seed=3")
    got = pump(f, amp)
    c = f.faults
    assert within_binomial(c.duplicated, N, 0.01)
    seqs = [m.seq for m in got]
    assert len(seqs) == N + c.duplicated
    assert sum(1 for a, b in zip(seqs, seqs[1:]) if a == b) == c.duplicated
    assert sorted(set(seqs)) == list(range(N))


def test_reorder_at_its_rate_swaps_neighbours(pty_pair):
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "reorder=0.01,seed=4")
    got = pump(f, amp)
    c = f.faults
    assert within_binomial(c.reordered, N, 0.01, k=5.0)
    seqs = [m.seq for m in got]
    # Every message arrives (the last one may still be held), each reorder is one inversion k+1, k.
    assert len(seqs) >= N - 1
    inversions = [(a, b) for a, b in zip(seqs, seqs[1:]) if b < a]
    assert len(inversions) == c.reordered - (len(seqs) == N - 1)
    assert all(a == b + 1 for a, b in inversions)


def test_bit_flips_at_their_rate_never_deliver_a_corrupted_message(pty_pair):
    """Per-bit rate 2e-4 over all encoded bytes: the CRC-32/COBS decoder drops every damaged
    frame (a flipped delimiter can take its neighbour with it) and no message differs from what was
    sent."""
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "flip=2e-4,seed=5")
    got = pump(f, amp)
    c = f.faults
    bits = 8 * ctl.counters.bytes_sent
    assert within_binomial(c.flipped_bits, bits, 2e-4)
    for m in got:
        assert m == as_received(Setpoint(m.seq, (float(m.seq % 1000),)))
    lost = N - len(got)
    assert c.flipped_frames <= lost <= 2 * c.flipped_frames
    rc = amp.counters
    assert rc.bad_crc + rc.bad_cobs + rc.truncated + rc.oversize > 0.9 * c.flipped_frames


def test_delay_and_jitter_hold_received_messages_in_order(pty_pair):
    """delay 2 ms + jitter U[0, 1 ms) on the receiving side: every hold is in [2, 3) ms (measured
    by the wrapper) and their mean within 5 sd of 2.5 ms (uniform: sd = 1 ms / sqrt(12 n)); each
    message arrives no earlier than 2 ms after it was sent (a lower bound: the machine may add more)."""
    ctl, amp = pty_pair
    rx = faults.wrap(amp, "delay=0.002,jitter=0.001,seed=6")
    n = 400
    lat, seqs = [], []
    for i in range(n):
        t = time.monotonic()
        ctl.send(Setpoint(i, (1.0,)))
        m = rx.recv(1.0)
        lat.append(time.monotonic() - t)
        seqs.append(m.seq)
    c = rx.faults
    assert c.delayed == n and seqs == list(range(n))
    mean = c.delay_s_total / n
    assert abs(mean - 0.0025) <= 5 * 0.001 / math.sqrt(12 * n) + 2e-4  # + sequential sends' ordering
    assert min(lat) >= 0.002


def test_link_dies_after_n_messages_silently(pty_pair):
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "die_after=100")
    got = pump(f, amp, n=300)
    assert [m.seq for m in got] == list(range(100))
    assert f.faults.died and f.faults.dead_dropped_tx == 200
    # Dead both ways: what the peer sends is taken off the wire and discarded.
    amp.send(Sample(1, 0, (0.0,)))
    time.sleep(0.05)
    assert f.recv(0.05) is None and f.recv_all() == [] and f.faults.dead_dropped_rx == 1


def test_link_dies_after_t_seconds_and_close_mode_raises(pty_pair):
    ctl, amp = pty_pair
    f = faults.wrap(ctl, "die=0.2,die_mode=close")
    f.send(Setpoint(1, (0.0,)))
    assert amp.recv(1.0) == Setpoint(1, (0.0,))
    time.sleep(0.25)
    with pytest.raises(LinkClosed):
        f.send(Setpoint(2, (0.0,)))
    with pytest.raises(LinkClosed):
        f.recv(0.01)
    assert f.faults.died and f.faults.died_at_s >= 0.2 and ctl.closed


def test_can_link_loss_and_flips_never_raise():
    """CAN (python-can virtual bus, one process): loss at its rate; ID and data bit flips at 1e-3
    per bit are counted by the receiver or decoded, never raised (CAN has no CRC of ours: the bus's
    CRC guards real wires, so a flipped data bit can decode to another value)."""
    ch = f"faults-{time.monotonic_ns()}"
    tx = CanLink(can.Bus(interface="virtual", channel=ch), role="controller")
    rx = CanLink(can.Bus(interface="virtual", channel=ch), role="amplifier")
    try:
        f = faults.wrap(tx, "loss=0.05,flip=1e-3,seed=8")
        got = pump(f, rx, n=5000, every=50)
        c = f.faults
        assert within_binomial(c.lost, 5000, 0.05)
        assert c.flipped_frames > 0
        assert len(got) <= 5000 - c.lost
        intact = sum(1 for m in got if type(m) is Setpoint
                     and m == as_received(Setpoint(m.seq, (float(m.seq % 1000),)), can_bus=True))
        assert intact >= 5000 - c.lost - c.flipped_frames
    finally:
        tx.close()
        rx.close()
