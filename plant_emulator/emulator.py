"""The plant emulator: a bench piezo amplifier with its beam and sensors, serving a link.

:class:`Emulator` is the device without a transport (truth model, sensors, amplifier, safety,
excitation), advanced one fixed step at a time; :func:`serve` runs it in real time on a link.

Each step ``k`` (device time ``t_k = k dt``):
1. the messages received since step ``k - 1`` are read, then the sensors read the state ``x_k``
   and a :class:`Sample` (``seq = k mod 2^16``, ``device_time_us = floor(t_k 1e6 + 0.5) mod 2^32``)
   goes out;
2. the messages read act: commands in order, setpoints are validated and the newest valid one
   wins (a controller answering sample ``k - 1`` is applied at ``t_k``: one sample of delay, as a
   real amplifier sampled and driven on the same clock, however fast the controller answers);
3. the safety logic and the amplifier give the voltages held over ``[t_k, t_k+1)``, the
   excitation the nodal forces, and the exact ZOH step gives ``x_k+1``;
4. a Status heartbeat every ``1 / heartbeat`` s (and after every command).

Until the controller is first heard the emulator repeats its handshake every 50 ms and sends
nothing else, so a pty peer that connects late does not meet a backlog of stale samples.

Real time: the loop kernel (:mod:`plant_emulator.realtime`): absolute deadlines on the monotonic
clock, sleep then spin; a step that starts a whole period or more late skips the missed steps
(counted), never bursts: the beam still moves through them in one exact multi-step update with
the inputs held.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from firmware_protocol.messages import (COMM_BAD_FRAMES, COMM_WINDOW, PROTOCOL_VERSION, Command, CommandCode, Fault,
                                        Setpoint, State, Status)

from plant_emulator import excitation as exmod

from plant_emulator.model import truth as truthmod
from plant_emulator.amplifier import Amplifier
from plant_emulator.realtime import ExitReason, Histogram, MonotonicClock, Rate, frozen_gc, timer_slack
from plant_emulator.model.rig import EmulatorConfig, Rig
from plant_emulator.safety import Safety
from plant_emulator.wire import describe as describe_amplifier
from plant_emulator.model.sensors import SensorBank

HANDSHAKE_REPEAT = 0.05  #: s between handshakes until the controller is heard (README: 20 Hz)
MAX_STEPPED_SKIP = 5000  #: skipped steps computed one by one while a load is active
#: At most this fraction of a period is spun before each deadline (the rest is slept, with a
#: timer slack of 1 us, so a sleep wakes ~20 us late at the median): on a 2-core host a longer
#: spin takes the CPU the controller and the pty's kernel worker need (measured: 100 us of 100 at
#: 10 kHz starved the link), and a loaded scheduler favours the loop that uses less CPU. A spin
#: only trims the median lateness; the misses come from wake-ups late by a period, which no spin
#: shorter than the period removes.
MAX_SPIN_FRACTION = 0.1


@dataclass
class Options:
    """Run-time choices not in the rig: ``rate`` [Hz] (0 = ``[emulator].rate`` or the control
    rate), ``schedule`` (run the rig's ``[excitation]`` from t = 0), ``spin`` [s] spent spinning
    before each deadline instead of sleeping (at most :data:`MAX_SPIN_FRACTION` of the period)."""

    rate: float = 0.0
    schedule: bool = True
    spin: float = 100e-6
    log_modes: int = 12
    #: Multiplies every actuator's modal force per volt in the truth model (-1: wired backwards),
    #: a truth-model fault for supervision tests; the handshake and the design do not see it.
    actuator_gain: float = 1.0


@dataclass
class Stats:
    steps: int = 0
    missed: int = 0
    late: Histogram = field(default_factory=Histogram)
    compute: Histogram = field(default_factory=Histogram)
    messages: int = 0
    unknown_commands: int = 0
    heartbeats: int = 0
    handshakes: int = 0
    controller_heartbeats: int = 0
    protocol_mismatches: int = 0
    armed_steps: int = 0  # steps served or skipped while ARMED
    fresh_steps: int = 0  # of those, served with a new setpoint since the step before


class Emulator:
    """The device: built from a rig, fed with :meth:`command` and :attr:`safety`, read with
    :meth:`readings`, advanced with :meth:`step` (or :meth:`skip` when the loop ran late)."""

    def __init__(self, rig: Rig, options: Options | None = None, config: EmulatorConfig | None = None,
                 session: int | None = None):
        self.rig = rig
        self.options = opt = options or Options()
        self.config = cfg = config or rig.emulator_config
        rate = opt.rate or cfg.rate or rig.control.rate
        if not (rate > 0 and float(rate).is_integer() and rate <= 65535):
            raise ValueError(f"the emulator rate must be a whole number of Hz in 1..65535, got {rate}")
        self.rate = float(rate)
        self.dt = 1.0 / self.rate
        self.truth = truthmod.build(rig, cfg)
        if opt.actuator_gain != 1.0:
            self.truth = dataclasses.replace(self.truth, Bv=self.truth.Bv * float(opt.actuator_gain))
        self.sensors = SensorBank(self.truth, seed=cfg.seed)
        self.stepper = truthmod.Stepper(self.truth, self.dt, C=self.sensors.C)
        self.m = self.truth.Bv.shape[1]
        # One description of the amplifier for the handshake, the rig's DBC and the design file.
        self.spec = describe_amplifier(rig, self.rate, cfg)
        self.clamp = list(self.spec.clamp)
        self.output_full_scale = list(self.spec.output_full_scale)
        slew = cfg.slew_rate if cfg.slew_rate >= 0 else rig.limits.slew_rate
        self.amplifier = Amplifier(self.clamp, self.dt, slew_rate=slew, bandwidth=cfg.bandwidth)
        lsb = [f / 32767.0 for f in self.output_full_scale]
        # The watchdog runs on the whole milliseconds the handshake announces.
        wd = self.spec.watchdog_ms * 1e-3
        self.safety = Safety(self.clamp, wd, cfg.stale or wd, tolerance=lsb, session=session)
        self.comm_window_steps = max(1, round(COMM_WINDOW * self.rate))
        self._comm_start = 0  # step index and bad-frame count at the start of the COMM window
        self._comm_bad = 0
        self.excitation = exmod.Excitation(self.truth.n_nodes, self.dt)
        if opt.schedule:
            src = exmod.from_rig(rig.excitation, rig.excitation_node, self.dt)
            if src is not None:
                self.excitation.add(src)
        self.k = 0  # step index: device time t = k dt
        self.force_total = 0.0  # sum of nodal forces held over the last step [N]
        self.volts = [0.0] * self.m  # voltages held over the last step [V]
        self.stats = Stats()
        self.recorder = None  # optional truth_log.Recorder: .record(emulator) after each step
        self._forces = np.zeros(self.truth.n_nodes)

    @property
    def t(self) -> float:
        """Device time [s] of the current state."""
        return self.k * self.dt

    # ------------------------------------------------------------------ device behaviour
    def readings(self) -> list[float]:
        """ADC readings of the current state."""
        return self.sensors.adc.convert(self.stepper.outputs)

    def command(self, code: int, node: int = 0, amplitude: float = 0.0, frequency: float = 0.0,
                duration: float = 0.0, session: int | None = None, key: int = 0) -> bool:
        """Act on a command (a protocol ``CommandCode``); False if refused or unknown. ``session``
        and ``key`` come with state commands from the wire; None means a local (trusted) call."""
        C = CommandCode
        s = self.safety
        now = self.t
        if code == C.ARM:
            return s.arm(now, session)
        if code == C.DISARM:
            s.disarm()
        elif code == C.ESTOP:
            s.estop()
        elif code == C.CLEAR_FAULT:
            if not s.clear_fault(session, key):
                return False
        elif code in (C.IMPULSE, C.SINE, C.CHIRP, C.RANDOM):
            node = node or self.rig.excitation_node
            if not 1 <= node <= self.truth.n_nodes:
                self.stats.unknown_commands += 1
                return False
            if code == C.IMPULSE:
                src = exmod.Impulse(node, amplitude, now, duration if duration > 0 else self.rig.excitation.duration)
            elif code == C.SINE:
                src = exmod.Sine(node, amplitude, now, duration if duration > 0 else math.inf, frequency)
            elif code == C.CHIRP:
                if duration <= 0 or frequency <= 0:
                    self.stats.unknown_commands += 1
                    return False
                src = exmod.Chirp(node, amplitude, now, duration, 0.0, frequency)
            else:
                if frequency <= 0 or frequency >= 0.5 * self.rate:
                    self.stats.unknown_commands += 1
                    return False
                src = exmod.Random(node, amplitude, now, duration if duration > 0 else math.inf, frequency,
                                   self.dt, self.config.seed + self.excitation.started)
            self.excitation.add(src)
        elif code == C.STOP_EXCITATION:
            self.excitation.stop()
        else:
            self.stats.unknown_commands += 1
            return False
        if not s.armed:
            self.amplifier.zero()
        return True

    # ------------------------------------------------------------------ the wire (protocol v2)
    def handle(self, m, wall: float) -> str | None:
        """One received message; what to send back: "status" (a command was acted on, or
        refused), "handshake" (REQUEST_HANDSHAKE) or None."""
        tm = type(m)
        if tm is Setpoint:
            age = wall - m.rx_time if m.rx_time is not None else 0.0
            self.safety.setpoint(m.seq, m.voltages, age, m.session)
            return None
        if tm is Command:
            if m.code is CommandCode.REQUEST_HANDSHAKE:
                return "handshake"
            self.command(m.code, m.node, m.amplitude, m.frequency, m.duration, m.session, m.key)
            return "status"
        if tm is Status:  # the controller's heartbeat: version negotiation
            self.stats.controller_heartbeats += 1
            if m.version != PROTOCOL_VERSION:
                self.stats.protocol_mismatches += 1
                if not self.safety.faults & int(Fault.PROTOCOL):
                    self.safety.fault(int(Fault.PROTOCOL))
                    return "status"
        return None

    def watch_link(self, counters) -> None:
        """COMM fault: COMM_BAD_FRAMES bad frames within one COMM_WINDOW (fixed, back-to-back
        windows of the device clock) while ARMED. Call once per step."""
        k = self.k
        if k - self._comm_start >= self.comm_window_steps:
            self._comm_start = k
            self._comm_bad = counters.frames_bad
        elif self.safety.state != State.ARMED:
            self._comm_bad = counters.frames_bad  # only bad frames while ARMED count
        elif counters.frames_bad - self._comm_bad >= COMM_BAD_FRAMES:
            self.safety.fault(int(Fault.COMM))

    def status(self, seq: int, counters):
        """STATUS_AMP: state, faults, session; rx_bad counts damaged frames only (``frames_bad``:
        not this node's own echoes on a multicast bus, not other nodes' frames)."""
        s = self.safety
        return Status(seq & 0xFF, s.state, s.faults, self.stats.messages & 0xFFFF, counters.frames_bad & 0xFFFF,
                      (s.rejected_total + sum(s.commands_refused.values())) & 0xFFFF,
                      session=s.session, ack_seq=s.last_seq or 0)

    def step(self) -> None:
        """Advance one step from the current state: safety, amplifier, excitation, plant."""
        s = self.safety
        target = s.tick(self.k * self.dt)
        amp = self.amplifier
        if s.state == State.ARMED:
            volts = amp.update(target)
        else:
            amp.zero()
            volts = amp.output
        st = self.stepper
        self.force_total = self.excitation.forces(self.k * self.dt, self._forces)
        st.set_inputs(volts, self._forces)
        st.step()
        self.volts = volts
        self.k += 1
        if self.recorder is not None:
            self.recorder.record(self)

    def skip(self, steps: int) -> None:
        """Let ``steps`` steps pass unserved (the loop was late): the beam moves on exactly with
        the voltages held, as the amplifier holds its output. While a load is active the
        skipped steps are computed one by one (no samples), so an impulse lands when it should;
        otherwise in one exact multi-step update."""
        if steps <= 0:
            return
        st = self.stepper
        self.stats.missed += steps
        if self.excitation.sources and steps <= MAX_STEPPED_SKIP:
            for _ in range(steps):
                self.force_total = self.excitation.forces(self.k * self.dt, self._forces)
                st.set_inputs(self.volts, self._forces)
                st.step()
                self.k += 1
            return
        # Loads averaged over the gap keep an impulse's impulse (see excitation), if not its timing.
        self.force_total = self.excitation.forces(self.k * self.dt, self._forces, steps * self.dt)
        st.set_inputs(self.volts, self._forces)
        st.advance(steps)
        self.k += steps

    def handshake(self):
        """The handshake: the rig's amplifier (:func:`plant_emulator.wire.describe`) in the current session."""
        return self.spec.handshake(self.safety.session, self.stats.handshakes)

    def summary(self) -> dict:
        st = self.stats
        s = self.safety.summary()
        return {
            "steps": st.steps,
            "missed_steps": st.missed,
            "device_time_s": self.t,
            "lateness_us": st.late.summary(),
            "compute_us": st.compute.summary(),
            **s,
            "max_abs_voltage_v": self.amplifier.peak,
            "clamp_v": self.clamp,
            "excitations": self.excitation.started,
            "adc_saturated": self.sensors.adc.saturated,
            "messages_received": st.messages,
            "unknown_commands": st.unknown_commands,
            "heartbeats": st.heartbeats,
            "controller_heartbeats": st.controller_heartbeats,
            "protocol_mismatches": st.protocol_mismatches,
            "armed_steps": st.armed_steps,
            "steps_without_new_setpoint": st.armed_steps - st.fresh_steps,
        }


def _f32(x: float) -> float:
    """``x`` rounded to float32, as the handshake carries it (so both ends agree exactly)."""
    return float(np.float32(x))


# ====================================================================== the real-time loop

def serve(emu: Emulator, link, duration: float = math.inf, stop=lambda: False, clock=None) -> ExitReason:
    """Serve ``link`` in real time until ``duration`` [s] of device time or ``stop()``; returns
    why it ended (DURATION, STOPPED, LINK_CLOSED). Outputs end at 0 V and disarmed."""
    from firmware_protocol.links import LinkClosed
    from firmware_protocol.messages import Sample

    # A real amplifier drops frames the peer does not read; it never blocks its loop on them.
    link.write_timeout = 0.0
    st = emu.stats
    if clock is None:
        timer_slack()  # wake-ups within a few us of the deadline: a short spin suffices
        clock = MonotonicClock(min(round(emu.options.spin * 1e9), round(MAX_SPIN_FRACTION * emu.dt * 1e9)))
    dt_us = emu.dt * 1e6
    hb_every = max(1, round(emu.rate / emu.config.heartbeat))
    hs_every = max(1, round(emu.rate * HANDSHAKE_REPEAT))
    end_k = math.inf if duration == math.inf else round(duration * emu.rate)
    safety = emu.safety
    add_late, add_comp = st.late.add_ns, st.compute.add_ns
    heard = False
    hb_seq = 0
    hb_next = 0  # step of the next heartbeat: a step index, so skipped steps cannot skip it
    reason = ExitReason.DURATION
    send, recv_all = link.send, link.recv_all
    counters = link.counters
    mono, wall = clock.now_ns, time.time

    def status() -> Status:
        nonlocal hb_seq
        hb_seq = (hb_seq + 1) & 0xFF
        st.heartbeats += 1
        return emu.status(hb_seq, counters)

    with frozen_gc():  # the set-up's objects never need scanning again: shorter collections
        rate = Rate(round(emu.dt * 1e9), clock)
        try:
            send(emu.handshake())
            st.handshakes += 1
            while emu.k < end_k:
                if stop():
                    reason = ExitReason.STOPPED
                    break
                rate.k = emu.k  # the device's step index is the loop's cycle index
                late = rate.wait(stop)
                if late is None:
                    reason = ExitReason.STOPPED
                    break
                start = rate.start
                if rate.skipped:  # a whole period or more late: skip, do not burst
                    emu.skip(min(rate.skipped, end_k - emu.k))  # never past the duration
                    if emu.k >= end_k:
                        break
                k = emu.k
                # What came before t_k is read before sample k goes out: a controller that answers
                # sample k within microseconds (it wakes on the sample) still has its setpoint
                # applied from t_k+1 on, the one sample of delay its design predicts away.
                msgs = recv_all()
                # 1. sample of the current state
                if heard:
                    send(Sample(k & 0xFFFF, int(k * dt_us + 0.5) & 0xFFFFFFFF, tuple(emu.readings())))  # half up, as the spec
                elif k % hs_every == 0:
                    send(emu.handshake())
                    st.handshakes += 1
                # 2. messages
                if msgs:
                    heard = True
                    w = wall()
                    answer = False
                    for m in msgs:
                        st.messages += 1
                        what = emu.handle(m, w)  # protocol handling (Emulator.handle)
                        if what == "handshake":
                            send(emu.handshake())
                            st.handshakes += 1
                        elif what == "status":
                            answer = True
                    if answer:
                        send(status())
                if safety.state == State.ARMED:  # the closed loop's own miss count, seen from here
                    st.armed_steps += 1 + rate.skipped
                    if msgs and any(type(m) is Setpoint for m in msgs):
                        st.fresh_steps += 1
                emu.watch_link(counters)  # COMM fault (Emulator.watch_link)
                # 3. the device advances
                emu.step()
                # 4. heartbeat
                if heard and k >= hb_next:
                    send(status())
                    hb_next = k + hb_every
                st.steps += 1
                add_late(late)
                add_comp(mono() - start)
        except LinkClosed:
            reason = ExitReason.LINK_CLOSED
        finally:
            safety.safe_stop()
            emu.amplifier.zero()
            if reason != ExitReason.LINK_CLOSED:
                try:
                    send(status())  # tell the controller: IDLE, 0 V
                except Exception:  # the link may be gone: nothing more to tell
                    pass
    return reason
