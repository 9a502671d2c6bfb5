"""Reading piezohil's own recordings back (``.rrd``), with rerun-sdk's chunk reader: the scalar
series on the timeline ``t``, their series names, the gaps marked in them, and the text events.

Used by ``piezohil demo`` (the plant's truth at full rate for the figure) and ``piezohil export``.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Series:
    """One entity's scalars: ``t`` [s] ascending, ``values`` (N, k), ``names`` (k) and the device
    times of marked gaps (a rerun Clear: rows are missing from just after there)."""

    t: np.ndarray
    values: np.ndarray
    names: list[str]
    gaps: np.ndarray = field(default_factory=lambda: np.zeros(0))


def rerun_cli() -> list[str]:
    """The rerun CLI as shipped inside the rerun-sdk package (``python -m rerun_cli``), so that no
    ``rerun`` on PATH is needed (an unactivated venv has none)."""
    return [sys.executable, "-m", "rerun_cli"]


def _times(col) -> np.ndarray:
    import pyarrow as pa

    return np.asarray(col.cast(pa.int64()).to_numpy(zero_copy_only=False), np.int64) * 1e-9


def read(path: str | Path) -> tuple[dict[str, Series], list[tuple[float, str, str]]]:
    """``({entity: Series}, [(t, level, text), ...])`` of a recording (all its recording stores)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    data: dict[str, list] = {}
    names: dict[str, list[str]] = {}
    clears: dict[str, list] = {}
    events: list[tuple[float, str, str]] = []
    for store in reader.recordings():
        for ch in reader.stream(store=store):
            rb = ch.to_record_batch()
            cols = rb.schema.names
            ent = ch.entity_path
            if ch.is_static:
                if "SeriesLines:names" in cols:
                    names[ent] = [str(x) for x in rb.column(cols.index("SeriesLines:names"))[0].as_py()]
                continue
            if "t" not in cols:
                continue
            t = _times(rb.column(cols.index("t")))
            if "Scalars:scalars" in cols:
                rows = rb.column(cols.index("Scalars:scalars")).to_pylist()
                data.setdefault(ent, []).append((t, np.asarray(rows, float).reshape(len(rows), -1)))
            if "Clear:is_recursive" in cols:
                clears.setdefault(ent, []).append(t)
            if "TextLog:text" in cols:
                texts = rb.column(cols.index("TextLog:text")).to_pylist()
                levels = (rb.column(cols.index("TextLog:level")).to_pylist() if "TextLog:level" in cols
                          else [["INFO"]] * len(texts))
                events += [(float(a), (lv or ["INFO"])[0], (tx or [""])[0]) for a, lv, tx in zip(t, levels, texts)]
            if "StateChange:state" in cols:
                states = rb.column(cols.index("StateChange:state")).to_pylist()
                events += [(float(a), "STATE", f"{ent}: {(s or [''])[0]}") for a, s in zip(t, states)]
    out = {}
    for ent, parts in data.items():
        t = np.concatenate([p[0] for p in parts])
        k = max(p[1].shape[1] for p in parts)
        v = np.concatenate([p[1] if p[1].shape[1] == k else np.full((len(p[0]), k), np.nan) for p in parts])
        order = np.argsort(t, kind="stable")
        nm = names.get(ent) or [f"{ent.rsplit('/', 1)[-1]} {i + 1}" for i in range(k)]
        g = np.sort(np.concatenate(clears[ent])) if ent in clears else np.zeros(0)
        out[ent] = Series(t[order], v[order], list(nm)[:k] + [f"{i + 1}" for i in range(len(nm), k)], g)
    events.sort(key=lambda e: e[0])
    return out, events
