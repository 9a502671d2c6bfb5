"""Run-time supervision of the control loop: the guards of :mod:`plant_emulator.realtime`, with
thresholds derived from the saved design, that stop a loop which has gone wrong.

Everything is derived from the design's arrays and metadata, whatever its modes or state layout:

- ``T1``, the period of the slowest oscillation the observer models: the design's lowest
  ``frequencies_hz``, or, for a design that states none, from the eigenvalues of its discrete
  ``A`` (``f = |arg z| / (2 pi dt)``; delay or integrator states, at ``arg z = 0``, are ignored);
  at most 0.1 s. Every time window below is a whole number of ``T1``: one period is
  the shortest span over which a vibration's amplitude (a peak) is defined.
- **saturated** (clamped commands): a sliding window of ``4 T1``; it trips when a quarter of the
  window's commands (``T1`` worth of samples) had to be clamped. A loop that controls the beam
  clamps, if at all, near the peaks of a decaying response to a large hit; a loop that clamps a
  quarter of the time over four periods is not in the linear regime the design's stability proof
  covers. Clamped output before the trip is at most ``T1`` (7.3 ms on the built-in cantilever).
- **diverging** (exponential growth of the command): the peak ``|v|`` (before the clamp) over
  blocks of one ``T1``; ``3`` blocks in a row each ``sqrt 2`` x (energy 2x) larger than the one
  before, above 5 % of the clamp, trip it. The design's closed loop is checked stable, so on the
  design model a peak can only grow from an external load, and a bounded load drives a response
  from rest about linearly (block peaks 1, 2, 3, 4: ratios 2, 1.5, 1.33: at most two in a row above
  sqrt 2); three in a row means an amplitude growing at least ``ln 2 / (2 T1)`` per second
  (48 /s on the built-in cantilever), which only an unstable loop does. The 5 % floor keeps the
  test away from noise and small excitations.
- **adc_saturated**: a sliding window of ``4 T1``; it trips when, in a quarter of it, some sensor
  read at its full scale (``sensor_full_scale``, as the handshake reports it): the observer is blind
  while a reading is clipped.
- **overrun** (missed cycles): blocks of ``max(1 s, loss time)``; it trips when more than
  ``L / (L + 1)`` of a block's periods were missed (at least 1/4), where ``L`` is the number of late
  samples the design's stability check proved tolerable (``robust_to_late_setpoints``,
  ``robust_to_two_late_setpoints``: 0, 1 or 2). A missed cycle leaves the amplifier holding the last
  setpoint one sample longer: past that fraction the average setpoint is later than the design
  tolerates.
- **status_lost**: no Status from the amplifier while the samples of the design's loss time
  (``loss_periods``, at least 0.1 s worth) were received: the protocol's heartbeat comes at 20 Hz or
  more (the emulator's at 50 Hz). Counted in samples received, so a stall of the controller
  process (during which the amplifier drops statuses and samples alike) does not count.
- The amplifier's state (it left ARMED: **amplifier_disarmed**, or FAULT/ESTOP:
  **amplifier_fault**) and a new handshake mid-run (**handshake_changed** on a mismatch) are
  checked by the controller as the messages arrive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_emulator.realtime import BlockFraction, ExitReason, Growth, Timeout, WindowCount

GROWTH_RATIO = math.sqrt(2.0)  #: per-block peak ratio that counts as growth (energy 2x)
GROWTH_RUNS = 3  #: blocks in a row
GROWTH_FLOOR = 0.05  #: of the clamp: peaks below this are never judged
WINDOW_PERIODS = 4  #: sliding windows in slowest periods
WINDOW_FRACTION = 0.25  #: of a window: clamped or saturated commands that trip
MIN_STATUS_TIMEOUT = 0.1  #: s
OVERRUN_BLOCK = 1.0  #: s: missed cycles are judged over blocks this long (a stall is not a loaded host)
MAX_PERIOD = 0.1  #: s: a slower mode (quasi-static) does not stretch the windows beyond this


def slowest_period(A: np.ndarray, dt: float) -> float:
    """The period [s] of the slowest oscillatory mode of the discrete ``A`` (step ``dt``); ``dt``
    times 8 if none oscillates; at most :data:`MAX_PERIOD`."""
    z = np.linalg.eigvals(A)
    ang = np.abs(np.angle(z))
    ang = ang[ang > 1e-9]
    if ang.size == 0:
        return 8 * dt
    return float(min(2 * np.pi * dt / ang.min(), MAX_PERIOD))


def tolerated_late_samples(stability: dict) -> int:
    """Late setpoints in a row the design's loop is robust to, from its stability verdicts."""
    s = stability.get("design", {})
    if s.get("robust_to_two_late_setpoints"):
        return 2
    return 1 if s.get("robust_to_late_setpoints") else 0


