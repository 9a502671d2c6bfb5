"""The emulator's ground truth in an .rrd, read back with rerun's own tools."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest


@pytest.mark.skipif(shutil.which("rerun") is None, reason="the rerun CLI is not installed")
def test_rrd_holds_every_step_of_the_ground_truth(tmp_path, cli):
    rrd = tmp_path / "truth.rrd"
    r = cli("emulate", "steel-cantilever", "--link", "pty", "--duration", "0.5", "--rrd", str(rrd),
            "--recording-id", "test-rec-1", timeout=60)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.strip().splitlines()]
    assert [x["event"] for x in lines] == ["ready", "summary"]
    summary = lines[-1]
    assert summary["rerun"]["dropped_rows"] == 0 and "error" not in summary["rerun"]
    v = subprocess.run(["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr
    p = subprocess.run(["rerun", "rrd", "print", "-v", str(rrd)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert '"test-rec-1"' in p.stdout and '"piezohil"' in p.stdout
    rows: dict[str, int] = {}
    for m in re.finditer(r"with (\d+) rows .* - (/plant/\S+) - data columns: \[\S+@Scalars:scalars\]", p.stdout):
        rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    want = {"/plant/y", "/plant/modal/q", "/plant/modal/qdot", "/plant/voltage/applied",
            "/plant/excitation/force", "/plant/safety/state"}
    assert set(rows) == want
    # One row per served step (skipped steps are not served, so not logged).
    assert all(n == summary["steps"] for n in rows.values()), (rows, summary["steps"])
