"""The loop kernel's policies on a fake clock (as ros2_control tests its sleeping policies):
deadlines, the overrun policy, histograms, the guards, housekeeping, exit reasons, and the
thresholds the supervision derives from a design. No test here depends on real time."""
from __future__ import annotations

import gc
import math

import numpy as np
import pytest

from plant_emulator.realtime import (FAULTS, MAX_SLEEP, BlockFraction, ExitReason, FakeClock, Growth, Histogram,
                                     Periodic, Rate, Timeout, WindowCount, frozen_gc)

P = 200_000  # ns: a 5 kHz period


def test_rate_keeps_absolute_deadlines_without_drift():
    c = FakeClock(1000)
    r = Rate(P, c)
    for k in range(1, 1001):
        r.tick()
        c.advance(37_000)  # work takes 37 us
        assert r.wait() == 0  # the fake clock wakes exactly at the deadline
        assert c.now_ns() == 1000 + k * P
    assert r.missed == 0


def test_an_overrun_skips_whole_periods_and_never_bursts():
    c = FakeClock(0)
    r = Rate(P, c)
    assert r.wait() == 0
    c.advance(3 * P + 50_000)  # cycle 0 stalls for 3.25 periods
    r.tick()
    late = r.wait()
    # Cycles 1 and 2 are gone (skipped and counted); cycle 3 runs now, 50 us late.
    assert (r.skipped, r.missed, r.k, late) == (2, 2, 3, 50_000)
    assert r.deadline == r.k * P and r.deadline <= c.now_ns() < r.deadline + P
    r.tick()
    assert r.wait() == 0 and r.skipped == 0  # the next one is on time again: no burst
    assert r.missed == 2


def test_less_than_a_period_late_is_lateness_not_a_miss():
    c = FakeClock(0)
    r = Rate(P, c)
    r.wait()
    c.advance(P + P - 1)
    r.tick()
    assert r.wait() == P - 1 and r.skipped == 0 and r.missed == 0


def test_a_far_deadline_is_waited_in_slices_that_ask_stop():
    """A huge period (a design with dt = 1000 s) must not make the loop deaf to a signal: the
    wait asks stop() every MAX_SLEEP and gives up when it is true."""
    c = FakeClock(0)
    r = Rate(10**12, c)
    r.tick()
    asked = []

    def stop():
        asked.append(c.now_ns())
        return len(asked) >= 3

    assert r.wait(stop) is None
    assert c.now_ns() == 3 * int(MAX_SLEEP * 1e9)


def test_histogram_percentiles_are_nearest_rank():
    h = Histogram()
    for us in range(1, 101):
        h.add_ns(us * 1000 + 999)  # whole microseconds: the bin of 1..100 us
    assert h.percentile(50) == 50.0 and h.percentile(99) == 99.0 and h.percentile(100) == 100.0
    assert h.summary()["max"] == 100.0 and h.n == 100
    h.add_ns(-5)  # never negative
    h.add_ns(10**12)  # the last bin holds everything above
    assert h.counts[0] == 1 and h.counts[-1] == 1 and h.max_us == 10**9
    assert Histogram().percentile(50) is None
    # the same as numpy's "inverted_cdf" (nearest rank) on the bin values
    rng = np.random.default_rng(1)
    x = rng.integers(0, 500, 2001)
    g = Histogram()
    for v in x:
        g.add_ns(int(v) * 1000)
    for p in (1, 50, 90, 99, 99.9):
        assert g.percentile(p) == np.percentile(x, p, method="inverted_cdf")


def test_window_count_is_a_sliding_window():
    g = WindowCount(10, 3, ExitReason.SATURATED, "commands clamped")
    # two events every ten cycles never trip it, however long
    for k in range(1000):
        assert not g.add(k % 10 in (0, 5))
    assert g.count == 2
    # three inside any ten do
    seq = [True, False, False, False, False, False, False, False, True, True]
    trips = [g.add(e) for e in seq]
    assert trips[-1] and not any(trips[:-1])
    assert "3 of the last 10 commands clamped" in g.message()
    with pytest.raises(ValueError):
        WindowCount(3, 4, ExitReason.SATURATED)


def test_window_count_of_n_in_a_row():
    g = WindowCount(5, 5, ExitReason.SATURATED)
    assert not any(g.add(True) for _ in range(4))
    assert not g.add(False)
    assert not any(g.add(True) for _ in range(4))
    assert g.add(True)


