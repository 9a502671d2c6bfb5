"""``piezohil export RUN.rrd|SERIES.npz (--csv | --mat) [-o OUT]``: a recording (or a file of named
time series, such as a sweep) on one uniform time base, for a spreadsheet, MATLAB or pandas.

The time base: ``t`` from the first to the last sample in steps of ``--dt`` (default: the smallest
median sample step among the series, i.e. the loop or emulator period). Each sample goes to its
nearest grid point; nothing is interpolated. A grid point with no sample holds NaN and its series'
``valid`` flag is 0, so missed cycles and logging gaps stay visible as gaps.

- ``.rrd``: every scalar entity of the recording (controller and plant), one column per series,
  named ``entity/series`` with the unit in the entity's name (``controller/voltage/sent/sent (el. 1)``,
  ``plant/deflection_um/true y node 4``); the text events (arm, impulse, clamp, fault, safety state)
  go to ``OUT.events.csv``.
- ``.npz``: assumed to hold a time vector ``t`` [s] (1-D) and series whose first dimension is
  ``len(t)`` (1-D, or 2-D with one column per channel); other arrays are skipped and listed. This is
  how ``numpy.savez(path, t=t, force=f, response=y)`` writes a sweep.

CSV: one header line, then one row per grid point (``t_s``, then each series and its ``valid``
flag). MAT (scipy.io.savemat, v5): ``t_s``, and per entity ``<name>`` (N x k), ``<name>_valid``
(N x k, 0/1) and ``<name>_names`` (the series names); variable names are sanitised to MATLAB's rules.
"""
from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path

import numpy as np

from controller import argtypes

MAX_ROWS = 20_000_000  #: grid points (a 20 M-row CSV is several GB already)
MAX_NPZ_BYTES = 1 << 30  #: declared size of one .npz member


def register(sub) -> None:
    p = sub.add_parser("export", help="a recording (.rrd) or a file of time series (.npz) as CSV or MAT, on one "
                                      "uniform time base with gap flags")
    p.add_argument("source", help="RUN.rrd (control/emulate/demo) or SERIES.npz (t plus series)")
    fmt = p.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--csv", action="store_true", help="write CSV")
    fmt.add_argument("--mat", action="store_true", help="write a MATLAB .mat file")
    p.add_argument("-o", "--output", metavar="OUT", help="output file (default: the source with .csv or .mat)")
    p.add_argument("--dt", type=argtypes.number(1e-7, 10.0, unit="s"), default=None, metavar="S",
                   help="time step of the grid (default: the smallest median sample step)")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=run)


def _grid(series: dict[str, tuple[np.ndarray, np.ndarray, list[str]]], dt: float | None):
    from controller.errors import UsageError

    times = [t for t, _, _ in series.values() if t.size]
    if not times:
        raise UsageError("no time series in the source")
    if dt is None:
        steps = [float(np.median(np.diff(t))) for t in times if t.size > 1]
        steps = [s for s in steps if s > 0]
        dt = min(steps) if steps else 1.0
    t0 = min(float(t[0]) for t in times)
    t1 = max(float(t[-1]) for t in times)
    n = int(round((t1 - t0) / dt)) + 1
    if n > MAX_ROWS:
        raise UsageError(f"{n} grid points at dt = {dt:g} s: at most {MAX_ROWS}; give a larger --dt")
    return t0 + dt * np.arange(n), dt


def _place(grid: np.ndarray, dt: float, t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values on the grid (NaN where no sample) and the valid flags; the last sample wins a tie."""
    out = np.full((grid.size, v.shape[1]), np.nan)
    ok = np.zeros((grid.size, v.shape[1]), np.uint8)
    k = np.clip(np.rint((t - grid[0]) / dt).astype(np.int64), 0, grid.size - 1)
    out[k] = v
    ok[k] = np.isfinite(v)
    return out, ok


def _from_rrd(path: Path):
    from controller.runtime.rrd_read import read

    try:
        s, events = read(path)
    except Exception as exc:
        from controller.errors import UsageError

        raise UsageError(f"{path}: not a readable rerun recording ({type(exc).__name__}: {' '.join(str(exc).split())})") \
            from None
    return {ent.strip("/"): (x.t, x.values, x.names) for ent, x in s.items()}, events, []


def _from_npz(path: Path):
    import zipfile

    from controller.errors import UsageError

    try:
        with zipfile.ZipFile(path) as zf:
            big = [i for i in zf.infolist() if i.file_size > MAX_NPZ_BYTES]
    except Exception as exc:
        raise UsageError(f"{path}: not an .npz archive ({type(exc).__name__}: {exc})") from None
    if big:
        raise UsageError(f"{path}: member {big[0].filename!r} declares {big[0].file_size} bytes: at most {MAX_NPZ_BYTES}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:
        raise UsageError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None
    t = arrays.get("t")
    if t is None or t.ndim != 1 or t.dtype.kind not in "fiu" or t.size < 1 or not np.all(np.isfinite(t)):
        raise UsageError(f"{path}: needs a 1-D finite time vector 't' [s] (have: {', '.join(sorted(arrays))})")
    order = np.argsort(t, kind="stable")
    t = t.astype(float)[order]
    series, skipped = {}, []
    for k, a in arrays.items():
        if k == "t":
            continue
        if a.dtype.kind in "fiub" and a.ndim in (1, 2) and a.shape[0] == t.size:
            v = a.reshape(t.size, -1).astype(float)[order]
            names = [k] if a.ndim == 1 else [f"{k} {i + 1}" for i in range(v.shape[1])]
            series[k] = (t, v, names)
        else:
            skipped.append(k)
    return series, [], skipped


def _mat_name(s: str, used: set[str]) -> str:
    n = re.sub(r"[^0-9A-Za-z_]", "_", s).strip("_") or "x"
    if not n[0].isalpha():
        n = "s_" + n
    n = n[:55]
    base, i = n, 2
    while n in used:
        n, i = f"{base}_{i}", i + 1
    used.add(n)
    return n


def run(args) -> int:
    from controller.errors import UsageError

    src = Path(args.source)
    if not src.is_file():
        raise UsageError(f"{src}: no such file")
    ext = ".csv" if args.csv else ".mat"
    out = Path(args.output) if args.output else src.with_suffix(ext)
    argtypes.check_output(out, "-o/--output")
    if src.suffix == ".rrd":
        series, events, skipped = _from_rrd(src)
    elif src.suffix == ".npz":
        series, events, skipped = _from_npz(src)
    else:
        raise UsageError(f"{src}: export reads .rrd recordings and .npz time series")
    grid, dt = _grid(series, args.dt)
    placed = {ent: (*_place(grid, dt, t, v), names) for ent, (t, v, names) in series.items()}
    if args.csv:
        with open(out, "w", newline="") as fh:
            w = csv.writer(fh)
            head = ["t_s"]
            for ent, (_, _, names) in placed.items():
                head += [f"{ent}/{n}" for n in names] + [f"{ent}/{n} valid" for n in names]
            w.writerow(head)
            cols = [grid[:, None]] + [np.hstack([v, ok]) for v, ok, _ in placed.values()]
            table = np.hstack(cols)
            for row in table:
                w.writerow([f"{x:.9g}" if x == x else "" for x in row])
        if events:
            ev_path = out.with_suffix(".events.csv")
            with open(ev_path, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["t_s", "level", "text"])
                w.writerows([(f"{t:.9g}", lv, tx) for t, lv, tx in events])
    else:
        import scipy.io

        used: set[str] = {"t_s"}
        mdict = {"t_s": grid}
        for ent, (v, ok, names) in placed.items():
            n = _mat_name(ent, used)
            mdict[n], mdict[n + "_valid"] = v, ok
            mdict[n + "_names"] = np.array(names, dtype=object)
        if events:
            mdict["events_t_s"] = np.array([e[0] for e in events])
            mdict["events_text"] = np.array([f"{e[1]}: {e[2]}" for e in events], dtype=object)
        scipy.io.savemat(out, mdict, do_compression=True)
    summary = {"source": str(src), "output": str(out), "rows": int(grid.size), "dt_s": dt,
               "t0_s": float(grid[0]), "series": {ent: len(names) for ent, (_, _, names) in placed.items()},
               "missing_fraction": {ent: float(1 - ok.mean()) for ent, (_, ok, _) in placed.items()},
               "events": len(events), "skipped": skipped}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"export: {len(placed)} entities, {sum(summary['series'].values())} series, {grid.size} rows at "
              f"dt = {dt:g} s -> {out}" + (f" (+ {out.with_suffix('.events.csv')})" if events and args.csv else ""))
        for ent, f in summary["missing_fraction"].items():
            if f > 0:
                print(f"  {ent}: {100 * f:.1f} % of grid points without a sample (valid = 0)")
        if skipped:
            print(f"  skipped (not a series on t): {', '.join(skipped)}", file=sys.stderr)
    return 0
