"""Every bad input of issue 14 answered through the command line (separate processes): exit code 2,
one line on stderr naming the field or option, no traceback, and no large allocation or long run
before the answer."""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
import zipfile

import pytest

from conftest import ROOT, run_cli

BASE = """
[beam]
width = 0.0125
mass_matrix = "lumped"
[[beam.segment]]
length = 0.15
thickness = 0.0021
material = "steel"
elements = ELEMENTS
[[support]]
node = 1
[[actuator]]
element = 1
material = "PZT"
thickness = 0.0042
[[sensor]]
kind = "displacement"
node = NODE
"""


def rig_text(elements: int = 3, extra: str = "") -> str:
    return BASE.replace("ELEMENTS", str(elements)).replace("NODE", str(elements + 1)) + extra


def one_line_exit_2(proc: subprocess.CompletedProcess, *words: str) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-500:], err[-2000:])
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------------------------------ rig files
SENSOR = '\n[[sensor]]\nkind = "strain"\nelement = 1\n'
RIG_CASES = {
    "nested-20000": ("x = " + "[" * 20000 + "]" * 20000 + "\n", "nested too deep"),
    "elements-10000": (rig_text(10000), "beam.segment[1].elements"),
    "elements-1e9": (rig_text(10**9), "beam.segment[1].elements"),
    "elements-20-digits": (rig_text(10**19), "beam.segment[1].elements"),
    "65-sensors": (rig_text(3, SENSOR * 64), "at most 64"),
    "300-sensors": (rig_text(3, SENSOR * 299), "at most 64"),
    "full-scale-1e-300": (rig_text(3).replace('node = 4\n', 'node = 4\nfull_scale = 1e-300\n'), "sensor[1].full_scale"),
    "full-scale-1e300": (rig_text(3).replace('node = 4\n', 'node = 4\nfull_scale = 1e300\n'), "sensor[1].full_scale"),
    "output-full-scale-1e39": (rig_text(3, "[emulator]\noutput_full_scale = 1e39\n"), "emulator.output_full_scale"),
    "stiffness-error-1e300": (rig_text(3, "[emulator]\nstiffness_error = 1e300\n"), "emulator.stiffness_error"),
    "rate-1e300": (rig_text(3, "[control]\nrate = 1e300\n"), "control.rate"),
    "rate-1e-300": (rig_text(3, "[control]\nrate = 1e-300\n"), "control.rate"),
    "weighting-1e300": (rig_text(3, "[control]\nweighting = 1e300\n"), "control.weighting"),
    "weighting-1e-300": (rig_text(3, "[control]\nweighting = 1e-300\n"), "control.weighting"),
    "process-noise-1e300": (rig_text(3, "[observer]\nprocess_noise = 1e300\n"), "observer.process_noise"),
    "process-noise-1e-300": (rig_text(3, "[observer]\nprocess_noise = 1e-300\n"), "observer.process_noise"),
    "horizon-1e6": (rig_text(3, "[control]\nhorizon = 1e6\n"), "control.horizon"),
    "watchdog-1e9": (rig_text(3, "[link]\nwatchdog = 1e9\n"), "link.watchdog"),
    "watchdog-1e-9": (rig_text(3, "[link]\nwatchdog = 1e-9\n"), "link.watchdog"),
    "loss-periods-huge": (rig_text(3, "[link]\nloss_periods = 10000000000\n"), "link.loss_periods"),
    "loss-periods-too-long": (rig_text(3, "[control]\nrate = 100.0\n[link]\nloss_periods = 5000\n"), "link.loss_periods"),
    "pins-1e-7-apart": (rig_text(3).replace("[[beam.segment]]", '[[beam.segment]]\nlength = 1e-7\nthickness = 0.0021\n'
                                           'material = "steel"\nelements = 1\n[[beam.segment]]', 1)
                        .replace("[[support]]\nnode = 1", '[[support]]\nnode = 1\nfix = ["y"]\n[[support]]\nnode = 2\n'
                                                          'fix = ["y"]'), "beam.segment[1].length"),
}


@pytest.mark.parametrize("case", sorted(RIG_CASES))
@pytest.mark.parametrize("command", ["rig", "design", "emulate"])
def test_bad_rig_files_get_one_line_and_exit_2(tmp_path, case, command):
    text, field = RIG_CASES[case]
    p = write(tmp_path, "bad.toml", text)
    args = {"rig": ["rig", str(p)], "design": ["design", str(p), "-o", str(tmp_path / "d.npz")],
            "emulate": ["emulate", str(p), "--link", "pty", "--duration", "0.1"]}[command]
    t0 = time.monotonic()
    proc = run_cli(*args, timeout=60)
    one_line_exit_2(proc, field)
    # Refused on load: no FE model of 10^9 elements was ever built (that took minutes and GBs).
    assert time.monotonic() - t0 < 30


