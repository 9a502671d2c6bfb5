"""Commissioning parts without a link: identification of a simulated sweep, robustness, the
modal-model file, the design from a model, and the sweep's refusals."""
from __future__ import annotations

import argparse
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from conftest import ROOT

RIG = "steel-cantilever"
MIS = dict(refine=10, mass_matrix="consistent", damping=(0.003,), stiffness_error=-0.10, mass_error=0.05)


@pytest.fixture(scope="module")
def fe_design():
    from controller.method import robustness, runtime_design as rd
    from plant_emulator.model import rig as rigmod

    d = rd.build(rigmod.load(RIG))
    d.meta["robustness"] = robustness.analyse(d)
    return d


@pytest.fixture(scope="module")
def truth():
    from plant_emulator.model.modal_model import from_truth
    from plant_emulator.model import rig as rigmod, truth as truthmod
    from plant_emulator.model.rig import EmulatorConfig

    r = rigmod.load(RIG)
    return from_truth(truthmod.build(r, EmulatorConfig(**MIS)), r, {"kind": "truth"})


def simulated_sweep(truth, d, loss: float, seed: int = 0, late: float = 0.0):
    """A sweep record as `piezohil sweep` writes it, from an exact ZOH simulation of ``truth``, with
    a fraction ``loss`` of the samples lost (the emulator skipped those steps, holding the voltage)
    and the rig's sensor noise."""
    from controller.commission import frf as frfmod
    from controller.commands import sweep as swc
    from controller.commission.identify import Sweep
    from controller.commission.sweep import held_voltages

    args = argparse.Namespace(band=None, level=None, duration=12.0, period=2.0, settle=2.0, signal="multisine", seed=0)
    plan = swc.make_plan(args, d)
    v = plan.voltages()
    rng = np.random.default_rng(seed)
    got = rng.random(len(v)) >= loss
    got[0] = True
    sent = np.roll(got, 1)  # the reply to each sample that came
    sent[0] = True
    u = held_voltages(v, got, sent)
    ua = u.copy()  # what the amplifier applied: a share ``late`` of the setpoints one sample late
    lt = rng.random(len(u)) < late
    lt[0] = False
    ua[lt] = u[np.flatnonzero(lt) - 1]
    A, B, C = truth.discrete(d.dt)
    _, y, _ = signal.dlsim(signal.StateSpace(A, B, C, np.zeros((C.shape[0], B.shape[1])), dt=d.dt), ua)
    y = y + rng.standard_normal(y.shape) * np.array([1e-8, 1e-8, 1e-8, 5e-8])
    y[~got] = np.nan
    est = frfmod.estimate(plan, v, y, got)
    meta = {"format": "piezohil-sweep", "rig": d.meta["rig"], "dt": d.dt, "rate_hz": 1 / d.dt, "band_hz": list(plan.band),
            "segments": est.segments, "sensor_kinds": d.meta["sensor_kinds"], "sensor_places": d.meta["sensor_places"],
            "actuator_elements": d.meta["actuator_elements"]}
    return Sweep("simulated.npz", meta, {"f": est.f, "H": est.H, "coherence": est.coherence, "y": y, "ok": got,
                                        "u_held": u})


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_identify_a_simulated_sweep(truth, fe_design, loss):
    """Exact data (ZOH simulation of the 60-mode truth model, the rig's sensor noise), 0 or 30 % of the
    samples lost: the three modes below the Nyquist frequency to 1e-4 in frequency and 2 % in damping
    (measured 7e-5 and 0.3 %), nothing else."""
    from controller.commission.identify import identify
    from plant_emulator.model.modal_model import fe_model
    from plant_emulator.model import rig as rigmod

    model, rep = identify(simulated_sweep(truth, fe_design, loss), None, fe_model(rigmod.load(RIG)))
    assert model.n_modes == 3, rep
    np.testing.assert_allclose(model.frequencies_hz, truth.frequencies_hz[:3], rtol=1e-4)
    np.testing.assert_allclose(model.zeta, truth.zeta[:3], rtol=0.02)
    assert rep["time_fit"] > 0.99
    assert [m["fe_mode"] for m in rep["modes"]] == [1, 2, 3]  # paired by sensor pattern, not nearest frequency
    # The rank-one gains reproduce the truth's C Bv products (the modal scale cancels).
    for k in range(3):
        np.testing.assert_allclose(model.C[:, k] * model.Bv[k, 0], truth.C[:, k] * truth.Bv[k, 0],
                                   rtol=0.02, atol=0.02 * np.abs(truth.C[:, k] * truth.Bv[k, 0]).max())


