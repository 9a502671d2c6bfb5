"""``simulate DESIGN.npz`` (controller.method.runtime_sim) against independent references: the closed-loop
matrices of controller.method.runtime_design (plant + observer + law + one-sample delay, clamp inactive)
and a step-by-step run of the runtime's own Controller.update and clamp on the emulator's exact
stepper (clamp active); and the command's mode roles and warnings."""
from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest

from controller.method import design_checks, runtime_design as rd, runtime_sim

from controller.runtime import loop as runtime
from controller.runtime.design_file import RuntimeDesign
from firmware_protocol.messages import Sample
from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.model.sensors import output_matrix

BASE = (resources.files("plant_emulator") / "rigs" / "steel-cantilever.toml").read_text("utf-8")
# A truth model that is not the design model: finer mesh, damping, a stiffness error.
TRUTH = '\n[emulator]\nrefine = 2\ndamping = 0.01\nstiffness_error = 0.03\n'


def _design(tmp_path, extra: str = "", name: str = "rig"):
    p = tmp_path / f"{name}.toml"
    p.write_text(BASE + TRUTH + extra)
    rig = rigmod.load(p)
    d = rd.build(rig)
    f = d.save(tmp_path / f"{name}.npz")
    return RuntimeDesign.load(f), rig, f


def test_runtime_sim_matches_the_closed_loop_matrices(tmp_path):
    d, rig, _ = _design(tmp_path)
    plant = runtime_sim.Plant(d, runtime_sim.rig_of(d))  # the rig recorded in the file
    assert plant.truth.n_modes == 12  # refine = 2: the truth is not the 6-mode design model
    n = plant.truth.n_modes
    q0 = np.zeros(n)
    q0[[0, 2, 5]] = [2e-6, 5e-7, 1e-7]  # small: the clamp (4200 V) never acts
    N = 600
    run = runtime_sim.simulate(d, plant, N * d.dt, excitation=False, q0=q0)
    assert run.clamped.sum() == 0
    Ap, Bp, Cp = rd.plant_matrices(plant.truth, d.dt, rig.sensors)
    maps = [rd.closed_loop_step(Ap, Bp, Cp, d, w) for w in range(d.n_windows)]
    S, m = d.n_states, d.n_outputs
    z = np.concatenate([q0, np.zeros(n), np.zeros(S), np.zeros(m)])
    q_ref, v_ref = np.empty((N, n)), np.empty((N, m))
    for k in range(N):
        q_ref[k], v_ref[k] = z[:n], z[2 * n + S:]
        z = maps[d.window_at(k + 1)] @ z  # the command computed after sample k is for step k + 1
    # Both sides are exact discretisations (closed form per mode vs matrix exponential): they
    # differ by rounding only. 1e-9 of the peak is far below any timing error (one sample of
    # delay changes the voltage by ~w dt ~ 0.2 of itself).
    assert np.max(np.abs(run.q - q_ref)) <= 1e-9 * np.max(np.abs(q_ref))
    assert np.max(np.abs(run.v - v_ref)) <= 1e-9 * np.max(np.abs(v_ref))
    assert np.max(np.abs(v_ref)) > 1.0  # the loop really acts


def test_runtime_sim_clamps_as_the_runtime_does(tmp_path):
    """Clamp active (a 3 V cap): the runtime's Controller.update + runtime.clamp on the emulator's
    exact Stepper give the same voltages, step for step, and never more than the clamp."""
    d, rig, _ = _design(tmp_path, "\n[limits]\nvoltage = 3.0\n", "capped")
    assert np.all(d.clamp == 3.0)
    plant = runtime_sim.Plant(d, rig)
    n = plant.truth.n_modes
    q0 = np.zeros(n)
    q0[0] = 5e-5
    N = 500
    run = runtime_sim.simulate(d, plant, N * d.dt, excitation=False, q0=q0)

    truth = truthmod.build(rig)
    st = truthmod.Stepper(truth, d.dt, C=output_matrix(truth, rig.sensors))
    st.set_state(q0, np.zeros(n))
    ctl = runtime.Controller(d, None)
    held, v_ref, clamped, run_len, longest = [0.0] * d.n_outputs, [], 0, 0, 0
    for k in range(N):
        v_ref.append(held)
        cmd = ctl.update(Sample(k, 0, tuple(st.outputs)))
        vc, over = runtime.clamp(cmd, d.clamp)
        clamped += over
        run_len = run_len + 1 if over else 0
        longest = max(longest, run_len)
        st.set_inputs(held)
        st.step()
        ctl.v_held = held = vc
    v_ref = np.array(v_ref)
    assert clamped > 50  # the cap really acts
    assert int(np.sum(np.any(run.v_cmd != np.clip(run.v_cmd, -3, 3), axis=1))) == clamped
    assert np.max(np.abs(run.v)) <= 3.0
    assert np.max(np.abs(run.v - v_ref)) <= 1e-9 * 3.0
    assert runtime_sim.summary(run, plant)["longest_clamped_run_s"] == pytest.approx(longest * d.dt)


