"""MIMSC design and offline simulation against references (issue 4)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings, strategies as st, HealthCheck

from controller.method import gains, indices, laws, offline, placement, stability
from controller.method.simulation import Load, Member, simulate, control_step
from plant_emulator.model import beam as bm, modal, rig as rigmod
from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh
from plant_emulator.model.materials import PZT, STEEL, ALUMINIUM, G1278, KYNAR

W, T, L = 0.0125, 0.0021, 0.15


@pytest.mark.parametrize("w", [50.0, 865.0, 6000.0, 24000.0])
@pytest.mark.parametrize("R", [1.0, 20.0, 50.0, 200.0])
def test_gains_are_the_riccati_solution(w, R):
    g1, g2 = gains.modal_gains(np.array([w]), R)
    A = np.array([[0.0, w], [-w, 0.0]])  # state [w u, u']
    P = scipy.linalg.solve_continuous_are(A, np.array([[0.0], [1.0]]), w**2 * np.eye(2), np.array([[R]]))
    assert g1[0] == pytest.approx(P[0, 1], rel=1e-9)
    assert g2[0] == pytest.approx(P[1, 1], rel=1e-9)
    # And the printed closed form of eq. (22).
    assert g1[0] == pytest.approx(-w * R + np.sqrt((w * R) ** 2 + w**2 * R), rel=1e-9)


def two_mode_plant():
    """Clamped at both ends, y held at nodes 2 and 3: two free rotations, two actuators (m = n)."""
    spec = bm.BeamSpec(W, (bm.Segment(L, T, STEEL, 3),),
                       (bm.Support(1), bm.Support(4), bm.Support(2, ("y",)), bm.Support(3, ("y",))),
                       (bm.Actuator(1, PZT, 0.001), bm.Actuator(3, PZT, 0.001)), "consistent")
    return modal.analyse(bm.build(spec))


def test_full_control_decouples_to_the_predicted_poles():
    p = two_mode_plant()
    assert p.n_modes == 2
    law = laws.design("mimsc", p.omega, p.B, 20.0, 1e-3)
    assert len(law.windows) == 1
    A = modal_state_matrix(p.omega) - modal_input_matrix(p.B) @ law.windows[0].K
    got = np.sort_complex(np.linalg.eigvals(A))
    want = np.sort_complex(gains.closed_loop_poles(p.omega, 20.0).ravel())
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_sampled_closed_loop_damping_matches_prediction():
    """At a control step of 1/2000 of the fastest period, the sampled loop's damping ratios are
    within 1 % of the continuous prediction (the hold adds a lag of about w dt / 2 = 0.16 %)."""
    p = two_mode_plant()
    R = 20.0
    law = laws.design("mimsc", p.omega, p.B, R, 1.0)
    dt = 2 * np.pi / p.omega.max() / 2000
    Ad, Bd = zoh(modal_state_matrix(p.omega), modal_input_matrix(p.B), dt)
    s = np.log(np.linalg.eigvals(Ad - Bd @ law.windows[0].K)) / dt
    s = s[np.imag(s) > 0]
    s = s[np.argsort(np.abs(s))]
    zeta = -np.real(s) / np.abs(s)
    np.testing.assert_allclose(zeta, gains.damping_ratio(p.omega, R), rtol=1e-2)


def test_undamped_free_response_conserves_the_pulse_energy():
    r = rigmod.load("steel-cantilever")
    p = modal.analyse(bm.build(r.beam))
    dt, tau, F0 = 2.7e-5, 1e-3, 0.1
    res = simulate([Member(p, None, Load("impulse", 4, F0, tau))], dt, 0.05)[0]
    E = 0.5 * np.sum(res.U_dot**2, axis=1) + 0.5 * np.sum((res.U * p.omega) ** 2, axis=1)
    after = res.t > tau + dt
    assert np.ptp(E[after]) <= 1e-9 * E[after].mean()
    # Reference: each mode driven by modal force q = phi_tip F0 for tau from rest ends with
    # energy q^2 / w^2 (1 - cos w tau).
    q = p.phi_full[bm.dof_index(4, "y")] * F0
    exact = np.sum(q**2 / p.omega**2 * (1 - np.cos(p.omega * tau)))
    assert E[after].mean() == pytest.approx(exact, rel=1e-9)


def test_spillover_zero_only_when_all_modes_are_controlled():
    p = two_mode_plant()
    law = laws.design("mimsc", p.omega, p.B, 50.0, 1e-3)
    np.testing.assert_allclose(law.spillover(0), np.eye(2), atol=1e-12)  # f = f_C exactly, f_R empty
    r = rigmod.load("steel-cantilever-two")
    q = modal.analyse(bm.build(r.beam))
    law = laws.design("mimsc", q.omega, q.B, 50.0, 1e-3)
    assert len(law.windows) == 5  # modes (1,2), (2,3), ..., (5,6)
    for k, w in enumerate(law.windows):
        S = law.spillover(k)
        ctrl = list(w.modes)
        res = [i for i in range(6) if i not in ctrl]
        np.testing.assert_allclose(S[ctrl], np.eye(2), atol=1e-9)
        assert np.min(np.abs(S[res]).max(axis=1)) > 1e-3  # every residual mode is driven
    # IMSC: one window, modes 1..m.
    imsc = laws.design("imsc", q.omega, q.B, 50.0, 1e-3)
    assert [w.modes for w in imsc.windows] == [(0, 1)]


def test_singular_window_is_reported_not_inverted():
    # Clamped-clamped beam with the actuator on the middle element: the structure is symmetric,
    # so the antisymmetric modes 2 and 4 turn both ends of that element equally and its couple
    # cannot touch them (B = theta_2 - theta_3 = 0).
    spec = bm.BeamSpec(W, (bm.Segment(L, T, STEEL, 3),), (bm.Support(1), bm.Support(4)),
                       (bm.Actuator(2, PZT, 0.001),), "consistent")
    p = modal.analyse(bm.build(spec))
    with pytest.raises(laws.DesignError, match="mode\\(s\\) 2 has a singular B_CC"):
        laws.design("mimsc", p.omega, p.B, 50.0, 1e-3)
    law = laws.design("mimsc", p.omega, p.B, 50.0, 1e-3, skip_singular=True)
    assert [w.modes for w in law.windows] == [(0,), (2,)]
    assert [s[0] for s in law.skipped] == [(1,), (3,)]


def test_time_sharing_cycles_through_windows():
    r = offline.with_control(rigmod.load("steel-cantilever"), time_sharing_interval=10 * 2.568917116606686e-05)
    s = offline.setup(r)
    assert [w.modes for w in s.law.windows] == [(i,) for i in range(6)]
    assert s.law.interval == pytest.approx(10 * s.dt, rel=1e-6)
    sched = s.law.window_schedule(130, s.dt)
    np.testing.assert_array_equal(sched[:60], np.repeat(np.arange(6), 10))
    np.testing.assert_array_equal(sched[60:70], 0)


def test_auto_interval_picks_the_fastest_decaying_stable_cycle():
    s = offline.setup(rigmod.load("steel-cantilever"))
    law, scan = stability.choose_interval(s.plant, s.law, s.dt)
    rates = {iv: st.decay_rate for iv, st in scan}
    assert law.interval == max(rates, key=rates.get)
    assert stability.check(s.plant, law, s.dt).stable
    # The reason for scanning: a fixed interval of ten steps is unstable on a thin actuator.
    thin = offline.with_actuators(rigmod.load("steel-cantilever"), [1], thickness=0.525e-3)
    auto = offline.setup(thin)
    assert stability.check(auto.plant, auto.law, auto.dt).stable
    fixed = offline.setup(offline.with_control(thin, time_sharing_interval=10 * auto.dt))
    assert not stability.check(fixed.plant, fixed.law, fixed.dt).stable


def test_cycle_radius_predicts_simulated_growth():
    """The linear cycle map (products of per-step matrices) against the batched simulation
    (einsum stepping): with the clamp out of the way, the modal energy of an unstable design grows
    by radius^2 per cycle."""
    r = offline.with_control(rigmod.load("steel-cantilever"), weighting=1.0, time_sharing_interval=10 * 2.568917116606686e-05)
    s = offline.setup(r)
    st = stability.check(s.plant, s.law, s.dt)
    assert st.radius > 1.5
    res = simulate([Member(s.plant, s.law, s.load, 0.0, np.full(1, np.inf))], s.dt, 40 * st.cycle_s)[0]
    E = 0.5 * np.sum(res.U_dot**2, axis=1) + 0.5 * np.sum((res.U * s.plant.omega) ** 2, axis=1)
    k1, k2 = 20 * st.steps, 39 * st.steps  # whole cycles, long after the pulse
    growth = (E[k2] / E[k1]) ** (1 / (2 * 19))
    assert growth == pytest.approx(st.radius, rel=0.02)


def test_eq_29_step():
    assert control_step(2 * np.pi * 1000.0) == pytest.approx(1e-4)


def test_control_damps_the_paper_cantilever():
    s = offline.setup(rigmod.load("steel-cantilever"))
    u, c = offline.run_pair(s)
    su, sc = indices.summary(u), indices.summary(c)
    assert sc["U_d"] < 0.5 * su["U_d"]
    assert su["U_c"] == 0.0 and sc["U_c"] > 0
    # Late-time tip amplitude. One actuator shared over six windows gives mode 1 about a sixth
    # of its full-time damping ratio 1/sqrt(2R) = 0.1, so after 0.08 s its amplitude falls to
    # about exp(-0.1 / 6 * w1 * 0.08) = 0.31 of the uncontrolled one; assert below 0.45.
    tip = list(s.plant.beam.free).index(bm.dof_index(4, "y"))
    late = c.t > 0.08
    zeta_eff = gains.damping_ratio(s.plant.omega[:1], 50.0)[0] / len(s.law.windows)
    predicted = np.exp(-zeta_eff * s.plant.omega[0] * 0.08)
    assert 0.25 < predicted < 0.35
    assert np.max(np.abs(c.delta[late, tip])) < 0.45 * np.max(np.abs(u.delta[late, tip]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    t1=st.floats(2e-4, 8e-3),
    mat=st.sampled_from([PZT, G1278, KYNAR]),
    host=st.sampled_from([STEEL, ALUMINIUM]),
    element=st.integers(1, 3),
    R=st.floats(1e-4, 200.0),
    amp=st.floats(0.01, 1000.0),
    law=st.sampled_from(["mimsc", "imsc", "pinv"]),
)
def test_clamp_is_never_exceeded(t1, mat, host, element, R, amp, law):
    """Random rigs, weightings and load sizes (so random states), including absurdly aggressive
    ones: the applied voltage never leaves the actuator's clamp."""
    spec = bm.BeamSpec(W, (bm.Segment(L, T, host, 3),), (bm.Support(1),), (bm.Actuator(element, mat, t1),), "lumped")
    model = bm.build(spec)
    p = modal.analyse(model)
    try:
        lw = laws.design(law, p.omega, p.B, R, 2 * np.pi / p.omega.max())
    except laws.DesignError:
        return
    res = simulate([Member(p, lw, Load("impulse", 4, amp, 1e-3))], control_step(p.omega.max()), 0.01)[0]
    lim = model.material_clamp[0]
    assert np.max(np.abs(res.v)) <= lim * (1 + 1e-12)
    assert np.max(np.abs(res.F)) <= lim * model.moment_per_volt[0] * (1 + 1e-12)


