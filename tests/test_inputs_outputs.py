"""Outputs under adverse conditions (issue 14), two real processes over a pty: a recording on a
full disk ends the run safely and the summary still reaches stdout; ``--spawn-viewer`` with no
display falls back to a file with a one-line note."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


@pytest.fixture
def emulator():
    p = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", "steel-cantilever", "--link", "pty",
                          "--no-schedule", "--duration", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT, env=ENV)
    ready = json.loads(p.stdout.readline())
    yield ready["peer_url"]
    p.terminate()
    p.communicate(timeout=20)


def _can_mount_tmpfs(tmp_path) -> bool:
    if shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {tmp_path}"],
                       capture_output=True)
    return r.returncode == 0


def _in_small_fs(full, size: str, *args: str) -> subprocess.CompletedProcess:
    cmd = f"mount -t tmpfs -o size={size} tmpfs {full} && exec {sys.executable} -m controller.cli " + " ".join(args)
    return subprocess.run(["unshare", "-m", "sh", "-c", cmd], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, env=ENV)


def test_full_disk_recording_still_prints_the_summary(tmp_path, emulator):
    full = tmp_path / "full"
    full.mkdir()
    if not _can_mount_tmpfs(full):
        pytest.skip("cannot mount a small tmpfs in a private mount namespace here")
    # 1.1 MiB (just above the 1 MiB asked for up front): the recording starts and fills the file
    # system within the first second of a 3 s run.
    proc = _in_small_fs(full, "1100k", "control", "steel-cantilever", "--link", emulator, "--duration", "3",
                        "--json", "--rrd", f"{full}/run.rrd")
    # 0 normally; 3 if the loaded host made the loop fault (seen once in a full-suite run): either
    # way the run ended by itself and printed its summary.
    assert proc.returncode in (0, 3), proc.stderr[-2000:]
    s = json.loads(proc.stdout)
    assert s["reason"] == "duration" or s["fault"], s["reason"]
    assert s["cycles"] > 1000
    assert "error" in s["log"], s["log"]  # the recording says it failed ...
    assert "warning: the recording failed" in proc.stderr  # ... and so does stderr, in one line
    assert "Traceback" not in proc.stderr


def test_nearly_full_disk_is_refused_before_the_run(tmp_path):
    """rerun's file sink blocks for good when the disk fills while it writes the blueprint (found
    with a 64 KiB file system: control hung): so too little free space is refused up front."""
    full = tmp_path / "full"
    full.mkdir()
    if not _can_mount_tmpfs(full):
        pytest.skip("cannot mount a small tmpfs in a private mount namespace here")
    proc = _in_small_fs(full, "64k", "control", "steel-cantilever", "--link", "serial:///dev/null",
                        "--duration", "3", "--rrd", f"{full}/run.rrd")
    assert proc.returncode == 2 and "--rrd: only" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, \
        proc.stderr


def test_spawn_viewer_without_a_display_writes_a_file(tmp_path, emulator):
    env = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run([sys.executable, "-m", "controller.cli", "control", "steel-cantilever", "--link", emulator,
                           "--duration", "0.5", "--json", "--spawn-viewer"], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path, env={**env, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    notes = [ln for ln in proc.stderr.splitlines() if "note:" in ln]
    assert len(notes) == 1 and "no display" in notes[0], proc.stderr
    assert "Traceback" not in proc.stderr
    s = json.loads(proc.stdout)
    path = s["log"]["sink"]
    assert path.endswith(".rrd") and os.path.getsize(path) > 10_000
    from controller.runtime.rrd_read import rerun_cli

    v = subprocess.run([*rerun_cli(), "rrd", "verify", path], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr
