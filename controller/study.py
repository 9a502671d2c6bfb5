"""The numerical studies of Baz & Poh, reproduced: each study is a table of indices (our numbers
beside the paper's where it prints them) and the time histories as PNGs.

Fixed across every impulse study (see :mod:`controller.offline`): control step of eq. (29) per
configuration, horizon 0.2 s, time-sharing interval of one period of the highest modelled mode,
R = 50 unless the study varies it, no structural damping. Indices are reported in the paper's
scaling (``U_d x 1e9``, ``U_c x 1e9``, ``U_E x 1e6``).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from plant_emulator import rig as rigmod
from plant_emulator.materials import G1278, KYNAR, PZT, STEEL, ALUMINIUM

from . import indices, offline, placement, stability
from .laws import DesignError
from .simulation import Load, Member, simulate

THICKNESSES_MM = [0.525, 1.05, 2.1, 4.2, 8.4]
WEIGHTINGS = [1, 20, 35, 50, 100, 200]
SCALE = {"U_d": 1e9, "U_c": 1e9, "U_E": 1e6}

# The paper's printed values (Tables 2, 4, 6); the rest of its tables are withheld from us.
PAPER_T2 = {"U_d": [2.264, 1.750, 1.354, 1.195, 0.975], "U_c": [4.740, 5.299, 6.003, 10.337, 3616.3],
            "U_E": [0.354, 0.343, 0.350, 0.307, 28.690]}
PAPER_T4 = {"U_d": [1.195, 1.516, 1.326], "U_c": [10.337, 356.75, 2658.8], "U_E": [0.307, 11.07, 61.8]}
PAPER_T6 = {"U_d": [0.204, 0.778, 1.017, 1.195, 158.26, 199.20], "U_c": [2450, 25.2, 14.1, 10.3, 6.18, 4.027],
            "U_E": [9.017, 0.497, 0.386, 0.308, 0.227, 0.173]}
PAPER_PEAKS = {1: (1.26e-5, 236.0), 35: (1.47e-5, 11.3)}  # R: (max amplitude m, max voltage V)


@dataclass
class Table:
    key: str
    title: str
    columns: list[str]
    rows: list[dict] = field(default_factory=list)
    note: str = ""
    figures: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        out = [f"### {self.title}", ""]
        if self.note:
            out += [self.note, ""]
        out.append("| " + " | ".join(self.columns) + " |")
        out.append("|" + "---|" * len(self.columns))
        for r in self.rows:
            out.append("| " + " | ".join(_fmt(r.get(c, "")) for c in self.columns) + " |")
        if self.figures:
            out += ["", "Figures: " + ", ".join(f"[{Path(f).name}]({Path(f).name})" for f in self.figures)]
        return "\n".join(out) + "\n"


def _fmt(v) -> str:
    if isinstance(v, float):
        if v == 0:
            return "0"
        if abs(v) >= 1e4 or abs(v) < 1e-2:
            return f"{v:.3e}"
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


class Study:
    """Runs the studies, writing tables and figures into ``out``."""

    def __init__(self, out: Path | None, figures: bool = True, progress=None, pool=None):
        self.out = Path(out) if out else None
        self.figures = figures and self.out is not None
        self.progress = progress
        self.pool = pool  # an executor that draws figures while we compute, or None
        self.pending: list = []
        self.tables: list[Table] = []
        self.base = {n: rigmod.load(n) for n in ("steel-cantilever", "aluminium-cantilever", "overhung-steel")}

    def _tick(self, label: str) -> None:
        if self.progress is not None:
            self.progress.set_postfix_str(label[:40])
            self.progress.update(1)

    def case(self, rig, label: str, figure: str | None = None, title: str = "") -> dict:
        """Indices of one rig, controlled and uncontrolled."""
        try:
            s = offline.setup(rig)
        except DesignError as exc:
            self._tick(label)
            return {"case": label, "error": str(exc)}
        u, c = offline.run_pair(s)
        sc, su = indices.summary(c), indices.summary(u)
        row = {"case": label}
        for k in ("U_d", "U_c", "U_E"):
            row[k] = sc[k] * SCALE[k]
        row["U_d uncontrolled"] = su["U_d"] * SCALE["U_d"]
        row["peak |y| (m)"] = sc["peak_displacement_m"]
        row["peak V"] = sc["peak_voltage_v"]
        row["clamp V"] = s.voltage_limits.tolist()
        row["clamped"] = sc["clamped_samples"]
        row["f1 (Hz)"] = float(s.plant.frequencies_hz[0])
        if s.law is not None:
            try:
                row["cycle radius"] = stability.check(s.plant, s.law, s.dt, s.rig.control.damping).radius
            except ValueError:
                row["cycle radius"] = float("nan")
        if figure and self.figures:
            path = self.out / figure
            self._draw("time_histories", u, c, path, title or label, s.voltage_limits)
            row["_figure"] = str(path)
        self._tick(label)
        return row

    def _draw(self, name: str, *args) -> None:
        from . import plotting

        if self.pool is None:
            getattr(plotting, name)(*args)
        else:
            self.pending.append(self.pool.submit(getattr(plotting, name), *args))

    def finish(self) -> None:
        for f in self.pending:
            f.result()
        self.pending.clear()

    def add(self, table: Table) -> Table:
        table.figures = [r.pop("_figure") for r in table.rows if "_figure" in r]
        self.tables.append(table)
        return table

    # ------------------------------------------------------------------ studies
    def thickness(self, two: bool) -> Table:
        base = self.base["steel-cantilever"]
        els = [1, 3] if two else [1]
        cols = ["thickness (mm)", "U_d", "U_c", "U_E", "U_d uncontrolled", "peak |y| (m)", "peak V", "clamp V", "clamped",
                "cycle radius", "f1 (Hz)"]
        if not two:
            cols[4:4] = ["paper U_d", "paper U_c", "paper U_E"]
        t = Table("thickness_two" if two else "thickness_one",
                  ("Table 3 - two PZT actuators on elements 1 and 3" if two else
                   "Table 2 - one PZT actuator on element 1") + ": effect of actuator thickness (steel cantilever, R = 50)",
                  cols)
        for i, tmm in enumerate(THICKNESSES_MM):
            r = offline.with_actuators(base, els, thickness=tmm * 1e-3, material=PZT)
            tag = "two" if two else "one"
            row = self.case(r, f"{tmm} mm", f"thickness_{tag}_{tmm}mm.png",
                            f"steel cantilever, PZT {tmm} mm on element(s) {els}, R = 50")
            row["thickness (mm)"] = tmm
            if not two:
                for k in ("U_d", "U_c", "U_E"):
                    row[f"paper {k}"] = PAPER_T2[k][i]
            t.rows.append(row)
        return self.add(t)

    def location(self, two: bool) -> Table:
        base = self.base["steel-cantilever"]
        cases = [[1, 2], [1, 3], [2, 3]] if two else [[1], [2], [3]]
        cols = ["elements", "U_d", "U_c", "U_E", "U_d uncontrolled", "peak |y| (m)", "peak V", "clamped", "cycle radius",
                "f1 (Hz)"]
        if not two:
            cols[4:4] = ["paper U_d", "paper U_c", "paper U_E"]
        t = Table("location_two" if two else "location_one",
                  ("Table 5 - two" if two else "Table 4 - one") +
                  " PZT actuator(s) of 4.2 mm: effect of location (steel cantilever, R = 50)", cols)
        for i, els in enumerate(cases):
            r = offline.with_actuators(base, els, thickness=4.2e-3, material=PZT)
            row = self.case(r, str(els), f"location_{'_'.join(map(str, els))}.png",
                            f"steel cantilever, PZT 4.2 mm on element(s) {els}, R = 50")
            row["elements"] = els
            if not two:
                for k in ("U_d", "U_c", "U_E"):
                    row[f"paper {k}"] = PAPER_T4[k][i]
            t.rows.append(row)
        return self.add(t)

    def weighting(self, two: bool) -> Table:
        base = self.base["steel-cantilever"]
        els = [1, 3] if two else [1]
        cols = ["R", "U_d", "U_c", "U_E", "peak |y| (m)", "peak V", "clamped", "cycle radius"]
        if not two:
            cols[4:4] = ["paper U_d", "paper U_c", "paper U_E", "paper peak |y| (m)", "paper peak V"]
        t = Table("weighting_two" if two else "weighting_one",
                  ("Table 7 - two PZT actuators on elements 1 and 3" if two else
                   "Table 6 - one PZT actuator on element 1") + ": effect of the weighting factor R (4.2 mm)", cols)
        for i, R in enumerate(WEIGHTINGS):
            r = offline.with_control(offline.with_actuators(base, els, thickness=4.2e-3, material=PZT), weighting=float(R))
            row = self.case(r, f"R = {R}", f"weighting_{'two' if two else 'one'}_R{R}.png",
                            f"steel cantilever, PZT 4.2 mm on element(s) {els}, R = {R}")
            row["R"] = R
            if not two:
                for k in ("U_d", "U_c", "U_E"):
                    row[f"paper {k}"] = PAPER_T6[k][i]
                if R in PAPER_PEAKS:
                    row["paper peak |y| (m)"], row["paper peak V"] = PAPER_PEAKS[R]
            t.rows.append(row)
        return self.add(t)

    def materials(self) -> Table:
        cols = ["beam", "actuator", "U_d", "U_c", "U_E", "U_d uncontrolled", "peak |y| (m)", "peak V", "clamp V",
                "clamped", "cycle radius", "f1 (Hz)"]
        t = Table("materials", "Beam and actuator material (one 4.2 mm actuator on element 1, R = 50)", cols)
        for beam_name, host in (("steel", STEEL), ("aluminium", ALUMINIUM)):
            for act in (PZT, G1278, KYNAR):
                base = self.base[f"{beam_name}-cantilever"]
                r = offline.with_actuators(base, [1], thickness=4.2e-3, material=act)
                row = self.case(r, f"{beam_name}/{act.name}", f"material_{beam_name}_{act.name}.png",
                                f"{beam_name} cantilever, {act.name} 4.2 mm on element 1, R = 50")
                row["beam"], row["actuator"] = beam_name, act.name
                t.rows.append(row)
        return self.add(t)

    def overhung(self) -> Table:
        base = self.base["overhung-steel"]
        cols = ["elements", "U_d", "U_c", "U_E", "U_d uncontrolled", "peak |y| (m)", "peak V", "clamped", "cycle radius",
                "f1 (Hz)"]
        t = Table("overhung", "Table 8 - overhung steel beam, two 4.2 mm PZT actuators: placement (R = 50)", cols)
        for els in ([1, 2], [1, 3], [2, 3]):
            r = offline.with_actuators(base, els, thickness=4.2e-3, material=PZT)
            row = self.case(r, str(els), f"overhung_{'_'.join(map(str, els))}.png",
                            f"overhung steel beam, PZT 4.2 mm on elements {els}, R = 50")
            row["elements"] = els
            t.rows.append(row)
        return self.add(t)

    def interval(self) -> Table:
        base = self.base["steel-cantilever"]
        s0 = offline.setup(base)
        cols = ["interval (steps)", "interval (ms)", "U_d", "U_c", "U_E", "peak |y| (m)", "peak V", "cycle radius"]
        t = Table("interval", "Time-sharing interval (steel cantilever, one PZT 4.2 mm on element 1, R = 50; "
                  f"the default, auto, picks {s0.law.interval / s0.dt:.0f} steps)", cols)
        for k in (1, 2, 5, 10, 20, 50, 100, 300):
            r = offline.with_control(base, time_sharing_interval=k * s0.dt)
            row = self.case(r, f"{k} steps")
            row["interval (steps)"], row["interval (ms)"] = k, k * s0.dt * 1e3
            t.rows.append(row)
        row = self.case(base, "auto")
        row["interval (steps)"], row["interval (ms)"] = f"auto ({s0.law.interval / s0.dt:.0f})", s0.law.interval * 1e3
        t.rows.append(row)
        return self.add(t)

    def paper_configurations(self) -> list[tuple[str, object]]:
        """Every impulse configuration of the paper's studies."""
        base, alu, ov = self.base["steel-cantilever"], self.base["aluminium-cantilever"], self.base["overhung-steel"]
        cases = []
        for tmm in THICKNESSES_MM:
            for els in ([1], [1, 3]):
                cases.append((f"thickness {tmm} mm on {els}",
                              offline.with_actuators(base, els, thickness=tmm * 1e-3, material=PZT)))
        for els in ([2], [3], [1, 2], [2, 3]):
            cases.append((f"location {els}", offline.with_actuators(base, els, thickness=4.2e-3, material=PZT)))
        for R in WEIGHTINGS:
            if R != 50:
                for els in ([1], [1, 3]):
                    cases.append((f"R = {R} on {els}", offline.with_control(
                        offline.with_actuators(base, els, thickness=4.2e-3, material=PZT), weighting=float(R))))
        for beam_name, b in (("steel", base), ("aluminium", alu)):
            for act in (G1278, KYNAR) if beam_name == "steel" else (PZT, G1278, KYNAR):
                cases.append((f"{beam_name}/{act.name}", offline.with_actuators(b, [1], thickness=4.2e-3, material=act)))
        for els in ([1, 2], [1, 3], [2, 3]):
            cases.append((f"overhung {els}", offline.with_actuators(ov, els, thickness=4.2e-3, material=PZT)))
        return cases

    def interval_robustness(self) -> Table:
        """How many of the paper's configurations each interval rule leaves unstable."""
        cases = self.paper_configurations()
        rules = [("1 step", 1), ("2 steps", 2), ("10 steps (one period of the fastest mode)", 10), ("50 steps", 50),
                 ("auto (fastest-decaying scan)", None)]
        cols = ["interval rule", "unstable", "median decay rate (1/s)", "unstable cases"]
        t = Table("interval_rules", f"Time-sharing interval rules over the paper's {len(cases)} impulse "
                  "configurations: linear stability of the sampled, time-shared loop", cols)
        setups = [(name, offline.setup(r)) for name, r in cases]
        for label, k in rules:
            bad, rates = [], []
            for name, s in setups:
                law = s.law if k is None else replace(s.law, interval=k * s.dt)
                st = stability.check(s.plant, law, s.dt)
                rates.append(st.decay_rate)
                if not st.stable:
                    bad.append(name)
            t.rows.append({"interval rule": label, "unstable": len(bad),
                           "median decay rate (1/s)": float(np.median(rates)), "unstable cases": "; ".join(bad) or "-"})
            self._tick(f"interval rule {label}")
        return self.add(t)

    def horizon(self) -> Table:
        base = self.base["steel-cantilever"]
        cols = ["horizon (s)", "U_d", "U_c", "U_E", "U_d uncontrolled"]
        t = Table("horizon", "Horizon t* (steel cantilever, one PZT 4.2 mm on element 1, R = 50; "
                  "the default is 0.2 s)", cols)
        for h in (0.025, 0.05, 0.1, 0.2, 0.4):
            row = self.case(offline.with_control(base, horizon=h), f"t* = {h}")
            row["horizon (s)"] = h
            t.rows.append(row)
        return self.add(t)

    def law_comparison(self) -> Table:
        cols = ["rig", "law", "U_d", "U_c", "U_E", "peak |y| (m)", "peak V", "clamped", "cycle radius"]
        t = Table("laws", "MIMSC against plain IMSC and the pseudo-inverse baseline (R = 50)", cols)
        for name in ("steel-cantilever", "steel-cantilever-two", "overhung-steel"):
            for law in ("mimsc", "imsc", "pinv"):
                r = offline.with_control(rigmod.load(name), law=law)
                row = self.case(r, f"{name}/{law}")
                row["rig"], row["law"] = name, law
                t.rows.append(row)
        return self.add(t)

    def placement(self) -> Table:
        cols = ["rig", "actuators", "univariate", "J univariate", "evaluations", "exhaustive", "J exhaustive", "same"]
        t = Table("placement", "Optimal placement by univariate search (eq. 25) against exhaustive search", cols)
        for name, m in (("steel-cantilever", 1), ("steel-cantilever", 2), ("overhung-steel", 2)):
            r = rigmod.load(name)
            ev = placement.Evaluator(r, m)
            u = placement.univariate(r, m, evaluator=ev)
            n_uni = ev.evaluations
            e = placement.exhaustive(r, m, evaluator=ev)
            t.rows.append({"rig": name, "actuators": m, "univariate": list(u.elements), "J univariate": u.J,
                           "evaluations": n_uni, "exhaustive": list(e.elements), "J exhaustive": e.J,
                           "same": u.elements == e.elements})
            self._tick(f"placement {name} {m}")
        return self.add(t)

    def sinusoid(self, horizon: float = 0.5) -> Table:
        """Fig. 19: controlled over uncontrolled amplitude per DOF, dB, 15 Hz to 1 kHz.

        The amplitude is the peak over the second half of the run (0.25 s to 0.5 s), after the
        controlled start-up transient has decayed; the undamped uncontrolled beam keeps its free
        vibration for ever, which is part of what control removes."""
        base = self.base["steel-cantilever"]
        s = offline.setup(base)
        freqs = np.unique(np.round(np.geomspace(15, 1000, 25), 1))
        extra = np.array([100, 900, 3100]) / (2 * np.pi)  # Fig. 18's rad/s cases
        all_f = np.concatenate([freqs, extra])
        mems = []
        for f in all_f:
            ld = Load("sine", 4, 0.1, frequency=float(f))
            mems += [Member(s.plant, None, ld, 0.0, s.voltage_limits), Member(s.plant, s.law, ld, 0.0, s.voltage_limits)]
        res = simulate(mems, s.dt, horizon)
        self._tick("sinusoid")
        free = s.plant.beam.free
        labels = [f"{'y' if d % 2 == 0 else 'theta'}{d // 2 + 1}" for d in free]
        db = np.empty((len(all_f), len(free)))
        for i in range(len(all_f)):
            u, c = res[2 * i], res[2 * i + 1]
            late = u.t >= horizon / 2
            db[i] = 20 * np.log10(np.max(np.abs(c.delta[late]), axis=0) / np.max(np.abs(u.delta[late]), axis=0))
        cols = ["f (Hz)"] + [f"{lab} (dB)" for lab in labels] + ["peak V"]
        t = Table("sinusoid", f"Fig. 19 - sinusoidal 0.1 N at node 4: controlled / uncontrolled peak amplitude "
                  f"over {horizon / 2:g} s to {horizon:g} s, dB (negative = attenuation)", cols)
        for i, f in enumerate(all_f):
            row = {"f (Hz)": float(f)}
            for k, lab in enumerate(labels):
                row[f"{lab} (dB)"] = float(db[i, k])
            row["peak V"] = float(np.max(np.abs(res[2 * i + 1].v)))
            t.rows.append(row)
        if self.figures:
            n = len(freqs)
            ylab = [k for k, lab in enumerate(labels) if lab.startswith("y")]
            tlab = [k for k, lab in enumerate(labels) if lab.startswith("theta")]
            for row, idx, name, title in ((0, ylab, "sinusoid_linear.png", "Fig. 19-a: linear DOFs"),
                                          (1, tlab, "sinusoid_angular.png", "Fig. 19-b: angular DOFs")):
                self._draw("attenuation", freqs, db[:n, idx], [labels[k] for k in idx], self.out / name, title)
                t.rows[row]["_figure"] = str(self.out / name)
            for j, w in enumerate((100, 900, 3100)):
                i = n + j
                path = self.out / f"sinusoid_{w}rad.png"
                self._draw("time_histories", res[2 * i], res[2 * i + 1], path,
                           f"steel cantilever, 0.1 N sine at {w} rad/s")
                t.rows[i]["_figure"] = str(path)
        return self.add(t)

    def run_all(self) -> list[Table]:
        self.thickness(False)
        self.thickness(True)
        self.location(False)
        self.location(True)
        self.weighting(False)
        self.weighting(True)
        self.materials()
        self.sinusoid()
        self.overhung()
        self.interval()
        self.interval_robustness()
        self.horizon()
        self.law_comparison()
        self.placement()
        return self.tables

    N_CASES = 5 + 5 + 3 + 3 + 6 + 6 + 6 + 1 + 3 + 9 + 5 + 5 + 9 + 3

    def write(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        md = ["# Baz & Poh numerical studies, reproduced by piezohil", "",
              "Generated by `piezohil study paper`. Indices in the paper's scaling: U_d x 1e9, U_c x 1e9, "
              "U_E x 1e6. Control step eq. (29), horizon 0.2 s, time-sharing interval one period of the highest "
              "mode, no structural damping, lumped mass, 3 elements. `cycle radius` is the spectral radius of the "
              "closed loop over one full time-sharing cycle (clamp inactive): above 1 the design is unstable.", ""]
        md += [t.markdown() for t in self.tables]
        (self.out / "study.md").write_text("\n".join(md))
        (self.out / "study.json").write_text(json.dumps(
            {t.key: {"title": t.title, "columns": t.columns, "rows": t.rows, "figures": t.figures} for t in self.tables},
            indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def run(out: Path | None, figures: bool = True, progress: bool = True) -> tuple[list[Table], float]:
    """Run every study; figures are drawn by two worker processes while this one computes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=Study.N_CASES, desc="study paper", unit="run", disable=not progress, leave=False)
    pool = ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("fork")) if figures else None
    try:
        st = Study(out, figures, bar, pool)
        st.run_all()
        st.finish()
    finally:
        if pool is not None:
            pool.shutdown()
        bar.close()
    st.write()
    return st.tables, time.perf_counter() - t0