def test_identify_sees_late_setpoints(truth, fe_design):
    """Half the setpoints applied a sample late (a loaded host) while the record says they were on
    time: the identification estimates that share (0.5 +- 0.05) and gives the modal gains C Bv to
    15 % (the plain projection gave mode 3 at 0.2 of its gain, and flipped its sign at 0.7 late)."""
    from controller.commission.identify import identify
    from plant_emulator.model.modal_model import fe_model
    from plant_emulator.model import rig as rigmod

    sw = simulated_sweep(truth, fe_design, 0.3, late=0.5)
    model, rep = identify(sw, None, fe_model(rigmod.load(RIG)))
    assert abs(rep["late_setpoints"] - 0.5) < 0.05, rep["late_setpoints"]
    np.testing.assert_allclose(model.frequencies_hz, truth.frequencies_hz[:3], rtol=1e-3)
    for k in range(3):
        ref = truth.C[:, k] * truth.Bv[k, 0]
        got = model.C[:, k] * model.Bv[k, 0]
        i = int(np.argmax(np.abs(ref)))
        assert abs(got[i] / ref[i] - 1) < 0.15, (k, got[i] / ref[i])


def test_identify_two_actuators_driven_in_turn():
    """Two actuators (elements 1 and 3), each driven in its own block: the truth's modes below the
    Nyquist frequency (92.0, 770.8, 1883.4 Hz) to 1e-4, the alias of its 8541 Hz mode at 1459 Hz
    (damping 0.003 x 8541 / 1459 = 0.0176 as the sampled loop sees it), every mode's 4 x 2 gain
    matrix nearly rank one (a real normal mode: > 0.95 of its energy in the first singular value),
    and a stable design from the model."""
    from controller.method import runtime_design as rd
    from controller.commission.identify import identify
    from plant_emulator.model.modal_model import fe_model, from_truth
    from plant_emulator.model import rig as rigmod, truth as truthmod
    from plant_emulator.model.rig import EmulatorConfig

    r = rigmod.load("steel-cantilever-two")
    d = rd.build(r)
    tr = from_truth(truthmod.build(r, EmulatorConfig(**MIS)), r, {"kind": "truth"})
    model, rep = identify(simulated_sweep(tr, d, 0.2), None, fe_model(r))
    f = model.frequencies_hz
    for ft in tr.frequencies_hz[:3]:
        assert np.min(np.abs(f / ft - 1)) < 1e-4, (f, ft)
    alias = 10000 - tr.frequencies_hz[4]  # 8541 Hz seen at 5 kHz; weak, so 1 % (measured 0.24 %)
    assert np.min(np.abs(f / alias - 1)) < 1e-2, (f, alias)
    assert all(m["rank_one"] > 0.95 for m in rep["modes"]), rep["modes"]
    assert rd.build(r, model=model).meta["stability"]["design"]["stable"]


def test_design_from_a_model_equals_the_fe_design_for_the_fe_model(fe_design):
    """build(model=fe_model(rig)) is the FE design, array for array."""
    from controller.method import runtime_design as rd
    from plant_emulator.model.modal_model import fe_model
    from plant_emulator.model import rig as rigmod

    r = rigmod.load(RIG)
    d2 = rd.build(r, model=fe_model(r))
    for k in ("A", "B", "C", "L", "K"):
        np.testing.assert_array_equal(getattr(d2, k), getattr(fe_design, k))
    assert d2.meta["model_source"]["kind"] == "fe"


def test_modal_model_file_round_trip_and_refusals(truth, tmp_path):
    from plant_emulator.model.modal_model import ModalModel, ModelFileError

    m = truth.truncated(3)
    m.save(tmp_path / "m.npz")
    m2 = ModalModel.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(m2.omega, m.omega)
    np.testing.assert_array_equal(m2.C, m.C)
    assert m2.source == {"kind": "truth"}
    np.savez(tmp_path / "bad.npz", omega=np.array([2.0, 1.0]), zeta=np.zeros(2), Bv=np.ones((2, 1)),
             C=np.ones((4, 2)), meta=np.frombuffer(b'{"format": "piezohil-modal-model", "version": 1}', np.uint8))
    with pytest.raises(ModelFileError, match="ascending"):
        ModalModel.load(tmp_path / "bad.npz")
    with pytest.raises(ModelFileError, match="no such file"):
        ModalModel.load(tmp_path / "none.npz")


