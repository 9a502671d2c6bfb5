"""The fixed-rate control loop: read samples from a link, update the modal observer, run the
time-shared law, clamp, write the setpoint (ros2_control's read / update / write).

Timing: absolute deadlines ``t0 + k T`` on the monotonic clock; sleep until shortly before the
deadline, then spin. A cycle that starts a whole period late skips the missed cycles (counted,
never burst). Lateness (start - deadline) and compute time go into histograms. Nothing in the loop
allocates for logging: rows go into a preallocated ring that another thread sends to rerun.

Safety: every command passes :func:`clamp`; on the way out, whatever the reason (duration, Ctrl-C,
SIGTERM, link loss, an amplifier fault, an exception in the law) the loop sends 0 V and DISARM.
"""
from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field

import numpy as np

from firmware_protocol.links import LinkClosed
from firmware_protocol.layout import ESTOP_RELEASE_KEY
from firmware_protocol.messages import (PROTOCOL_VERSION, Command, CommandCode, Handshake, Sample, Setpoint,
                                        State, Status, fault_names)
from firmware_protocol.payload import float32

from plant_emulator.realtime import sleep_until

from .design_file import RuntimeDesign
from .timing import Histogram

#: Exit reasons that are faults (non-zero exit code).
FAULTS = ("link_loss", "link_closed", "amplifier_fault", "law_error", "not_armed", "handshake", "saturated")


#: STATUS_CTRL period [s] (README: 10 Hz, and at least 4 per amplifier watchdog period).
HEARTBEAT_PERIOD = 0.1
#: The amplifier's watchdog must span at least this many loop periods.
MIN_WATCHDOG_PERIODS = 5


class ControlError(RuntimeError):
    """A refusal before or during start-up (handshake mismatch, arming refused)."""


class AmplifierFaulted(ControlError):
    """The amplifier is in FAULT or ESTOP (or ARMED by someone else) before we start."""


@dataclass
class Options:
    """Runtime options. ``wait`` is how long into a cycle [fraction of the period] the loop waits
    for the sample it expects before it runs without it."""

    duration: float = math.inf
    spin: float = 60e-6
    wait: float = 0.6
    loss_periods: int = 0  # 0: the design's ([link] loss_periods)
    control: bool = True  # False: estimate only, command 0 V (an uncontrolled run, armed)
    #: Stop (a fault) when every command for this long [s] had to be clamped: a loop that only
    #: saturates is not controlling the beam (unstable, a plant unlike the design, or more delay
    #: than the design tolerates). 0 disables the guard.
    saturation_time: float = 0.1


@dataclass
class Stats:
    cycles: int = 0
    missed: int = 0
    samples: int = 0
    sample_gaps: int = 0
    stale_cycles: int = 0
    waited: int = 0
    clamped: int = 0
    setpoints: int = 0
    max_command_v: float = 0.0
    max_sent_v: float = 0.0
    faults: list = field(default_factory=list)
    late: Histogram = field(default_factory=Histogram)
    compute: Histogram = field(default_factory=Histogram)  # observer + law + clamp
    busy: Histogram = field(default_factory=Histogram)  # read + update + write


def clamp(v, limit) -> tuple[list[float], bool]:
    """``v`` clipped to ``+-limit`` [V], NaN to 0 V; whether anything was clipped.

    Plain floats: an amplifier has a handful of channels, where numpy's per-call cost is most of
    the work."""
    out, over = [], False
    for x, lim in zip(v, limit):
        x = float(x)
        if not -lim <= x <= lim:  # also catches NaN
            over = True
            x = 0.0 if x != x else (lim if x > 0 else -lim)
        out.append(x)
    return out, over


