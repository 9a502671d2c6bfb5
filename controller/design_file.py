"""The saved runtime design: the arrays the fixed-rate loop runs on, and their file format.

Only numpy: loading a design for a bench deployment needs none of the FE code (building one does;
see :mod:`controller.runtime_design`). A design file is user input, so :meth:`RuntimeDesign.load`
checks every array and metadata field the runtime reads and raises :class:`DesignFileError`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DesignFileError

FORMAT = "piezohil-design"
VERSION = 1


@dataclass
class RuntimeDesign:
    """Arrays of the runtime controller (see the module docstring). ``meta`` is JSON-ready."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    L: np.ndarray
    K: np.ndarray  # (W, m, S) volts per state
    clamp: np.ndarray  # (m,) V
    interval_steps: int
    meta: dict = field(default_factory=dict)

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])

    @property
    def n_windows(self) -> int:
        return self.K.shape[0]

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.B.shape[1]

    @property
    def n_inputs(self) -> int:
        return self.C.shape[0]

    def window_at(self, k: int) -> int:
        """Time-sharing window of loop step ``k``."""
        return (k // self.interval_steps) % self.n_windows

    # ------------------------------------------------------------------ file
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = json.dumps({"format": FORMAT, "version": VERSION, **self.meta})
        with open(path, "wb") as fh:
            np.savez(fh, A=self.A, B=self.B, C=self.C, L=self.L, K=self.K, clamp=self.clamp,
                     interval_steps=np.array(self.interval_steps), meta=np.frombuffer(meta.encode(), np.uint8))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "RuntimeDesign":
        """Load and validate a design file; :class:`DesignFileError` on any problem."""
        path = Path(path)

        def bad(problem: str) -> DesignFileError:
            return DesignFileError(f"{path}: {problem}")

        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise bad("no such file") from None
        except Exception as exc:  # zip/npy format errors of every kind
            raise bad(f"not a piezohil design file ({type(exc).__name__}: {exc})") from None
        need = {"A", "B", "C", "L", "K", "clamp", "interval_steps", "meta"}
        if missing := sorted(need - set(arrays)):
            raise bad(f"missing array(s) {', '.join(missing)}")
        try:
            meta = json.loads(arrays["meta"].tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise bad(f"metadata is not JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise bad("metadata is not a piezohil design")
        if meta.get("version") != VERSION:
            raise bad(f"design format version {meta.get('version')!r}, this piezohil reads {VERSION}")
        A, B, C, L, K, clamp = (np.asarray(arrays[k]) for k in ("A", "B", "C", "L", "K", "clamp"))
        for name, a in (("A", A), ("B", B), ("C", C), ("L", L), ("K", K), ("clamp", clamp)):
            if a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                raise bad(f"array {name} must be finite floats")
        S = A.shape[0] if A.ndim == 2 else -1
        ok = (A.ndim == 2 and A.shape == (S, S) and B.ndim == 2 and B.shape[0] == S and C.ndim == 2
              and C.shape[1] == S and L.shape == (S, C.shape[0]) and K.ndim == 3 and K.shape[1:] == (B.shape[1], S)
              and clamp.shape == (B.shape[1],))
        if not ok:
            raise bad("array shapes are inconsistent")
        if np.any(clamp <= 0):
            raise bad("clamps must be positive")
        ivs = arrays["interval_steps"]
        if ivs.shape != () or ivs.dtype.kind not in "iu" or int(ivs) < 1:
            raise bad("interval_steps must be one integer, at least 1")
        iv = int(ivs)
        _check_meta(meta, C.shape[0], B.shape[1], bad)
        return cls(A.astype(float), B.astype(float), C.astype(float), L.astype(float), K.astype(float),
                   clamp.astype(float), iv, meta)


def _check_meta(meta: dict, p: int, m: int, bad) -> None:
    """The metadata the runtime reads, checked field by field (a design file is user input)."""
    def num(key, positive=True):
        v = meta.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or (positive and v <= 0):
            raise bad(f"metadata {key!r} must be a {'positive ' if positive else ''}number, got {v!r}")

    def seq(key, n, ok, what):
        v = meta.get(key)
        if not isinstance(v, list) or len(v) != n or not all(ok(x) for x in v):
            raise bad(f"metadata {key!r} must be a list of {n} {what}, got {v!r}")

    is_int = lambda x: isinstance(x, int) and not isinstance(x, bool)  # noqa: E731
    is_pos = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) and x > 0  # noqa: E731
    num("dt")
    num("rate_hz")
    seq("sensor_kinds", p, lambda x: x in ("strain", "displacement"), '"strain"/"displacement"')
    seq("sensor_full_scale", p, is_pos, "positive numbers")
    seq("sensor_places", p, is_int, "integers")
    seq("actuator_elements", m, is_int, "integers")
    for key in ("node_id", "loss_periods"):
        v = meta.get(key)
        if not is_int(v) or not (0 <= v <= 15 if key == "node_id" else v > 0):
            raise bad(f"metadata {key!r} out of range: {v!r}")
    ex = meta.get("excitation")
    if not (isinstance(ex, dict) and is_int(ex.get("node")) and all(
            isinstance(ex.get(k), (int, float)) and not isinstance(ex.get(k), bool) for k in ("amplitude", "duration"))):
        raise bad(f"metadata 'excitation' must hold node, amplitude and duration, got {ex!r}")
    st = meta.get("stability")
    if not (isinstance(st, dict) and isinstance(st.get("design"), dict)):
        raise bad("metadata 'stability' is missing its design verdict")
    for which, v in st.items():
        if not (isinstance(v, dict) and isinstance(v.get("stable"), bool) and all(
                isinstance(v.get(k, 0.0), (int, float)) and not isinstance(v.get(k, 0.0), bool)
                for k in ("radius", "controlled_radius"))):
            raise bad(f"metadata 'stability.{which}' must hold a stable flag and numeric radii")
