"""The amplifier's safety logic: sessions, arming, setpoint validation, watchdog, e-stop, faults.

States and fault bits are the protocol's (:class:`firmware_protocol.messages.State`,
:class:`~firmware_protocol.messages.Fault`; pure enums, so the logic is still tested without a
link); firmware_protocol/README.md has the full state table.

- IDLE: outputs 0 V, setpoints rejected ("not_armed"). ARM of the current session -> ARMED.
- ARMED: the newest valid setpoint is the output target. A setpoint is valid when it carries the
  current session, has the right channel count, finite values within +-limit (plus one LSB of the
  wire scaling, the rounding a controller that sends exactly the clamp may meet), a sequence
  number newer than the last accepted (modulo 2^16, a forward step of 1..32767) and is not older
  than ``stale`` s on arrival. Invalid ones are rejected and counted by reason, never clamped into
  use; one beyond the limit also raises the OVERVOLTAGE warning bit (the state stays ARMED).
  Only accepted setpoints feed the watchdog: none for ``watchdog`` s (the timer starts at ARM)
  -> FAULT with WATCHDOG. DISARM -> IDLE.
- FAULT: outputs 0 V until CLEAR_FAULT of the current session (-> IDLE; the controller re-arms).
- ESTOP (from any state, any session): outputs 0 V, latched until CLEAR_FAULT of the current
  session carrying the release key (``key == ESTOP_RELEASE_KEY``, the deliberate step).

Every way out of ARMED starts a new session (the next id), so nothing a controller sent in an
earlier session (a late or replayed frame) is accepted after it.
"""
from __future__ import annotations

import math
import random
from collections import Counter
from typing import Sequence

from firmware_protocol.layout import ESTOP_RELEASE_KEY
from firmware_protocol.messages import WARNING_FAULTS, Fault, State

IDLE, ARMED, FAULT, ESTOP = State.IDLE, State.ARMED, State.FAULT, State.ESTOP

#: Reasons a setpoint is rejected (keys of ``Safety.rejected``).
REASONS = ("not_armed", "session", "channels", "not_finite", "beyond_limit", "out_of_sequence", "stale")


def next_session(s: int) -> int:
    """The session after ``s``: 1..65535, cycling, never 0."""
    return s % 0xFFFF + 1