def check_handshake(d: RuntimeDesign, hs: Handshake, tol: float = 0.01) -> list[str]:
    """Problems with an amplifier's handshake for design ``d`` (empty when it matches). The rules
    (firmware_protocol/README.md, "The controller's acceptance rules"): the protocol version ours;
    as many outputs as actuators, each limit at least the clamp less one LSB of its full scale
    (else the amplifier rejects the largest setpoints) and at most ``tol`` above it (else the rig's
    [limits] do not describe this amplifier); as many inputs as sensors, kinds equal, full scales
    equal to the rig's as float32 (the wire's); the rate equal; a watchdog of at least
    ``MIN_WATCHDOG_PERIODS`` loop periods."""
    if hs.version != PROTOCOL_VERSION:
        return [f"the amplifier speaks protocol version {hs.version}, this controller version "
                f"{PROTOCOL_VERSION}: update the amplifier's firmware or piezohil so both speak one version"]
    out = []
    if len(hs.outputs) != d.n_outputs:
        out.append(f"amplifier has {len(hs.outputs)} output(s), the rig {d.n_outputs} actuator(s)")
    else:
        for j, (o, c) in enumerate(zip(hs.outputs, d.clamp)):
            lsb = o.full_scale / 32767.0
            if o.limit < c - lsb or o.limit > c * (1 + tol):
                out.append(f"output {j + 1}: amplifier limit {o.limit:.4g} V, rig clamp {c:.4g} V "
                           "(set [limits] voltage to the amplifier's range)")
    kinds = {"strain": 1, "displacement": 2}
    if len(hs.inputs) != d.n_inputs:
        out.append(f"amplifier has {len(hs.inputs)} input(s), the rig {d.n_inputs} sensor(s)")
    else:
        for i, (ch, k, fs) in enumerate(zip(hs.inputs, d.meta["sensor_kinds"], d.meta["sensor_full_scale"])):
            if int(ch.kind) != kinds[k]:
                out.append(f"input {i + 1}: amplifier reports kind {int(ch.kind)}, the rig a {k} sensor")
            elif float32(ch.full_scale) != float32(fs):  # equal as the wire carries them
                out.append(f"input {i + 1}: full scale {ch.full_scale:.9g}, the rig {fs:.9g}")
    if hs.rate_hz != d.meta["rate_hz"]:
        out.append(f"amplifier samples at {hs.rate_hz} Hz, the design is for {d.meta['rate_hz']:g} Hz")
    if hs.watchdog_ms * 1e-3 < MIN_WATCHDOG_PERIODS * d.dt:
        out.append(f"the amplifier's watchdog ({hs.watchdog_ms} ms) is shorter than {MIN_WATCHDOG_PERIODS} "
                   f"loop periods ({MIN_WATCHDOG_PERIODS * d.dt * 1e3:g} ms)")
    return out


def fault_advice(state: State, faults: int, url: str) -> str:
    """One line for an amplifier found in FAULT or ESTOP: what it says and how to clear it."""
    names = ", ".join(fault_names(faults)) or "no fault bits"
    if state == State.ESTOP:
        return (f"amplifier is in ESTOP ({names}): find out why it was stopped, then release the latch "
                f"deliberately with `piezohil amp clear --estop --link {url}` and run control again")
    return (f"amplifier is in {state.name} ({names}): clear it with `piezohil amp clear --link {url}` "
            "(see `piezohil amp status`), then run control again")


