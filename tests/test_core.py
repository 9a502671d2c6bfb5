"""The compiled update step (controller/runtime/_core.c) against its numpy reference, which is the
runtime's own arithmetic (issue 16): same state, voltages and clamp verdicts on the real designs,
NaN and out-of-range commands handled as runtime.clamp does, and the backend reported."""
from __future__ import annotations

import numpy as np
import pytest

from controller.runtime import core, loop as runtime

from controller.method import runtime_design as rd
from firmware_protocol.messages import Sample
from plant_emulator.model import rig as rigmod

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
    from controller.runtime import _core

    with pytest.raises(ValueError, match="inconsistent shapes"):
        _core.step(c.M, c.z[:-1], c.K[0], c.limit, c.v_raw, c.v_out)
    with pytest.raises(TypeError, match="float64"):
        _core.step(c.M.astype(np.float32), c.z, c.K[0], c.limit, c.v_raw, c.v_out)
    y, vh = [0.0] * design.n_inputs, [0.0] * design.n_outputs
    with pytest.raises(ValueError, match="readings must have"):
        _core.step(c.M, c.z, c.K[0], c.limit, c.v_raw, c.v_out, y[:-1], vh)
    with pytest.raises(ValueError, match="v_held must have"):
        _core.step(c.M, c.z, c.K[0], c.limit, c.v_raw, c.v_out, y, vh + [0.0])
    with pytest.raises(TypeError):
        _core.step(c.M, c.z, c.K[0], c.limit, c.v_raw, c.v_out, ["a"] * design.n_inputs, vh)
    with pytest.raises(TypeError, match="go together"):
        _core.step(c.M, c.z, c.K[0], c.limit, c.v_raw, c.v_out, y)


# ---------------------------------------------------------------- the core in the runtime (issue 16)
def _readings(rng, d, k):
    """Sensor noise at 1 % of full scale (commands of tens to hundreds of volts), a burst at 5 %
    now and then (commands beyond a lowered clamp)."""
    scale = 0.05 if k % 97 < 6 else 0.01
    return tuple(rng.normal(0, scale, d.n_inputs) * np.asarray(d.sensor_full_scale))


def test_controller_cores_are_reported_and_chosen():
    d = rd.build(rigmod.load("steel-cantilever"), 5000, check_truth=False)
    assert runtime.Controller(d, None, options=runtime.Options(core="python")).core == "python"
    excite = runtime.Controller(d, None, law=lambda k, x: [0.0])
    assert excite._core is None and excite.core.startswith("python")
    auto = runtime.Controller(d, None)
    assert auto.core == ("c" if core.BACKEND == "c" else core.BACKEND) and (auto._core is not None) == (core.BACKEND == "c")
    with pytest.raises(ValueError, match="core must be one of"):
        runtime.Options(core="fortran")


def test_core_c_refused_when_not_built(monkeypatch):
    """``--core c`` on an install without the compiled core: an error naming why, not a fallback."""
    d = rd.build(rigmod.load("steel-cantilever"), 5000, check_truth=False)
    monkeypatch.setattr(core, "BACKEND", "python (compiled core not available: No module named 'controller.runtime._core')")
    with pytest.raises(runtime.ControlError, match="core 'c' asked for, but compiled core not available: No module"):
        runtime.Controller(d, None, options=runtime.Options(core="c"))
    assert runtime.Controller(d, None).core.startswith("python (compiled core not available")


@needs_c
def test_controller_update_is_the_same_in_both_cores(design):
    """A long random run through Controller.update with core c and core python: the same state and
    raw command to 1e-12 (relative to the largest command, summation order only), the same clamp
    verdicts and clamped voltages (the C core's clamp against runtime.clamp on the Python side),
    through lost-sample gaps (the prediction in update()), a repeated sample, and a clamp lowered
    mid-run (as a new handshake does: the core's limit must follow)."""
    rng = np.random.default_rng(3)
    c = runtime.Controller(design, None, options=runtime.Options(core="c"))
    py = runtime.Controller(design, None, options=runtime.Options(core="python"))
    assert c._core is not None and py._core is None
    lim0 = float(design.clamp[0])
    seq, n_over, n_gap, peak = 0, 0, 0, 0.0
    for k in range(6000):
        if k == 3000:  # below the commands seen so far (whatever the default gains): bursts now clamp
            assert 0.0 < peak <= lim0
            for ctl in (c, py):
                ctl._set_limit([0.3 * peak] * design.n_outputs)
        seq += 1 + (k % 500 == 250) * (1 + k % 3)  # a gap of 1..3 lost samples every 500
        n_gap += k % 500 == 250
        s = Sample(seq & 0xFFFF, seq * 200, _readings(rng, design, k))
        vc_, vp = c.update(s), py.update(s)
        if k % 777 == 5:
            assert c.update(s) is None and py.update(s) is None  # repeated: ignored by both
        scale = max(1.0, np.abs(vp).max())
        peak = max(peak, np.abs(vp).max())
        np.testing.assert_allclose(vc_, vp, rtol=1e-12, atol=1e-12 * scale)
        np.testing.assert_allclose(c.x, py.x, rtol=0, atol=1e-12 * np.abs(py.x).max())
        assert c.window == py.window
        out_p, over_p = runtime.clamp(vp, py._limit)
        out_c, over_c = c._core.v_out.tolist(), c._over
        assert over_c == over_p
        np.testing.assert_allclose(out_c, out_p, rtol=1e-12, atol=1e-12 * scale)
        n_over += over_p
        c.v_held, py.v_held = out_c, out_p
    assert c.stats.sample_gaps == py.stats.sample_gaps > n_gap and c.stats.samples == py.stats.samples
    assert n_over > 50  # the lowered clamp acted
    assert float(design.clamp[0]) == lim0  # the core's limit is its own: the design's clamp is untouched


