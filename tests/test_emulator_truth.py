"""Truth model and exact ZOH stepping against closed forms and the continuous FE model."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg

from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.excitation import Impulse


def _truth(name="steel-cantilever", **cfg):
    r = rigmod.load(name)
    return truthmod.build(r, dataclasses.replace(r.emulator_config, **cfg))


def _continuous_free(beam, x0, times):
    """Free response x(t) of M x'' + K x = 0 from (x0, 0) on the free DOFs, by expm of the
    first-order system: the continuous reference, no modal decomposition involved."""
    Kf, Mf = beam.K_free, beam.M_free
    n = Kf.shape[0]
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(Mf, Kf), np.zeros((n, n))]])
    s0 = np.concatenate([x0, np.zeros(n)])
    return np.array([(scipy.linalg.expm(A * t) @ s0)[:n] for t in times])


@pytest.mark.parametrize("dense", [True, False])
@pytest.mark.parametrize("zeta", [0.0, 0.02])
def test_free_response_matches_modal_closed_form(dense, zeta):
    T = _truth(damping=(zeta,))
    dt, steps = 2e-4, 3000
    st = truthmod.Stepper(T, dt, dense=dense)
    q0 = np.linspace(1e-4, 2e-5, T.n_modes)
    v0 = np.linspace(-0.02, 0.05, T.n_modes)
    st.set_state(q0, v0)
    got = []
    for _ in range(steps):
        st.step()
        got.append(st.q.copy())
    t = dt * np.arange(1, steps + 1)[:, None]
    w, z = T.omega[None, :], T.zeta[None, :]
    wd = w * np.sqrt(1 - z**2)
    # Textbook damped free vibration u(t) = e^{-z w t}(u0 cos wd t + (v0 + z w u0)/wd sin wd t).
    ref = np.exp(-z * w * t) * (q0 * np.cos(wd * t) + (v0 + z * w * q0) / wd * np.sin(wd * t))
    scale = np.max(np.abs(ref), axis=0)
    # 3000 steps of a rotation by a rounded 2x2: error grows ~ steps * eps; 1e-10 is ample.
    assert np.max(np.abs(np.array(got) - ref) / scale) < 1e-10


def test_cantilever_free_vibration_matches_continuous_fe_model():
    """The 3-element cantilever released from (a) a pure mode-2 displacement and (b) its static
    deflection under a tip force: nodal deflections against expm of the FE equations."""
    T = _truth()
    beam = T.beam
    dt = 2e-4
    times = dt * np.array([1, 7, 50, 333, 1000])
    for x0 in (1e-4 * T.modal.phi[:, 1],
               np.linalg.solve(beam.K_free, beam.load_vector(4, force=0.1)[beam.free])):
        ref = _continuous_free(beam, x0, times)
        st = truthmod.Stepper(T, dt)
        # Modal initial condition of a nodal displacement: q0 = phi^T M x0 (mass-normalised).
        st.set_state(T.modal.phi.T @ beam.M_free @ x0, np.zeros(T.n_modes))
        got, k = [], 0
        for n_steps in np.rint(times / dt).astype(int):
            while k < n_steps:
                st.step()
                k += 1
            full = np.zeros(beam.n_dof)
            full[beam.free] = T.modal.phi @ st.q
            got.append(full[beam.free])
        assert np.max(np.abs(np.array(got) - ref)) < 1e-9 * np.max(np.abs(x0))
    # The pure mode stays a pure mode: x(t) = x0 cos(w2 t) (closed form).
    x0 = 1e-4 * T.modal.phi[:, 1]
    ref = _continuous_free(beam, x0, times)
    assert np.allclose(ref, np.outer(np.cos(T.omega[1] * times), x0), atol=1e-12 * 1e-4 * 10)


@pytest.mark.parametrize("dense", [True, False])
def test_same_trajectory_at_two_rates(dense):
    """Inputs piecewise constant on a common 0.5 ms grid: 4 kHz and 10 kHz agree where their
    samples coincide, to rounding (the step is exact, not an approximation of dt)."""
    T = _truth(refine=2, damping=(0.01,))
    out = {}
    for rate in (4000.0, 10000.0):
        dt = 1.0 / rate
        st = truthmod.Stepper(T, dt, C=T.Y, dense=dense)
        st.set_state(np.full(T.n_modes, 1e-6), np.zeros(T.n_modes))
        pulse = Impulse(node=4, amplitude=0.1, start=0.0, duration=1e-3)
        ys = {}
        n = int(round(0.05 * rate))
        forces = np.zeros(T.n_nodes)
        for k in range(n):
            t = k * dt
            forces[3] = pulse.force(t, dt)
            volts = 300.0 if 1e-3 <= t + 1e-12 < 2.5e-3 else 0.0
            st.set_inputs([volts], forces)
            st.step()
            ys[k + 1] = st.outputs.copy()
        out[rate] = ys
    a = np.array([out[4000.0][2 * j] for j in range(1, 101)])  # every 0.5 ms
    b = np.array([out[10000.0][5 * j] for j in range(1, 101)])
    assert np.max(np.abs(a - b)) < 1e-10 * np.max(np.abs(b))


def test_advance_many_steps_equals_stepping():
    for dense in (True, False):
        T = _truth(damping=(0.03,))
        s1, s2 = truthmod.Stepper(T, 1e-4, dense=dense), truthmod.Stepper(T, 1e-4, dense=dense)
        for s in (s1, s2):
            s.set_state(np.full(T.n_modes, 1e-5), np.zeros(T.n_modes))
            s.set_inputs([50.0], [0, 0, 0.05, 0])
        for _ in range(7):
            s1.step()
        s2.advance(7)
        assert np.allclose(s1.q, s2.q, rtol=0, atol=1e-12 * np.max(np.abs(s1.q)))
        assert np.allclose(s1.qd, s2.qd, rtol=0, atol=1e-12 * np.max(np.abs(s1.qd)))


def test_parameter_errors_and_truncation():
    base = _truth()
    # Uniform relative errors scale every frequency by sqrt((1 + ek) / (1 + em)).
    assert np.allclose(_truth(stiffness_error=0.21).omega, 1.1 * base.omega, rtol=1e-10)
    assert np.allclose(_truth(mass_error=0.44).omega, base.omega / 1.2, rtol=1e-10)
    cut = _truth(modes=3)
    assert cut.n_modes == 3 and np.allclose(cut.omega, base.omega[:3], rtol=1e-12)
    # Refinement keeps the rig's numbering: 3 rig elements -> 4 rig nodes, whatever the mesh.
    fine = _truth(refine=5, mass_matrix="consistent")
    assert fine.Y.shape == (4, fine.n_modes) and fine.beam.n_nodes == 16
    # A finer consistent mesh converges from above (Rayleigh-Ritz): below the coarse consistent.
    coarse_c = _truth(mass_matrix="consistent")
    assert np.all(fine.omega[:3] < coarse_c.omega[:3])


def test_emulator_table_is_validated():
    text = rigmod.builtin_text("steel-cantilever")
    good = rigmod.loads(text + "\n[emulator]\nrefine = 3\ndamping = [0.01, 0.02]\nrate = 10000.0\n")
    assert good.emulator_config.refine == 3 and good.emulator_config.damping == (0.01, 0.02)
    for bad, field in [("refine = 0", "emulator.refine"), ("damping = 1.5", "emulator.damping"),
                       ("mass_error = -1.0", "emulator.mass_error"), ("speed = 3", "emulator.speed"),
                       ("mass_matrix = 'wobbly'", "emulator.mass_matrix")]:
        with pytest.raises(rigmod.RigError) as e:
            rigmod.loads(text + f"\n[emulator]\n{bad}\n", "x.toml")
        assert e.value.field == field and e.value.source == "x.toml"
