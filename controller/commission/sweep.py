"""A commissioning sweep on the runtime's own loop: drive the actuators with a planned voltage
sequence (or run the law), record every sensor with the device time.

:class:`SweepController` is a :class:`controller.runtime.loop.Controller` whose ``update`` returns the
planned voltage instead of the law's (or the law's, in ``closed`` mode, while recording), so
connect, arm, the clamp, the supervision (link loss, amplifier fault, saturation) and every stop
path (0 V + DISARM) are the runtime's, unchanged. What it relies on in ``Controller``: ``update``
being called once per received sample in order and its return value being clamped and sent as
the setpoint held from the next sample; ``_unwrap`` and ``k_last`` for the sample index;
``run(stop=...)`` ending (reason "stopped") when ``stop()`` is true; ``stats``. Porting it to a
pluggable law means moving :meth:`SweepController.update` into that law.

Timing: after sample ``j`` (counted from the first one the sweep sees) it commands ``s[j + 1]``,
held by the amplifier over ``[t_j+1, t_j+2)``; so ``u[j] = s[j]`` is the voltage held over
``[t_j, t_j+1)``, exactly what :mod:`controller.commission.frf` assumes. A sample that never arrives leaves its
row NaN and ``ok`` False (nothing is interpolated); the command after it was never sent, so the
amplifier held the previous one: ``sent`` marks that.
"""
from __future__ import annotations

import numpy as np

from controller.runtime.loop import Controller, Options


class SweepController(Controller):
    """Record ``n`` samples while commanding ``plan`` (n, m) [V] (``law=False``) or the law's
    voltage plus ``plan`` (``law=True``)."""

    def __init__(self, d, link, plan: np.ndarray, options: Options | None = None, law: bool = False,
                 full_scale=None):
        super().__init__(d, _SentLog(link, self), None, options or Options())
        self.closed_loop = law  # the runtime's pluggable law (self.law) stays the design's feedback
        if not law:
            # An open-loop excitation is not feedback: its ramp must not read as a growing loop (the
            # growth guard is off; the clamp, ADC, overrun, status and amplifier guards stay on).
            self.law.feedback = False
        fs = np.asarray(full_scale if full_scale is not None else d.sensor_full_scale, float)
        self._sat = fs * (1 - 1.5 / 32767)  # within 1.5 LSB of full scale: the ADC clipped
        self.reset(plan)

    def reset(self, plan: np.ndarray) -> None:
        """A new recording with a new plan; the observer's state and the sample count carry on
        (several phases on one armed-and-disarmed controller, as the demo does)."""
        self._nxt = 0
        self.plan = np.asarray(plan, float)
        n, p = len(self.plan), self.d.n_inputs
        self.n = n
        self.y = np.full((n, p), np.nan)
        self.t_us = np.zeros(n, np.int64)
        self.got = np.zeros(n, bool)  # sample j arrived
        self.sent = np.zeros(n, bool)  # s[j] went out (after sample j - 1)
        self.sent[0] = True  # s[0] = 0 V: the amplifier holds 0 V when armed
        self.j0: int | None = None
        self.done = False
        self.saturated = 0

    def update(self, sample):
        k = self._unwrap(sample.seq)
        if self.k_last is not None and k <= self.k_last:
            return None  # old or repeated
        if self.closed_loop:
            v = super().update(sample)  # observer + law (also keeps k_last and the gap count)
        else:
            if self.k_last is not None:
                self.stats.sample_gaps += k - self.k_last - 1
            self.k_last = k
            self.stats.samples += 1
            v = self._zero
        if self.j0 is None:
            self.j0 = k
        j = k - self.j0
        if j < self.n:
            r = np.asarray(sample.readings, float)
            self.y[j] = r
            self.t_us[j] = sample.device_time_us
            self.got[j] = True
            if np.any(np.abs(r) >= self._sat):
                self.saturated += 1
        nxt = j + 1
        if nxt >= self.n:
            self.done = True
            self._nxt = -1
            return np.asarray(v, float)
        # The loop sends only the newest of the cycle's answers: :class:`_SentLog` marks what went out.
        self._nxt = nxt
        return np.asarray(v, float) + self.plan[nxt]

    def record(self) -> dict:
        """``y`` (n, p), ``u`` (n, m) as planned, ``ok`` (n,), ``t_us`` device time (unwrapped)."""
        # ``ok``: the reading was measured (and is finite, not clipped). A setpoint not sent is
        # recorded (``sent``) but does not void the reading: the amplifier held the one before,
        # an input error the averaging and the coherence see as noise.
        ok = self.got.copy()
        bad = ~np.isfinite(self.y).all(axis=1)
        ok &= ~bad
        sat = np.zeros(self.n, bool)
        sat[self.got] = np.any(np.abs(self.y[self.got]) >= self._sat, axis=1)
        ok &= ~sat
        t = self.t_us.astype(np.int64)
        if self.got.any():
            g = np.flatnonzero(self.got)
            tt = t[g]
            tt = tt[0] + np.concatenate([[0], np.cumsum(np.diff(tt) % (1 << 32))])  # u32 wrap
            t = np.full(self.n, -1, np.int64)
            t[g] = tt
        return {"y": self.y, "u": self.plan, "ok": ok, "got": self.got, "sent": self.sent, "t_us": t,
                "saturated": int(sat.sum()), "u_held": held_voltages(self.plan, self.got, self.sent)}


def held_voltages(plan: np.ndarray, got: np.ndarray, sent: np.ndarray) -> np.ndarray:
    """The voltage the amplifier held over each interval (n, m), from what was sent and which
    samples came: at a step it executed (its sample came) it applies the newest setpoint sent before
    it, ``s[q]`` with ``q`` the last sent index <= the step (assumed on time); over steps it skipped
    (no sample: the emulator advanced through them with the inputs held) it held the one before.
    An exact account of the protocol's hold semantics, not an interpolation."""
    n = len(plan)
    idx = np.arange(n)
    q = np.maximum.accumulate(np.where(sent, idx, 0))
    last = np.maximum.accumulate(np.where(got, idx, 0))
    return plan[q[last]]


class _SentLog:
    """The link, passing everything through, marking which plan index each Setpoint carried."""

    def __init__(self, link, owner: SweepController):
        self._link, self._owner = link, owner

    def send(self, msg) -> None:
        self._link.send(msg)
        o = self._owner
        if type(msg).__name__ == "Setpoint" and o._nxt > 0:
            o.sent[o._nxt] = True
            o._nxt = 0

    def __getattr__(self, name):
        return getattr(self._link, name)

    def __setattr__(self, name, value):
        if name in ("_link", "_owner"):
            object.__setattr__(self, name, value)
        else:
            setattr(self._link, name, value)
