"""The saved runtime design: the arrays the fixed-rate loop runs on, and their file format.

Only numpy: loading a design for a bench deployment needs none of the FE code (building one does;
see :mod:`controller.method.runtime_design`). A design file is user input, so :meth:`RuntimeDesign.load`
checks every array and metadata field the runtime reads and raises :class:`DesignFileError`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_protocol.layout import MAX_NODE
from firmware_protocol.messages import SENSOR_KINDS

from controller.errors import DesignFileError

FORMAT = "piezohil-design"
VERSION = 1

# Bounds checked before anything is read (a design file is user input: a small archive may declare
# a 4 GiB member). Members are the arrays below and nothing else; each at most MAX_MEMBER_BYTES.
MEMBERS = ("A", "B", "C", "L", "K", "clamp", "interval_steps", "meta")
MAX_FILE_BYTES = 256 << 20  #: the archive on disk
MAX_MEMBER_BYTES = 64 << 20  #: one array, uncompressed (A of 2048 states is 32 MiB)
MAX_TOTAL_BYTES = 256 << 20  #: all arrays, uncompressed
MAX_STATES = 2048  #: observer states (twice the modes)
MAX_CHANNELS = 64  #: sensors and actuators each (the handshake carries at most 64)
MAX_WINDOWS = 4096  #: time-sharing windows
RATE_HZ = (1, 65535)  #: loop rate, whole Hz (the handshake's u16)
LOSS_PERIODS = (1, 100_000)  #: periods without a sample before the link counts as lost
MAX_LOSS_S = 10.0  #: ... and at most this long at the design's rate


@dataclass(frozen=True)
class Excitation:
    """The excitation a run applies: ``node`` (1-based), ``amplitude`` [N], ``duration`` [s]."""

    node: int
    amplitude: float
    duration: float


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

    # Typed views of the metadata the runtime reads (checked by :meth:`load`; ``meta`` stays the
    # file's JSON, so files written before these existed load unchanged).
    @property
    def rate_hz(self) -> float:
        """Loop rate [Hz] (a whole number)."""
        return float(self.meta["rate_hz"])

    @property
    def dt(self) -> float:
        """Loop period [s], ``1 / rate_hz``."""
        return 1.0 / self.rate_hz

    @property
    def loss_periods(self) -> int:
        """Periods without a sample before the link counts as lost (1000 in a hand-built design
        without it; a loaded file always has it)."""
        return int(self.meta.get("loss_periods", 1000))

    @property
    def node_id(self) -> int:
        """The amplifier's CAN node (1 in a hand-built design without it)."""
        return int(self.meta.get("node_id", 1))

    @property
    def sensor_kinds(self) -> list[str]:
        """Per input, "strain" or "displacement" (keys of ``firmware_protocol.messages.SENSOR_KINDS``)."""
        return list(self.meta["sensor_kinds"])

    @property
    def sensor_full_scale(self) -> list[float]:
        """Per input, the full scale in its SI unit (m/m or m)."""
        return [float(x) for x in self.meta["sensor_full_scale"]]

    @property
    def sensor_places(self) -> list[int]:
        """Per input, the element (strain) or node (displacement) it sits on, 1-based."""
        return [int(x) for x in self.meta["sensor_places"]]

    @property
    def actuator_elements(self) -> list[int]:
        """Per output, the element its actuator is bonded to, 1-based."""
        return [int(x) for x in self.meta["actuator_elements"]]

    @property
    def excitation(self) -> Excitation:
        """The rig's excitation pulse (node 1-based, amplitude [N], duration [s])."""
        ex = self.meta["excitation"]
        return Excitation(int(ex["node"]), float(ex["amplitude"]), float(ex["duration"]))

    @property
    def amplifier(self) -> dict:
        """The amplifier the rig describes (``plant_emulator.wire.AmplifierSpec.as_dict``), {} when
        the design has none (kept a dict: loading a design imports no plant_emulator code)."""
        return self.meta.get("amplifier") or {}

    @property
    def frequencies_hz(self) -> list[float]:
        """Observer mode frequencies [Hz] ([] when the file has none)."""
        return list(self.meta.get("frequencies_hz") or [])

    @property
    def stability(self) -> dict:
        """The design's stability verdicts ({} when the file has none)."""
        return self.meta.get("stability", {})

    @property
    def kalman_solver(self) -> str:
        """The Riccati solver the observer gain came from: "scipy", "doubling" ("" if not recorded)."""
        return str(self.meta.get("kalman_solver", ""))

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

        _check_archive(path, bad)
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
        except RecursionError:  # "[[[[..." thousands deep
            raise bad("metadata is nested too deep") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise bad("metadata is not a piezohil design")
        if meta.get("version") != VERSION:
            raise bad(f"design format version {meta.get('version')!r}, this piezohil reads {VERSION}")
        A, B, C, L, K, clamp = (np.asarray(arrays[k]) for k in ("A", "B", "C", "L", "K", "clamp"))
        for name, a in (("A", A), ("B", B), ("C", C), ("L", L), ("K", K), ("clamp", clamp)):
            if a.dtype.kind != "f" or not np.all(np.isfinite(a)):
                raise bad(f"array {name} must be finite floats")
        if why := _shape_problem(A, B, C, L, K, clamp):
            raise bad(f"array shapes are inconsistent: {why}")
        S = A.shape[0]
        if S > MAX_STATES or C.shape[0] > MAX_CHANNELS or B.shape[1] > MAX_CHANNELS or K.shape[0] > MAX_WINDOWS:
            raise bad(f"too large: {S} states (at most {MAX_STATES}), {C.shape[0]} sensors and {B.shape[1]} "
                      f"actuators (at most {MAX_CHANNELS} each), {K.shape[0]} windows (at most {MAX_WINDOWS})")
        if S < 1 or C.shape[0] < 1 or B.shape[1] < 1 or K.shape[0] < 1:
            raise bad("array shapes are empty")
        if np.any(clamp <= 0):
            raise bad("clamps must be positive")
        ivs = arrays["interval_steps"]
        if ivs.shape != () or ivs.dtype.kind not in "iu" or int(ivs) < 1:
            raise bad("interval_steps must be one integer, at least 1")
        iv = int(ivs)
        _check_meta(meta, C.shape[0], B.shape[1], bad)
        return cls(A.astype(float), B.astype(float), C.astype(float), L.astype(float), K.astype(float),
                   clamp.astype(float), iv, meta)


