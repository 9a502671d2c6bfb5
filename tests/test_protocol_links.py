"""Links in one process: URL parsing, python-can virtual bus, pyserial loop://, pty pair, timeouts."""
from __future__ import annotations

import os
import time

import pytest

from firmware_protocol.links import LinkClosed, open_link
from firmware_protocol.links.url import parse_can_url, parse_value, vcan0_up
from firmware_protocol.messages import (Command, CommandCode, Handshake, InputChannel, InputKind,
                                        OutputChannel, Sample, Setpoint, State, Status)

HS = Handshake(tuple(OutputChannel(100.0, 90.0) for _ in range(4)),
               tuple(InputChannel(InputKind.DISPLACEMENT, 0.5) for _ in range(35)), 8000, 1, 1)


def test_parse_values_and_can_urls():
    assert [parse_value(v) for v in ("3", "0x10", "1.5", "true", "False", "vcan0")] == [3, 16, 1.5, True, False, "vcan0"]
    assert parse_can_url("can://socketcan/vcan0?fd=true&node=3") == ("socketcan", "vcan0", {"fd": True, "node": 3})
    assert parse_can_url("can://slcan//dev/ttyACM0?bitrate=1000000") == ("slcan", "/dev/ttyACM0", {"bitrate": 1000000})
    assert parse_can_url("can://udp_multicast/239.74.163.2") == ("udp_multicast", "239.74.163.2", {})
    with pytest.raises(ValueError):
        open_link("tcp://nowhere")


def exchange(amp, ctl):
    """The conversation every link must carry: handshake, setpoints, samples, command, status."""
    amp.send(HS)
    hs = ctl.recv(1.0)
    assert hs.inputs == HS.inputs and hs.rate_hz == 8000 and ctl.handshake is hs
    assert [o.limit for o in hs.outputs] == pytest.approx([90.0] * 4, abs=100 / 65535)
    assert ctl.scales.output_fs == (100.0,) * 4
    assert hs.rx_time is not None and abs(hs.rx_time - time.time()) < 5
    ctl.send(Command(CommandCode.ARM))
    assert amp.recv(1.0) == Command(CommandCode.ARM)
    for seq in range(20):
        ctl.send(Setpoint(seq, (seq * 1.0, -50.0, 99.0, 250.0)))
        sp = amp.recv(1.0)
        assert sp.seq == seq and sp.voltages == pytest.approx((seq, -50.0, 99.0, 100.0), abs=100 / 32767)
        amp.send(Sample(seq, 1000 * seq, tuple(0.01 * i for i in range(35))))
        s = ctl.recv(1.0)
        assert s.seq == seq and s.device_time_us == 1000 * seq
        assert s.readings == pytest.approx(tuple(0.01 * i for i in range(35)), abs=0.5 / 32767)
    amp.send(Status(3, State.ARMED, 0, 21, 0, 0))
    assert ctl.recv(1.0) == Status(3, State.ARMED, 0, 21, 0, 0)
    assert ctl.recv(0) is None and amp.recv(0) is None
    for link in (amp, ctl):
        c = link.counters
        assert c.bad_crc == c.bad_cobs == c.truncated == c.unknown_id == c.bad_field == 0
        assert c.incomplete_dropped == 0


@pytest.mark.parametrize("fd", [False, True])
def test_virtual_can_bus(fd):
    q = "?fd=true" if fd else ""
    with open_link(f"can://virtual/ph{fd}{q}", role="amplifier") as amp, \
            open_link(f"can://virtual/ph{fd}{q}", role="controller") as ctl:
        exchange(amp, ctl)
    assert amp.closed and ctl.closed


def test_pty_pair_in_one_process():
    with open_link("pty", role="amplifier") as amp:
        assert amp.peer_url.startswith("serial:///dev/pts/")
        with open_link(amp.peer_url + "?baudrate=1000000", role="controller") as ctl:
            exchange(amp, ctl)


def test_pty_partial_writes_are_reassembled():
    with open_link("pty", role="amplifier") as amp, open_link(amp.peer_url, role="controller") as ctl:
        data = amp.codec.encode(Sample(1, 5, (1e-4,) * 40))
        for i in range(0, len(data), 3):  # dribble the bytes in 3-byte writes
            os.write(amp._fd, data[i:i + 3])
            time.sleep(0.0005)
        m = ctl.recv(1.0)
        assert m is not None and m.seq == 1 and len(m.readings) == 40


def test_loop_url_drops_own_frames():
    with open_link("loop://", role="controller") as link:
        link.send(Setpoint(1, (1.0, 2.0)))
        assert link.recv(0.05) is None
        assert link.counters.own_dropped == 1 and link.counters.frames_received == 1


def test_recv_timeout_waits_and_recv_zero_never_waits():
    with open_link("pty", role="amplifier") as amp, open_link(amp.peer_url, role="controller") as ctl:
        t = time.monotonic()
        assert ctl.recv(0.05) is None
        assert 0.04 <= time.monotonic() - t < 1.0
        t = time.monotonic()
        for _ in range(100):
            assert ctl.recv(0) is None
        assert time.monotonic() - t < 0.5  # 100 polls: far below one 50 ms timeout each (not a speed test)


def test_recv_all_drains_and_closed_peer_raises():
    amp = open_link("pty", role="amplifier")
    ctl = open_link(amp.peer_url, role="controller")
    for i in range(5):
        amp.send(Status(i))
    time.sleep(0.05)
    got = ctl.recv_all()
    assert [m.seq for m in got] == [0, 1, 2, 3, 4]
    amp.close()
    with pytest.raises(LinkClosed):
        ctl.recv(0.5)
    ctl.close()
    with pytest.raises(LinkClosed):
        ctl.recv(0)


def test_auto_is_pty_without_vcan0():
    if vcan0_up():
        pytest.skip("vcan0 is up here: auto picks SocketCAN")
    with open_link("auto", role="amplifier") as link:
        assert link.url == "pty" and link.peer_url


def test_serial_url_forms_and_our_query_keys():
    with open_link("serial://loop://?node=2", role="controller") as link:
        assert link.codec.node == 2
        link.send(Setpoint(1, (1.0,)))
        assert link.recv(0.05) is None and link.counters.own_dropped == 1
    with open_link("pty", role="amplifier", node=3) as amp:
        path = amp.peer_url[len("serial://"):]
        with open_link(path, role="controller", node=3) as ctl:  # a bare device path works too
            amp.send(Status(9))
            assert ctl.recv(1.0) == Status(9)
        with open_link(amp.peer_url + "?node=4", role="controller") as other:
            amp.send(Status(10))
            assert other.recv(0.2) is None and other.counters.other_node == 3  # v2: 3 status pages


def test_can_url_passes_bus_kwargs_and_fd():
    with open_link("can://virtual/phkw?fd=true&node=5&receive_own_messages=false", role="controller") as link:
        assert link.codec.fd and link.codec.node == 5 and link.codec.brs
    with open_link("can://virtual/phkw2?fd=true&brs=false", role="controller") as link:
        assert link.codec.fd and not link.codec.brs