class Controller:
    """The runtime controller on ``link`` with design ``d``; ``log`` is an optional ring log."""

    def __init__(self, d: RuntimeDesign, link, log=None, options: Options | None = None):
        self.d, self.link, self.log = d, link, log
        self.o = options or Options()
        if link is not None:  # every Link has write_timeout (firmware_protocol.links.base)
            # A peer that stops reading must cost the loop at most half a period, not block it:
            # what does not fit is dropped (the receiver resynchronises on the next frame).
            link.write_timeout = 0.5 * d.dt
        self.stats = Stats()
        S, m = d.n_states, d.n_outputs
        self.x = np.zeros(S)  # predicted state for the next sample instant
        self.v_held = [0.0] * m  # voltage held over the current sample interval (as sent)
        self.k_last: int | None = None  # unwrapped index of the last sample used
        self.amp_state: State | None = None
        self.amp_faults = 0
        self.amp_session = 0  # the amplifier's session as its STATUS_AMP reports it
        self.session = 0  # ours: from the handshake; setpoints and ARM carry it
        self.heartbeat_period = HEARTBEAT_PERIOD
        self._hb_next = 0
        self._hb_seq = 0
        self.reason = ""
        self._seq = 0
        self._zero = np.zeros(m)
        self._limit = [float(c) for c in d.clamp]
        # Update and prediction fused: x+ = (A - A L C) x + A L y + B v = M [x, y, v], one product.
        p = d.n_inputs
        AL = d.A @ d.L
        self._M = np.hstack([d.A - AL @ d.C, AL, d.B])
        self._z = np.zeros(S + p + m)
        self._ys = slice(S, S + p)
        self._vs = slice(S + p, S + p + m)
        self._S = S

    # ------------------------------------------------------------------ start-up
    def connect(self, timeout: float = 3.0) -> Handshake:
        """Speak first (STATUS_CTRL), ask for the handshake until it comes, refuse an amplifier
        that does not match (version first), take its session, and learn its state: one in FAULT
        or ESTOP, or already ARMED, is refused with :class:`AmplifierFaulted` saying what to do."""
        link = self.link
        end = time.monotonic() + timeout
        nxt = 0.0
        before = link.handshake  # only a handshake that came after we asked counts
        while link.handshake is None or link.handshake is before:
            now = time.monotonic()
            if now > end:
                self.reason = "handshake"
                raise ControlError(f"no handshake from the amplifier within {timeout:g} s on {link.url}")
            if now >= nxt:
                self.heartbeat(force=True)
                link.send(Command(CommandCode.REQUEST_HANDSHAKE))
                nxt = now + 0.2
            self._absorb(link.recv(0.02))
        hs = link.handshake
        problems = check_handshake(self.d, hs)
        if problems:
            self.reason = "handshake"
            raise ControlError("amplifier does not match the rig: " + "; ".join(problems))
        self.session = hs.session
        self.heartbeat_period = min(HEARTBEAT_PERIOD, hs.watchdog_ms * 1e-3 / 4)
        # Its state: the first STATUS_AMP after we spoke (it answers commands and heartbeats at its rate).
        end = time.monotonic() + max(0.5, 3 * hs.heartbeat_ms * 1e-3)
        self.amp_state = None
        while self.amp_state is None and time.monotonic() < end:
            self.heartbeat()
            self._absorb(link.recv(0.02))
        if self.amp_session:
            self.session = self.amp_session  # newer than the handshake's if it changed since
        if self.amp_state in (State.FAULT, State.ESTOP):
            self.reason = "amplifier_fault"
            raise AmplifierFaulted(fault_advice(self.amp_state, self.amp_faults, link.url))
        if self.amp_state == State.ARMED:
            self.reason = "not_armed"
            raise AmplifierFaulted(f"amplifier is already ARMED (session {self.amp_session}): another controller "
                                   f"is driving it; stop that one, or `piezohil amp disarm --link {link.url}`")
        return hs

    def arm(self, timeout: float = 1.0) -> None:
        """ARM the amplifier in its current session (as its newest STATUS_AMP reports it: every
        way out of ARMED starts a new one) and wait for it to report ARMED. If a newer session
        shows up meanwhile (our last DISARM was still on its way), ARM again in that one."""
        end = time.monotonic() + timeout
        for m in self.link.recv_all():
            self._absorb(m)
        tried = None
        while self.amp_state != State.ARMED:
            if time.monotonic() > end:
                self.reason = "not_armed"
                if self.amp_state in (State.FAULT, State.ESTOP):
                    msg = fault_advice(self.amp_state, self.amp_faults, self.link.url)
                else:
                    msg = (f"amplifier did not arm within {timeout:g} s (state "
                           f"{self.amp_state.name if self.amp_state is not None else 'unknown'}, faults "
                           f"{', '.join(fault_names(self.amp_faults)) or 'none'}, its session "
                           f"{self.amp_session}, ours {self.session})")
                self.stats.faults.append(msg)
                raise ControlError(msg)
            if self.amp_session and self.amp_session != self.session:
                self.session = self.amp_session
            if self.session != tried:
                tried = self.session
                self.link.send(Setpoint(self._next_seq(), tuple(self._zero), self.session))
                self.link.send(Command(CommandCode.ARM, session=self.session))
            self.heartbeat()
            self._absorb(self.link.recv(0.02))

    def heartbeat(self, now_ns: int | None = None, force: bool = False) -> None:
        """Send STATUS_CTRL when it is due (every ``heartbeat_period`` s): our state, counters and
        session. It carries the protocol version (the amplifier faults PROTOCOL on another); it
        does not feed the amplifier's watchdog (only accepted setpoints do)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        if not force and now < self._hb_next:
            return
        self._hb_next = now + round(self.heartbeat_period * 1e9)
        self._hb_seq = (self._hb_seq + 1) & 0xFF
        c = self.link.counters
        running = self.amp_state == State.ARMED and self.k_last is not None
        bad = getattr(c, "frames_bad", 0)
        msg = Status(self._hb_seq, State.ARMED if running else State.IDLE, 0, c.messages_received & 0xFFFF,
                     bad & 0xFFFF, 0, session=self.session, ack_seq=(self.k_last or 0) & 0xFFFF)
        try:
            self.link.send(msg)
        except OSError as exc:  # EIO on a pty whose peer died: the link is gone, not the law
            if isinstance(exc, LinkClosed):
                raise
            raise LinkClosed(f"{self.link.url}: {exc}") from exc

    def clear_fault(self, estop: bool = False, timeout: float = 1.0) -> State | None:
        """CLEAR_FAULT in the amplifier's current session (with the ESTOP release key when
        ``estop``: the deliberate step); the state it reports after, None if it did not answer."""
        session = self.amp_session or self.session
        self.link.send(Command(CommandCode.CLEAR_FAULT, session=session, key=ESTOP_RELEASE_KEY if estop else 0))
        end = time.monotonic() + timeout
        self.amp_state = None
        while self.amp_state is None and time.monotonic() < end:
            self.heartbeat()
            self._absorb(self.link.recv(0.02))
        if self.amp_session:
            self.session = self.amp_session
        return self.amp_state

    def command(self, code: CommandCode, **kw) -> None:
        self.link.send(Command(code, **kw))

    # ------------------------------------------------------------------ loop
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _absorb(self, m) -> Sample | None:
        t = type(m)
        if t is Sample:
            return m
        if t is Status:
            self.amp_state = m.state
            self.amp_faults = m.faults
            self.amp_session = m.session
        return None

    def _unwrap(self, seq: int) -> int:
        if self.k_last is None:
            return seq
        delta = (seq - self.k_last) & 0xFFFF
        if delta >= 0x8000:  # older than the last one: out of order
            return self.k_last - (0x10000 - delta)
        return self.k_last + delta

    def update(self, sample: Sample) -> np.ndarray | None:
        """Observer and law for one sample; the voltage to hold from the next interval, or None
        if the sample is old (out of order or repeated)."""
        d, st = self.d, self.stats
        k = self._unwrap(sample.seq)
        if self.k_last is not None:
            gap = k - self.k_last - 1
            if gap < 0:
                return None
            if gap > 0:  # lost samples: predict through them with the voltage held
                st.sample_gaps += gap
                x, v = self.x, np.asarray(self.v_held)
                for _ in range(min(gap, 1000)):
                    x = d.A @ x + d.B @ v
                self.x = x
                self._z[: self._S] = x
        self.k_last = k
        z = self._z
        z[self._ys] = sample.readings
        z[self._vs] = self.v_held
        x = self._M @ z  # measurement update and prediction to the next sample instant
        z[: self._S] = x
        self.x = x
        st.samples += 1
        if not self.o.control:
            return self._zero
        w = d.window_at(k + 1)
        self.window = w
        return -(d.K[w] @ x)

    def run(self, stop=lambda: False, arm: bool = True, on_start=None) -> str:
        """Arm (unless ``arm`` is False: already armed), run until the duration, ``stop()``, link
        loss or a fault, and end in 0 V, disarmed. ``on_start()`` is called once, right after
        arming (e.g. to trigger an excitation). Returns the reason."""
        d, link, st, o = self.d, self.link, self.stats, self.o
        period_ns = round(d.dt * 1e9)
        spin_ns = round(o.spin * 1e9)
        wait_ns = round(o.wait * period_ns)
        limit = self._limit
        mono = time.monotonic_ns
        log = self.log
        self.window = 0
        reason = "duration"
        end_ns = math.inf if o.duration == math.inf else o.duration * 1e9
        since_sample = 0
        clamped_run = 0
        saturation_cycles = math.inf if not o.saturation_time else max(1, round(o.saturation_time / d.dt))
        loss_periods = o.loss_periods or int(d.meta.get("loss_periods", 1000))
        # Collect before arming: a full collection takes longer than the amplifier's watchdog.
        gc.collect()
        gc.freeze()
        try:
            if arm:
                self.arm()
            if on_start is not None:
                on_start()
        except ControlError:
            gc.unfreeze()
            return self._finish(self.reason or "not_armed")
        except Exception as exc:
            # ARM may have gone out: on_start or the link failing here must still end in 0 V and
            # DISARM (it used to escape, leaving the amplifier ARMED until its watchdog faulted it).
            gc.unfreeze()
            self.stats.faults.append(f"start-up: {type(exc).__name__}: {exc}")
            return self._finish("link_closed" if isinstance(exc, LinkClosed) else "law_error")
        # Start from the newest sample: what queued up during start-up is history.
        first = None
        t_wait = mono()
        while True:
            for m in link.recv_all():
                s = self._absorb(m)
                if s is not None:
                    first = s
            if first is not None:
                break
            if mono() - t_wait > 1e9:
                gc.unfreeze()
                return self._finish("link_loss")
            self._absorb(link.recv(0.001))
        pending = [first]
        # Deadlines a third of a period after sample arrivals: the sample of a cycle is usually
        # there when it starts, and the wait budget covers the jitter.
        t0 = mono() + period_ns // 3
        k = 0
        try:
            while True:
                if stop():
                    reason = "stopped"
                    break
                deadline = t0 + k * period_ns
                if deadline - t0 > end_ns:
                    break
                sleep_until(deadline, spin_ns)
                start = mono()
                late = start - deadline
                if late >= period_ns:
                    skip = late // period_ns
                    st.missed += skip
                    k += skip
                    deadline = t0 + k * period_ns
                    late = start - deadline
                # read
                for m in link.recv_all():
                    s = self._absorb(m)
                    if s is not None:
                        pending.append(s)
                if not pending:
                    # The sample is late: wait for it within the cycle's budget, blocked in the
                    # kernel (a spinning wait would take the CPU the emulator needs on a small host).
                    while True:
                        left = wait_ns - (mono() - deadline)
                        if left <= 0:
                            break
                        s = self._absorb(link.recv(left * 1e-9))
                        if s is not None:
                            pending.append(s)
                            break
                    st.waited += 1
                    start = mono()  # compute time counts from the sample, not the wait
                # update
                t_upd = mono()
                v = None
                for s in pending:
                    r = self.update(s)
                    if r is not None:
                        v = r
                newest = pending[-1] if pending else None
                pending = []
                if v is None:
                    since_sample += 1
                    st.stale_cycles += 1
                    if since_sample >= loss_periods:
                        reason = "link_loss"
                        break
                else:
                    since_sample = 0
                    # write
                    vc, over = clamp(v, limit)
                    if over:
                        st.clamped += 1
                        clamped_run += 1
                        if clamped_run >= saturation_cycles:
                            reason = "saturated"
                            st.faults.append(f"every command clamped for {o.saturation_time:g} s: the loop is not "
                                             "controlling the beam")
                            break
                    else:
                        clamped_run = 0
                    st.compute.add_ns(mono() - t_upd)
                    link.send(Setpoint(self._next_seq(), tuple(vc), self.session))
                    self.heartbeat(t_upd)  # proto: STATUS_CTRL when due (one comparison otherwise)
                    self.v_held = vc
                    st.setpoints += 1
                    for a, b in zip(v, vc):
                        a, b = abs(a), abs(b)
                        if a > st.max_command_v:
                            st.max_command_v = a if a == a else st.max_command_v
                        if b > st.max_sent_v:
                            st.max_sent_v = b
                    if log is not None:
                        log.row(newest.device_time_us, newest.readings, self.x, v, vc, self.window,
                                late, mono() - start)
                if self.amp_state in (State.FAULT, State.ESTOP):
                    reason = "amplifier_fault"
                    st.faults.append(fault_advice(self.amp_state, self.amp_faults, link.url))  # proto: names + how to clear
                    break
                st.cycles += 1
                st.late.add_ns(late)
                st.busy.add_ns(mono() - start)
                k += 1
        except LinkClosed as exc:
            reason = "link_closed"
            st.faults.append(str(exc))
        except Exception as exc:  # a law that raises must still end in 0 V
            reason = "law_error"
            st.faults.append(f"{type(exc).__name__}: {exc}")
        finally:
            gc.unfreeze()
        return self._finish(reason)

    def _finish(self, reason: str) -> str:
        self.reason = reason
        self.safe_stop()
        return reason

    def safe_stop(self) -> None:
        """0 V, then DISARM, a few times over (frames may be lost); never raises."""
        for _ in range(3):
            try:
                self.link.send(Setpoint(self._next_seq(), tuple(self._zero), self.session))
                self.link.send(Command(CommandCode.DISARM, session=self.session))
            except Exception:  # the link may be gone: the amplifier's watchdog takes over
                return
        self.v_held = [0.0] * self.d.n_outputs

    def summary(self) -> dict:
        st = self.stats
        return {
            "reason": self.reason,
            "fault": self.reason in FAULTS,
            "cycles": st.cycles,
            "missed_cycles": st.missed,
            "missed_fraction": st.missed / max(1, st.cycles + st.missed),
            "lateness_us": st.late.summary(),
            "compute_us": st.compute.summary(),
            "busy_us": st.busy.summary(),
            "samples": st.samples,
            "sample_gaps": st.sample_gaps,
            "stale_cycles": st.stale_cycles,
            "waited_cycles": st.waited,
            "setpoints": st.setpoints,
            "clamped_samples": st.clamped,
            "max_command_v": st.max_command_v,
            "max_sent_v": st.max_sent_v,
            "clamp_v": self.d.clamp.tolist(),
            "faults": st.faults,
            "link_counters": self.link.counters.as_dict() if hasattr(self.link.counters, "as_dict") else {},
        }