def test_block_fraction_of_missed_periods():
    g = BlockFraction(100, 0.5, ExitReason.OVERRUN, "missed")
    # one miss per executed cycle: half the periods missed, at the limit, not above
    assert not any(g.add(1, 2) for _ in range(200))
    # two misses per executed cycle: 2/3 missed
    res = [g.add(2, 3) for _ in range(34)]
    assert res[-1] and not any(res[:-1]) and g.last == pytest.approx(2 / 3)
    assert "67% of 100 periods" in g.message()


def test_growth_trips_on_exponential_growth_only():
    def peaks(values, block=10):
        return [v for v in values for _ in range(block)]

    g = Growth(10, math.sqrt(2), 3, 1.0, ExitReason.DIVERGING, "the command", " V")
    # linear build-up from rest (a resonant load on a stable loop): block peaks 1, 2, 3, ... never trip
    assert not any(g.add(x) for x in peaks(range(1, 200)))
    g = Growth(10, math.sqrt(2), 3, 1.0, ExitReason.DIVERGING, "the command", " V")
    # an impulse: one jump, then decay, never trips
    assert not any(g.add(x) for x in peaks([0.1, 100.0, 60.0, 36.0, 500.0, 300.0]))
    g = Growth(10, math.sqrt(2), 3, 1.0, ExitReason.DIVERGING, "the command", " V")
    # exponential growth at 1.5x a block: trips on the third growing block above the floor
    vals = [0.5 * 1.5 ** i for i in range(12)]  # 0.5, 0.75, 1.125 (above the floor), 1.69, 2.53
    res = [g.add(x) for x in peaks(vals)]
    first = res.index(True)
    assert first == 10 * 5 - 1  # blocks 3, 4, 5 grew above the floor: tripped at the end of block 5
    assert "in each of 3 blocks" in g.message()
    # the same growth below the floor never trips
    g = Growth(10, math.sqrt(2), 3, 1e6, ExitReason.DIVERGING)
    assert not any(g.add(x) for x in peaks(vals))


def test_timeout_and_periodic_on_the_clock():
    t = Timeout(200_000_000, ExitReason.STATUS_LOST, "status", now=0)
    assert not t.expired(200_000_000) and t.expired(200_000_001)
    t.feed(150_000_000)
    assert not t.expired(350_000_000) and t.expired(350_000_001)
    assert "no status for more than 0.2 s" in t.message()
    # counted in samples received: a stall in which nothing arrives does not count
    t = Timeout(1000, ExitReason.STATUS_LOST, "status", 0, 2e-4, "samples received")
    assert not t.expired(1000) and t.expired(1001)
    assert t.message() == "no status for more than 0.2 s (1000 samples received)"
    p = Periodic(20_000_000, now_ns=0)  # a heartbeat every 20 ms
    fired = [now for now in range(0, 200_000_000, P) if p.due(now)]
    assert fired == list(range(20_000_000, 200_000_000, 20_000_000))
    # after a stall of 100 ms it fires once, not five times, then a whole period on
    assert p.due(300_000_000) and not p.due(300_000_000 + P) and p.due(320_000_000)


def test_frozen_gc_unfreezes_on_every_way_out():
    before = gc.get_freeze_count()
    with frozen_gc():
        assert gc.get_freeze_count() >= before
    assert gc.get_freeze_count() == 0
    with pytest.raises(KeyError):
        with frozen_gc():
            raise KeyError("x")
    assert gc.get_freeze_count() == 0


def test_exit_reasons_are_strings_and_say_if_they_are_faults():
    import json

    assert ExitReason.SATURATED == "saturated" and str(ExitReason.DIVERGING) == "diverging"
    assert f"{ExitReason.LINK_LOSS}" == "link_loss" and json.dumps(ExitReason.OVERRUN) == '"overrun"'
    assert not ExitReason.DURATION.fault and not ExitReason.STOPPED.fault
    assert set(FAULTS) == {r.value for r in ExitReason} - {"duration", "stopped"}
    assert "amplifier_disarmed" in FAULTS and "handshake_changed" in FAULTS and "status_lost" in FAULTS


# ---------------------------------------------------------------- thresholds from the design

