"""Issue 16, design side: the default ("robust-model") runtime design considers every mode below
the Nyquist frequency less its margin, keeps only gains that decay each mode over its model band
and 0..2 late samples and whose whole loop holds on converged-mesh check plants, reports every
mode's role, decay rate and the reason it is not controlled, and holds on the mismatched plant of
issue 16 without reading its [emulator] table. Also: one interval scan for study and runtime."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import MISMATCH

from controller.method import gains, offline, runtime_design as rd, stability
from plant_emulator.model import rig as rigmod, truth as truthmod

BUILTIN = rigmod.builtin_text("steel-cantilever")


@pytest.fixture(scope="module")
def mismatched(tmp_path_factory):
    p = tmp_path_factory.mktemp("mis") / "mis.toml"
    p.write_text(BUILTIN.replace('name = "steel-cantilever"', 'name = "steel-cantilever-mismatched"') + MISMATCH)
    return rigmod.load(p)


@pytest.fixture(scope="module")
def designs(mismatched):
    # check_truth stays off: the design must hold on the plant without reading [emulator].
    return {rate: rd.build(mismatched, rate) for rate in (5000, 10000, 20000)}


def test_design_json_lists_every_mode_with_role_and_decay_rate(tmp_path, cli):
    r = cli("design", "steel-cantilever", "-o", str(tmp_path / "d.npz"), "--json", check=True)
    meta = json.loads(r.stdout)
    modes = meta["modes"]
    assert len(modes) == meta["design_modes"] == len(meta["frequencies_hz"])
    assert [m["mode"] for m in modes] == list(range(1, len(modes) + 1))
    np.testing.assert_allclose([m["frequency_hz"] for m in modes], meta["frequencies_hz"], rtol=1e-12)
    n_c = meta["control_modes"]
    assert [m["role"] for m in modes] == ["controlled"] * n_c + ["observed only"] * (len(modes) - n_c)
    for m in modes:
        assert np.isfinite(m["decay_rate_per_s"]) and len(m["late_decay_rates_per_s"]) == meta["late_samples"]
        if m["role"] == "controlled":
            assert min(m["decay_rate_per_s"], *m["late_decay_rates_per_s"]) > 0, m
            assert m["model_band"][0] < 1 < m["model_band"][1] and 0 < m["authority"] <= 1
        else:
            assert m["why_not_controlled"], m
            # On the undamped design model a mode the law never drives stays put (radius 1).
            assert abs(m["decay_rate_per_s"]) < 1e-6, m
    assert meta["cycle_radius"] == meta["stability"]["design"]["radius"] <= 1 + rd.GROWTH_TOL
    assert meta["cycle_s"] == meta["stability"]["design"]["cycle_s"]
    r = cli("design", "steel-cantilever", "-o", str(tmp_path / "d.npz"), check=True)
    assert "why a mode is not controlled:" in r.stdout and "aliased" in r.stdout


def test_candidates_are_every_mode_below_the_nyquist_margin(designs, mismatched):
    """A mode below f_s / 2 (1 - margin) is controlled unless its band gains cannot damp it at
    MIN_ROBUST_DAMPING or the whole loop fails a check with it (then the report says which); a
    mode above is never controlled and the report says it is aliased."""
    for rate, d in designs.items():
        lim = rd.nyquist_limit(rate)
        assert lim == pytest.approx(rate / 2 * (1 - rd.NYQUIST_MARGIN))
        for m in d.meta["modes"]:
            if m["frequency_hz"] >= lim:
                assert m["role"] != "controlled" and "aliased" in m["why_not_controlled"], (rate, m)
            elif m["role"] == "controlled":
                assert m["robust_gain_worst_rate_per_s"] >= rd.MIN_ROBUST_DAMPING * 2 * np.pi * m["frequency_hz"]
            else:
                w = m["why_not_controlled"]
                assert "model band" in w or "dropped" in w or "lower mode" in w, (rate, m)


def test_band_gains_decay_the_mode_over_its_band_and_delays():
    """The single-mode loop of gains.band_robust_rows, re-evaluated on a denser grid of frequency
    scalings than the search used: the worst rate there is within 2 % of the reported one (the
    worst case sits at the band's ends or at 1) and positive."""
    w, dt = 2 * np.pi * np.array([162.0, 859.0]), 1e-4
    bands = [(0.9, 1.1), (0.9, 1.11)]
    kp, kv, worst = gains.band_robust_rows(w, 50.0, dt, 2, bands)
    for i in range(2):
        dense = gains.worst_band_rate(w[i], dt, kp[i], kv[i], 2, np.linspace(*bands[i], 41))[0]
        assert worst[i] > 0 and dense == pytest.approx(worst[i], rel=0.02)
        # Mismatch s = 1 with no late sample is the plain delay loop of the delay-robust gains.
        a = gains.mismatch_loop_matrices(w[i], 1.0, dt, kp[i], kv[i], 1)
        b = gains.delay_loop_matrices(w[i], dt, kp[i], kv[i], 1)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("rate", [5000, 10000, 20000])
def test_default_design_holds_on_the_mismatched_plant(designs, mismatched, rate):
    """Built without the truth (as on a bench), the default design's loop on the issue-16
    mismatched plant decays on time and with one or two late setpoints; every controlled truth mode
    decays faster than its open-loop rate on time; the truth's modes above the Nyquist frequency
    and below four loop rates (those that alias into the controlled band, what the check plants
    model) keep at least half their open-loop decay rate in every timing (measured 0.78 at 20 kHz
    on the 11 kHz mode 7, above 0.99 at 5 and 10 kHz); above that every mode still decays (the
    radius), but the MHz modes' eigenvalues (e^-4 a step and less) cluster near 0 where the
    per-mode assignment swaps them, so their ratios mean nothing."""
    d = designs[rate]
    truth = truthmod.build(mismatched)
    At, Bt, Ct = rd.plant_matrices(truth, d.dt, mismatched.sensors)
    for late in (0, 1, 2):
        assert rd.closed_loop_radius(At, Bt, Ct, d, late=late) < 1, (rate, late)
    n_c, n_o = d.meta["control_modes"], d.meta["observer_modes"]
    rows = rd.mode_report(At, Bt, Ct, d, truth.omega, truth.zeta, n_c, n_o, 2)
    for r in rows[:n_c]:
        assert r["decay_rate_per_s"] > r["open_loop_decay_rate_per_s"], (rate, r)
    low = [x for x in rows if x["frequency_hz"] < rd.CHECK_BAND * rate]
    assert rd.spillover_ratio(low) > 0.5, rate
    cp = d.meta["stability"]["check_plants"]
    assert cp["stable"] and cp["above_nyquist_min_rate_ratio"] > 0.5


def test_more_modes_are_controlled_as_the_loop_gets_faster(designs):
    n = [designs[r].meta["control_modes"] for r in (5000, 10000, 20000)]
    assert n == sorted(n) and n[-1] > n[0]


def test_one_interval_scan_for_study_and_runtime(designs):
    """Both scans draw their candidates from stability.interval_steps_candidates (14 for the
    study, 12 for the runtime, the one stated difference)."""
    s = offline.setup(rigmod.load("steel-cantilever"))
    _, scan = stability.choose_interval(s.plant, s.law, s.dt)
    want = stability.interval_steps_candidates(len(s.law.windows), s.plant.omega[0], s.dt, stability.STUDY_CANDIDATES)
    np.testing.assert_allclose([iv for iv, _ in scan], want * s.dt, rtol=1e-12)
    d = next(d for d in designs.values() if d.n_windows > 1)
    want = stability.interval_steps_candidates(d.n_windows, 2 * np.pi * d.meta["frequencies_hz"][0], d.dt,
                                               stability.RUNTIME_CANDIDATES)
    assert sorted(int(k) for k in d.meta["interval_scan"]) == want.tolist()
    assert d.interval_steps in want
