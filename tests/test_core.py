"""The compiled update step (controller/_core.c) against its numpy reference, which is the
runtime's own arithmetic (issue 16): same state, voltages and clamp verdicts on the real designs,
NaN and out-of-range commands handled as runtime.clamp does, and the backend reported."""
from __future__ import annotations

import numpy as np
import pytest

from controller import core, runtime, runtime_design as rd
from firmware_protocol.messages import Sample
from plant_emulator import rig as rigmod

needs_c = pytest.mark.skipif(core.BACKEND != "c", reason=core.BACKEND)


@pytest.fixture(scope="module", params=[5000, 20000])
def design(request):
    return rd.build(rigmod.load("steel-cantilever"), request.param, check_truth=False)


def test_backend_is_reported():
    assert core.BACKEND == "c" or core.BACKEND.startswith("python (compiled core not available")


def test_python_core_is_the_runtimes_update(design):
    """The reference: the same state and command as Controller.update + runtime.clamp, to 1e-12."""
    rng = np.random.default_rng(1)
    ctl = runtime.Controller(design, link=None)
    ref = core.UpdateCore(design, use_c=False)
    v_held = [0.0] * design.n_outputs
    for k in range(200):
        y = tuple(rng.normal(0, 1e-6, design.n_inputs))
        ctl.v_held = list(v_held)
        v = ctl.update(Sample(k, k * 200, y))
        w = design.window_at(k + 1)
        over = ref.step(y, v_held, w)
        scale = np.abs(ctl.x).max()
        np.testing.assert_allclose(ref.x, ctl.x, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(ref.v_raw, v, rtol=1e-12, atol=1e-300)
        vc, over_ref = runtime.clamp(v, design.clamp)
        assert list(ref.v_out) == pytest.approx(vc, rel=1e-12) and over == over_ref
        v_held = list(ref.v_out)


@needs_c
def test_c_core_matches_the_reference(design):
    """Random states and readings, every window, large enough commands to clamp now and then:
    states and raw commands agree to 1e-12 (summation order only), clamped ones exactly."""
    rng = np.random.default_rng(2)
    c, py = core.UpdateCore(design, use_c=True), core.UpdateCore(design, use_c=False)
    for k in range(300):
        x0 = rng.normal(0, 1e-5, design.n_states) * (10.0 if k % 7 == 0 else 1.0)
        c.z[:design.n_states] = py.z[:design.n_states] = x0
        y = rng.normal(0, 1e-5, design.n_inputs)
        vh = rng.normal(0, 100.0, design.n_outputs)
        w = k % design.n_windows
        oc, op = c.step(y, vh, w), py.step(y, vh, w)
        np.testing.assert_allclose(c.x, py.x, rtol=0, atol=1e-12 * np.abs(py.x).max())
        np.testing.assert_allclose(c.v_raw, py.v_raw, rtol=1e-12, atol=1e-9)
        assert oc == op
        clamped = np.abs(py.v_out) == design.clamp
        np.testing.assert_array_equal(c.v_out[clamped], py.v_out[clamped])


@needs_c
def test_c_core_clamps_nan_and_overrange_like_runtime_clamp(design):
    c = core.UpdateCore(design, use_c=True)
    lim = design.clamp
    for x0, expect in ((np.full(design.n_states, np.nan), 0.0), (np.full(design.n_states, 1e300), None)):
        c.z[:design.n_states] = x0
        over = c.step(np.zeros(design.n_inputs), np.zeros(design.n_outputs), 0)
        assert over
        ref, _ = runtime.clamp(c.v_raw, lim)
        assert list(c.v_out) == ref
        assert np.all(np.abs(c.v_out) <= lim)
        if expect is not None:
            assert np.all(c.v_out == expect)


@needs_c
def test_c_core_refuses_bad_arrays(design):
    c = core.UpdateCore(design, use_c=True)
    from controller import _core

    with pytest.raises(ValueError, match="inconsistent shapes"):
        _core.step(c.M, c.z[:-1], c.K[0], c.limit, c.v_raw, c.v_out)
    with pytest.raises(TypeError, match="float64"):
        _core.step(c.M.astype(np.float32), c.z, c.K[0], c.limit, c.v_raw, c.v_out)