@pytest.mark.parametrize("name,m", [("steel-cantilever", 1), ("steel-cantilever-two", 2), ("overhung-steel", 2)])
def test_univariate_finds_the_exhaustive_optimum(name, m):
    r = rigmod.load(name)
    ev = placement.Evaluator(r, m)
    uni = placement.univariate(r, m, evaluator=ev)
    ex = placement.exhaustive(r, m, evaluator=ev)
    assert uni.elements == ex.elements
    assert uni.J == ex.J


def test_univariate_from_a_bad_start_on_a_finer_beam():
    r = rigmod.load("steel-cantilever")
    r = offline.with_control(r, modes=4, horizon=0.03)
    from dataclasses import replace
    r = replace(r, beam=replace(r.beam, segments=(replace(r.beam.segments[0], elements=8),)))
    ev = placement.Evaluator(r, 2)
    uni = placement.univariate(r, 2, start=(7, 8), evaluator=ev)
    ex = placement.exhaustive(r, 2, evaluator=ev)
    assert uni.J >= ex.J * (1 - 1e-12)  # a single start may stop at a local optimum, never below
    multi = placement.univariate(r, 2, evaluator=ev)  # the default starts
    assert multi.starts == 3 and multi.elements == ex.elements and multi.J == ex.J


def test_simulate_cli_json(cli, tmp_path):
    import json

    png = tmp_path / "h.png"
    proc = cli("simulate", "steel-cantilever", "--json", "--plot", str(png), check=True)
    d = json.loads(proc.stdout)
    for k in ("U_d", "U_c", "U_E", "peak_displacement_m", "peak_voltage_v", "clamped_samples", "frequencies_hz"):
        assert k in d
    assert len(d["peak_voltage_v"]) == 1 and d["peak_voltage_v"][0] <= d["voltage_clamp_v"][0]
    assert d["U_d"] < d["uncontrolled"]["U_d"]
    assert png.stat().st_size > 10_000