@dataclass
class Thresholds:
    """The supervision's numbers for one design (reported in the summary)."""

    slowest_period_s: float
    window_cycles: int
    clamped_limit: int
    adc_limit: int
    growth_block: int
    growth_floor_v: float
    overrun_block: int
    overrun_fraction: float
    status_timeout_s: float
    loss_periods: int

    @classmethod
    def derive(cls, d, clamp: list[float], loss_periods: int = 0) -> "Thresholds":
        dt = d.dt
        f = d.frequencies_hz
        # The design's own lowest frequency when it states one (a mode above the Nyquist rate
        # aliases to a low frequency in A's eigenvalues); else from A.
        T1 = min(1.0 / float(f[0]), MAX_PERIOD) if f and float(f[0]) > 0 else slowest_period(d.A, dt)
        per = max(1, math.ceil(T1 / dt))
        win = WINDOW_PERIODS * per
        loss = loss_periods or d.loss_periods
        L = tolerated_late_samples(d.stability)
        return cls(slowest_period_s=T1, window_cycles=win, clamped_limit=max(1, math.ceil(WINDOW_FRACTION * win)),
                   adc_limit=max(1, math.ceil(WINDOW_FRACTION * win)), growth_block=per,
                   growth_floor_v=GROWTH_FLOOR * min(clamp), overrun_block=max(round(OVERRUN_BLOCK / dt), loss),
                   overrun_fraction=max(0.25, L / (L + 1)), status_timeout_s=max(MIN_STATUS_TIMEOUT, loss * dt),
                   loss_periods=loss)


class Supervisor:
    """The guards of one run. ``command(peak, clamped)`` per setpoint, ``readings(r)`` per
    sample, ``cycle(skipped)`` per executed cycle: each returns the guard that tripped or None."""

    def __init__(self, d, clamp: list[float], loss_periods: int = 0, *, growth: bool = True,
                 clamp_guard: bool = True, guards: bool = True, now_ns: int = 0):
        self.t = t = Thresholds.derive(d, clamp, loss_periods)
        dt = d.dt
        self.clamped = (WindowCount(t.window_cycles, t.clamped_limit, ExitReason.SATURATED,
                                    "commands clamped", dt) if clamp_guard else None)
        self.growth = (Growth(t.growth_block, GROWTH_RATIO, GROWTH_RUNS, t.growth_floor_v, ExitReason.DIVERGING,
                              "the commanded voltage", " V", dt) if growth else None)
        self.adc = WindowCount(t.window_cycles, t.adc_limit, ExitReason.ADC_SATURATED,
                               "samples with a sensor at full scale", dt)
        self.overrun = BlockFraction(t.overrun_block, t.overrun_fraction, ExitReason.OVERRUN, "missed", dt)
        self.guards = guards  # False: the ADC and overrun guards are off too (tests of what lies beneath)
        # Counted in samples received, not in time: after a stall of this process (the amplifier
        # dropped what did not fit, statuses with samples) samples and statuses resume together.
        self.status = Timeout(round(t.status_timeout_s / dt), ExitReason.STATUS_LOST,
                              "status from the amplifier", 0, dt, "samples received")
        self._fs = [0.999 * f for f in d.sensor_full_scale]

    def command(self, peak: float, clamped: bool):
        g = self.clamped
        if g is not None and g.add(clamped):
            return g
        g = self.growth
        if g is not None and g.add(peak):
            return g
        return None

    def at_full_scale(self, r) -> bool:
        """Whether any reading of ``r`` is at its sensor's full scale."""
        return any(not -f < x < f for x, f in zip(r, self._fs))

    def readings(self, r):
        if not self.guards:
            return None
        at_fs = False
        for x, f in zip(r, self._fs):
            if not -f < x < f:
                at_fs = True
                break
        return self.adc if self.adc.add(at_fs) else None

    def cycle(self, skipped: int):
        if not self.guards:
            return None
        return self.overrun if self.overrun.add(skipped, skipped + 1) else None

    def describe(self) -> dict:
        return dict(self.t.__dict__)
