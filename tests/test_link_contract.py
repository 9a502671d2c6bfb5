"""The link contract (``firmware_protocol/links/base.py``) on every transport: a failed transport is
``LinkClosed`` (never a bare ``OSError`` or ``can.CanError``), ``send`` waits at most its timeout for a
full transmit buffer and drops what does not fit, and the fault wrapper is a Link that composes.

Transports are real: a pty (one process, and with the peer in another process that is killed),
python-can's ``virtual`` bus with a one-frame receive queue (a reader that stopped reading),
pyserial ``loop://`` (its simulated baud rate makes long writes take time), udp_multicast in a
private network namespace whose interface is taken down. Time bounds are functional (a 50 ms wait is
not a 1 s block), not speed claims: each has an order of magnitude of slack.
"""
from __future__ import annotations

import errno
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import can
import pytest

from firmware_protocol import faults
from firmware_protocol.links import Link, LinkClosed, open_link
from firmware_protocol.links.can_link import tx_full
from firmware_protocol.links.serial_link import SerialLink, SerialPortLink
from firmware_protocol.messages import Sample, Setpoint, Status

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
BIG = Sample(1, 0, tuple(1e-5 * i for i in range(40)))  # 3 serial frames, ~230 bytes


@pytest.fixture
def pty_pair():
    amp = open_link("pty", role="amplifier")
    ctl = open_link(amp.peer_url, role="controller")
    yield ctl, amp
    ctl.close()
    amp.close()


# ---- failed transports are LinkClosed ------------------------------------------------------------

def test_pty_write_and_read_after_the_peer_closed_raise_link_closed(pty_pair):
    """The controller's end of a pty whose serving end closed: the write fails with EIO in the
    kernel; the link raises LinkClosed with that OSError as its cause (a runtime ends "link_closed",
    not "law_error")."""
    ctl, amp = pty_pair
    ctl.send(Setpoint(1, (1.0,)))
    assert amp.recv(1.0).seq == 1
    amp.close()
    with pytest.raises(LinkClosed) as ei:
        ctl.send(Setpoint(2, (1.0,)))
    assert isinstance(ei.value.__cause__, OSError) and ei.value.__cause__.errno == errno.EIO
    with pytest.raises(LinkClosed):  # a waiting recv sees the hang-up (a raw tty's poll reads b"")
        ctl.recv(0.5)
    with pytest.raises(LinkClosed):  # the wrapper passes it on unchanged
        faults.wrap(ctl, "loss=0.1").send(Setpoint(3, (1.0,)))


