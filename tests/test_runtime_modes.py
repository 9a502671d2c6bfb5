"""Issue 16: the runtime design damps every mode below the Nyquist frequency that a delay-robust
law can damp, and reports every mode's closed-loop decay rate, checked here against simulations
of the loop's own arithmetic on the emulator's exact stepper."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import MISMATCH

from controller.method import gains, runtime_design as rd

from controller.runtime import loop as runtime
from firmware_protocol.messages import Sample
from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.model.rig import EmulatorConfig
from plant_emulator.model.sensors import output_matrix



#: The delay-robust law is opt-in ([observer] gains = "robust"; the default is "robust-model", which
#: holds on a plant unlike its model: plant_emulator/model/rig.py ObserverConfig).
BUILTIN = rigmod.builtin_text("steel-cantilever")
ROBUST = '\n[observer]\ngains = "robust"\n'


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    p = tmp_path_factory.mktemp("robust") / "steel-cantilever-robust.toml"
    p.write_text(BUILTIN + ROBUST)
    return rigmod.load(p)


@pytest.fixture(scope="module")
def designs(rig):
    return {rate: rd.build(rig, rate) for rate in (5000, 10000, 20000)}


def test_half_plane_limit_of_delay_robust_gains():
    """One feedback damps a mode for every delay 0..L samples only below f_s / (2 L) (the phases
    0, theta, .., L theta must fit in a half plane): at 5 kHz with L = 2, 978 Hz (below 1250 Hz)
    gets a positive worst-case rate, 1508 Hz and 1933 Hz (above) none worth the name; with L = 1
    the limit is the Nyquist frequency and both become dampable."""
    w = 2 * np.pi * np.array([977.7, 1508.2, 1932.8])
    _, _, worst2 = gains.robust_feedback_rows(w, 50.0, 2e-4, late_samples=2)
    assert worst2[0] > rd.MIN_ROBUST_DAMPING * w[0]
    # Above the limit the best is the smallest gain tried, within 1e-4 of w of neutral.
    assert np.all(worst2[1:] < 1e-4 * w[1:])
    _, _, worst1 = gains.robust_feedback_rows(w, 50.0, 2e-4, late_samples=1)
    assert np.all(worst1 > rd.MIN_ROBUST_DAMPING * w)


def test_robust_gains_never_worse_than_the_lqr_and_bounded_by_it():
    w, dt = 2 * np.pi * np.array([137.7, 569.8, 977.7]), 2e-4
    kp, kv, worst = gains.robust_feedback_rows(w, 50.0, dt)
    kpL, kvL = gains.discrete_feedback_rows(w, 50.0, dt)
    for i in range(3):
        lqr = gains.worst_decay_rate(w[i], dt, kpL[i], kvL[i], 2)[0]
        assert worst[i] >= lqr - 1e-9
        assert gains.worst_decay_rate(w[i], dt, kp[i], kv[i], 2)[0] == pytest.approx(worst[i], rel=1e-12)
        # The effort bound: |(kp / w, kv)| no larger than the LQR's (1e-9: rounding of the grid).
        assert np.hypot(kp[i] / w[i], kv[i]) <= np.hypot(kpL[i] / w[i], kvL[i]) * (1 + 1e-9)


@pytest.mark.parametrize("rate,late,controlled", [(5000, 3, 2), (10000, 3, 4), (20000, 3, 5),
                                                  (5000, 2, 3), (10000, 2, 4), (20000, 2, 6)])
def test_every_dampable_mode_below_nyquist_is_controlled(rig, designs, tmp_path, rate, late, controlled):
    """The modes below f_s / (2 late_samples) that the delay-robust gains damp: with the default three
    late samples 2 / 4 / 5 of the cantilever's 6 at 5 / 10 / 20 kHz (limits 833, 1667, 3333 Hz),
    with two 3 / 4 / 6 (1250, 2500, 5000 Hz); every controlled one decays in every timing."""
    if late == 3:
        d = designs[rate]
    else:
        p = tmp_path / "late.toml"
        p.write_text(rigmod.builtin_text("steel-cantilever")
                     + f"\n[observer]\ngains = \"robust\"\nlate_samples = {late}\n")
        d = rd.build(rigmod.load(p), rate)
    modes = d.meta["modes"]
    roles = [m["role"] for m in modes]
    assert roles == ["controlled"] * controlled + ["observed only"] * (6 - controlled)
    assert [m["above_nyquist"] for m in modes] == [m["frequency_hz"] >= rate / 2 for m in modes]
    assert not any(m["above_nyquist"] for m in modes[:controlled])
    for m in modes[:controlled]:  # damped on time and with one or two late setpoints
        assert min(m["decay_rate_per_s"], *m["late_decay_rates_per_s"]) > 0, m
    st = d.meta["stability"]["design"]
    assert st["stable"] and st["robust_to_late_setpoints"] and st["robust_to_two_late_setpoints"]


def _loop(design, rig, x0_plant, xhat0, steps, v0=None):
    """The runtime controller's update on the exact stepper of the design model (no noise, no
    clamp); plant modal energy per mode [(m/s)^2 per kg] after each step."""
    truth = truthmod.build(rig, EmulatorConfig())
    n = truth.n_modes
    st = truthmod.Stepper(truth, design.dt, C=output_matrix(truth, rig.sensors))
    st.set_state(x0_plant[:n], x0_plant[n:])
    ctl = runtime.Controller(design, link=None)
    ctl.x = xhat0.copy()
    ctl._z[:design.n_states] = xhat0
    if v0 is not None:  # the command sent after the last sample, held over the next step
        ctl.v_held = list(v0)
    E = np.empty((steps, n))
    # The update after sample k commands the window of step k + 1: start where that is the first
    # step of a cycle, as the cycle map does.
    k0 = design.n_windows * design.interval_steps - 1
    for k in range(k0, k0 + steps):
        v = ctl.update(Sample(k & 0xFFFF, k * 200, tuple(st.outputs)))
        st.set_inputs(ctl.v_held)
        st.step()
        ctl.v_held = list(v)
        E[k - k0] = truth.omega**2 * st.q**2 + st.qd**2
    return E


@pytest.mark.parametrize("rate", [5000, 10000])
def test_reported_decay_rates_match_a_simulated_free_decay(rig, designs, rate):
    """For each controlled mode, the loop started on the real part of the eigenvector the report
    took its rate from (an invariant plane of the loop), run through the runtime's update and the emulator's exact stepper: the
    energy of that mode decays at twice the reported rate, and the mode holds most of it. The
    tolerance: over 40 cycles the energy of a 2-D invariant subspace in a non-orthogonal basis
    oscillates by at most its condition number, a log error we bound by fitting the slope by
    least squares over every cycle (5 %). The plant is undamped, so all of the decay is the loop's."""
    d = designs[rate]
    truth = truthmod.build(rig, EmulatorConfig())
    Ap, Bp, Cp = rd.plant_matrices(truth, d.dt, rig.sensors)
    P = rd.cycle_map(Ap, Bp, Cp, d)
    T = rd.cycle_seconds(d)
    lam, V = np.linalg.eig(P)
    rates = -np.log(np.abs(lam)) / T
    n = truth.n_modes
    steps_per_cycle = round(T / d.dt)
    for m in d.meta["modes"]:
        if m["role"] != "controlled":
            continue
        i = m["mode"] - 1
        E = truth.omega[:, None] ** 2 * np.abs(V[:n]) ** 2 + np.abs(V[n:2 * n]) ** 2
        cand = np.where(np.isclose(rates, m["decay_rate_per_s"], rtol=1e-9, atol=1e-9))[0]
        assert len(cand), m
        cand = cand[np.argsort(-E[i, cand])]
        v = V[:, cand[0]]
        v = (v / v[np.argmax(np.abs(v))]).real  # the real part spans the pair's invariant plane
        cycles = max(40, int(np.ceil(8.0 / (m["decay_rate_per_s"] * T))))  # 8 e-folds at least
        steps = cycles * steps_per_cycle
        Es = _loop(d, rig, v[:2 * n], v[2 * n:2 * n + d.n_states], steps, v[2 * n + d.n_states:])
        at = Es[steps_per_cycle - 1::steps_per_cycle]
        t = T * np.arange(1, len(at) + 1)
        slope = np.polyfit(t, np.log(at[:, i]), 1)[0]
        assert -slope / 2 == pytest.approx(m["decay_rate_per_s"], rel=0.05), m
        # The mode takes part in that motion (the rest is the forced response of the modes its
        # window's command spills into).
        assert at[0, i] / at[0].sum() > 0.05, (m, at[0])


