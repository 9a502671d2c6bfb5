"""Two real OS processes over real transports: pty (always), udp_multicast in a private network
namespace (root only), SocketCAN vcan0 (when it exists). No mocks: the peer is
``python -m firmware_protocol.peer`` in a subprocess.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_protocol.links import open_link
from firmware_protocol.messages import (Command, CommandCode, Handshake, Sample, Setpoint, State,
                                        Status)
from firmware_protocol.peer import ECHO_GAIN

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
GROUP = "239.74.163.2"


def start_peer(prefix: list[str], url: str, *extra: str) -> tuple[subprocess.Popen, dict]:
    proc = subprocess.Popen([*prefix, sys.executable, "-m", "firmware_protocol.peer", "serve", url, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise AssertionError(f"peer did not start: {proc.stderr.read()}")
    return proc, json.loads(line)


def stop_peer(proc: subprocess.Popen) -> dict:
    proc.terminate()
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])["counters"]


def controller_session(url: str, n_out: int, n_in: int, count: int = 500) -> Status:
    """The test process as controller: handshake, arm, ping-pong setpoints checked value by value."""
    with open_link(url, role="controller") as link:
        hs = None
        for _ in range(100):
            m = link.recv(0.1)
            if type(m) is Handshake:
                hs = m
                break
        assert hs is not None and len(hs.outputs) == n_out and len(hs.inputs) == n_in
        link.send(Command(CommandCode.ARM))
        st = link.recv(2.0)
        assert type(st) is Status and st.state is State.ARMED
        tol = hs.outputs[0].full_scale / 32767 * ECHO_GAIN + hs.inputs[0].full_scale / 32767
        for seq in range(count):
            volts = tuple(float((seq + 11 * j) % 301 - 150) for j in range(n_out))
            link.send(Setpoint(seq, volts))
            m = link.recv(2.0)
            assert type(m) is Sample and m.seq == seq
            want = [volts[j % n_out] * ECHO_GAIN for j in range(n_in)]
            assert m.readings == pytest.approx(want, abs=tol)
            assert m.rx_time is not None
        link.send(Status(1))
        final = link.recv(2.0)
        assert type(final) is Status and final.rx_ok >= count
        c = link.counters
        assert c.frames_dropped - c.own_dropped == 0 and c.incomplete_dropped == 0
        return final


@pytest.mark.parametrize("n_out,n_in", [(2, 3), (5, 40)])
def test_pty_two_processes(n_out, n_in):
    """The peer serves a pty; this process opens its slave path. 40 inputs span 2 serial frames."""
    proc, hello = start_peer([], "pty", "--outputs", str(n_out), "--inputs", str(n_in))
    try:
        assert hello["peer_url"].startswith("serial:///dev/pts/")
        controller_session(hello["peer_url"], n_out, n_in)
    finally:
        counters = stop_peer(proc)
    assert counters["bad_crc"] == counters["bad_cobs"] == counters["truncated"] == 0
    assert counters["messages_received"] >= 502


# ---- udp_multicast in a private network namespace ------------------------------------------
# (the netns fixture is in conftest.py)


@pytest.mark.parametrize("query,n_out,n_in", [("", 2, 3), ("?fd=true", 4, 40)])
def test_udp_multicast_two_processes_in_netns(netns, query, n_out, n_in):
    """Both processes run inside the namespace. udp_multicast may lose frames: most must arrive, and
    nothing corrupt is accepted (the client checks every value)."""
    url = f"can://udp_multicast/{GROUP}{query}"
    prefix = ["ip", "netns", "exec", netns]
    proc, _ = start_peer(prefix, url, "--outputs", str(n_out), "--inputs", str(n_in))
    try:
        r = subprocess.run([*prefix, sys.executable, "-m", "firmware_protocol.peer", "client", url,
                            "--count", "600", "--timeout", "0.05"],
                           capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=60)
        assert r.returncode == 0, r.stderr
        res = json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        counters = stop_peer(proc)
    assert res["n_out"] == n_out and res["n_in"] == n_in and res["armed"]
    assert res["bad"] == 0
    assert res["received"] >= 0.8 * res["sent"], res
    # the peer heard its own frames echoed by multicast and dropped them by role
    assert counters["own_dropped"] > 0
    assert counters["truncated"] == counters["bad_field"] == counters["unknown_id"] == 0


# ---- SocketCAN vcan0 ------------------------------------------------------------------------
def vcan_mtu() -> int | None:
    try:
        return int(Path("/sys/class/net/vcan0/mtu").read_text())
    except OSError:
        return None


@pytest.mark.parametrize("fd", [False, True])
def test_socketcan_vcan0_two_processes(fd):
    mtu = vcan_mtu()
    if mtu is None:
        pytest.skip("no /sys/class/net/vcan0 (modprobe vcan; ip link add dev vcan0 type vcan; ip link set vcan0 up)")
    if fd and mtu < 72:
        pytest.skip("vcan0 MTU < 72: no CAN FD (ip link set vcan0 mtu 72)")
    url = "can://socketcan/vcan0" + ("?fd=true" if fd else "")
    proc, _ = start_peer([], url, "--outputs", "3", "--inputs", "7")
    try:
        controller_session(url, 3, 7)
    finally:
        counters = stop_peer(proc)
    assert counters["truncated"] == counters["bad_field"] == 0