class _ScriptedLink:
    """An amplifier in a script: each ``recv_all`` hands over the next batch of messages; ``recv``
    waits on the fake clock and returns nothing (a sample that does not come); ``send`` records."""

    url = "script://"

    class counters:  # noqa: N801 (what heartbeat reads)
        messages_received = 0
        frames_bad = 0

    def __init__(self, batches, clock):
        self.batches, self.clock, self.sent, self.handshake = list(batches), clock, [], None

    def recv_all(self):
        return self.batches.pop(0) if self.batches else []

    def recv(self, timeout=None):
        self.clock.advance(round((timeout or 0) * 1e9))
        return None

    def send(self, m):
        self.sent.append(m)


def _script(d, n, rng, handshake_at=None, hs=None, burst_from=None):
    from firmware_protocol.messages import State, Status

    batches, seq = [], 0
    for k in range(n):
        seq += 1 + (k % 400 == 200) * 2  # two lost samples every 400
        b = [Sample(seq & 0xFFFF, seq * 200, _readings(rng, d, k) if burst_from is None or k < burst_from
                    else tuple(0.3 * np.asarray(d.sensor_full_scale)))]
        if k % 50 == 0:
            b.append(Status(k & 0xFF, State.ARMED, 0, 0, 0, 0, session=1))
        if k == handshake_at:
            b.append(hs)
        if k % 300 == 150:
            b = [b[0], b[0]]  # a duplicate in the same cycle
        if k % 700 == 350:
            b = []  # a cycle whose sample does not come (it waits, then goes stale)
        if k % 250 == 100:  # a stalled cycle: three samples queued, all taken at once
            for _ in range(2):
                seq += 1
                b.append(Sample(seq & 0xFFFF, seq * 200, _readings(rng, d, k)))
        batches.append(b)
    return batches


def _strong_design():
    """The built-in rig at 5 kHz with the nominal sampled LQR gains (``gains = "discrete"``): strong
    enough that the scripted bursts drive the command into the clamp (the model-robust default at
    5 kHz controls mode 1 at a quarter authority and would not), which is what these tests compare."""
    import dataclasses

    rig = rigmod.load("steel-cantilever")
    rig = dataclasses.replace(rig, observer_config=dataclasses.replace(rig.observer_config, gains="discrete"))
    return rd.build(rig, 5000, check_truth=False)


_SUPERVISOR_COMMAND = runtime.Supervisor.command  # unpatched, whatever a run patched before


def _run_loop(d, which, batches, monkeypatch, supervise=True):
    from plant_emulator.realtime import FakeClock

    seen = []
    orig = _SUPERVISOR_COMMAND
    monkeypatch.setattr(runtime.Supervisor, "command", lambda self, peak, over: seen.append((peak, over)) or orig(self, peak, over))
    clock = FakeClock()
    link = _ScriptedLink(batches, clock)
    n = len(batches)
    ctl = runtime.Controller(d, link, options=runtime.Options(core=which, duration=(n - 5) * d.dt, supervise=supervise),
                             clock=clock)
    ctl.amp_state = runtime.State.ARMED
    reason = ctl.run(arm=False)
    sp = [m.voltages for m in link.sent if type(m).__name__ == "Setpoint"]
    return reason, ctl, sp, seen


