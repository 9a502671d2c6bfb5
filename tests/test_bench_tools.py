"""The benchmark floors run and account for every step (their numbers are the benchmarks' job)."""
from __future__ import annotations

import json
import subprocess
import sys

from conftest import ROOT


def _run(script: str, *args: str) -> dict:
    p = subprocess.run([sys.executable, str(ROOT / "tools" / script), *args], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_bare_loop_counts_every_period():
    out = _run("bare_loop.py", "1000", "0.3", "60")
    # a skip at the end may step past the last period: never fewer than them, no cycle beyond
    assert out["cycles"] + out["missed"] >= 300 and out["cycles"] <= 300
    assert 0.0 <= out["missed_fraction"] <= 1.0


def test_bare_pty_loop_answers_every_sample_it_reads():
    out = _run("bare_pty_loop.py", "1000", "0.3", "60")
    assert out["device_steps"] + out["device_missed"] >= 300 and out["device_steps"] <= 300
    # every sample written reached the controller (the pty holds 0.3 s of them easily)
    assert out["samples_read"] == out["device_steps"]
    assert 0 <= out["superseded"] < out["samples_read"]
    assert 0.0 <= out["steps_without_setpoint_fraction"] <= 1.0
