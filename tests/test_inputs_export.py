"""``piezohil export``: a recording or a file of time series on one uniform time base, with gaps
kept as gaps (NaN, valid = 0), in CSV and MAT."""
from __future__ import annotations

import csv
import json

import numpy as np
import scipy.io

from conftest import run_cli


def test_npz_series_on_a_uniform_grid_with_gap_flags(tmp_path):
    dt = 1e-3
    t = np.arange(100) * dt
    keep = np.ones(100, bool)
    keep[40:45] = False  # five samples missing
    f = np.sin(2 * np.pi * 10 * t)
    y = np.stack([t, 2 * t], axis=1)
    src = tmp_path / "sweep.npz"
    np.savez(src, t=t[keep], force=f[keep], response=y[keep], rate=np.array(1000.0))
    proc = run_cli("export", str(src), "--csv", "--json")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["rows"] == 100 and abs(s["dt_s"] - dt) < 1e-12 and s["skipped"] == ["rate"]
    with open(tmp_path / "sweep.csv") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    assert head == ["t_s", "force/force", "force/force valid", "response/response 1", "response/response 2",
                    "response/response 1 valid", "response/response 2 valid"]
    assert len(body) == 100
    tt = np.array([float(r[0]) for r in body])
    np.testing.assert_allclose(tt, t, atol=1e-12)
    valid = np.array([int(float(r[2])) for r in body])
    np.testing.assert_array_equal(valid, keep.astype(int))
    assert all(r[1] == "" for r in body[40:45])  # a gap is empty, not interpolated
    np.testing.assert_allclose([float(r[1]) for r in body[:40]], f[:40], rtol=1e-8, atol=1e-9)
    # The same as MAT.
    proc = run_cli("export", str(src), "--mat", "-o", str(tmp_path / "s.mat"))
    assert proc.returncode == 0, proc.stderr
    m = scipy.io.loadmat(tmp_path / "s.mat")
    assert m["response"].shape == (100, 2) and np.isnan(m["response"][42]).all()
    np.testing.assert_array_equal(m["response_valid"][:, 0], keep.astype(np.uint8))


def test_rrd_export_holds_every_logged_step(tmp_path):
    rrd = tmp_path / "truth.rrd"
    r = run_cli("emulate", "steel-cantilever", "--link", "pty", "--duration", "0.3", "--rrd", str(rrd), timeout=60)
    assert r.returncode == 0, r.stderr
    steps = json.loads(r.stdout.strip().splitlines()[-1])["steps"]
    proc = run_cli("export", str(rrd), "--csv", "--json", "-o", str(tmp_path / "t.csv"))
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["dt_s"] == 1 / 5000 or abs(s["dt_s"] - 2e-4) < 1e-12
    # Every served step is one valid grid point; skipped steps are the invalid ones.
    miss = s["missing_fraction"]["plant/deflection_um"]
    assert round((1 - miss) * s["rows"]) == steps
    assert s["events"] >= 1  # the safety state (IDLE)


def test_export_refuses_other_files(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("hello")
    r = run_cli("export", str(p), "--csv")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    r = run_cli("export", str(bad), "--csv")
    assert r.returncode == 2 and "time vector 't'" in r.stderr
