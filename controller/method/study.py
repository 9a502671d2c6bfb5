"""The numerical studies of Baz & Poh, reproduced: each study is a table of indices (our numbers
beside the paper's where it prints them) and the time histories as PNGs.

Every paper study runs in both readings of :mod:`controller.method.offline` ("paper": t* = 0.1 s, the
window switched every step; "piezohil": t* = 0.2 s, the auto interval), each row labelled, with
the paper's printed values beside both. Fixed throughout: control step of eq. (29) per
configuration, R = 50 unless the study varies it, no structural damping. Indices are reported in the paper's
scaling (``U_d x 1e9``, ``U_c x 1e9``, ``U_E x 1e6``).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from plant_emulator.model import rig as rigmod
from plant_emulator.model.materials import G1278, KYNAR, PZT, STEEL, ALUMINIUM

from controller.method import indices, offline, placement, stability
from controller.method.laws import LAWS, DesignError
from controller.method.simulation import Load, Member, SimResult, simulate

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
# Table 6's U_d at R = 100 and 200 (158.26, 199.20) read as a misplaced decimal point: every other
# entry of the row is of order 1, the row rises smoothly from R = 20 to 50, and the paper reading
# gives 1.553 and 1.937 (docs/STUDY.md).
PAPER_T6_UD_READ = [0.204, 0.778, 1.017, 1.195, 1.5826, 1.9920]

READINGS = ("paper", "piezohil")
#: A cycle radius above 1 - this is "not decaying" (undamped to rounding, or growing).
NOT_DECAYING_TOL = 1e-9
READING_LABEL = {"paper": "paper reading", "piezohil": "piezohil"}


def _cut(r: SimResult, n: int) -> SimResult:
    """The first ``n`` samples of a run."""
    return SimResult(r.t[:n], r.dt, r.U[:n], r.U_dot[:n], r.F[:n], r.v[:n], r.window[:n],
                     r.clamped.copy(), r.member)


def _elements(els) -> str:
    """``element 1`` / ``elements 1 and 3``: one spelling for titles and tables."""
    els = list(els)
    if len(els) == 1:
        return f"element {els[0]}"
    return "elements " + ", ".join(map(str, els[:-1])) + f" and {els[-1]}"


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
            out.append("| " + " | ".join(_fmt(r.get(c, ""), c) for c in self.columns) + " |")
        if self.figures:
            out += ["", "Figures: " + ", ".join(f"[{Path(f).name}]({Path(f).name})" for f in self.figures)]
        return "\n".join(out) + "\n"


def _fmt(v, column: str = "") -> str:
    if column == "cycle radius" and isinstance(v, float):
        return f"{v:.5f}"  # 1.00003 (growing) must not print as 1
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
        self._free_runs: dict = {}

    def _tick(self, label: str) -> None:
        if self.progress is not None:
            self.progress.set_postfix_str(label[:40])
            self.progress.update(1)

    def case(self, rig, label: str, figure: str | None = None, title: str = "", reading: str = "piezohil") -> dict:
        """Indices of one rig, controlled and uncontrolled, under ``reading``."""
        try:
            s = offline.setup(rig, reading=reading)
        except DesignError as exc:
            self._tick(label)
            return {"case": label, "reading": reading, "error": str(exc)}
        u, c = self._uncontrolled(s), offline.run(s)
        sc, su = indices.summary(c), indices.summary(u)
        row = {"case": label, "reading": reading}
        for k in ("U_d", "U_c", "U_E"):
            row[k] = sc[k] * SCALE[k]
        row["U_d uncontrolled"] = su["U_d"] * SCALE["U_d"]
        row["peak |y| (m)"] = sc["peak_displacement_m"]
        row["peak V"] = sc["peak_voltage_v"]
        row["clamp V"] = s.clamp.tolist()
        row["clamped"] = sc["clamped_samples"]
        row["f1 (Hz)"] = float(s.plant.frequencies_hz[0])
        row["interval (steps)"] = round(s.interval / s.dt) if s.law is not None else 0
        if s.law is not None:
            try:
                row["cycle radius"] = stability.check(s.plant, s.law, s.dt, s.rig.control.damping).radius
            except ValueError:
                row["cycle radius"] = float("nan")
        if figure and self.figures:
            if reading != "paper":
                figure = figure.replace(".png", f"_{reading}.png")
            path = self.out / figure
            self._draw("time_histories", u, c, path, f"{title or label} ({READING_LABEL[reading]})", s.clamp)
            row["_figure"] = str(path)
        self._tick(label)
        return row

    def both(self, rig, label: str, figure: str | None = None, title: str = "", printed: dict | None = None,
             **extra) -> list[dict]:
        """Rows of one case under both readings, each with the paper's printed values beside it.
        Figures: the paper reading's always (the reproduction, to set beside the paper's figures);
        piezohil's for two-actuator cases only, where the readings differ in stability (drawing
        every case twice would double the study's time)."""
        rows = []
        two = len(rig.beam.actuators) > 1
        for reading in READINGS:
            row = self.case(rig, label, figure if reading == "paper" or two else None, title, reading)
            row.update(extra)
            row["reading"] = READING_LABEL[reading]
            if printed:
                for k, v in printed.items():
                    row[f"printed {k}"] = v
                ref = printed.get("U_d read as", printed.get("U_d"))
                if ref is not None and "U_d" in row:
                    row["U_d / printed"] = f"{100 * (row['U_d'] / ref - 1):+.1f} %"
            rows.append(row)
        return rows

    def _uncontrolled(self, s: offline.Setup) -> SimResult:
        """The uncontrolled run of ``s``: it depends on the beam, the load, the step and the
        horizon only, so both readings and every R of a study share one (cut to the horizon)."""
        key = (repr(s.rig.beam), s.load, s.rig.control.damping, s.dt, s.rig.control.plant_modes)
        n = int(round(s.horizon / s.dt))
        hit = self._free_runs.get(key)
        if hit is None or len(hit.t) < n:
            m = Member(s.plant, None, s.load, s.rig.control.damping, s.clamp)
            hit = self._free_runs[key] = simulate([m], s.dt, max(s.horizon, 0.2))[0]
        return hit if len(hit.t) == n else _cut(hit, n)

    def _draw(self, name: str, *args) -> None:
        from controller.method import plotting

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
    @staticmethod
    def _columns(first: str, printed: bool, extra: tuple[str, ...] = ()) -> list[str]:
        cols = [first, "reading", "U_d"]
        if printed:
            cols += ["printed U_d", *extra, "U_d / printed", "U_c", "printed U_c", "U_E", "printed U_E"]
        else:
            cols += ["U_c", "U_E"]
        return cols + ["U_d uncontrolled", "peak |y| (m)", "peak V", "clamped", "interval (steps)", "cycle radius",
                       "f1 (Hz)"]

    def thickness(self, two: bool) -> Table:
        base = self.base["steel-cantilever"]
        els = [1, 3] if two else [1]
        t = Table("thickness_two" if two else "thickness_one",
                  ("Table 3 - two PZT actuators on elements 1 and 3" if two else
                   "Table 2 - one PZT actuator on element 1") + ": effect of actuator thickness (steel cantilever, R = 50)",
                  self._columns("thickness (mm)", not two))
        for i, tmm in enumerate(THICKNESSES_MM):
            r = offline.with_actuators(base, els, thickness=tmm * 1e-3, material=PZT)
            tag = "two" if two else "one"
            printed = None if two else {k: PAPER_T2[k][i] for k in PAPER_T2}
            t.rows += self.both(r, f"{tmm} mm", f"thickness_{tag}_{tmm}mm.png",
                                f"steel cantilever, PZT {tmm} mm on {_elements(els)}, R = 50", printed,
                                **{"thickness (mm)": tmm})
        return self.add(t)

    def location(self, two: bool) -> Table:
        base = self.base["steel-cantilever"]
        cases = [[1, 2], [1, 3], [2, 3]] if two else [[1], [2], [3]]
        t = Table("location_two" if two else "location_one",
                  ("Table 5 - two PZT actuators" if two else "Table 4 - one PZT actuator") +
                  " of 4.2 mm: effect of location (steel cantilever, R = 50)",
                  self._columns("elements", not two))
        for i, els in enumerate(cases):
            r = offline.with_actuators(base, els, thickness=4.2e-3, material=PZT)
            printed = None if two else {k: PAPER_T4[k][i] for k in PAPER_T4}
            t.rows += self.both(r, _elements(els), f"location_{'_'.join(map(str, els))}.png",
                                f"steel cantilever, PZT 4.2 mm on {_elements(els)}, R = 50", printed,
                                elements=_elements(els))
        return self.add(t)

    def weighting(self, two: bool) -> Table:
        base = self.base["steel-cantilever"]
        els = [1, 3] if two else [1]
        cols = self._columns("R", not two, ("printed U_d read as",))
        if not two:
            cols[cols.index("peak |y| (m)") + 1:cols.index("peak |y| (m)") + 1] = ["printed peak |y| (m)"]
            cols[cols.index("peak V") + 1:cols.index("peak V") + 1] = ["printed peak V"]
        t = Table("weighting_two" if two else "weighting_one",
                  ("Table 7 - two PZT actuators on elements 1 and 3" if two else
                   "Table 6 - one PZT actuator on element 1") + ": effect of the weighting factor R (4.2 mm)", cols,
                  note="" if two else "Printed U_d at R = 100 and 200 (158.26, 199.20) is read as 1.5826 and 1.9920: "
                  "a misplaced decimal point (docs/STUDY.md); `U_d / printed` uses that reading.")
        for i, R in enumerate(WEIGHTINGS):
            r = offline.with_control(offline.with_actuators(base, els, thickness=4.2e-3, material=PZT), weighting=float(R))
            printed = None
            if not two:
                printed = {k: PAPER_T6[k][i] for k in PAPER_T6}
                printed["U_d read as"] = PAPER_T6_UD_READ[i]
                if R in PAPER_PEAKS:
                    printed["peak |y| (m)"], printed["peak V"] = PAPER_PEAKS[R]
            t.rows += self.both(r, f"R = {R}", f"weighting_{'two' if two else 'one'}_R{R}.png",
                                f"steel cantilever, PZT 4.2 mm on {_elements(els)}, R = {R}", printed, R=R)
        return self.add(t)

    def materials(self) -> Table:
        cols = ["beam", "actuator", *self._columns("x", False)[1:]]
        cols.insert(cols.index("clamped"), "clamp V")
        t = Table("materials", "Beam and actuator material (one 4.2 mm actuator on element 1, R = 50)", cols)
        for beam_name, host in (("steel", STEEL), ("aluminium", ALUMINIUM)):
            for act in (PZT, G1278, KYNAR):
                base = self.base[f"{beam_name}-cantilever"]
                r = offline.with_actuators(base, [1], thickness=4.2e-3, material=act)
                t.rows += self.both(r, f"{beam_name}/{act.name}", f"material_{beam_name}_{act.name}.png",
                                    f"{beam_name} cantilever, {act.name} 4.2 mm on element 1, R = 50",
                                    beam=beam_name, actuator=act.name)
        return self.add(t)

    def overhung(self) -> Table:
        base = self.base["overhung-steel"]
        t = Table("overhung", "Table 8 - overhung steel beam, two 4.2 mm PZT actuators: placement (R = 50)",
                  self._columns("elements", False))
        for els in ([1, 2], [1, 3], [2, 3]):
            r = offline.with_actuators(base, els, thickness=4.2e-3, material=PZT)
            t.rows += self.both(r, _elements(els), f"overhung_{'_'.join(map(str, els))}.png",
                                f"overhung steel beam, PZT 4.2 mm on {_elements(els)}, R = 50", elements=_elements(els))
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
        """How many of the paper's configurations each interval rule leaves undamped or growing
        (cycle radius within 1e-9 of 1 or above: a radius of exactly 1 rounds either way)."""
        cases = self.paper_configurations()
        rules = [("1 step", 1), ("2 steps", 2), ("10 steps (one period of the fastest mode)", 10), ("50 steps", 50),
                 ("auto (fastest-decaying scan)", None)]
        cols = ["interval rule", "not decaying", "median decay rate (1/s)", "cases not decaying"]
        t = Table("interval_rules", f"Time-sharing interval rules over the paper's {len(cases)} impulse "
                  "configurations: linear stability of the sampled, time-shared loop (not decaying: cycle radius "
                  "within 1e-9 of 1, an undamped mode, or above)", cols)
        setups = [(name, offline.setup(r)) for name, r in cases]
        for label, k in rules:
            bad, rates = [], []
            for name, s in setups:
                law = s.law if k is None else replace(s.law, interval=k * s.dt)
                st = stability.check(s.plant, law, s.dt)
                rates.append(st.decay_rate)
                if st.radius >= 1.0 - NOT_DECAYING_TOL:
                    bad.append(name)
            t.rows.append({"interval rule": label, "not decaying": len(bad),
                           "median decay rate (1/s)": float(np.median(rates)), "cases not decaying": "; ".join(bad) or "-"})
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
            for law in LAWS:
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
        """Fig. 19: controlled over uncontrolled amplitude per DOF, dB, 15 Hz to 1 kHz, in both
        readings (the paper gives no horizon for the sine: both use ``horizon``; the paper reading
        switches the window every step).

        The amplitude is the peak over the second half of the run (0.25 s to 0.5 s), after the
        controlled start-up transient has decayed; the undamped uncontrolled beam keeps its free
        vibration for ever, which is part of what control removes."""
        base = self.base["steel-cantilever"]
        setups = {rd: offline.setup(base, reading=rd) for rd in READINGS}
        s = setups["paper"]
        freqs = np.unique(np.round(np.geomspace(15, 1000, 25), 1))
        extra = np.array([100, 900, 3100]) / (2 * np.pi)  # Fig. 18's rad/s cases
        all_f = np.concatenate([freqs, extra])
        mems = []
        for f in all_f:
            ld = Load("sine", 4, 0.1, frequency=float(f))
            mems.append(Member(s.plant, None, ld, 0.0, s.clamp))
            mems += [Member(setups[rd].plant, setups[rd].law, ld, 0.0, s.clamp) for rd in READINGS]
        res = simulate(mems, s.dt, horizon)  # both readings share the eq. (29) step
        self._tick("sinusoid")
        free = s.plant.beam.free
        labels = [f"{'y' if d % 2 == 0 else 'theta'}{d // 2 + 1}" for d in free]
        nr = 1 + len(READINGS)
        cols = ["f (Hz)", "reading"] + [f"{lab} (dB)" for lab in labels] + ["peak V"]
        t = Table("sinusoid", f"Fig. 19 - sinusoidal 0.1 N at node 4: controlled / uncontrolled peak amplitude "
                  f"over {horizon / 2:g} s to {horizon:g} s, dB (negative = attenuation)", cols)
        n = len(freqs)
        ylab = [k for k, lab in enumerate(labels) if lab.startswith("y")]
        tlab = [k for k, lab in enumerate(labels) if lab.startswith("theta")]
        for j, rd in enumerate(READINGS):
            db = np.empty((len(all_f), len(free)))
            first = len(t.rows)
            for i in range(len(all_f)):
                u, c = res[nr * i], res[nr * i + 1 + j]
                late = u.t >= horizon / 2
                db[i] = 20 * np.log10(np.max(np.abs(c.delta[late]), axis=0) / np.max(np.abs(u.delta[late]), axis=0))
                row = {"f (Hz)": float(all_f[i]), "reading": READING_LABEL[rd]}
                for k, lab in enumerate(labels):
                    row[f"{lab} (dB)"] = float(db[i, k])
                row["peak V"] = float(np.max(np.abs(c.v)))
                t.rows.append(row)
            if not self.figures or rd != "paper":  # piezohil's sine figures: not worth doubling the time
                continue
            tag = ""
            for r0, idx, name, title in ((0, ylab, f"sinusoid_linear{tag}.png", "Fig. 19-a: linear DOFs"),
                                         (1, tlab, f"sinusoid_angular{tag}.png", "Fig. 19-b: angular DOFs")):
                self._draw("attenuation", freqs, db[:n, idx], [labels[k] for k in idx], self.out / name,
                           f"{title} ({READING_LABEL[rd]})")
                t.rows[first + r0]["_figure"] = str(self.out / name)
            for q, (w, fig) in enumerate(((100, "18-a"), (900, "18-b"), (3100, "18-c"))):
                i = n + q
                path = self.out / f"sinusoid_{w}rad{tag}.png"
                self._draw("time_histories", res[nr * i], res[nr * i + 1 + j], path,
                           f"steel cantilever, 0.1 N sine at {w / (2 * np.pi):.1f} Hz (Fig. {fig}), "
                           f"{READING_LABEL[rd]}", s.clamp)
                t.rows[first + i]["_figure"] = str(path)
        return self.add(t)

    def summary(self) -> Table:
        """How many single-actuator U_d of Tables 2, 4 and 6 each reading puts within 5 % of print."""
        cols = ["reading", "within 5 %", "within 10 %", "cases", "off by more than 5 %"]
        t = Table("summary", "Reproduction summary: single-actuator U_d of Tables 2, 4 and 6 against the printed "
                  "values (Table 6 at R = 100 and 200 read as 1.5826 and 1.9920)", cols)
        rows = [r for tb in self.tables if tb.key in ("thickness_one", "location_one", "weighting_one")
                for r in tb.rows if "U_d" in r and "printed U_d" in r]
        for rd in READINGS:
            mine = [r for r in rows if r["reading"] == READING_LABEL[rd]]
            err = [(r, r["U_d"] / r.get("printed U_d read as", r["printed U_d"]) - 1) for r in mine]
            bad = [f"{r['case']} ({100 * e:+.1f} %)" for r, e in err if abs(e) > 0.05]
            t.rows.append({"reading": READING_LABEL[rd], "within 5 %": sum(abs(e) <= 0.05 for _, e in err),
                           "within 10 %": sum(abs(e) <= 0.10 for _, e in err), "cases": len(err),
                           "off by more than 5 %": "; ".join(bad) or "-"})
        self.tables.remove(t) if t in self.tables else None
        self.tables.insert(0, t)
        return t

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
        self.summary()
        return self.tables

    # Paper studies twice (both readings), then ours once.
    N_CASES = 2 * (5 + 5 + 3 + 3 + 6 + 6 + 6 + 3) + 1 + 9 + 5 + 5 + 9 + 3

    def write(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        md = ["# Baz & Poh numerical studies, reproduced by piezohil", "",
              "Generated by `piezohil study paper`. Indices in the paper's scaling: U_d x 1e9, U_c x 1e9, "
              "U_E x 1e6. Lumped mass, 3 elements, no structural damping, control step eq. (29) in both readings. "
              "Each paper study runs twice: **paper reading** (t* = 0.1 s, the time-shared window switched at every "
              "step: the settings the printed numbers imply) and **piezohil** (t* = 0.2 s, the auto interval: the "
              "fastest-decaying whole-step interval of the sampled time-shared loop). `printed` columns are the "
              "paper's values where our copy prints them. Our own analyses (interval, interval rules, horizon, "
              "laws, placement) use the piezohil reading. `cycle radius` is the spectral radius of the closed loop "
              "over one full time-sharing cycle (clamp inactive): above 1 the design is unstable.", ""]
        md += [t.markdown() for t in self.tables]
        (self.out / "study.md").write_text("\n".join(md))
        (self.out / "study.json").write_text(json.dumps(
            {t.key: {"title": t.title, "columns": t.columns, "rows": t.rows, "figures": t.figures} for t in self.tables},
            indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _one_blas_thread() -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def run(out: Path | None, figures: bool = True, progress: bool = True) -> tuple[list[Table], float]:
    """Run every study; figures are drawn by two worker processes while this one computes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    bar = tqdm(total=Study.N_CASES, desc="study paper", unit="run", disable=not progress, leave=False)
    # One BLAS thread: the study's matrices are 12x12 to 20x20, where OpenBLAS's threads only
    # contend (measured with the machine under load 15: 41.8 s with threads, 10.4 s without).
    with threadpool_limits(limits=1):
        pool = ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_one_blas_thread) if figures else None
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