def test_simulate_cli_reports_singular_design(cli, tmp_path):
    p = tmp_path / "sym.toml"
    p.write_text("""
[beam]
width = 0.0125
[[beam.segment]]
length = 0.15
thickness = 0.0021
material = "steel"
elements = 3
[[support]]
node = 1
[[support]]
node = 4
[[actuator]]
element = 2
material = "PZT"
thickness = 0.001
[excitation]
node = 2
""")
    proc = cli("simulate", str(p))
    assert proc.returncode == 2 and "singular B_CC" in proc.stderr and "Traceback" not in proc.stderr
    proc = cli("simulate", str(p), "--skip-singular", "--json", check=True)
    assert json_load(proc.stdout)["skipped_windows"] == [[2], [4]]


def json_load(s):
    import json

    return json.loads(s)


def test_place_cli_json(cli):
    d = json_load(cli("place", "steel-cantilever", "--actuators", "2", "--json", "--exhaustive", check=True).stdout)
    assert d["elements"] == d["exhaustive"]["elements"]
    assert len(d["elements"]) == 2
    assert d["J"] > 0 and d["evaluations"] >= 3


def test_study_tables_follow_the_papers_location_trend(tmp_path):
    """Table 4's trend (element 1 best on all three indices, then 3 or 2) holds in our model;
    the figures are off in this test (the study command draws them)."""
    from controller.method import study

    st = study.Study(None, figures=False)
    t = st.location(False)
    for reading in ("paper reading", "piezohil"):
        rows = [r for r in t.rows if r["reading"] == reading]
        Uc = [r["U_c"] for r in rows]
        UE = [r["U_E"] for r in rows]
        assert Uc[0] < Uc[1] < Uc[2] and UE[0] < UE[1] < UE[2]
        assert rows[0]["U_d"] == min(r["U_d"] for r in rows)
    md = t.markdown()
    assert "printed U_c" in md and "| 10.34 |" in md