def _shape_problem(A, B, C, L, K, clamp) -> str:
    """The first array whose shape disagrees with the others, named with what it should be ("" if
    none): A (S, S), B (S, m), C (p, S), L (S, p), K (W, m, S), clamp (m,)."""
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        return f"A is {A.shape}, must be square (S, S)"
    S = A.shape[0]
    if B.ndim != 2 or B.shape[0] != S:
        return f"B is {B.shape}, must be (S, m) = ({S}, m)"
    m = B.shape[1]
    if C.ndim != 2 or C.shape[1] != S:
        return f"C is {C.shape}, must be (p, S) = (p, {S})"
    p = C.shape[0]
    if L.shape != (S, p):
        return f"L is {L.shape}, must be (S, p) = ({S}, {p})"
    if K.ndim != 3 or K.shape[1:] != (m, S):
        return f"K is {K.shape}, must be (W, m, S) = (W, {m}, {S})"
    if clamp.shape != (m,):
        return f"clamp is {clamp.shape}, must be (m,) = ({m},)"
    return ""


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
    rate, dt = meta["rate_hz"], meta["dt"]
    if not (float(rate).is_integer() and RATE_HZ[0] <= rate <= RATE_HZ[1]):
        raise bad(f"metadata 'rate_hz' must be a whole number of Hz in [{RATE_HZ[0]}, {RATE_HZ[1]}], got {rate!r}")
    if abs(dt * rate - 1.0) > 1e-9:
        raise bad(f"metadata 'dt' ({dt!r} s) must be 1 / rate_hz ({1.0 / rate!r} s)")
    seq("sensor_kinds", p, lambda x: x in SENSOR_KINDS, "/".join(f'"{k}"' for k in SENSOR_KINDS))
    seq("sensor_full_scale", p, is_pos, "positive numbers")
    seq("sensor_places", p, is_int, "integers")
    seq("actuator_elements", m, is_int, "integers")
    v = meta.get("node_id")
    if not is_int(v) or not 0 <= v <= MAX_NODE:
        raise bad(f"metadata 'node_id' must be in [0, {MAX_NODE}], got {v!r}")
    v = meta.get("loss_periods")
    if not is_int(v) or not LOSS_PERIODS[0] <= v <= LOSS_PERIODS[1] or v / meta["rate_hz"] > MAX_LOSS_S:
        raise bad(f"metadata 'loss_periods' must be in [{LOSS_PERIODS[0]}, {LOSS_PERIODS[1]}] periods and at most "
                  f"{MAX_LOSS_S:g} s at the design's rate, got {v!r}")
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


def _check_archive(path: Path, bad) -> None:
    """Names and declared sizes of the zip members, read from the central directory only: an extra
    member or one too large is refused before a byte of it is decompressed."""
    import zipfile

    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise bad("no such file") from None
    except OSError as exc:
        raise bad(f"cannot read ({exc})") from None
    if size > MAX_FILE_BYTES:
        raise bad(f"{size} bytes: a design file is at most {MAX_FILE_BYTES} bytes")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except Exception as exc:  # BadZipFile, NotImplementedError (an unknown method), OSError, ...
        raise bad(f"not a piezohil design file (not a zip archive: {type(exc).__name__}: {exc})") from None
    allowed = {f"{k}.npy" for k in MEMBERS}
    seen: set[str] = set()
    total = 0
    for info in infos:
        if info.filename not in allowed:
            raise bad(f"unexpected member {info.filename[:80]!r} (a design holds only "
                      f"{', '.join(sorted(allowed))})")
        if info.filename in seen:
            raise bad(f"member {info.filename!r} appears twice")
        seen.add(info.filename)
        if info.file_size > MAX_MEMBER_BYTES:
            raise bad(f"member {info.filename!r} declares {info.file_size} bytes: at most {MAX_MEMBER_BYTES}")
        total += info.file_size
    if total > MAX_TOTAL_BYTES:
        raise bad(f"members declare {total} bytes in all: at most {MAX_TOTAL_BYTES}")
