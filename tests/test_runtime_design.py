"""The runtime design and the loop's arithmetic, in one process, against independent references
(issue 6): the exact plant stepper of the emulator, scipy's Riccati solvers, the continuous gains."""
from __future__ import annotations

import numpy as np
import pytest

from controller.method import gains, runtime_design as rd

from controller.runtime import loop as runtime
from controller.errors import DesignFileError
from firmware_protocol.messages import Handshake, InputChannel, InputKind, OutputChannel, Sample
from plant_emulator.model import rig as rigmod, truth as truthmod
from plant_emulator.model.rig import EmulatorConfig
from plant_emulator.model.sensors import output_matrix


@pytest.fixture(scope="module")
def rig():
    return rigmod.load("steel-cantilever")


@pytest.fixture(scope="module")
def design(rig):
    return rd.build(rig, 5000)


def test_discrete_gains_tend_to_the_papers_gains():
    w, R = np.array([865.0, 3580.0]), 50.0
    kp, kv = gains.feedback_rows(w, R)
    # The sampled LQR differs from the continuous one at first order in w dt: at w dt = 2e-3 the
    # position gain is within 5 % and the velocity gain within 0.5 %.
    for wi, kpi, kvi in zip(w, kp, kv):
        dkp, dkv = gains.discrete_feedback_rows(np.array([wi]), R, 2e-3 / wi)
        assert dkp[0] == pytest.approx(kpi, rel=0.05)
        assert dkv[0] == pytest.approx(kvi, rel=0.005)


def test_design_file_round_trip(tmp_path, design):
    p = design.save(tmp_path / "d.npz")
    d2 = rd.RuntimeDesign.load(p)
    for k in ("A", "B", "C", "L", "K", "clamp"):
        np.testing.assert_array_equal(getattr(d2, k), getattr(design, k))
    assert d2.interval_steps == design.interval_steps and d2.meta["rig"] == "steel-cantilever"


@pytest.mark.parametrize("content,words", [
    (b"", "not a piezohil design"),
    (b"garbage" * 10, "not a piezohil design"),
])
def test_bad_design_file(tmp_path, content, words):
    p = tmp_path / "bad.npz"
    p.write_bytes(content)
    with pytest.raises(DesignFileError, match=words):
        rd.RuntimeDesign.load(p)


def test_design_file_with_wrong_shapes(tmp_path, design):
    import dataclasses

    bad = dataclasses.replace(design, L=design.L[:-1])
    with pytest.raises(DesignFileError, match="shapes are inconsistent"):
        rd.RuntimeDesign.load(bad.save(tmp_path / "x.npz"))
    nan = dataclasses.replace(design, K=design.K * np.nan)
    with pytest.raises(DesignFileError, match="finite"):
        rd.RuntimeDesign.load(nan.save(tmp_path / "y.npz"))


@pytest.mark.parametrize("name", ["B", "C", "L", "K", "clamp"])
def test_a_wrong_shape_is_named(tmp_path, design, name):
    """The load error names the array whose shape disagrees, and the shape it should have."""
    import dataclasses

    a = getattr(design, name)
    bad = dataclasses.replace(design, **{name: a[:-1] if name == "B" else a[..., :-1]})  # B[:, :-1] is K's fault
    with pytest.raises(DesignFileError, match=rf"shapes are inconsistent: {name} is \("):
        rd.RuntimeDesign.load(bad.save(tmp_path / "x.npz"))


def test_design_records_its_solver_and_reads_typed(tmp_path, design):
    """The Kalman solver used is recorded, and the typed views agree with the saved metadata."""
    d = rd.RuntimeDesign.load(design.save(tmp_path / "d.npz"))
    assert d.kalman_solver in ("scipy", "doubling")
    assert d.meta["interval_steps"] == d.interval_steps
    assert d.dt == d.meta["dt"] and d.rate_hz == d.meta["rate_hz"]
    assert d.sensor_kinds == d.meta["sensor_kinds"] and d.node_id == d.meta["node_id"]
    assert d.excitation.node == d.meta["excitation"]["node"]


def test_control_refuses_a_bad_design_file(tmp_path, cli):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"PK\x03\x04 not really")
    proc = cli("control", str(p), "--link", "loop://")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and str(p) in proc.stderr


def test_observer_tracks_the_exact_plant(rig, design):
    """Noise-free samples of the emulator's exact stepper (the design model itself): after 40 ms
    the estimated modal state matches the truth to 1e-3 of its amplitude."""
    truth = truthmod.build(rig, EmulatorConfig())
    C = output_matrix(truth, rig.sensors)
    st = truthmod.Stepper(truth, design.dt, C=C)
    st.set_state(np.r_[3e-6, -1e-6, 5e-7, 2e-7, 1e-7, 0.0], np.zeros(6))
    ctl = runtime.Controller(design, link=None, options=runtime.Options(control=False))
    n_o = design.n_states // 2
    for k in range(200):
        ctl.update(Sample(k, k * 200, tuple(st.outputs)))
        st.step()
    # ctl.x predicts the state at the next sample instant, which the stepper now holds.
    x_true = np.r_[st.q[:n_o], st.qd[:n_o]]
    scale = np.abs(x_true).max()
    np.testing.assert_allclose(ctl.x[:n_o], x_true[:n_o], atol=1e-3 * np.abs(x_true[:n_o]).max())
    assert np.abs(ctl.x - x_true).max() < 1e-3 * scale


