"""Fuzzing the design-file loader: truncated files, random bytes, damaged bytes, valid archives with
missing, extra, mistyped or misshapen arrays, NaN/inf values and wrong metadata. In process only
``DesignFileError`` may come out of ``RuntimeDesign.load`` (or a design that passes its checks); through
``piezohil control BAD.npz --link ...``: exit code 2, one line on stderr, no traceback.

Found here and fixed in ``RuntimeDesign.load``: a non-scalar or non-integer ``interval_steps`` and a
``sensor_kinds`` that is not a list used to raise TypeError/ValueError; the loader now checks every
metadata field the runtime reads. Input counts in each docstring.
"""
from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.errors import DesignFileError
from controller.method.runtime_design import RuntimeDesign, build
from plant_emulator.model import rig as rigmod

ROOT = Path(__file__).resolve().parents[1]
ARRAYS = ("A", "B", "C", "L", "K", "clamp")


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> tuple[bytes, dict, dict]:
    """A valid design file's bytes, its arrays and its metadata."""
    p = build(rigmod.load("steel-cantilever")).save(tmp_path_factory.mktemp("design") / "good.npz")
    data = p.read_bytes()
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    return data, arrays, json.loads(arrays["meta"].tobytes())


def npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def meta_array(meta) -> np.ndarray:
    return np.frombuffer(json.dumps(meta).encode(), np.uint8)


def load_bytes(tmp_path: Path, data: bytes, name: str = "bad.npz"):
    """``RuntimeDesign.load`` of ``data``: the design, or None after a DesignFileError naming the file."""
    p = tmp_path / name
    p.write_bytes(data)
    try:
        d = RuntimeDesign.load(p)
    except DesignFileError as exc:
        assert str(p) in str(exc)
        return None
    for a in (d.A, d.B, d.C, d.L, d.K, d.clamp):  # what passes must pass the checks
        assert np.all(np.isfinite(a))
    assert d.interval_steps >= 1 and d.dt > 0 and np.all(d.clamp > 0)
    return d


def test_the_good_file_loads(good, tmp_path):
    assert load_bytes(tmp_path, good[0]) is not None


def test_truncated_files(good, tmp_path):
    """120 truncations of the valid file at evenly spaced lengths from 0 bytes to one byte short."""
    data = good[0]
    for n in np.linspace(0, len(data) - 1, 120).astype(int):
        assert load_bytes(tmp_path, data[:n]) is None, n


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2000), zip_magic=st.booleans())
def test_random_bytes(tmp_path, data, zip_magic):
    """200 hypothesis examples of up to 2000 random bytes, half behind a zip local-header magic."""
    assert load_bytes(tmp_path, (b"PK\x03\x04" if zip_magic else b"") + data) is None


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=8))
def test_damaged_bytes(good, tmp_path, flips):
    """200 hypothesis examples: 1-8 bytes of the valid file XOR-ed with a non-zero value (zip CRCs
    and the loader's checks must catch what matters; a design that still loads is a valid one)."""
    b = bytearray(good[0])
    for pos, x in flips:
        b[int(pos * len(b))] ^= x
    load_bytes(tmp_path, bytes(b))


def odd_array(draw, shape_hint: tuple[int, ...]):
    kind = draw(st.sampled_from(["shape", "nan", "inf", "int", "complex", "bool", "str", "empty", "scalar", "f32"]))
    if kind == "shape":
        shape = draw(st.lists(st.integers(0, 5), max_size=4).map(tuple))
        return np.zeros(shape)
    base = np.ones(shape_hint if np.prod(shape_hint) > 0 else (2,))
    if kind == "nan":
        base.flat[draw(st.integers(0, max(0, base.size - 1)))] = np.nan
        return base
    if kind == "inf":
        base.flat[0] = -np.inf
        return base
    if kind == "int":
        return base.astype(np.int64)
    if kind == "complex":
        return base.astype(complex)
    if kind == "bool":
        return base.astype(bool)
    if kind == "str":
        return np.array(["x"] * max(1, base.size))
    if kind == "empty":
        return np.zeros((0,) * len(shape_hint))
    if kind == "f32":
        return base.astype(np.float32) * np.float32(np.nan)
    return np.array(1.0)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_valid_archives_with_wrong_arrays(good, tmp_path, data):
    """300 hypothesis examples: a valid archive with one to three of A, B, C, L, K, clamp replaced
    (wrong shape, NaN, inf, int/complex/bool/str dtype, empty, scalar), deleted, or an extra array."""
    _, arrays, _ = good
    arrays = dict(arrays)
    for _ in range(data.draw(st.integers(1, 3))):
        name = data.draw(st.sampled_from(ARRAYS))
        op = data.draw(st.sampled_from(["replace", "replace", "delete", "extra"]))
        if op == "replace":
            arrays[name] = odd_array(data.draw, arrays.get(name, np.zeros(2)).shape)
        elif op == "delete":
            arrays.pop(name, None)
        else:
            arrays["extra_" + name] = np.zeros(3)
    load_bytes(tmp_path, npz(arrays))