def test_robustness_reads_back_the_design_model(fe_design):
    """The robustness grid's plant is the design's own model, read back from the arrays."""
    from controller.method import robustness
    from plant_emulator.model.modal_model import fe_model
    from plant_emulator.model import rig as rigmod

    omega, zeta, Bv, Cu = robustness.design_plant(fe_design)
    fe = fe_model(rigmod.load(RIG))
    np.testing.assert_allclose(omega, fe.omega, rtol=1e-12)
    np.testing.assert_allclose(Bv, fe.Bv, rtol=1e-9)
    np.testing.assert_allclose(Cu, fe.C, rtol=1e-12)


def test_robustness_ranges(fe_design):
    """Nominal plant stable and decaying (its decay rate is the design's controlled-mode rate);
    reversing an actuator's sign destabilises the loop; the ranges bracket 1. (Before issue 16 a
    20 % stiffer beam broke the design; the model-robust default holds over the whole grid,
    x0.8..x1.2 in frequency and x0.25..x3 in gain, so that assertion went.)"""
    from controller.method import robustness

    rob = fe_design.meta["robustness"]
    assert rob["freq_range"][0] <= 1.0 <= rob["freq_range"][1]
    assert rob["gain_range"][0] <= 1.0 <= rob["gain_range"][1]
    assert not rob["negative_gain_stable"]
    st = fe_design.meta["stability"]["design"]
    # The grid's damping floor adds to each mode's rate at most about its own zeta w: bracket the
    # nominal rate by the design's and the design's plus the floor's share on its fastest
    # controlled mode (10 % slack for the coupling through the observer).
    w_top = 2 * np.pi * fe_design.meta["frequencies_hz"][fe_design.meta["control_modes"] - 1]
    assert st["controlled_decay_rate"] * 0.9 <= rob["nominal_decay_rate"] <= (
        st["controlled_decay_rate"] + 1.1 * robustness.ZETA_FLOOR * w_top)
    gi, fi = rob["gain_scales"].index(-1.0), rob["freq_scales"].index(1.0)
    assert not rob["stable"][gi][fi]
    lines = robustness.describe(rob)
    assert any("reversed sign UNSTABLE" in ln for ln in lines)


def test_control_check_against_a_measured_model(fe_design, truth):
    from controller.method import robustness
    from plant_emulator.model.modal_model import fe_model
    from plant_emulator.model import rig as rigmod

    fe = fe_model(rigmod.load(RIG))
    plant = robustness.design_plant(fe_design)
    rob = fe_design.meta["robustness"]
    assert robustness.check_against(rob, fe_design.meta, plant, fe) is None
    # The model-robust default (issue 16) controls at 5 kHz only the modes it can make robust to
    # the FE model's error; the mismatched truth's mode 1 (x1.09) lies inside its stable range.
    # A plant 25 % stiffer everywhere does not.
    ctl = fe_design.meta["control_modes"]
    why = robustness.check_against(rob, fe_design.meta, plant, truth)
    assert why is None or ("mode 2" in why and "x1.41" in why and ctl >= 2), why
    far = robustness.check_against(rob, fe_design.meta, plant, fe.scaled(freq=1.25))
    assert far and "mode 1" in far and "x1.250" in far
    flipped = fe.scaled(gain=-1.0)
    assert "gain is x-1.00" in robustness.check_against(rob, fe_design.meta, plant, flipped)


@pytest.mark.parametrize("extra, message", [
    (["--level", "3000"], "--level 3000 V: must be positive and at most 0.5 of the smallest clamp"),
    (["--band", "100:9000"], "--band 100:9000: need 0 < F1 < F2 < 2500 Hz"),
    (["--duration", "3"], "--duration 3 s holds"),
])
def test_sweep_refuses_bad_settings_in_one_line(extra, message):
    p = subprocess.run([sys.executable, "-m", "controller.cli", "sweep", RIG, "--link", "serial:///dev/null-x",
                        "-o", "/dev/null", *extra], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 2, p.stderr
    assert message in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