def test_mode_roles_and_nyquist_warning(tmp_path):
    d, rig, _ = _design(tmp_path)
    plant = runtime_sim.Plant(d, rig)
    roles = design_checks.mode_roles(d, plant.frequencies_hz)
    ctl = [r["mode"] for r in roles if r["role"] == "controlled"]
    assert ctl == [w for win in d.meta["windows"] for w in win][: len(ctl)] and ctl
    n_o = d.A.shape[0] // 2
    assert all(r["role"] == "neither" for r in roles[n_o:])  # truth modes the observer does not model
    nyq = [r["mode"] for r in roles if r["above_nyquist"]]
    assert nyq == [r["mode"] for r in roles if r["frequency_hz"] > 2500.0] and nyq
    text = "\n".join(design_checks.warnings_for(d, plant.frequencies_hz))
    for k in nyq[:4]:
        assert f"{k} (" in text
    assert "above the loop's Nyquist frequency (2500 Hz at 5000 Hz)" in text


NODE_LINE = '''
[rig]
name = "clamped-clamped-midspan"
[beam]
width = 0.0125
mass_matrix = "lumped"
[[beam.segment]]
length = 0.2
thickness = 0.0021
material = "steel"
elements = 4
[[support]]
node = 1
[[support]]
node = 5
[[actuator]]
element = 1
material = "PZT"
thickness = 0.0021
[[actuator]]
element = 4
material = "PZT"
thickness = 0.0021
[[sensor]]
kind = "displacement"
node = 3
full_scale = 1e-3
resolution = 3e-8
noise = 5e-8
[excitation]
kind = "impulse"
node = 2
[control]
rate = 20000.0
'''


def test_sensor_on_a_node_line_is_reported_by_design_and_simulate(tmp_path, cli):
    """A symmetric clamped-clamped beam with its only sensor at midspan: the antisymmetric modes
    (2 and 4 at least) have a node there, so the observer cannot move their poles. Without
    --skip-singular the design refuses (a window is singular) when the law controls the modes
    whose windows are singular (the "discrete" gains' choice: every mode with eight samples a
    period); the default model-robust choice (issue 16) may stop below them, and then its windows
    are regular. With --skip-singular, both commands warn."""
    p = tmp_path / "cc.toml"
    p.write_text(NODE_LINE + '\n[observer]\ngains = "discrete"\n')
    out = tmp_path / "cc.npz"
    r = cli("design", str(p), "-o", str(out))
    assert r.returncode == 2 and "singular" in r.stderr and "Traceback" not in r.stderr
    p.write_text(NODE_LINE)
    r = cli("design", str(p), "-o", str(out), "--json")
    assert (r.returncode == 2 and "singular" in r.stderr) or (
        r.returncode == 0 and max(json.loads(r.stdout)["window_condition"]) < 1e6), r.stderr
    assert "Traceback" not in r.stderr
    r = cli("design", str(p), "-o", str(out), "--skip-singular", "--json", check=True)
    meta = json.loads(r.stdout)
    # Either the singular window is left out of the cycle (and said so), or the delay-robust mode
    # choice (issue 16) settled on fewer modes whose windows are all regular.
    assert ("left out of the cycle" in r.stderr and meta["skipped_windows"]) or (
        not meta["skipped_windows"] and max(meta["window_condition"]) < 1e6), (meta["windows"], r.stderr)
    for k in (2, 4):
        assert f"estimate of mode {k} (error time constant" in r.stderr
    r = cli("simulate", str(out), "--json", check=True)
    js = json.loads(r.stdout)
    assert any("estimate of mode 2 (" in w for w in js["warnings"])
    assert "estimate of mode 2 (" in r.stderr


def test_simulate_design_file_command(tmp_path, cli):
    d, rig, f = _design(tmp_path)
    png = tmp_path / "h.png"
    r = cli("simulate", str(f), "--plot", str(png), "--horizon", "0.05", check=True)
    assert "controlled" in r.stdout and "observed only" in r.stdout and "neither" in r.stdout
    assert "above the loop's Nyquist frequency" in r.stderr
    assert png.stat().st_size > 10000
    js = json.loads(cli("simulate", str(f), "--json", "--horizon", "0.05", check=True).stdout)
    assert js["truth_modes"] == 12 and len(js["modes"]) == 12
    assert js["U_d"] < js["uncontrolled"]["U_d"] and js["clamped_samples"] == 0
    noisy = json.loads(cli("simulate", str(f), "--json", "--horizon", "0.05", "--noise", check=True).stdout)
    # The emulator's ADC noise (1e-8 strain RMS) perturbs the run but not its outcome.
    assert noisy["noise"] and noisy["U_d"] != js["U_d"] and noisy["U_d"] == pytest.approx(js["U_d"], rel=0.05)
    bad = cli("simulate", str(f), "--weighting", "3")
    assert bad.returncode == 2 and "design file" in bad.stderr and "Traceback" not in bad.stderr