def test_observed_only_modes_are_untouched_on_the_design_model(rig, designs):
    """Spillover into a mode the law never controls cannot move it on the design model: the
    observer models it, the law has no gain on it, so the loop is block triangular. A mode 4 or
    6 motion alone (observer knowing it) keeps its energy to 1e-9 and nothing else moves, through
    the runtime's own arithmetic; the report gives those modes their open-loop rate (0)."""
    d = designs[5000]
    n = 6
    for i in (3, 5):
        x0 = np.zeros(2 * n)
        x0[i] = 1e-6
        xh = np.zeros(d.n_states)
        xh[i] = 1e-6
        E = _loop(d, rig, x0, xh, 3000)
        assert np.allclose(E[:, i], E[0, i], rtol=1e-9)
        assert np.delete(E, i, axis=1).max() < 1e-18 * E[0, i]
        assert d.meta["modes"][i]["decay_rate_per_s"] == pytest.approx(0.0, abs=1e-6)


def test_decay_rate_without_control_is_the_open_loop_rate(rig):
    """The rate report on a damped plant with the law switched off (K = 0) is zeta w per mode."""
    import dataclasses

    d = rd.build(rig, 5000, check_truth=False)
    off = dataclasses.replace(d, K=np.zeros_like(d.K))
    truth = truthmod.build(rig, EmulatorConfig(damping=(0.01,)))
    Ap, Bp, Cp = rd.plant_matrices(truth, d.dt, rig.sensors)
    np.testing.assert_allclose(rd.mode_decay_rates(Ap, Bp, Cp, off, truth.omega), truth.zeta * truth.omega, rtol=1e-6)