@pytest.fixture(scope="module")
def design():
    from controller.method import runtime_design as rd
    from plant_emulator.model import rig as rigmod

    return rd.build(rigmod.load("steel-cantilever"))


def test_thresholds_follow_the_design(design):
    """The slowest period comes from the design's A (the first mode, 137.7 Hz on the built-in
    cantilever at 5 kHz: 37 samples), the windows are whole numbers of it, the growth floor 5 %
    of the clamp, the overrun limit 2/3 (the design tolerates two late samples)."""
    from controller.runtime.supervision import Thresholds, slowest_period

    f1 = design.meta["frequencies_hz"][0]
    assert slowest_period(design.A, design.dt) == pytest.approx(1 / f1, rel=1e-6)
    t = Thresholds.derive(design, list(design.clamp))
    assert t.slowest_period_s == pytest.approx(1 / f1, rel=1e-9)
    per = math.ceil(1 / f1 / design.dt)
    assert (t.growth_block, t.window_cycles, t.clamped_limit) == (per, 4 * per, per)
    assert t.growth_floor_v == pytest.approx(0.05 * 4200)
    assert t.overrun_fraction == pytest.approx(2 / 3) and t.overrun_block == 5000
    assert t.status_timeout_s == pytest.approx(0.2) and t.loss_periods == 1000
    # another rate, another design: the numbers move with it
    from controller.method import runtime_design as rd
    from plant_emulator.model import rig as rigmod

    d2 = rd.build(rigmod.load("steel-cantilever"), 2000)
    t2 = Thresholds.derive(d2, list(d2.clamp))
    # (the design's modes above 1 kHz alias in its discrete A: the period is the design's f1, not an alias)
    assert t2.growth_block == math.ceil(1 / f1 / d2.dt) < per


def test_a_delay_state_does_not_count_as_the_slowest_mode():
    """A design whose state carries pure delays (eigenvalues at 0) or integrators (at 1): only
    oscillatory eigenvalues set the period."""
    from controller.runtime.supervision import slowest_period

    dt = 1e-4
    w = 2 * np.pi * 50
    rot = np.array([[np.cos(w * dt), -np.sin(w * dt)], [np.sin(w * dt), np.cos(w * dt)]])
    A = np.zeros((4, 4))
    A[:2, :2], A[2, 2], A[3, 3] = rot, 0.0, 1.0
    assert slowest_period(A, dt) == pytest.approx(0.02)
    assert slowest_period(np.eye(2), dt) == 8 * dt


def test_supervisor_guards_in_order(design):
    from controller.runtime.supervision import Supervisor

    s = Supervisor(design, list(design.clamp))
    n = s.t.window_cycles
    # clamped commands: trips after a quarter of the window
    hits = [s.command(4200.0, True) for _ in range(n)]
    first = next(i for i, g in enumerate(hits) if g is not None)
    assert first == s.t.clamped_limit - 1 and hits[first].reason == ExitReason.SATURATED
    # readings at full scale
    s = Supervisor(design, list(design.clamp))
    fs = design.meta["sensor_full_scale"]
    ok = [0.5 * f for f in fs]
    sat = [fs[0]] + ok[1:]
    assert all(s.readings(ok) is None for _ in range(10 * n))
    res = [s.readings(sat) for _ in range(n)]
    assert res[s.t.adc_limit - 1] is not None and res[s.t.adc_limit - 1].reason == ExitReason.ADC_SATURATED
    # overrun
    s = Supervisor(design, list(design.clamp))
    assert all(s.cycle(1) is None for _ in range(5000))  # half missed: tolerated
    res = [s.cycle(3) for _ in range(2000)]
    assert any(g is not None and g.reason == ExitReason.OVERRUN for g in res)
    # no guards
    s = Supervisor(design, list(design.clamp), growth=False, clamp_guard=False, guards=False)
    assert all(s.command(1e9, True) is None for _ in range(n)) and s.readings(sat) is None and s.cycle(100) is None


