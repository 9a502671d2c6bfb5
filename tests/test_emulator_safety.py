"""Safety state machine, without a link (the two-process tests repeat the key cases over one)."""
from __future__ import annotations

import math

from plant_emulator.safety import ARMED, ESTOP, FAULT, IDLE, Safety


def _armed(**kw):
    s = Safety([100.0, 50.0], watchdog=0.01, tolerance=[0.01, 0.01], **kw)
    assert s.arm(0.0)
    return s


def test_outputs_stay_at_zero_until_armed():
    s = Safety([100.0], watchdog=0.01)
    assert s.setpoint(1, [10.0]) == "not_armed"
    assert s.tick(0.0) == [0.0] and s.state == IDLE
    s.arm(0.0)
    assert s.setpoint(2, [10.0]) is None
    assert s.tick(0.0001) == [10.0]


def test_rejections_by_reason_and_newest_valid_wins():
    s = _armed(stale=0.005)
    assert s.setpoint(10, [1.0, 2.0]) is None
    assert s.setpoint(11, [3.0, 4.0]) is None  # supersedes 10 in the same step
    assert s.setpoint(11, [5.0, 5.0]) == "out_of_sequence"
    assert s.setpoint(9, [5.0, 5.0]) == "out_of_sequence"
    assert s.setpoint(12, [math.nan, 0.0]) == "not_finite"
    assert s.setpoint(12, [0.0, 50.02]) == "beyond_limit"  # not clamped into use
    assert s.setpoint(12, [0.0]) == "channels"
    assert s.setpoint(12, [0.0, 0.0], age=0.006) == "stale"
    assert s.tick(0.001) == [3.0, 4.0]
    assert s.superseded == 1 and s.accepted == 2
    assert dict(s.rejected) == {"out_of_sequence": 2, "not_finite": 1, "beyond_limit": 1,
                                "channels": 1, "stale": 1}
    # Within one LSB of the limit is accepted, and the output is clamped to the limit.
    assert s.setpoint(13, [100.005, -50.0]) is None
    assert s.tick(0.002) == [100.0, -50.0]


def test_sequence_wraps_modulo_2_16():
    s = _armed()
    assert s.setpoint(65535, [0.0, 0.0]) is None
    assert s.setpoint(0, [1.0, 0.0]) is None
    assert s.setpoint(65535, [0.0, 0.0]) == "out_of_sequence"


def test_watchdog_trips_to_fault_and_needs_clear_and_rearm():
    s = _armed()
    s.setpoint(1, [20.0, 0.0])
    assert s.tick(0.001) == [20.0, 0.0]
    assert s.tick(0.0105) == [20.0, 0.0]  # 9.5 ms since the last valid setpoint: fine
    assert s.tick(0.0115) == [0.0, 0.0] and s.state == FAULT and s.faults & (1 << 3)
    assert s.watchdog_trips == 1
    assert s.setpoint(2, [1.0, 0.0]) == "not_armed"
    assert not s.arm(0.02)  # refused while faulted
    s.clear_fault()
    assert s.state == IDLE and s.faults == 0
    assert s.arm(0.03) and s.state == ARMED
    assert s.setpoint(1, [5.0, 0.0]) is None  # a new session may restart its sequence


def test_watchdog_runs_from_arming():
    s = _armed()
    assert s.tick(0.0099) == [0.0, 0.0] and s.state == ARMED
    s.tick(0.0101)
    assert s.state == FAULT


def test_estop_latches_until_clear_fault():
    s = _armed()
    s.setpoint(1, [20.0, 0.0])
    s.tick(0.001)
    s.estop()
    assert s.tick(0.0011) == [0.0, 0.0] and s.state == ESTOP and s.faults & (1 << 5)
    assert not s.arm(0.002)
    s.disarm()
    assert s.state == ESTOP
    s.clear_fault()
    assert s.state == IDLE
    assert s.arm(0.003)