def test_huge_rig_file_is_refused_unread(tmp_path):
    p = tmp_path / "big.toml"
    with open(p, "wb") as fh:
        fh.truncate(3 << 30)  # 3 GiB, sparse
    one_line_exit_2(run_cli("rig", str(p)), "at most")


# ------------------------------------------------------------------------------------------ design files
@pytest.fixture(scope="module")
def good_design(tmp_path_factory):
    out = tmp_path_factory.mktemp("design") / "good.npz"
    run_cli("design", "steel-cantilever", "-o", str(out), check=True)
    return out


def _declare_size(path, member: str, size: int) -> None:
    """Rewrite the central directory's uncompressed size of ``member`` (the reader's only source of
    it before decompressing): a 4 GiB member without writing 4 GiB."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    i = data.find(b"PK\x01\x02" + b"")
    while i >= 0:
        n = struct.unpack_from("<H", data, i + 28)[0]
        if bytes(data[i + 46:i + 46 + n]) == name:
            struct.pack_into("<I", data, i + 24, size)
            path.write_bytes(bytes(data))
            return
        i = data.find(b"PK\x01\x02", i + 4)
    raise AssertionError(member)


@pytest.mark.parametrize("case", ["extra-member", "A-declares-4GiB"])
def test_design_with_a_4gib_member_is_refused_before_reading_it(tmp_path, good_design, case):
    p = tmp_path / "bad.npz"
    p.write_bytes(good_design.read_bytes())
    if case == "extra-member":
        with zipfile.ZipFile(p, "a") as zf:
            zf.writestr("padding.npy", b"\0" * 1000)
        _declare_size(p, "padding.npy", 0xFFFFFFF0)
        words = ("unexpected member 'padding.npy'",)
    else:
        _declare_size(p, "A.npy", 0xFFFFFFF0)
        words = ("'A.npy' declares 4294967280 bytes",)
    proc = run_cli("control", str(p), "--link", "serial:///dev/null", "--duration", "1", timeout=60)
    one_line_exit_2(proc, *words)


# ------------------------------------------------------------------------------------------ options
OPTION_CASES = [
    (["control", "steel-cantilever", "--link", "serial:///dev/null", "--duration", "nan"], "--duration"),
    (["control", "steel-cantilever", "--link", "serial:///dev/null", "--duration", "-1"], "--duration"),
    (["control", "steel-cantilever", "--link", "serial:///dev/null", "--spin-us", "nan"], "--spin-us"),
    (["control", "steel-cantilever", "--link", "serial:///dev/null", "--rate", "nan"], "--rate"),
    (["emulate", "steel-cantilever", "--link", "pty", "--duration", "nan"], "--duration"),
    (["emulate", "steel-cantilever", "--link", "pty", "--spin-us", "-5"], "--spin-us"),
    (["emulate", "steel-cantilever", "--link", "pty", "--rate", "inf"], "--rate"),
    (["design", "steel-cantilever", "-o", "x.npz", "--rate", "-5000"], "--rate"),
    (["design", "steel-cantilever", "-o", "x.npz", "--rate", "nan"], "--rate"),
    (["design", "steel-cantilever", "-o", "x.npz", "--rate", "1e300"], "--rate"),
    (["simulate", "steel-cantilever", "--horizon", "nan"], "--horizon"),
    (["simulate", "steel-cantilever", "--horizon", "1e6"], "--horizon"),
    # Within --horizon's range but 2 GiB of history at eq. 29's 26 us step: refused before allocating.
    (["simulate", "steel-cantilever", "--horizon", "100"], "would hold"),
    (["simulate", "steel-cantilever", "-R", "1e300"], "--weighting"),
    (["demo", "--duration", "nan"], "--duration"),
    (["modes", "steel-cantilever", "--modes", "0"], "--modes"),
    (["place", "steel-cantilever", "-n", "0"], "--actuators"),
]


@pytest.mark.parametrize("args, option", OPTION_CASES, ids=[" ".join(a[:1] + a[-2:]) for a, _ in OPTION_CASES])
def test_bad_options_get_one_line_and_exit_2(tmp_path, args, option):
    one_line_exit_2(run_cli(*args, timeout=60, cwd=tmp_path), option)


@pytest.mark.parametrize("url, words", [
    ("can://nosuchiface/x", ["nosuchiface"]),
    ("can://slcan//dev/null", ["slcan"]),
    ("can://udp_multicast/127.0.0.1", ["not a multicast address"]),
    ("can://udp_multicast/not-an-address", ["multicast group address"]),
])
@pytest.mark.parametrize("command", ["control", "emulate"])
def test_bad_links_get_one_line_and_exit_2(url, words, command):
    args = ([command, "steel-cantilever", "--link", url, "--duration", "1"])
    one_line_exit_2(run_cli(*args, timeout=60), *words)


@pytest.mark.parametrize("args, option", [
    (["design", "steel-cantilever", "-o", "/proc/piezohil/x.npz"], "-o/--output"),
    (["design", "steel-cantilever", "-o", "."], "-o/--output"),
    (["simulate", "steel-cantilever", "--plot", "/proc/piezohil.png"], "--plot"),
    (["demo", "--out", "/etc/hostname"], "--out"),
    (["demo", "--out", "/proc/piezohil-demo"], "--out"),
    (["study", "paper", "--out", "/proc/piezohil-study"], "--out"),
    (["control", "steel-cantilever", "--link", "serial:///dev/null", "--rrd", "/proc/x.rrd"], "--rrd"),
    (["emulate", "steel-cantilever", "--link", "pty", "--rrd", "/proc/x.rrd"], "--rrd"),
])
def test_unwritable_outputs_are_refused_before_the_work(tmp_path, args, option):
    t0 = time.monotonic()
    one_line_exit_2(run_cli(*args, timeout=60, cwd=tmp_path), option)
    assert time.monotonic() - t0 < 20  # the study (or a demo) did not run first


def test_closed_pipe_ends_quietly(tmp_path):
    """``piezohil modes RIG --json | head -1``: no BrokenPipeError traceback."""
    p = write(tmp_path, "fine.toml", rig_text(200).replace('mass_matrix = "lumped"', 'mass_matrix = "consistent"'))
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "modes", str(p), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=os.environ.copy())
    assert proc.stdout.readline().strip() == b"{"
    proc.stdout.close()  # what `head -1` does after its line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_version():
    proc = run_cli("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("piezohil "), proc


def test_stale_pty_gets_one_line(tmp_path):
    emu = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", "steel-cantilever", "--link", "pty",
                            "--no-schedule"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    ready = json.loads(emu.stdout.readline())
    emu.send_signal(signal.SIGKILL)
    emu.wait()
    proc = run_cli("control", "steel-cantilever", "--link", f"serial://{ready['peer_url'].split('://', 1)[-1]}",
                   "--duration", "1", timeout=60)
    one_line_exit_2(proc)


# ------------------------------------------------------------------------------------------ CLI habits
def test_rig_list_json_and_toml_export_round_trip(tmp_path):
    from plant_emulator.model import rig as rigmod

    proc = run_cli("rig", "--list", "--json")
    assert proc.returncode == 0, proc.stderr
    listed = json.loads(proc.stdout)
    assert {x["name"] for x in listed} == set(rigmod.builtin_names())
    for name in rigmod.builtin_names():
        proc = run_cli("rig", name, "--toml")
        assert proc.returncode == 0, proc.stderr
        p = write(tmp_path, f"{name}.toml", proc.stdout)
        a, b = rigmod.load(name), rigmod.load(p)
        da, db = a.to_dict(), b.to_dict()
        for d in (da, db):
            d["rig"].pop("source")
            d.pop("emulator"), d.pop("observer")  # raw tables: the export fills every default in
        assert da == db, name
        assert a.emulator_config == b.emulator_config and a.observer_config == b.observer_config, name


def test_modes_warns_above_nyquist_and_states_the_normalisation(tmp_path):
    p = write(tmp_path, "fine.toml", rig_text(20))
    proc = run_cli("modes", str(p), "--json")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    high = [m["mode"] for m in s["modes"] if m["above_nyquist"]]
    assert s["nyquist_hz"] == 2500.0 and high and all(m["frequency_hz"] > 2500 for m in s["modes"] if m["above_nyquist"])
    assert "largest |y|" in s["shape_normalisation"]
    warn = [ln for ln in proc.stderr.splitlines() if "warning" in ln]
    assert len(warn) == 1 and "Nyquist" in warn[0] and f"modes {high[0]}..{high[-1]}" in warn[0], proc.stderr
    # Every shape is scaled to a largest |y| of exactly 1, as stated.
    assert all(abs(max(abs(v) for v in m["shape_y"]) - 1.0) < 1e-9 for m in s["modes"])


def test_design_metadata_nested_20000_deep_is_one_line(tmp_path, good_design):
    import numpy as np

    with np.load(good_design) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["meta"] = np.frombuffer(("[" * 20000 + "]" * 20000).encode(), np.uint8)
    p = tmp_path / "deep.npz"
    np.savez(p, **arrays)
    one_line_exit_2(run_cli("control", str(p), "--link", "serial:///dev/null", "--duration", "1"), "nested too deep")