def test_the_law_is_pluggable(design):
    """``Controller(..., law=obj)``: the loop calls ``obj(k, x)`` per sample with the index of the
    sample from which the voltage is held and the observer's prediction for it (what
    ``piezohil sweep`` uses to drive an excitation under the same supervision)."""
    from controller.runtime import loop as runtime
    from firmware_protocol.messages import Sample

    calls = []

    class Excite:
        feedback = False  # not a feedback law: its command may grow by design (no growth guard)
        window = 0

        def __call__(self, k, x):
            calls.append((k, x.copy()))
            return [10.0 * math.sin(2 * math.pi * 100.0 * k * design.dt)]

    ctl = runtime.Controller(design, link=None, law=Excite())
    zeros = tuple(0.0 for _ in range(design.n_inputs))
    out = [ctl.update(Sample(k, k * 200, zeros)) for k in range(5)]
    assert [k for k, _ in calls] == [1, 2, 3, 4, 5]
    assert out[1][0] == pytest.approx(10.0 * math.sin(2 * math.pi * 100.0 * 2 * design.dt))
    assert calls[0][1].shape == (design.n_states,)
    # the default is the design's feedback law, -K[w] x
    ctl = runtime.Controller(design, link=None)
    ctl.x[:] = 1e-6
    v = ctl.update(Sample(0, 0, zeros))
    assert np.allclose(v, -(design.K[design.window_at(1)] @ ctl.x))


def test_effective_clamp_is_the_smaller_limit(design):
    from controller.runtime import loop as runtime
    from firmware_protocol.messages import Handshake, InputChannel, InputKind, OutputChannel

    c = float(design.clamp[0])
    kinds = {"strain": InputKind.STRAIN, "displacement": InputKind.DISPLACEMENT}
    ins = tuple(InputChannel(kinds[k], f) for k, f in zip(design.meta["sensor_kinds"], design.meta["sensor_full_scale"]))
    lsb = 1.25 * c / 32767
    # Protocol v2's acceptance rule: an amplifier limit from one LSB below the clamp to 1 % above.
    for limit, want in ((c - 0.5 * lsb, c - 0.5 * lsb), (1.01 * c, c)):
        hs = Handshake((OutputChannel(1.25 * c, limit),), ins, rate_hz=5000, node_id=1, seq=0)
        assert runtime.check_handshake(design, hs) == []
        assert runtime.effective_clamp(design, hs) == [pytest.approx(want, rel=1e-12)]
    hs = Handshake((OutputChannel(1.25 * c, 0.99 * c),), ins, rate_hz=5000, node_id=1, seq=0)
    assert runtime.check_handshake(design, hs)  # the amplifier would reject the largest setpoints
    assert runtime.effective_clamp(design, hs) == [pytest.approx(0.99 * c)]
    assert runtime.effective_clamp(design, None) == [c]


class _FakeLink:
    """Just enough of a link for start-up logic: queued messages in, sent messages recorded."""

    url = "fake://"

    def __init__(self, queued):
        self.queued, self.sent, self.handshake, self.counters = list(queued), [], None, None

    def recv_all(self):
        out, self.queued = self.queued, []
        return out

    def recv(self, timeout=None):
        return self.queued.pop(0) if self.queued else None

    def send(self, m):
        self.sent.append(m)


def test_a_beam_beyond_the_sensors_range_is_not_armed(design):
    """Samples at full scale before arming (a beam still ringing after a diverged run): the run
    ends adc_saturated, a fault, with 0 V + DISARM sent and never ARM."""
    from controller.runtime import loop as runtime
    from firmware_protocol.messages import Command, CommandCode, Sample

    fs = design.meta["sensor_full_scale"]
    link = _FakeLink([Sample(1, 200, tuple([fs[0]] + [0.0] * (len(fs) - 1)))])
    ctl = runtime.Controller(design, link, clock=FakeClock())
    assert ctl.run() == ExitReason.ADC_SATURATED and ctl.summary()["fault"]
    codes = [int(m.code) for m in link.sent if isinstance(m, Command)]
    assert int(CommandCode.ARM) not in codes and int(CommandCode.DISARM) in codes
    assert "full scale before arming" in ctl.stats.faults[0]


def test_a_stop_before_arming_never_arms(design):
    from controller.runtime import loop as runtime
    from firmware_protocol.messages import Command, CommandCode

    link = _FakeLink([])
    ctl = runtime.Controller(design, link, clock=FakeClock())
    assert ctl.run(stop=lambda: True) == ExitReason.STOPPED
    assert int(CommandCode.ARM) not in [int(m.code) for m in link.sent if isinstance(m, Command)]


