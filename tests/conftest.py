"""Shared fixtures."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The issue-16 mismatched plant: the built-in cantilever as a bench would be, unlike its FE model
#: (a converged mesh, consistent mass, damping, stiffness -10 %, mass +5 %), appended to a rig's TOML.
MISMATCH = """
[emulator]
refine = 10
mass_matrix = "consistent"
damping = 0.003
stiffness_error = -0.10
mass_error = 0.05
"""


def run_cli(*args: str, timeout: float = 120, check: bool = False, **kw) -> subprocess.CompletedProcess:
    """Run ``piezohil ARGS`` as a separate process (the installed console entry point's module)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-m", "controller.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=kw.pop("cwd", ROOT), env=env, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"piezohil {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(params=["c", "python"])
def loop_core(request):
    """The runtime's update core (``control --core``), for the safety tests that must hold for
    both: the compiled one (skipped, with the reason, where the install did not build it) and numpy."""
    if request.param == "c":
        from controller.runtime import core

        if core.BACKEND != "c":
            pytest.skip(core.BACKEND)
    return request.param


@pytest.fixture
def netns():
    """A fresh private network namespace whose only interface is lo, multicast on and 224.0.0.0/4
    routed to lo: the only place udp_multicast may run (DEVELOPERS.md). Yields its name; skips
    with the reason where the user is not root or iproute2 is missing."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("udp_multicast tests need root and iproute2 to create a private network namespace")
    name = f"phtest-{uuid.uuid4().hex[:8]}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"ip netns add failed: {r.stderr.strip()}")
    try:
        for cmd in (["link", "set", "lo", "up"], ["link", "set", "lo", "multicast", "on"],
                    ["route", "add", "224.0.0.0/4", "dev", "lo"]):
            r = subprocess.run(["ip", "-n", name, *cmd], capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"ip -n {name} {' '.join(cmd)} failed: {r.stderr.strip()}")
        links = subprocess.run(["ip", "-n", name, "-o", "link"], capture_output=True, text=True).stdout
        assert [ln.split(":")[1].strip() for ln in links.splitlines()] == ["lo"]
        yield name
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


@pytest.fixture
def in_netns(netns):
    """The command prefix that runs a process inside :func:`netns`."""
    return ["ip", "netns", "exec", netns]
