"""The decoders under the fault wrapper, end to end over a real pty: whatever mix of loss, bursts,
bit flips, duplication and reordering (at rates far above the soak's), the receiving link never
raises and never delivers a message that was not sent (CRC-32 and the set reassembly hold), for
both directions and multi-frame messages. ``tests/test_protocol_fuzz.py`` fuzzes the codecs on
bytes and frames directly; this adds the wrapper's damage on a live link.
"""
from __future__ import annotations

import random
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import faults
from firmware_protocol.links import open_link
from firmware_protocol.messages import Command, CommandCode, Sample, Setpoint, Status
from firmware_protocol.serial_codec import SerialCodec


def clean(msg, sender: str, receiver: str):
    """``msg`` as a fault-free wire delivers it (scaled values quantised)."""
    return SerialCodec(receiver).feed(SerialCodec(sender).encode(msg))[0]


def stream(rng: random.Random, role: str, n: int) -> list:
    out = []
    for i in range(n):
        if role == "controller":
            kind = rng.randrange(3)
            if kind == 0:
                out.append(Setpoint(i, tuple(rng.uniform(-4000, 4000) for _ in range(rng.randint(1, 6)))))
            elif kind == 1:
                out.append(Command(rng.choice(list(CommandCode)), rng.randrange(10), rng.uniform(-5, 5)))
            else:
                out.append(Status(i & 0xFF))
        else:
            # 4-12 channels: two to three frames each, so reassembly meets loss and reordering
            out.append(Sample(i, i * 200, tuple(rng.uniform(-1e-4, 1e-4) for _ in range(rng.randint(4, 12)))))
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(loss=st.floats(0, 0.3), burst=st.floats(0, 0.05), burst_len=st.integers(1, 30), flip=st.floats(0, 5e-3),
       dup=st.floats(0, 0.3), reorder=st.floats(0, 0.3), seed=st.integers(0, 2**31),
       sender=st.sampled_from(["controller", "amplifier"]))
def test_damaged_live_link_delivers_only_what_was_sent(loss, burst, burst_len, flip, dup, reorder, seed, sender):
    """60 hypothesis examples of fault rates, each 300 messages through a pty pair."""
    receiver = "amplifier" if sender == "controller" else "controller"
    amp = open_link("pty", role="amplifier")
    ctl = open_link(amp.peer_url, role="controller")
    tx, rx = (ctl, amp) if sender == "controller" else (amp, ctl)
    spec = f"loss={loss},burst={burst}:{burst_len},flip={flip},dup={dup},reorder={reorder},seed={seed}"
    f = faults.wrap(tx, spec)
    try:
        msgs = stream(random.Random(seed), sender, 300)
        sent = {}
        for m in msgs:
            c = clean(m, sender, receiver)
            sent.setdefault(type(c), []).append(c)
        got = []
        for i, m in enumerate(msgs):
            f.send(m)
            if i % 20 == 19:
                got += rx.recv_all()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            m = rx.recv(0.02)
            if m is None:
                break
            got.append(m)
        for m in got:
            assert m in sent.get(type(m), []), m
        if not (loss or burst or flip or reorder):
            assert len(got) >= len(msgs)  # nothing lost, duplicates on top
    finally:
        ctl.close()
        amp.close()
