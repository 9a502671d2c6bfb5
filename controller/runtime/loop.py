"""The fixed-rate control loop: read samples from a link, update the modal observer, run the
law, clamp, write the setpoint (ros2_control's read / update / write), under supervision.

Timing: the device is the clock master (as a real ADC is): a cycle starts when its sample arrives,
the loop blocked in the kernel meanwhile (no timer of its own, no spin). The loop kernel's
:class:`~plant_emulator.realtime.Rate` on an injectable monotonic clock holds the expected arrivals
``t0 + k T``: the timeout after which a cycle runs without its sample (stale), and the reference for
lateness; a sample superseded before it was answered is a missed cycle (counted, never burst).
Lateness and compute time go into histograms, gc is frozen for the run. Logging stores
references into a preallocated ring; another thread turns them into arrays and sends them to rerun.

The law is pluggable: any object with ``law(k, x) -> voltages`` (the voltages [V] to hold from
sample ``k`` on, given the observer's prediction ``x`` for that instant) and a ``window``
attribute; :class:`FeedbackLaw` is the design's time-shared MIMSC law. ``piezohil sweep`` passes
an excitation law instead and keeps every guard. With the design's own law the update (observer,
law, clamp) runs in the compiled core (:mod:`controller.runtime.core`, ``Options.core``) when the install
built it, in numpy otherwise; both give the same voltages (tests/test_core.py) and pass through
the same guards; ``summary()["core"]`` says which ran.

Safety: every command passes :func:`clamp` against the effective limit (the smaller of the
design's clamp and the amplifier's handshake limit). The loop stops itself (see
:mod:`controller.runtime.supervision` for how each threshold follows from the design) on too many
clamped commands, exponential growth of the command, sensors at full scale, too many missed
cycles, a status that stops arriving, the amplifier leaving ARMED, a mismatching handshake
mid-run, link loss or an exception. On every way out it sends 0 V and DISARM.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_protocol.links import LinkClosed
from firmware_protocol.layout import ESTOP_RELEASE_KEY
from firmware_protocol.messages import (PROTOCOL_VERSION, SENSOR_KINDS, Command, CommandCode, Handshake, Sample,
                                        Setpoint, State, Status, fault_names)
from firmware_protocol.payload import float32

from plant_emulator.realtime import (FAULTS, MAX_SLEEP, ExitReason, Histogram, MonotonicClock, Periodic,
                                 Rate, frozen_gc)

from controller.runtime import core as _corelib
from controller.runtime.design_file import RuntimeDesign
from controller.runtime.supervision import Supervisor

__all__ = ["FAULTS", "AmplifierFaulted", "ControlError", "Controller", "ExitReason", "FeedbackLaw", "Options", "Stats",
           "check_handshake", "clamp", "effective_clamp"]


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
    """Runtime options. ``wait`` is how long after its sample is due [fraction of the period] the
    loop waits for it before it runs without it (a stale cycle). ``spin`` is the clock's spin
    before a timed wait; the loop itself waits on the sample, not on a timer. Values outside their range are clamped
    into it (``spin`` 0..1 ms, ``wait`` 0..0.95, ``loss_periods`` >= 0)."""

    duration: float = math.inf
    spin: float = 60e-6
    wait: float = 0.6
    loss_periods: int = 0  # 0: the design's ([link] loss_periods)
    control: bool = True  # False: estimate only, command 0 V (an uncontrolled run, armed)
    #: 0 disables the clamped-command guard (``saturated``); any other value keeps it, with the
    #: window and limit derived from the design (controller.runtime.supervision).
    saturation_time: float = 0.1
    supervise: bool = True  # False: only link loss and the amplifier's state (for tests of the guards' absence)
    #: Which core runs observer + law + clamp for the design's own law: "auto" (the compiled one
    #: when the install built it), "c" (refused with ControlError when it is not built) or "python"
    #: (numpy). A custom law (a sweep's) always runs in Python.
    core: str = "auto"

    def __post_init__(self):
        self.spin = min(max(float(self.spin), 0.0), 1e-3) if self.spin == self.spin else 60e-6
        self.wait = min(max(float(self.wait), 0.0), 0.95) if self.wait == self.wait else 0.6
        self.loss_periods = max(0, int(self.loss_periods))
        if not self.duration > 0:
            self.duration = 0.0
        if self.core not in CORES:
            raise ValueError(f"core must be one of {', '.join(CORES)}, got {self.core!r}")


#: The choices of :attr:`Options.core`.
CORES = ("auto", "c", "python")


def pick_core(choice: str, law_is_the_designs: bool) -> tuple[bool, str]:
    """Whether the compiled core runs the update, and what to report: ``"c"``, ``"python"`` or
    ``"python (why)"``. ``choice`` "c" when the core is not built raises :class:`ControlError`
    naming why (the import error)."""
    if choice == "python":
        return False, "python"
    if choice == "c" and _corelib.BACKEND != "c":
        why = _corelib.BACKEND.removeprefix("python (").removesuffix(")")
        raise ControlError(f"core 'c' asked for, but {why}: reinstall with a C compiler (`pip install .`, or "
                           "`python3 setup.py build_ext --inplace` in a source tree), or use core 'python'")
    if not law_is_the_designs:
        return False, "python (a custom law runs in Python)"
    if _corelib.BACKEND != "c":
        return False, _corelib.BACKEND
    return True, "c"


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
    busy: Histogram = field(default_factory=Histogram)  # read + update + write, cycles that answered a sample


class FeedbackLaw:
    """The design's time-shared law: ``-K[w] x`` with ``w`` the window active at sample ``k``."""

    feedback = True  # a feedback law: its command can only grow if the loop does (growth guard on)

    def __init__(self, d: RuntimeDesign):
        self.d, self.K, self.window = d, d.K, 0

    def __call__(self, k: int, x: np.ndarray):
        self.window = w = self.d.window_at(k)
        return -(self.K[w] @ x)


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