def test_mismatched_plant_stays_stable_and_spillover_above_nyquist_is_bounded(tmp_path):
    """The mismatched plant of issue 16 (fine consistent mesh, damping, stiffness -10 %, mass
    +5 %): the design only keeps modes whose loop on that plant decays, and every truth mode above
    the Nyquist frequency keeps at least 40 % of its open-loop decay rate with control on, on time
    and with one or two late setpoints (the stated spillover bound, reported by the design;
    measured 0.83, 0.48 and 0.91 at 5, 10 and 20 kHz, the 10 kHz one on the 11 kHz mode with one
    late setpoint). Modes dying by more than 1e-6 a cycle on their own are not resolved."""
    p = tmp_path / "mis.toml"
    p.write_text(rigmod.builtin_text("steel-cantilever") + MISMATCH + ROBUST)
    for rate in (5000, 10000, 20000):
        d = rd.build(rigmod.load(p), rate, check_truth=True)  # the [emulator] truth only when asked (issue 11)
        t = d.meta["stability"]["truth"]
        assert t["stable"], (rate, t)
        assert t["above_nyquist_min_rate_ratio"] > 0.4, (rate, t)
        rows = d.meta["truth_modes"]
        assert len(rows) == t["modes"]
        # The truth's first mode (150 Hz against the design's 138 Hz) decays 5x faster or more.
        assert rows[0]["decay_rate_per_s"] > 5 * rows[0]["open_loop_decay_rate_per_s"], rate


def test_bad_late_samples_is_one_clear_line(tmp_path, cli):
    p = tmp_path / "late.toml"
    p.write_text(rigmod.builtin_text("steel-cantilever")
                 + "\n[observer]\nlate_samples = 5\n")
    proc = cli("design", str(p), "-o", str(tmp_path / "d.npz"))
    assert proc.returncode == 2 and "observer.late_samples" in proc.stderr and "Traceback" not in proc.stderr