META_CASES = {
    "not JSON": np.frombuffer(b"\xff\xfe{", np.uint8),
    "JSON list": meta_array([1, 2]),
    "JSON string": meta_array("piezohil-design"),
    "no format": "drop:format",
    "wrong format": {"format": "other"},
    "version 2": {"version": 2},
    "version string": {"version": "1"},
    "no dt": "drop:dt",
    "dt zero": {"dt": 0},
    "dt negative": {"dt": -2e-4},
    "dt string": {"dt": "2e-4"},
    "dt NaN": {"dt": float("nan")},
    "dt list": {"dt": [2e-4]},
    "no sensor_kinds": "drop:sensor_kinds",
    "sensor_kinds too short": {"sensor_kinds": ["strain"]},
    "no sensor_full_scale": "drop:sensor_full_scale",
    "meta float array": np.zeros(4),
    "meta empty": np.zeros(0, np.uint8),
}


@pytest.mark.parametrize("case", sorted(META_CASES))
def test_wrong_metadata(good, tmp_path, case):
    """18 metadata cases (listed in META_CASES)."""
    _, arrays, meta = good
    v = META_CASES[case]
    if isinstance(v, str) and v.startswith("drop:"):
        m = dict(meta)
        del m[v[5:]]
        v = meta_array(m)
    elif isinstance(v, dict):
        v = meta_array({**meta, **v})
    assert load_bytes(tmp_path, npz({**arrays, "meta": v})) is None


KNOWN_BUGS = {
    "interval_steps vector": {"interval_steps": np.array([1, 2])},
    "interval_steps NaN": {"interval_steps": np.array(np.nan)},
    "interval_steps string": {"interval_steps": np.array("abc")},
    "sensor_kinds a number": {"meta": {"sensor_kinds": 5}},
}


def _known(good, case):
    _, arrays, meta = good
    v = dict(KNOWN_BUGS[case])
    if "meta" in v:
        v["meta"] = meta_array({**meta, **v["meta"]})
    return npz({**arrays, **v})


@pytest.mark.parametrize("case", sorted(KNOWN_BUGS))
def test_former_loader_bugs(good, tmp_path, case):
    """4 cases the loader once let through as TypeError/ValueError; now each is a DesignFileError."""
    p = tmp_path / "bad.npz"
    p.write_bytes(_known(good, case))
    with pytest.raises(DesignFileError):
        RuntimeDesign.load(p)


def test_control_exits_2_without_traceback_on_bad_design_files(good, tmp_path):
    """9 bad files through ``piezohil control FILE --link serial:///dev/null`` (each its own
    process, 60 s timeout): truncated, random bytes, a missing array, a NaN, a wrong shape, wrong
    metadata, and the loader's known bugs; exit 2, one stderr line naming the file."""
    data, arrays, meta = good
    bad_k = dict(arrays)
    bad_k["K"] = arrays["K"].copy()
    bad_k["K"].flat[0] = np.nan
    files = {
        "truncated": data[: len(data) // 2],
        "random": bytes(range(256)) * 4,
        "no_K": npz({k: v for k, v in arrays.items() if k != "K"}),
        "nan_K": npz(bad_k),
        "shape": npz({**arrays, "A": arrays["A"][:-1]}),
        "meta": npz({**arrays, "meta": meta_array({**meta, "version": 9})}),
        "no_rate": npz({**arrays, "meta": meta_array({k: v for k, v in meta.items() if k != "rate_hz"})}),
        "interval": _known(good, "interval_steps vector"),
        "kinds": _known(good, "sensor_kinds a number"),
    }
    for name, blob in files.items():
        p = tmp_path / f"{name}.npz"
        p.write_bytes(blob)
        r = subprocess.run([sys.executable, "-m", "controller.cli", "control", str(p), "--link", "serial:///dev/null",
                            "--duration", "0.1"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2, (name, r.stderr)
        assert "Traceback" not in r.stderr, (name, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(p) in lines[0], (name, r.stderr)