def test_killed_peer_process_is_link_closed_on_send():
    """The serving end in another process, killed with SIGKILL (no clean close): the next send
    from this side raises LinkClosed."""
    serve = subprocess.Popen([sys.executable, "-m", "firmware_protocol.peer", "serve", "pty"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    try:
        hello = json.loads(serve.stdout.readline())
        with open_link(hello["peer_url"], role="controller") as ctl:
            assert ctl.recv(2.0) is not None  # its handshake: the peer is alive
            serve.kill()
            serve.wait(timeout=10)
            with pytest.raises(LinkClosed):
                for i in range(100):  # the first send after the kill fails already; a bound anyway
                    ctl.send(Setpoint(i, (0.0,)))
    finally:
        serve.kill()
        serve.communicate(timeout=10)


def test_send_on_a_closed_link_raises_on_every_transport():
    for url in ("pty", "can://virtual/contract-closed", "loop://"):
        link = open_link(url, role="amplifier")
        link.close()
        with pytest.raises(LinkClosed):
            link.send(Status(1))


def test_python_can_errors_are_classified_full_or_failed():
    """What python-can raises from ``bus.send``: a full queue drops the frame, anything else is a
    failed bus. Exceptions built as python-can builds them (socketcan: errno as ``error_code``;
    udp_multicast: the OSError as ``__cause__``)."""
    down = can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
    full = can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
    wrapped = can.CanOperationError("failed to send via socket")
    wrapped.__cause__ = OSError(errno.ENETUNREACH, "Network is unreachable")
    assert not tx_full(down) and not tx_full(wrapped) and not tx_full(can.CanInterfaceNotImplementedError())
    assert tx_full(full) and tx_full(can.CanTimeoutError()) and tx_full(BlockingIOError(errno.EAGAIN, "x"))
    assert tx_full(can.CanOperationError("Transmit buffer full"))  # socketcan after its wait: no errno


def test_udp_multicast_interface_down_is_link_closed():
    """udp_multicast in a private network namespace; ``lo`` taken down under an open link: send
    raises LinkClosed (ENETUNREACH from the socket, wrapped by python-can)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for a private network namespace")
    name = f"phlink-{uuid.uuid4().hex[:8]}"
    if subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode != 0:
        pytest.skip("ip netns add failed")
    script = textwrap.dedent("""
        import json, subprocess
        from firmware_protocol.links import LinkClosed, open_link
        from firmware_protocol.messages import Setpoint
        url = "can://udp_multicast/239.74.163.2"
        with open_link(url, role="amplifier") as amp, open_link(url, role="controller") as ctl:
            ctl.send(Setpoint(1, (1.0,)))
            got = amp.recv(2.0) is not None
            subprocess.run(["ip", "link", "set", "lo", "down"], check=True)
            try:
                ctl.send(Setpoint(2, (1.0,)))
                raised = None
            except LinkClosed as exc:
                raised = str(exc)
        print(json.dumps({"got": got, "raised": raised}))
    """)
    try:
        for cmd in (["link", "set", "lo", "up"], ["link", "set", "lo", "multicast", "on"],
                    ["route", "add", "224.0.0.0/4", "dev", "lo"]):
            if subprocess.run(["ip", "-n", name, *cmd], capture_output=True).returncode != 0:
                pytest.skip(f"ip -n {name} {' '.join(cmd)} failed")
        r = subprocess.run(["ip", "netns", "exec", name, sys.executable, "-c", script], capture_output=True,
                           text=True, env=ENV, cwd=ROOT, timeout=60)
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["got"] and out["raised"] and "unreachable" in out["raised"].lower()


# ---- send timeouts -------------------------------------------------------------------------------

@pytest.mark.parametrize("url", ["pty", "can://virtual/contract-wt", "loop://"])
def test_write_timeout_is_declared_and_checked_on_every_link(url):
    with open_link(url, role="amplifier") as link:
        assert link.write_timeout == 0.05
        link.write_timeout = 0.0
        assert link.write_timeout == 0.0
        for bad in (-0.001, math.nan, math.inf):
            with pytest.raises(ValueError, match="write_timeout"):
                link.write_timeout = bad
        f = faults.wrap(link, "loss=0.5")
        f.write_timeout = 0.002  # the wrapper's is the inner link's
        assert isinstance(f, Link) and link.write_timeout == 0.002


@pytest.mark.parametrize("sender", ["controller", "amplifier"])
def test_pty_send_to_a_reader_that_stopped_waits_at_most_its_timeout(pty_pair, sender):
    """Fill the pty (the peer never reads) with timeout-0 sends: none blocks, frames are dropped
    and counted. A send with timeout 50 ms then waits 50 ms (not forever) and drops. When the peer
    reads again, the message after a cut-short write arrives intact (the torn frame is closed off
    by a leading 0x00, so it costs one bad frame, not the next message too)."""
    ctl, amp = pty_pair
    tx, rx = (ctl, amp) if sender == "controller" else (amp, ctl)
    msg = Setpoint(1, tuple(float(i) for i in range(30))) if sender == "controller" else BIG
    t = time.monotonic()
    n = 0
    while tx.counters.tx_dropped == 0 and n < 10000:
        tx.send(msg, timeout=0)
        n += 1
    assert tx.counters.tx_dropped > 0 and time.monotonic() - t < 5.0
    # The kernel moves bytes between the pty's two buffers on its own schedule, so room may appear
    # during a wait although nobody reads: refill and retry until a timed send finds none.
    for _ in range(20):
        while True:
            dropped = tx.counters.tx_dropped
            tx.send(msg, timeout=0)
            n += 1
            if tx.counters.tx_dropped > dropped:
                break
        dropped = tx.counters.tx_dropped
        t = time.monotonic()
        tx.send(msg, timeout=0.05)
        n += 1
        took = time.monotonic() - t
        assert took < 1.0  # never longer than its timeout (plus scheduling)
        if tx.counters.tx_dropped > dropped:
            assert took >= 0.04  # it waited its timeout before dropping
            break
    else:
        pytest.fail("room appeared during every one of 20 timed sends")
    got = []
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        m = rx.recv(0.05)
        if m is None:
            break
        got.append(m)
    assert len(got) >= n - tx.counters.tx_dropped - 1
    tx.send(Status(7) if sender == "controller" else Status(8))
    m = rx.recv(1.0)
    assert m == (Status(7) if sender == "controller" else Status(8))


def test_can_send_to_a_full_queue_waits_at_most_its_timeout_for_the_whole_message():
    """python-can virtual bus, the receiver's queue one frame long and never read: a frame waits
    ``timeout`` for room (python-can's ``send(timeout)``), then is dropped and counted; the four
    frames of one 8-channel Setpoint (8 classic frames in protocol v2) share one deadline (so about
    0.1 s, not 8 x 0.1 s)."""
    ch = f"contract-{time.monotonic_ns()}"
    with open_link(f"can://virtual/{ch}", role="controller") as tx, \
            open_link(f"can://virtual/{ch}?rx_queue_size=1", role="amplifier") as rx:
        tx.send(Setpoint(1, (1.0,)), timeout=0)  # fills the queue
        assert tx.counters.tx_dropped == 0
        t = time.monotonic()
        tx.send(Setpoint(2, (1.0,)), timeout=0)
        assert tx.counters.tx_dropped == 1 and time.monotonic() - t < 0.05
        t = time.monotonic()
        tx.send(Setpoint(3, (1.0,)), timeout=0.05)
        assert 0.04 <= time.monotonic() - t < 1.0 and tx.counters.tx_dropped == 2
        big = Setpoint(4, tuple(float(i) for i in range(8)))
        frames = len(tx.encode(big))
        assert frames == 8  # one channel per classic frame after the v2 header (seq, session, first, n)
        t = time.monotonic()
        tx.send(big, timeout=0.1)
        assert 0.09 <= time.monotonic() - t < 0.35 and tx.counters.tx_dropped == 2 + frames
        tx.write_timeout = 0.0  # the default of send()
        t = time.monotonic()
        tx.send(Setpoint(5, (1.0,)))
        assert tx.counters.tx_dropped == 3 + frames and time.monotonic() - t < 0.05
        assert rx.recv(0).seq == 1 and rx.recv(0) is None


def test_pyserial_port_without_fd_uses_the_timeout_as_its_write_timeout():
    """``loop://`` (no file descriptor: a SerialPortLink) simulates its baud rate (9600 by default):
    240 bytes take 0.25 s, so a 10 ms write timeout drops all three frames and a 1 s one passes."""
    with open_link("loop://", role="amplifier") as link:
        assert type(link) is SerialPortLink
        link.send(BIG, timeout=0.01)
        assert link.counters.tx_dropped == 3
        link.send(BIG, timeout=1.0)
        assert link.counters.tx_dropped == 3
        assert link.recv(0.5) is None and link.counters.own_dropped == 3  # its own frames, dropped
    with open_link("pty", role="amplifier") as amp, open_link(amp.peer_url, role="controller") as ctl:
        assert type(ctl) is SerialLink  # a port with a fd: read and written on the fd


# ---- the fault wrapper is a Link -----------------------------------------------------------------

def test_fault_wrappers_compose(pty_pair):
    """``dup=1`` (every frame doubled) wrapped in ``dup=1``: each message arrives four times, and each
    wrapper counts the frames it was offered (the inner one sees the outer one's copies). The
    link's own counters count each message once."""
    ctl, amp = pty_pair
    inner = faults.wrap(ctl, "dup=1")
    outer = faults.wrap(inner, "dup=1")
    assert isinstance(outer, Link) and outer.inner is inner and outer.counters is ctl.counters
    for i in range(10):
        outer.send(Setpoint(i, (1.0,)))
    got = []
    while (m := amp.recv(0.1)) is not None:
        got.append(m.seq)
    assert got == [i for i in range(10) for _ in range(4)]
    assert outer.faults.frames == 10 and outer.faults.frames_out == 20
    assert inner.faults.frames == 20 and inner.faults.frames_out == 40
    assert ctl.counters.messages_sent == 10 and ctl.counters.frames_sent == 10


def test_death_inside_a_composition_counts_the_inner_wrappers_messages(pty_pair):
    """The inner wrapper dies after 10 messages; the outer one doubles frames: 20 arrive, and the
    remaining sends are swallowed by the dead inner wrapper."""
    ctl, amp = pty_pair
    outer = faults.wrap(faults.wrap(ctl, "die_after=10"), "dup=1")
    for i in range(15):
        outer.send(Setpoint(i, (1.0,)))
    got = []
    while (m := amp.recv(0.1)) is not None:
        got.append(m.seq)
    assert got == [i for i in range(10) for _ in range(2)]
    assert outer.inner.faults.died and outer.inner.faults.dead_dropped_tx == 5


def test_receive_delays_compose_and_handshake_passes_through(pty_pair):
    """Two delaying wrappers on the receiving side: each message is held 2 ms + 3 ms, so it arrives
    no earlier than 5 ms after it was sent (a lower bound; the machine may add more). A handshake
    received through the wrappers is the inner link's ``handshake``."""
    ctl, amp = pty_pair
    rx = faults.wrap(faults.wrap(ctl, "delay=0.002"), "delay=0.003")
    from firmware_protocol.messages import Handshake, InputChannel, InputKind, OutputChannel

    hs = Handshake((OutputChannel(100.0, 90.0),), (InputChannel(InputKind.STRAIN, 1e-3),), 5000, 1, 0)
    amp.send(hs)
    got = rx.recv(1.0)
    assert type(got) is Handshake and ctl.handshake is got and rx.handshake is got
    lat = []
    for i in range(50):
        t = time.monotonic()
        amp.send(Status(i))
        m = rx.recv(1.0)
        lat.append(time.monotonic() - t)
        assert m == Status(i)
    assert min(lat) >= 0.005
    assert rx.faults.delayed == 51 and rx.inner.faults.delayed == 51


# ---- opening -------------------------------------------------------------------------------------

def test_a_transport_that_cannot_be_opened_is_a_link_error_and_a_usage_error(cli):
    """python-can's errors on open (unknown interface, missing device) are ``LinkError`` (an
    ``OSError``, like pyserial's), so a command prints one line and exits 2 instead of a traceback."""
    from firmware_protocol.links import LinkError

    for url in ("can://nosuch/x", "can://slcan//dev/phnonexistent", "serial:///dev/phnonexistent"):
        with pytest.raises(LinkError):
            open_link(url)
    with pytest.raises(ValueError):
        open_link("can:///x")
    r = cli("emulate", "aluminium-cantilever", "--link", "can://nosuch/x", "--duration", "0.1")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "nosuch" in r.stderr