def test_design_json_lists_every_mode(tmp_path, cli):
    import json

    proc = cli("design", "steel-cantilever", "-o", str(tmp_path / "d.npz"), "--json", check=True)
    out = json.loads(proc.stdout)
    assert [m["mode"] for m in out["modes"]] == [1, 2, 3, 4, 5, 6]
    for m in out["modes"]:
        assert {"frequency_hz", "role", "decay_rate_per_s", "late_decay_rates_per_s", "open_loop_decay_rate_per_s"} <= set(m)
    assert out["cycle_radius"] == out["stability"]["design"]["radius"]


def _every(design, rig, cadence, steps):
    """The runtime's update on the exact stepper when the controller runs only every
    ``cadence``-th cycle: the samples of the missed cycles are taken at the next one (the runtime's
    pending list), one command is sent, the amplifier holds it. Energy of each mode per step."""
    truth = truthmod.build(rig, EmulatorConfig())
    st = truthmod.Stepper(truth, design.dt, C=output_matrix(truth, rig.sensors))
    st.set_state(np.array([1e-6, 3e-7, 1e-7, 5e-8, 2e-8, 1e-8]), np.zeros(6))
    ctl = runtime.Controller(design, link=None)
    held, sent, pending, E = [0.0] * design.n_outputs, None, [], []
    for k in range(steps):
        if sent is not None:
            held, sent = sent, None
        pending.append(Sample(k & 0xFFFF, k * 200, tuple(st.outputs)))
        if k % cadence == cadence - 1:
            for s in pending:
                v = ctl.update(s)
            pending = []
            sent = list(v)
        st.set_inputs(held)
        st.step()
        if sent is not None:
            ctl.v_held = list(sent)
        E.append(truth.omega**2 * st.q**2 + st.qd**2)
    return np.array(E)


def test_design_decays_when_the_controller_misses_cycles(rig, designs):
    """A loaded host makes the controller miss cycles (50-65 % seen on this machine). The design
    checks every other and one in three cycles (MISSED_CADENCES) besides late setpoints; through
    the runtime's own update and the exact stepper, the controlled modes' energy at 5 kHz falls by
    100x in 0.6 s at each cadence (the slowest controlled mode, 7.8 /s on time, gives 1e-4 alone;
    measured 7e-5, 2e-4, 3e-22). With a one-step interval (what the scan picked before the cadences
    were checked) a cadence equal to the number of windows (every other cycle with the default two
    windows, one in three with three) leaves every command to one window: no decay of the others."""
    d = designs[5000]
    n = d.meta["control_modes"]
    for cadence in (1, 2, 3):
        E = _every(d, rig, cadence, 3000)
        assert E[-1, :n].sum() < 1e-2 * E[0, :n].sum(), cadence
    one_step = rd.build(rig, 5000, interval_steps=1)
    assert one_step.n_windows >= 2
    E = _every(one_step, rig, one_step.n_windows, 3000)
    assert E[-1, :n].sum() > 0.1 * E[0, :n].sum()


def test_default_design_bounds_spillover_on_the_mismatched_plant(tmp_path):
    """The default (model-robust) design on the issue-16 mismatched plant: the truth loop decays and
    every truth mode above the Nyquist frequency, up to four loop rates, keeps at least half of its
    open-loop decay rate on time and one or two late (measured 0.99 / 0.97 / 0.77 at 5 / 10 / 20
    kHz; before the ratio was limited to four loop rates a 1.1 MHz mode's crowded eigenvalues read
    0.014 at 5 kHz). Its first mode decays at least 5x faster than open loop."""
    p = tmp_path / "mis.toml"
    p.write_text(rigmod.builtin_text("steel-cantilever") + MISMATCH)
    for rate in (5000, 10000, 20000):
        d = rd.build(rigmod.load(p), rate, check_truth=True)
        t = d.meta["stability"]["truth"]
        assert t["stable"] and t["above_nyquist_min_rate_ratio"] > 0.5, (rate, t)
        assert d.meta["truth_modes"][0]["decay_rate_per_s"] > 5 * d.meta["truth_modes"][0]["open_loop_decay_rate_per_s"]