def effective_clamp(d: RuntimeDesign, hs: Handshake | None) -> list[float]:
    """Per output, the smaller of the design's clamp and the amplifier's limit [V]."""
    c = [float(x) for x in d.clamp]
    if hs is None or len(hs.outputs) != len(c):
        return c
    return [min(x, float(o.limit)) for x, o in zip(c, hs.outputs)]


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
    if len(hs.inputs) != d.n_inputs:
        out.append(f"amplifier has {len(hs.inputs)} input(s), the rig {d.n_inputs} sensor(s)")
    else:
        for i, (ch, k, fs) in enumerate(zip(hs.inputs, d.sensor_kinds, d.sensor_full_scale)):
            if int(ch.kind) != SENSOR_KINDS[k]:
                out.append(f"input {i + 1}: amplifier reports kind {int(ch.kind)}, the rig a {k} sensor")
            elif float32(ch.full_scale) != float32(fs):  # equal as the wire carries them
                out.append(f"input {i + 1}: full scale {ch.full_scale:.9g}, the rig {fs:.9g}")
    if hs.rate_hz != d.rate_hz:
        out.append(f"amplifier samples at {hs.rate_hz} Hz, the design is for {d.rate_hz:g} Hz")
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
    """The runtime controller on ``link`` with design ``d``; ``log`` is an optional ring log,
    ``law`` the per-sample law (default :class:`FeedbackLaw`), ``clock`` the loop's clock (default
    the monotonic one)."""

    def __init__(self, d: RuntimeDesign, link, log=None, options: Options | None = None, law=None, clock=None):
        self.d, self.link, self.log = d, link, log
        self.o = options or Options()
        self.law = law if law is not None else FeedbackLaw(d)
        self.clock = clock
        if link is not None:  # every Link has write_timeout (firmware_protocol.links.base)
            # A peer that stops reading must cost the loop at most half a period, not block it:
            # what does not fit is dropped (the receiver resynchronises on the next frame). At
            # most MAX_SLEEP, so even a design with a huge dt cannot block the loop on a write.
            link.write_timeout = min(0.5 * d.dt, MAX_SLEEP)
        self.stats = Stats()
        S, m = d.n_states, d.n_outputs
        self.x = np.zeros(S)  # predicted state for the next sample instant
        self.v_held = [0.0] * m  # voltage held over the current sample interval (as sent)
        self.k_last: int | None = None  # unwrapped index of the last sample used
        self.window = 0
        self.amp_state: State | None = None
        self.amp_faults = 0
        self.amp_session = 0  # the amplifier's session as its STATUS_AMP reports it
        self.session = 0  # ours: from the handshake; setpoints and ARM carry it
        self.heartbeat_period = HEARTBEAT_PERIOD
        self._hb_next = 0
        self._hb_seq = 0
        self.reason: str = ""
        self.supervisor: Supervisor | None = None
        self.periodic: list = []  # (Periodic, fn): housekeeping run once per cycle when due
        self._seq = 0
        self._zero = np.zeros(m)
        self._limit = [float(c) for c in d.clamp]  # effective clamp [V], set from the handshake
        self._running = False
        self._event: tuple | None = None  # (ExitReason, message) from a message mid-run
        self._pending: list = []
        # Update and prediction fused: x+ = (A - A L C) x + A L y + B v = M [x, y, v], one product.
        p = d.n_inputs
        AL = d.A @ d.L
        self._M = np.hstack([d.A - AL @ d.C, AL, d.B])
        self._z = np.zeros(S + p + m)
        self._ys = slice(S, S + p)
        self._vs = slice(S + p, S + p + m)
        self._S = S
        # The compiled core (controller/runtime/_core.c) runs observer, law and clamp in one call when the
        # law is the design's own; it then owns the state: _z is its z, x a view of its x.
        own = type(self.law) is FeedbackLaw and self.law.d is d
        use_c, self.core = pick_core(self.o.core, own)
        self._core: _corelib.UpdateCore | None = None
        self._over = False  # the core's clamp verdict for its last step
        if use_c:
            self._core = _corelib.UpdateCore(d, use_c=True)
            self._core.limit[:] = self._limit
            self._z = self._core.z
            self.x = self._xv = self._core.x
            c = self._core
            # The call's arguments per window, bound once (the update is one C call and no numpy).
            self._core_args = [(c.M, c.z, k, c.limit, c.v_raw, c.v_out) for k in c.K]
            self._core_step = _corelib._core.step
            self._window_at = d.window_at  # the design's schedule, whatever it is (not inlined)

    def _clock(self):
        if self.clock is None:
            self.clock = MonotonicClock(round(self.o.spin * 1e9))
        return self.clock

    def every(self, seconds: float, fn) -> None:
        """Run ``fn()`` once every ``seconds`` of the loop (housekeeping: a heartbeat to the
        amplifier), between cycles; never more than once a cycle, never in a burst."""
        self.periodic.append((Periodic(round(seconds * 1e9), self._clock().now_ns()), fn))

    # ------------------------------------------------------------------ start-up
    def connect(self, timeout: float = 3.0, stop=None) -> Handshake | None:
        """Speak first (STATUS_CTRL), ask for the handshake until it comes, refuse an amplifier
        that does not match (version first), take its session, and learn its state: one in FAULT
        or ESTOP, or already ARMED, is refused with :class:`AmplifierFaulted` saying what to do.
        None when ``stop()`` became true first (nothing armed)."""
        link = self.link
        mono = self._clock().now_ns
        end = mono() + timeout * 1e9
        nxt = 0
        before = link.handshake  # only a handshake that came after we asked counts
        while link.handshake is None or link.handshake is before:
            now = mono()
            if stop is not None and stop():
                return None
            if now > end:
                self.reason = ExitReason.HANDSHAKE
                raise ControlError(f"no handshake from the amplifier within {timeout:g} s on {link.url}")
            if now >= nxt:
                self.heartbeat(force=True)
                link.send(Command(CommandCode.REQUEST_HANDSHAKE))
                nxt = now + 200_000_000
            self._absorb(link.recv(0.02))
        hs = link.handshake
        self.check_handshake(hs)
        self.session = hs.session
        self.heartbeat_period = min(HEARTBEAT_PERIOD, hs.watchdog_ms * 1e-3 / 4)
        # Its state: the first STATUS_AMP after we spoke (it answers commands and heartbeats at its rate).
        end = mono() + max(0.5, 3 * hs.heartbeat_ms * 1e-3) * 1e9
        self.amp_state = None
        while self.amp_state is None and mono() < end:
            if stop is not None and stop():
                return None
            self.heartbeat()
            self._absorb(link.recv(0.02))
        if self.amp_session:
            self.session = self.amp_session  # newer than the handshake's if it changed since
        if self.amp_state in (State.FAULT, State.ESTOP):
            self.reason = ExitReason.AMPLIFIER_FAULT
            raise AmplifierFaulted(fault_advice(self.amp_state, self.amp_faults, link.url))
        if self.amp_state == State.ARMED:
            self.reason = ExitReason.NOT_ARMED
            raise AmplifierFaulted(f"amplifier is already ARMED (session {self.amp_session}): another controller "
                                   f"is driving it; stop that one, or `piezohil amp disarm --link {link.url}`")
        return hs

    def check_handshake(self, hs: Handshake) -> None:
        """Refuse (ControlError) an amplifier that does not match the design; adopt the smaller
        of the design's clamp and the amplifier's limit."""
        problems = check_handshake(self.d, hs)
        if problems:
            self.reason = ExitReason.HANDSHAKE
            raise ControlError("amplifier does not match the rig: " + "; ".join(problems))
        self._set_limit(effective_clamp(self.d, hs))

    def _set_limit(self, limit: list[float]) -> None:
        """The effective clamp [V], for the Python clamp and the compiled core alike."""
        self._limit[:] = limit
        if self._core is not None:
            self._core.limit[:] = limit

    def arm(self, timeout: float = 1.0) -> None:
        """ARM the amplifier in its current session (as its newest STATUS_AMP reports it: every
        way out of ARMED starts a new one) and wait for it to report ARMED. If a newer session
        shows up meanwhile (our last DISARM was still on its way), ARM again in that one."""
        mono = self._clock().now_ns
        end = mono() + timeout * 1e9
        for m in self.link.recv_all():
            self._absorb(m)
        tried = None
        while self.amp_state != State.ARMED:
            if mono() > end:
                self.reason = ExitReason.NOT_ARMED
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
        now = self._clock().now_ns() if now_ns is None else now_ns
        if not force and now < self._hb_next:
            return
        self._hb_next = now + round(self.heartbeat_period * 1e9)
        self._hb_seq = (self._hb_seq + 1) & 0xFF
        c = self.link.counters
        running = self.amp_state == State.ARMED and self.k_last is not None
        bad = getattr(c, "frames_bad", 0)
        self.link.send(Status(self._hb_seq, State.ARMED if running else State.IDLE, 0, c.messages_received & 0xFFFF,
                              bad & 0xFFFF, 0, session=self.session, ack_seq=(self.k_last or 0) & 0xFFFF))

    def clear_fault(self, estop: bool = False, timeout: float = 1.0) -> State | None:
        """CLEAR_FAULT in the amplifier's current session (with the ESTOP release key when
        ``estop``: the deliberate step); the state it reports after, None if it did not answer."""
        mono = self._clock().now_ns
        session = self.amp_session or self.session
        self.link.send(Command(CommandCode.CLEAR_FAULT, session=session, key=ESTOP_RELEASE_KEY if estop else 0))
        end = mono() + timeout * 1e9
        self.amp_state = None
        while self.amp_state is None and mono() < end:
            self.heartbeat()
            self._absorb(self.link.recv(0.02))
        if self.amp_session:
            self.session = self.amp_session
        return self.amp_state

    def command(self, code: CommandCode, **kw) -> None:
        self.link.send(Command(code, **kw))

    # ------------------------------------------------------------------ messages
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _absorb(self, m) -> Sample | None:
        t = type(m)
        if t is Sample:
            return m
        if t is Status:
            self.amp_state, self.amp_faults, self.amp_session = m.state, m.faults, m.session
            if self._running:
                self.supervisor.status.feed(self.stats.samples)
                if m.state != State.ARMED and self._event is None:
                    self._amplifier_left(m.state)
        elif t is Handshake and self._running and self._event is None:
            problems = check_handshake(self.d, m)
            if problems:
                self._event = (ExitReason.HANDSHAKE_CHANGED,
                               "a new handshake mid-run does not match the design: " + "; ".join(problems))
            else:
                self._set_limit(effective_clamp(self.d, m))
        return None

    def _amplifier_left(self, state: State) -> None:
        what = f"amplifier state {state.name}, faults {', '.join(fault_names(self.amp_faults)) or 'none'}"
        if state in (State.FAULT, State.ESTOP):
            self._event = (ExitReason.AMPLIFIER_FAULT, fault_advice(state, self.amp_faults, self.link.url))
        else:
            self._event = (ExitReason.AMPLIFIER_DISARMED, f"the amplifier left ARMED unasked: {what}")

    # ------------------------------------------------------------------ update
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
        c = self._core
        if c is not None:  # the compiled core: observer, the law of step k + 1's window, clamp
            w = self._window_at(k + 1)
            # = c.step(readings, v_held, w), without its Python frame
            self._over = self._core_step(*self._core_args[w], sample.readings, self.v_held)
            if self.x is not self._xv:  # rebound (by the gap's prediction, or a caller's initial state)
                self.x = self._xv
            st.samples += 1
            if not self.o.control:
                return self._zero
            self.law.window = self.window = w
            return c.v_raw.copy()  # a copy, as the numpy path returns a new array (callers may keep it)
        z = self._z
        z[self._ys] = sample.readings
        z[self._vs] = self.v_held
        x = self._M @ z  # measurement update and prediction to the next sample instant
        z[: self._S] = x
        self.x = x
        st.samples += 1
        if not self.o.control:
            return self._zero
        v = self.law(k + 1, x)
        self.window = self.law.window
        return v

    # ------------------------------------------------------------------ the loop
    def run(self, stop=lambda: False, arm: bool = True, on_start=None) -> str:
        """Arm (unless ``arm`` is False: already armed; never when ``stop()`` is already true),
        run until the duration, ``stop()``, a guard or a fault, and end in 0 V, disarmed.
        ``on_start()`` is called once, right after arming (e.g. to trigger an excitation).
        Returns the :class:`ExitReason`."""
        o, clock = self.o, self._clock()
        self._event = None
        self.supervisor = Supervisor(self.d, self._limit, o.loss_periods, now_ns=clock.now_ns(),
                                     growth=o.supervise and o.control and getattr(self.law, "feedback", True),
                                     clamp_guard=o.supervise and bool(o.saturation_time), guards=o.supervise)
        with frozen_gc():
            try:
                reason = self._start(stop, arm, on_start)
                if reason is None:
                    self._running = True
                    reason = self._loop(stop, self.supervisor)
            except LinkClosed as exc:
                reason = ExitReason.LINK_CLOSED
                self.stats.faults.append(str(exc))
            except Exception as exc:  # a law that raises must still end in 0 V
                reason = ExitReason.LAW_ERROR
                self.stats.faults.append(f"{type(exc).__name__}: {exc}")
            finally:
                self._running = False
        return self._finish(reason)

    def _start(self, stop, arm: bool, on_start) -> ExitReason | None:
        """Arm, start, and wait for the first sample; a reason when that fails, else None."""
        if stop():
            return ExitReason.STOPPED  # Ctrl-C before arming: nothing is armed
        try:
            if arm and self.o.supervise:
                # A beam already beyond a sensor's range (still ringing after a diverged run) would
                # be driven by a blind observer: refuse to arm.
                for m in self.link.recv_all():
                    s = self._absorb(m)
                    if s is not None and self.supervisor.at_full_scale(s.readings):
                        self.stats.faults.append("a sensor reads at full scale before arming: the beam moves "
                                                 "beyond the sensors' range; not armed")
                        return ExitReason.ADC_SATURATED
            if arm:
                self.arm()
            if on_start is not None:
                on_start()
        except ControlError:
            return ExitReason(self.reason or ExitReason.NOT_ARMED)
        except Exception as exc:
            # ARM may have gone out: on_start or the link failing here must still end in 0 V and
            # DISARM (it used to escape, leaving the amplifier ARMED until its watchdog faulted it).
            self.stats.faults.append(f"start-up: {type(exc).__name__}: {exc}")
            return ExitReason.LINK_CLOSED if isinstance(exc, LinkClosed) else ExitReason.LAW_ERROR
        # Start from the newest sample: what queued up during start-up is history.
        mono, link = self.clock.now_ns, self.link
        t_wait, first = mono(), None
        self.supervisor.status.feed(self.stats.samples)
        while first is None:
            for m in link.recv_all():
                s = self._absorb(m)
                if s is not None:
                    first = s
            if first is None:
                if mono() - t_wait > 1e9:
                    return ExitReason.LINK_LOSS
                if stop():
                    return ExitReason.STOPPED
                first = self._absorb(link.recv(0.001))
        self._pending = [first]
        return None

    def _trip(self, guard) -> ExitReason:
        self.stats.faults.append(guard.message())
        return guard.reason

    def _loop(self, stop, sup: Supervisor) -> ExitReason:
        """The cycles: read, update, supervise, write, housekeeping; returns why it ended."""
        d, link, st, o, log = self.d, self.link, self.stats, self.o, self.log
        clock = self.clock
        now = clock.now_ns
        # The device is the clock master, as a real ADC is: a cycle starts when its sample
        # arrives (blocked in the kernel: no timer of our own, no spin, so a second fixed-rate loop
        # is not put in series with the device's). The Rate holds the expected arrivals t0 + k T
        # (k: the sample's index since the first): a timeout for stale cycles and link loss, and the
        # reference for lateness and the overrun count.
        rate = Rate(round(d.dt * 1e9), clock)
        period = rate.period
        # t0 follows the earliest arrival seen (a sample read later was delayed on the way or by
        # us), creeping later by 1/4096 of a period per cycle so a device clock up to ~240 ppm slower
        # than ours is followed too.
        creep = max(1, period >> 12)
        wait_ns, slice_ns = round(o.wait * period), int(MAX_SLEEP * 1e9)
        end_ns = math.inf if o.duration == math.inf else o.duration * 1e9
        limit, pending, periodic = self._limit, self._pending, self.periodic
        loss_periods, status = sup.t.loss_periods, sup.status
        core = self._core  # its clamp serves when update() is the runtime's own (a sweep's adds its plan)
        fast = core is not None and o.control and getattr(self.update, "__func__", None) is Controller.update
        if core is not None:
            core.limit[:] = limit
        since_sample = 0
        k0 = self._unwrap(pending[-1].seq) if pending else 0
        absorb, recv, recv_all = self._absorb, link.recv, link.recv_all
        while True:
            if stop():
                return ExitReason.STOPPED
            if rate.k * period > end_ns:
                return ExitReason.DURATION
            # read: what has come; if no sample, wait for it until the expected arrival plus the
            # wait budget, in slices between which stop() is asked
            for m in recv_all():
                s = absorb(m)
                if s is not None:
                    pending.append(s)
            if not pending:
                give_up = rate.t0 + rate.k * period + wait_ns
                while True:
                    t = now()
                    left = give_up - t
                    if left <= 0:
                        break
                    s = absorb(recv(min(left, slice_ns) * 1e-9))
                    if s is not None:
                        pending.append(s)
                        for m in recv_all():  # and whatever came with it
                            s = absorb(m)
                            if s is not None:
                                pending.append(s)
                        break
                    if now() == t:  # a clock that does not move while the link waits (tests)
                        clock.sleep_until(t + min(left, slice_ns))
                    if left > slice_ns and stop():
                        return ExitReason.STOPPED
                if pending:
                    st.waited += 1
            start = now()
            rate.t0 += creep
            rate.skipped = 0
            late = 0
            if pending:
                # The newest sample sets the cycle; the valid ones before it were not answered: a
                # missed period each, unless its cycle already ran without it (a stale cycle).
                k_last, kn = self.k_last, self._unwrap(pending[-1].seq)
                for i in range(len(pending) - 1):
                    ki = self._unwrap(pending[i].seq)
                    if (k_last is None or ki > k_last) and ki - k0 >= rate.k:
                        rate.skipped += 1
                if k_last is None or kn > k_last:  # (an old or repeated one does not move the cycle)
                    rate.k = kn - k0
                due = rate.t0 + rate.k * period
                late = start - due
                if late < 0:  # earlier than any before: the device's phase
                    rate.t0 += late
                    late = 0
                # A cycle late by a period or more is not a miss by itself: nothing newer had come
                # (the device or the link was late); an overrun of ours shows as samples superseded.
                rate.missed += rate.skipped
            st.missed += rate.skipped
            # update
            t_upd = now()
            v = None
            for s in pending:
                r = self.update(s)
                if r is not None:
                    v = r
                g = sup.readings(s.readings)
                if g is not None:
                    return self._trip(g)
            newest = pending[-1] if pending else None
            pending.clear()
            if v is None:
                since_sample += 1
                st.stale_cycles += 1
                if since_sample >= loss_periods:
                    return ExitReason.LINK_LOSS
            else:
                since_sample = 0
                # supervise, then write
                if fast:  # the core clamped it in the same call, against the same limit
                    vc, over = core.v_out.tolist(), self._over
                else:
                    vc, over = clamp(v, limit)
                peak = 0.0
                for a, b in zip(v, vc):
                    a, b = abs(a), abs(b)
                    if a > peak:
                        peak = a
                    if b > st.max_sent_v:
                        st.max_sent_v = b
                if peak > st.max_command_v:
                    st.max_command_v = peak
                if over:
                    st.clamped += 1
                g = sup.command(peak, over)
                if g is not None:
                    return self._trip(g)  # this command is not sent: 0 V follows
                st.compute.add_ns(now() - t_upd)
                link.send(Setpoint(self._next_seq(), tuple(vc), self.session))
                self.heartbeat(t_upd)  # STATUS_CTRL when due (one comparison otherwise)
                self.v_held = vc
                st.setpoints += 1
                if log is not None:
                    log.row(newest.device_time_us, newest.readings, self.x, v, vc, self.window,
                            late, now() - start)
                # Judged only while samples come: when they stop, link loss is the reason.
                if status.expired(st.samples):
                    return self._trip(status)
                g = sup.cycle(rate.skipped)
                if g is not None:
                    return self._trip(g)
            if self._event is not None:
                st.faults.append(self._event[1])
                return self._event[0]
            for p, fn in periodic:
                if p.due(t_upd):
                    fn()
            st.cycles += 1
            st.late.add_ns(late)
            if v is not None:  # a stale cycle reads nothing and writes nothing: not a busy time
                st.busy.add_ns(now() - start)
            rate.tick()

    def _finish(self, reason: ExitReason) -> ExitReason:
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
        reason = str(self.reason)
        return {
            "reason": reason,
            "fault": reason in FAULTS,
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
            "effective_clamp_v": list(self._limit),
            "core": self.core,
            "supervision": self.supervisor.describe() if self.supervisor is not None else None,
            "faults": st.faults,
            "link_counters": self.link.counters.as_dict() if hasattr(self.link.counters, "as_dict") else {},
        }
