"""The reproduction of Baz & Poh's printed indices (issue 12), held: under the paper reading
(t* = 0.1 s, the eq. 29 step, the time-shared window switched every step) the displacement index
U_d of the single-actuator cases of Tables 2, 4 and 6 is within 5 % of the printed value, and the
paper's qualitative conclusions hold. The references are the paper's printed numbers (copied in
controller.method.study), not our own outputs."""
from __future__ import annotations

import pytest

from controller.method import indices, offline
from controller.method.study import PAPER_T2, PAPER_T4, PAPER_T6_UD_READ, THICKNESSES_MM, WEIGHTINGS
from plant_emulator.model import rig as rigmod
from plant_emulator.model.materials import PZT

BASE = rigmod.load("steel-cantilever")


def _case(elements=(1,), thickness=4.2e-3, R=50.0):
    r = offline.with_actuators(BASE, list(elements), thickness=thickness, material=PZT)
    return offline.with_control(r, weighting=float(R))


# (label, rig, printed U_d x 1e9). Table 6 at R = 100 and 200 prints 158.26 and 199.20, read as
# 1.5826 and 1.9920 (a misplaced decimal point: docs/STUDY.md). Table 4's element 1 and Table 6's
# R = 50 are Table 2's 4.2 mm case (same configuration, same printed 1.195).
CASES = ([(f"Table 2, {t} mm", dict(thickness=t * 1e-3), PAPER_T2["U_d"][i]) for i, t in enumerate(THICKNESSES_MM)]
         + [(f"Table 4, element {e}", dict(elements=(e,)), PAPER_T4["U_d"][i]) for i, e in enumerate((1, 2, 3))]
         + [(f"Table 6, R = {R}", dict(R=R), PAPER_T6_UD_READ[i]) for i, R in enumerate(WEIGHTINGS)])
#: Cases the paper reading does not bring within 5 % (docs/STUDY.md, "What is still off").
OFF = {"Table 2, 8.4 mm", "Table 4, element 3", "Table 6, R = 1"}

_cache: dict = {}


def _paper_reading(kw) -> dict:
    key = tuple(sorted(kw.items()))
    if key not in _cache:
        s = offline.setup(_case(**kw), reading="paper")
        assert s.horizon == 0.1 and s.interval == s.dt  # what the reading means
        _cache[key] = indices.summary(offline.run_pair(s)[1])
    return _cache[key]


@pytest.mark.parametrize("label,kw,printed", [c for c in CASES if c[0] not in OFF], ids=lambda v: v if isinstance(v, str) else "")
def test_paper_reading_reproduces_printed_Ud(label, kw, printed):
    ud = _paper_reading(kw)["U_d"] * 1e9
    assert ud == pytest.approx(printed, rel=0.05), f"{label}: U_d {ud:.4f} against the printed {printed}"


@pytest.mark.parametrize("label,kw,printed", [c for c in CASES if c[0] in OFF], ids=lambda v: v if isinstance(v, str) else "")
@pytest.mark.xfail(strict=True, reason="known disagreement (docs/STUDY.md); if it passes, update the page")
def test_known_disagreements_stay_documented(label, kw, printed):
    assert _paper_reading(kw)["U_d"] * 1e9 == pytest.approx(printed, rel=0.05)


def test_at_least_eleven_of_fourteen_and_more_than_piezohils_reading():
    """The count the issue states, and the reason the paper reading is the reproduction."""
    def within(reading):
        n = 0
        for _, kw, printed in CASES:
            s = offline.setup(_case(**kw), reading=reading)
            n += abs(indices.summary(offline.run_pair(s)[1])["U_d"] * 1e9 / printed - 1) <= 0.05
        return n
    paper = within("paper")
    assert paper >= 11
    assert within("piezohil") < paper


def test_the_papers_conclusions_hold_in_the_paper_reading():
    # Thickness: U_d falls monotonically from 0.525 to 8.4 mm (Table 2's main trend).
    ud_t = [_paper_reading(dict(thickness=t * 1e-3))["U_d"] for t in THICKNESSES_MM]
    assert all(a > b for a, b in zip(ud_t, ud_t[1:]))
    # Location: element 1 is best on all three indices; U_c and U_E rise towards the tip (Table 4).
    loc = [_paper_reading(dict(elements=(e,))) for e in (1, 2, 3)]
    assert loc[0]["U_d"] == min(x["U_d"] for x in loc)
    assert loc[0]["U_c"] < loc[1]["U_c"] < loc[2]["U_c"] and loc[0]["U_E"] < loc[1]["U_E"] < loc[2]["U_E"]
    # Weighting: raising R raises U_d and lowers U_c and U_E, monotonically over 1..200 (Table 6).
    w = [_paper_reading(dict(R=R)) for R in WEIGHTINGS]
    for a, b in zip(w, w[1:]):
        assert a["U_d"] < b["U_d"] and a["U_c"] > b["U_c"] and a["U_E"] > b["U_E"]
    # R = 1 and R = 35 peaks: the paper prints 1.26e-5 m and 1.47e-5 m (within 2 %).
    assert w[0]["peak_displacement_m"] == pytest.approx(1.26e-5, rel=0.02)
    assert w[2]["peak_displacement_m"] == pytest.approx(1.47e-5, rel=0.02)


def test_simulate_command_paper_reading(cli):
    import json

    js = json.loads(cli("simulate", "steel-cantilever", "--reading", "paper", "--json", check=True).stdout)
    assert js["reading"] == "paper" and js["horizon_s"] == 0.1
    assert js["time_sharing_interval_s"] == pytest.approx(js["dt_s"], rel=1e-12)
    assert js["U_d"] * 1e9 == pytest.approx(1.195, rel=0.05)  # Table 2 at 4.2 mm, printed
    bad = cli("simulate", "steel-cantilever", "--reading", "paper", "--horizon", "0.2")
    assert bad.returncode == 2 and "--reading paper fixes" in bad.stderr and "Traceback" not in bad.stderr