def test_loop_arithmetic_is_the_stability_models_closed_loop(rig, design):
    """The controller's update + the exact plant (no noise, no clamp) step by step against the
    linear closed-loop map used by the stability check: two code paths, one loop, to 1e-9."""
    truth = truthmod.build(rig, EmulatorConfig())
    Ap, Bp, Cp = rd.plant_matrices(truth, design.dt, rig.sensors)
    st = truthmod.Stepper(truth, design.dt, C=output_matrix(truth, rig.sensors))
    q0 = np.r_[2e-6, 1e-6, 0, 0, 0, 0]
    st.set_state(q0, np.zeros(6))
    ctl = runtime.Controller(design, link=None)
    n = truth.n_modes
    z = np.zeros(2 * n + design.n_states + design.n_outputs)
    z[:n] = q0
    for k in range(300):
        v = ctl.update(Sample(k, k * 200, tuple(st.outputs)))
        st.set_inputs(ctl.v_held)
        st.step()
        ctl.v_held = list(v)
        z = rd.closed_loop_step(Ap, Bp, Cp, design, design.window_at(k + 1)) @ z
        np.testing.assert_allclose(np.r_[st.q, st.qd], z[:2 * n], rtol=0, atol=1e-9 * np.abs(z[:2 * n]).max())
        np.testing.assert_allclose(v, z[-design.n_outputs:], rtol=1e-9, atol=1e-12)


def test_design_reports_stability_and_refuses_unstable(rig, cli, tmp_path):
    d = rd.build(rig, 5000)
    st = d.meta["stability"]["design"]
    assert st["stable"] and st["robust_to_late_setpoints"]
    # The controlled modes decay at 15 /s or more (before issue 16: 45 /s with the sampled LQR on
    # two modes; the model-robust default keeps mode 1 at a quarter authority at 5 kHz, 20 /s).
    assert st["controlled_decay_rate"] > 15.0
    # Controlling the third mode too (978 Hz, five samples a period at 5 kHz) with a weighting this
    # small asks, with the sampled LQR's gains, for gains the sampled loop cannot hold: the check
    # refuses it. (Delay-robust gains for two late samples pick smaller ones that it holds: issue 16.)
    p = tmp_path / "wild.toml"
    text = rigmod.builtin_text("steel-cantilever")
    wild = text.replace("weighting = 50.0", "weighting = 1e-3") + "\n[observer]\ncontrol_modes = 3\n"
    p.write_text(wild + "gains = \"robust\"\nlate_samples = 2\n")
    assert rd.build(rigmod.load(p), 5000).meta["stability"]["design"]["stable"]
    p.write_text(wild + 'gains = "discrete"\n')
    assert not rd.build(rigmod.load(p), 5000).meta["stability"]["design"]["stable"]
    proc = cli("control", str(p), "--link", "loop://")
    assert proc.returncode == 2 and "refusing to arm" in proc.stderr and "unstable" in proc.stderr


def test_handshake_mismatches_are_named(design):
    good = Handshake(tuple(OutputChannel(5250.0, 4200.0) for _ in range(1)),
                     tuple(InputChannel(InputKind.STRAIN if k == "strain" else InputKind.DISPLACEMENT, fs)
                           for k, fs in zip(design.meta["sensor_kinds"], design.meta["sensor_full_scale"])),
                     rate_hz=5000, node_id=1, seq=0)
    assert runtime.check_handshake(design, good) == []
    low = Handshake((OutputChannel(250.0, 200.0),), good.inputs, rate_hz=5000, node_id=1, seq=0)
    assert "amplifier limit 200 V, rig clamp 4200 V" in runtime.check_handshake(design, low)[0]
    fewer = Handshake(good.outputs, good.inputs[:3], rate_hz=5000, node_id=1, seq=0)
    assert "3 input(s), the rig 4 sensor(s)" in runtime.check_handshake(design, fewer)[0]
    rate = Handshake(good.outputs, good.inputs, rate_hz=10000, node_id=1, seq=0)
    assert "10000 Hz" in runtime.check_handshake(design, rate)[0]


def test_clamp_is_exact_and_catches_nan():
    out, over = runtime.clamp([5.0, -500.0, float("nan"), 1e308], [10.0, 100.0, 10.0, 20.0])
    assert out == [5.0, -100.0, 0.0, 20.0] and over
    out, over = runtime.clamp([1.0], [10.0])
    assert out == [1.0] and not over


def test_design_cli(tmp_path, cli):
    p = tmp_path / "d.npz"
    proc = cli("design", "steel-cantilever", "-o", str(p), check=True)
    assert "STABLE" in proc.stdout and p.exists()
    assert rd.RuntimeDesign.load(p).meta["observer_modes"] == 6


def test_a_bench_deployment_needs_no_fe_code(tmp_path, design):
    """Loading a design file and the runtime loop import neither the FE model nor scipy."""
    import subprocess
    import sys

    p = design.save(tmp_path / "d.npz")
    code = ("import sys\nfrom controller.commands.control import load_design\n"
            f"load_design({str(p)!r}, None)\nimport controller.runtime.loop, controller.runtime.rerun_log\n"
            "fe = [m for m in sys.modules if m.startswith('plant_emulator.') and m != 'plant_emulator.realtime']\n"
            "print(fe, 'scipy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[] False"
