"""The emulator's ground truth in an .rrd, read back with rerun's own tools."""
from __future__ import annotations

import json
import re
import subprocess

from controller.runtime.rrd_read import rerun_cli


def test_rrd_holds_every_step_of_the_ground_truth(tmp_path, cli):
    rrd = tmp_path / "truth.rrd"
    r = cli("emulate", "steel-cantilever", "--link", "pty", "--duration", "0.5", "--rrd", str(rrd),
            "--recording-id", "test-rec-1", timeout=60)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.strip().splitlines()]
    assert [x["event"] for x in lines] == ["ready", "summary"]
    summary = lines[-1]
    assert summary["rerun"]["dropped_rows"] == 0 and "error" not in summary["rerun"]
    v = subprocess.run([*rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr
    p = subprocess.run([*rerun_cli(), "rrd", "print", "-v", str(rrd)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert '"test-rec-1"' in p.stdout and '"piezohil"' in p.stdout
    rows: dict[str, int] = {}
    for m in re.finditer(r"with (\d+) rows .* - (/plant/\S+) - data columns: \[\S+@Scalars:scalars\]", p.stdout):
        rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    want = {"/plant/deflection_um", "/plant/modal/q", "/plant/modal/qdot", "/plant/voltage/applied",
            "/plant/excitation/force_n"}
    assert set(rows) == want
    # One row per served step (skipped steps are not served, so not logged).
    assert all(n == summary["steps"] for n in rows.values()), (rows, summary["steps"])
    # Read back in Python: full rate, gaps marked where the loop skipped steps, the safety state as
    # a state timeline (IDLE throughout: no controller armed it).
    from controller.runtime.rrd_read import read

    series, events = read(rrd)
    y = series["/plant/deflection_um"]
    assert len(y.t) == summary["steps"]
    assert y.names[0] == "true y node 1" and y.values.shape[1] == 4
    assert len(y.gaps) == summary["rerun"]["gaps"]
    steps = y.t[1:] - y.t[:-1]
    assert int((steps > 2.5 / 5000).sum()) == len(y.gaps)  # two or more steps missing make a gap
    assert [e[2] for e in events if e[1] == "STATE"] == ["/plant/safety/state: IDLE"]