class Safety:
    """``limits`` [V] per channel; ``tolerance`` [V] per channel accepted above the limit (the
    wire's LSB); ``watchdog`` [s]; ``stale`` [s] (0 = no age check); ``session``: the first
    session id (None: a random one, as a bench amplifier draws at power-up)."""

    def __init__(self, limits: Sequence[float], watchdog: float, stale: float = 0.0,
                 tolerance: Sequence[float] | None = None, session: int | None = None):
        self.limits = [float(v) for v in limits]
        self.m = len(self.limits)
        tol = [0.0] * self.m if tolerance is None else [float(t) for t in tolerance]
        self.accept_limit = [lim + t for lim, t in zip(self.limits, tol)]
        self.watchdog = float(watchdog)
        self.stale = float(stale)
        self.session = session if session is not None else random.SystemRandom().randrange(1, 0x10000)
        if not 1 <= self.session <= 0xFFFF:
            raise ValueError(f"session must be 1..65535, got {self.session}")
        self.sessions = 1  # sessions started (this one included)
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
        self.commands_refused: Counter = Counter()  # by command name
        self.refusals: Counter = Counter()  # by "COMMAND:reason"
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
    def _refuse(self, name: str, why: str) -> bool:
        self.commands_refused[name] += 1
        self.refusals[f"{name}:{why}"] += 1
        return False

    def _session_ok(self, session: int | None) -> bool:
        return session is None or session == self.session  # None: a local (front-panel) action

    def _leave_armed(self) -> None:
        """Every way out of ARMED: 0 V and a new session."""
        self.session = next_session(self.session)
        self.sessions += 1
        self.last_seq = None

    def arm(self, now: float, session: int | None = None) -> bool:
        """ARM: only from IDLE and only with the current session."""
        if not self._session_ok(session):
            return self._refuse("ARM", "session")
        if self.state == ARMED:
            return True
        if self.state != IDLE:
            return self._refuse("ARM", State(self.state).name)
        self.state = ARMED
        self.faults &= ~WARNING_FAULTS
        self.last_seq = None  # a new arming may start at any sequence number
        self.last_valid = now
        self.target = [0.0] * self.m
        self.commands["ARM"] += 1
        return True

    def disarm(self) -> None:
        """DISARM (any session: a stop is never refused): ARMED -> IDLE; FAULT, ESTOP stay."""
        self.commands["DISARM"] += 1
        if self.state == ARMED:
            self.state = IDLE
            self._leave_armed()
        self._safe()

    def estop(self) -> None:
        """ESTOP (any session, any state): latched."""
        self.commands["ESTOP"] += 1
        self.estops += 1
        if self.state == ARMED:
            self._leave_armed()
        self.state = ESTOP
        self.faults |= int(Fault.ESTOP)
        self.faults_seen |= int(Fault.ESTOP)
        self._safe()

    def clear_fault(self, session: int | None = None, key: int = 0) -> bool:
        """CLEAR_FAULT of the current session: FAULT -> IDLE; ESTOP -> IDLE only with the release
        key; IDLE/ARMED: clears the warning bits (outputs untouched)."""
        if not self._session_ok(session):
            return self._refuse("CLEAR_FAULT", "session")
        if self.state == ESTOP and key != ESTOP_RELEASE_KEY and session is not None:
            return self._refuse("CLEAR_FAULT", "estop_key")
        self.commands["CLEAR_FAULT"] += 1
        if self.state in (FAULT, ESTOP):
            self.state = IDLE
            self.faults = 0
            self._safe()
        else:
            self.faults &= ~WARNING_FAULTS
        return True

    def fault(self, bit: int) -> None:
        """Raise a latching fault (WATCHDOG, COMM, PROTOCOL, ...): FAULT, 0 V. An ESTOP stays ESTOP."""
        self.faults |= bit
        self.faults_seen |= bit
        if self.state == ESTOP:
            return
        if self.state == ARMED:
            self._leave_armed()
        self.state = FAULT
        self._safe()

    def safe_stop(self) -> None:
        """The emulator is stopping: outputs to 0 V, ARMED -> IDLE (faults stay reported)."""
        if self.state == ARMED:
            self.state = IDLE
            self._leave_armed()
        self._safe()

    def _safe(self) -> None:
        self.target = [0.0] * self.m
        self._pending = None

    # ------------------------------------------------------------------ setpoints
    def setpoint(self, seq: int, voltages: Sequence[float], age: float = 0.0,
                 session: int | None = None) -> str | None:
        """Validate a received setpoint (``age`` [s] since it arrived, ``session`` it carries;
        None: a local call); returns ``None`` if it is accepted as the newest, else the rejection
        reason (also counted)."""
        reason = self._check(seq, voltages, age, session)
        if reason is not None:
            self.rejected[reason] += 1
            if reason == "beyond_limit":
                self.faults |= int(Fault.OVERVOLTAGE)
                self.faults_seen |= int(Fault.OVERVOLTAGE)
            return reason
        if self._pending is not None:
            self.superseded += 1
        self._pending = voltages
        self.last_seq = seq & 0xFFFF
        self.accepted += 1
        return None

    def _check(self, seq: int, voltages: Sequence[float], age: float, session: int | None) -> str | None:
        if self.state != ARMED:
            return "not_armed"
        if session is not None and session != self.session:
            return "session"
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
            self.watchdog_trips += 1
            self.fault(int(Fault.WATCHDOG))
        return self.target

    def summary(self) -> dict:
        return {
            "state": State(self.state).name,
            "faults": self.faults,
            "faults_seen": self.faults_seen,
            "session": self.session,
            "sessions": self.sessions,
            "setpoints_accepted": self.accepted,
            "setpoints_superseded": self.superseded,
            "setpoints_rejected": {r: self.rejected.get(r, 0) for r in REASONS},
            "watchdog_trips": self.watchdog_trips,
            "estops": self.estops,
            "commands": dict(self.commands),
            "commands_refused": dict(self.commands_refused),
            "command_refusals": dict(self.refusals),
        }
