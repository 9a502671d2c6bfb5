"""The amplifier's safety logic: arming, setpoint validation, watchdog and e-stop.

States are the protocol's (:class:`firmware_protocol.messages.State` values, mirrored here so
the logic can be tested without a link):

- IDLE: outputs 0 V, setpoints rejected ("not_armed"). ARM -> ARMED.
- ARMED: the newest valid setpoint is the output target. A setpoint is valid when it has the
  right channel count, finite values within +-limit (plus one LSB of the wire scaling, the
  rounding a controller that sends exactly the clamp may meet), a sequence number newer than the
  last accepted (modulo 2^16, a forward step of 1..32767) and is not older than ``stale`` s on
  arrival. Invalid ones are rejected and counted by reason, never clamped into use.
  DISARM -> IDLE. No valid setpoint for ``watchdog`` s (the timer starts at ARM) -> FAULT with
  the WATCHDOG bit.
- FAULT: outputs 0 V until CLEAR_FAULT (-> IDLE; the controller must re-arm).
- ESTOP (from any state): outputs 0 V, latched until CLEAR_FAULT (-> IDLE).
"""
from __future__ import annotations

import math
from collections import Counter
from typing import Sequence

IDLE, ARMED, FAULT, ESTOP = 0, 1, 2, 3
STATE_NAMES = {IDLE: "IDLE", ARMED: "ARMED", FAULT: "FAULT", ESTOP: "ESTOP"}
FAULT_WATCHDOG = 1 << 3
FAULT_ESTOP = 1 << 5

#: Reasons a setpoint is rejected (keys of ``Safety.rejected``).
REASONS = ("not_armed", "channels", "not_finite", "beyond_limit", "out_of_sequence", "stale")


class Safety:
    """``limits`` [V] per channel; ``tolerance`` [V] per channel accepted above the limit (the
    wire's LSB); ``watchdog`` [s]; ``stale`` [s] (0 = no age check)."""

    def __init__(self, limits: Sequence[float], watchdog: float, stale: float = 0.0,
                 tolerance: Sequence[float] | None = None):
        self.limits = [float(v) for v in limits]
        self.m = len(self.limits)
        tol = [0.0] * self.m if tolerance is None else [float(t) for t in tolerance]
        self.accept_limit = [lim + t for lim, t in zip(self.limits, tol)]
        self.watchdog = float(watchdog)
        self.stale = float(stale)
        self.state = IDLE
        self.faults = 0
        self.faults_seen = 0  # every fault bit ever raised (faults clears on CLEAR_FAULT)
        self.target = [0.0] * self.m
        self.last_seq: int | None = None
        self.last_valid = -math.inf  # time [s] of the last valid setpoint (or of ARM)
        self.accepted = 0
        self.superseded = 0  # valid setpoints replaced by a newer one before they were applied
        self.rejected: Counter = Counter()
        self.commands: Counter = Counter()
        self.commands_refused: Counter = Counter()
        self.watchdog_trips = 0
        self.estops = 0
        self._pending: Sequence[float] | None = None

    @property
    def armed(self) -> bool:
        return self.state == ARMED

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    # ------------------------------------------------------------------ commands
    def arm(self, now: float) -> bool:
        if self.state == ARMED:
            return True
        if self.state != IDLE:
            self.commands_refused["ARM"] += 1
            return False
        self.state = ARMED
        self.last_seq = None  # a new session may start at any sequence number
        self.last_valid = now
        self.target = [0.0] * self.m
        self.commands["ARM"] += 1
        return True

    def disarm(self) -> None:
        self.commands["DISARM"] += 1
        if self.state == ARMED:
            self.state = IDLE
        self._safe()

    def estop(self) -> None:
        self.commands["ESTOP"] += 1
        self.estops += 1
        self.state = ESTOP
        self.faults |= FAULT_ESTOP
        self.faults_seen |= FAULT_ESTOP
        self._safe()

    def clear_fault(self) -> None:
        self.commands["CLEAR_FAULT"] += 1
        if self.state in (FAULT, ESTOP):
            self.state = IDLE
        self.faults = 0
        self._safe()

    def shutdown(self) -> None:
        """The emulator is stopping: outputs to 0 V, ARMED -> IDLE (faults stay reported)."""
        if self.state == ARMED:
            self.state = IDLE
        self._safe()

    def _safe(self) -> None:
        self.target = [0.0] * self.m
        self._pending = None

    # ------------------------------------------------------------------ setpoints
    def setpoint(self, seq: int, voltages: Sequence[float], age: float = 0.0) -> str | None:
        """Validate a received setpoint (``age`` [s] since it arrived); returns ``None`` if it
        is accepted as the newest, else the rejection reason (also counted)."""
        reason = self._check(seq, voltages, age)
        if reason is not None:
            self.rejected[reason] += 1
            return reason
        if self._pending is not None:
            self.superseded += 1
        self._pending = voltages
        self.last_seq = seq & 0xFFFF
        self.accepted += 1
        return None

    def _check(self, seq: int, voltages: Sequence[float], age: float) -> str | None:
        if self.state != ARMED:
            return "not_armed"
        if len(voltages) != self.m:
            return "channels"
        for v, lim in zip(voltages, self.accept_limit):
            if not math.isfinite(v):
                return "not_finite"
            if abs(v) > lim:
                return "beyond_limit"
        if self.last_seq is not None and not 0 < ((seq - self.last_seq) & 0xFFFF) < 0x8000:
            return "out_of_sequence"
        if self.stale > 0 and age > self.stale:
            return "stale"
        return None

    # ------------------------------------------------------------------ per step
    def tick(self, now: float) -> list[float]:
        """End of a step's message handling at time ``now`` [s]: apply the newest valid
        setpoint, run the watchdog; returns the target voltages (zeros unless ARMED)."""
        if self.state != ARMED:
            return self.target  # zeros: _safe() ran on every way out of ARMED
        if self._pending is not None:
            # Clamp defensively although validation bounded it: the tolerance may exceed it.
            self.target = [max(-lim, min(lim, v)) for v, lim in zip(self._pending, self.limits)]
            self._pending = None
            self.last_valid = now
        elif now - self.last_valid > self.watchdog:
            self.state = FAULT
            self.faults |= FAULT_WATCHDOG
            self.faults_seen |= FAULT_WATCHDOG
            self.watchdog_trips += 1
            self._safe()
        return self.target

    def summary(self) -> dict:
        return {
            "state": STATE_NAMES[self.state],
            "faults": self.faults,
            "faults_seen": self.faults_seen,
            "setpoints_accepted": self.accepted,
            "setpoints_superseded": self.superseded,
            "setpoints_rejected": {r: self.rejected.get(r, 0) for r in REASONS},
            "watchdog_trips": self.watchdog_trips,
            "estops": self.estops,
            "commands": dict(self.commands),
            "commands_refused": dict(self.commands_refused),
        }