class _ScriptedLink:
    """Samples that arrive at scripted instants of a FakeClock: ``recv(timeout)`` moves the clock
    to the next arrival (or by the timeout), as a blocking read would; ``recv_all`` takes what
    has arrived by now. Sent messages are kept."""

    url = "scripted://"

    def __init__(self, clock, arrivals):
        self.clock, self.arrivals, self.sent = clock, list(arrivals), []
        self.handshake, self.write_timeout = None, 0.0
        self.counters = types.SimpleNamespace(messages_received=0, frames_bad=0)

    def recv_all(self):
        out = []
        while self.arrivals and self.arrivals[0][0] <= self.clock.t:
            out.append(self.arrivals.pop(0)[1])
        return out

    def recv(self, timeout=None):
        limit = self.clock.t + round((timeout or 0.0) * 1e9)
        if self.arrivals and self.arrivals[0][0] <= limit:
            self.clock.t = max(self.clock.t, self.arrivals[0][0])
            return self.arrivals.pop(0)[1]
        self.clock.t = limit
        return None

    def send(self, m):
        self.sent.append(m)


import types  # noqa: E402


def _run_scripted(design, arrivals, loss_periods=50, slow_at=None, slow_ns=0):
    """The loop alone (no arming) on scripted sample arrivals, the law taking ``slow_ns`` of the
    clock for sample ``slow_at``; the controller, its reason and the setpoints sent."""
    from controller.runtime import loop as runtime
    from controller.runtime.supervision import Supervisor
    from firmware_protocol.messages import Setpoint

    clock = FakeClock(arrivals[0][0])
    link = _ScriptedLink(clock, arrivals[1:])
    law = runtime.FeedbackLaw(design)

    def slow_law(k, x):
        if k == slow_at + 1:  # the law is asked for the voltage from the next sample on
            clock.advance(slow_ns)
        return law(k, x)

    slow_law.window = 0
    ctl = runtime.Controller(design, link, options=runtime.Options(loss_periods=loss_periods, supervise=False),
                             law=slow_law, clock=clock)
    ctl.supervisor = sup = Supervisor(design, ctl._limit, loss_periods, now_ns=clock.t, growth=False,
                                      clamp_guard=False, guards=False)
    ctl._pending = [arrivals[0][1]]
    reason = ctl._loop(lambda: False, sup)
    return ctl, reason, [m for m in link.sent if isinstance(m, Setpoint)]


def test_the_loop_wakes_on_the_sample_and_counts_what_it_could_not_answer(design):
    """The device is the clock master: each cycle runs on its sample's arrival (lateness from the
    earliest arrival seen: 0 or 15 us here). A cycle that takes 2.2 periods (sample 100) leaves
    sample 101 superseded by 102 before it is answered: one missed period, and 102 starts 40 us
    late. A sample that never comes (50) is one stale cycle, not a miss of ours; one delivered a
    period late together with the next (150) is a stale cycle too, not also a miss. Samples that
    stop end in link loss after loss_periods stale cycles."""
    from firmware_protocol.messages import Sample

    T = round(design.dt * 1e9)
    zeros = tuple(0.0 for _ in range(design.n_inputs))
    t0 = 10**9 + 30_000
    arrivals = []
    for k in range(200):
        if k == 50:
            continue  # lost: never arrives
        t = t0 + k * T + (15_000 if k % 2 else 0)
        if k == 150:
            t = t0 + 151 * T + 15_000  # held back and delivered with 151
        arrivals.append((t, Sample(k, round(k * T / 1000), zeros)))
    arrivals.sort(key=lambda a: a[0])
    ctl, reason, setpoints = _run_scripted(design, arrivals, loss_periods=50, slow_at=100, slow_ns=round(2.2 * T))
    st = ctl.stats
    assert reason == ExitReason.LINK_LOSS
    assert st.samples == 199 and st.sample_gaps == 1  # all but 50 reach the observer
    assert st.missed == 1  # 101 only
    assert st.stale_cycles == 1 + 1 + 50  # 50, 150, then 50 in a row after the last sample
    assert len(setpoints) == st.setpoints == 197  # 101 and 150 were folded into the next one's cycle
    # 40 us less the reference's creep (1/4096 of a period a cycle since the last on-time sample)
    assert st.late.max_us == 39 and st.late.percentile(50) in (0.0, 14.0, 15.0)