@needs_c
def test_the_loop_sends_the_same_setpoints_in_both_cores(monkeypatch):
    """The loop itself (fake clock, scripted amplifier) with core c and core python: the same
    setpoints, supervisor inputs (peak command, clamped), clamped count, max command and sent
    volts, through lost samples, duplicates, several samples in one cycle, a late sample and a
    mid-run handshake that lowers the
    effective clamp to one LSB below the design's (the acceptance rule's lowest): the C core's limit
    follows it, so no setpoint exceeds it."""
    from firmware_protocol.messages import Handshake, InputChannel, InputKind, OutputChannel

    d = _strong_design()
    c0 = float(d.clamp[0])
    kinds = {"strain": InputKind.STRAIN, "displacement": InputKind.DISPLACEMENT}
    ins = tuple(InputChannel(kinds[k], f) for k, f in zip(d.meta["sensor_kinds"], d.meta["sensor_full_scale"]))
    low = c0 - 0.9 * 1.25 * c0 / 32767
    hs = Handshake((OutputChannel(1.25 * c0, low),), ins, rate_hz=5000, node_id=1, seq=0, session=1)
    assert runtime.check_handshake(d, hs) == []
    runs = {}
    for which in ("c", "python"):
        # readings that drive the command into the clamp from cycle 1500 on (the handshake at 1000)
        runs[which] = _run_loop(d, which, _script(d, 3000, np.random.default_rng(4), 1000, hs, burst_from=1500),
                                monkeypatch, supervise=False)
    (rc, cc, spc, sc), (rp, cp, spp, sp_) = runs["c"], runs["python"]
    assert rc == rp == runtime.ExitReason.DURATION
    assert cc.summary()["core"] == "c" and cp.summary()["core"] == "python"
    assert len(spc) == len(spp) > 2500 and cc.stats.setpoints == cp.stats.setpoints
    np.testing.assert_allclose(np.array(spc), np.array(spp), rtol=1e-12, atol=1e-12 * c0)
    assert [o for _, o in sc] == [o for _, o in sp_] and any(o for _, o in sc)
    np.testing.assert_allclose([p for p, _ in sc], [p for p, _ in sp_], rtol=1e-12, atol=1e-12 * c0)
    for f in ("clamped", "sample_gaps", "stale_cycles", "waited", "samples"):
        assert getattr(cc.stats, f) == getattr(cp.stats, f), f
    assert cc.stats.max_command_v == pytest.approx(cp.stats.max_command_v, rel=1e-12)
    assert cc.stats.max_sent_v == cp.stats.max_sent_v == pytest.approx(low, rel=1e-15)
    assert list(cc._core.limit) == cc._limit == cp._limit == [low]
    assert all(abs(v) <= low for s in spc for v in s)


@needs_c
@pytest.mark.parametrize("readings", ["burst", "nan"])
def test_the_guards_and_nan_act_alike_in_both_cores(monkeypatch, readings):
    """A step to 30 % of the sensors' full scale at cycle 800 (the command leaps and stays at the
    clamp): the same guard trips at the same setpoint in both cores, after the same commands, and
    the run ends in 0 V. NaN readings from cycle 800 on, with the guards off (else the ADC guard
    stops the run first): every command is NaN, sent as 0 V and counted as clamped, and reaches the supervisor as a
    clamped command of peak 0 V (abs(NaN) > peak is false), alike."""
    d = _strong_design()
    out = {}
    for which in ("c", "python"):
        b = _script(d, 3000, np.random.default_rng(5), burst_from=800)
        if readings == "nan":
            for batch in b[800:]:
                for i, m in enumerate(batch):
                    if type(m) is Sample:
                        batch[i] = Sample(m.seq, m.device_time_us, (float("nan"),) * d.n_inputs)
        out[which] = _run_loop(d, which, b, monkeypatch, supervise=readings != "nan")
    (rc, cc, spc, sc), (rp, cp, spp, sp_) = out["c"], out["python"]
    assert len(spc) == len(spp) and spc[-1] == spp[-1] == (0.0,) * d.n_outputs  # safe_stop's 0 V
    np.testing.assert_allclose(np.array(spc), np.array(spp), rtol=1e-12, atol=1e-12 * float(d.clamp[0]))
    assert [o for _, o in sc] == [o for _, o in sp_]
    assert cc.stats.clamped == cp.stats.clamped > 0 and cc.stats.faults == cp.stats.faults
    if readings == "burst":
        assert rc == rp and rc in runtime.FAULTS and 800 < len(spc) < 1500, (rc, len(spc))
    else:
        assert rc == rp == runtime.ExitReason.DURATION
        assert cc.stats.clamped == cp.stats.clamped >= len(spc) - 800 - 10
        assert all(v == 0.0 for s in spc[810:] for v in s) and all(p == 0.0 and o for p, o in sc[810:])


@needs_c
def test_an_update_overridden_is_clamped_from_what_it_returns():
    """A caller that wraps ``update`` (as a sweep adds its plan) gets its own voltages clamped and
    sent, not the core's: the loop takes the core's clamp only for the runtime's own update."""
    from plant_emulator.realtime import FakeClock

    d = rd.build(rigmod.load("steel-cantilever"), 5000, check_truth=False)
    clock = FakeClock()
    link = _ScriptedLink(_script(d, 300, np.random.default_rng(6)), clock)
    ctl = runtime.Controller(d, link, options=runtime.Options(core="c", duration=250 * d.dt, supervise=False,
                                                              saturation_time=0), clock=clock)
    inner = ctl.update
    ctl.update = lambda s: None if (v := inner(s)) is None else v + 1e6  # noqa: E731
    ctl.amp_state = runtime.State.ARMED
    assert ctl.run(arm=False) == runtime.ExitReason.DURATION and ctl.core == "c"
    sp = [m.voltages for m in link.sent if type(m).__name__ == "Setpoint"]
    assert len(sp) > 200 and all(s == (float(d.clamp[0]),) for s in sp[:-3])  # the last three: safe_stop's 0 V
    assert ctl.stats.clamped == len(sp) - 3
