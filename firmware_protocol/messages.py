"""Message definitions: the one source of truth for what crosses the wire.

All fields are SI (V, N, Hz, s, m/m, m) unless a name says otherwise (``_us``, ``_hz`` integers).
Every decoded message carries ``rx_time``: the receive timestamp in seconds (the kernel timestamp when
the interface gives one, else ``time.time()`` at decode), ``None`` on messages built locally.
``rx_time`` does not take part in equality, so a decoded message compares equal to the one sent.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

#: Bumped on any incompatible change of a frame layout, ID or scaling. Version 2 added sessions
#: (SETPOINT header, state commands, STATUS page 2, HANDSHAKE link page) and the watchdog period.
PROTOCOL_VERSION = 2


class State(enum.IntEnum):
    """Amplifier (or controller) state reported in :class:`Status`."""

    IDLE = 0  #: outputs held at 0 V, setpoints ignored (counted as rejected)
    ARMED = 1  #: setpoints are applied
    FAULT = 2  #: outputs at 0 V until CLEAR_FAULT; see ``Status.faults``
    ESTOP = 3  #: emergency stop latched; outputs at 0 V until CLEAR_FAULT


class Fault(enum.IntFlag):
    """Fault bits in ``Status.faults`` (u32). Unassigned bits are reserved, sent as 0, kept on decode."""

    OVERVOLTAGE = 1 << 0  #: warning: a setpoint beyond an output's limit was rejected (not applied, not clamped)
    OVERCURRENT = 1 << 1
    OVERTEMP = 1 << 2
    WATCHDOG = 1 << 3  #: no accepted setpoint within the watchdog period while ARMED
    COMM = 1 << 4  #: COMM_BAD_FRAMES or more bad frames within COMM_WINDOW s while ARMED
    ESTOP = 1 << 5  #: emergency stop received or pressed
    SENSOR = 1 << 6  #: an input is out of range or disconnected
    PROTOCOL = 1 << 7  #: a STATUS_CTRL of another protocol version was received


#: Fault bits that only warn: they do not change the state (the others come with FAULT or ESTOP).
WARNING_FAULTS = int(Fault.OVERVOLTAGE)
#: COMM fault threshold: this many bad frames (``Counters.frames_bad``) within COMM_WINDOW s.
COMM_BAD_FRAMES = 20
COMM_WINDOW = 0.1  #: s


def fault_names(bits: int) -> list[str]:
    """Names of the set fault bits, lowest first; reserved bits as ``BIT<n>``."""
    out = []
    for i in range(32):
        if bits >> i & 1:
            try:
                out.append(Fault(1 << i).name)
            except ValueError:
                out.append(f"BIT{i}")
    return out


class CommandCode(enum.IntEnum):
    """``Command.code``. 1-15 state commands (they carry ``session`` and ``key``), 16-31 emulator
    excitation triggers (they carry ``node``, ``amplitude``, ``frequency``, ``duration``)."""

    ARM = 1
    DISARM = 2
    ESTOP = 3
    CLEAR_FAULT = 4
    REQUEST_HANDSHAKE = 5  #: ask the amplifier to (re)send its :class:`Handshake`
    IMPULSE = 16  #: rectangular force pulse: ``amplitude`` N for ``duration`` s at ``node``
    SINE = 17  #: ``amplitude`` N sine at ``frequency`` Hz at ``node`` for ``duration`` s (0 = until stopped)
    STOP_EXCITATION = 18
    CHIRP = 19  #: ``amplitude`` N linear sweep from 0 Hz to ``frequency`` Hz over ``duration`` s (> 0)
    RANDOM = 20  #: band-limited Gaussian force of RMS ``amplitude`` N below ``frequency`` Hz for ``duration`` s


class InputKind(enum.IntEnum):
    """What an input channel measures; fixes the SI unit of its readings."""

    STRAIN = 1  #: m/m
    DISPLACEMENT = 2  #: m


#: The sensor-kind names rig and design files use, and the protocol :class:`InputKind` of each.
SENSOR_KINDS: dict[str, InputKind] = {"strain": InputKind.STRAIN, "displacement": InputKind.DISPLACEMENT}


@dataclass(slots=True, eq=True)
class Status:
    """Heartbeat, sent both ways (controller -> amplifier and amplifier -> controller).

    seq: u8 heartbeat counter (modulo 256). version: sender's PROTOCOL_VERSION.
    state: :class:`State`. faults: :class:`Fault` bits (u32).
    rx_ok / rx_bad / rejected: the sender's counts (modulo 65536) of messages received and accepted,
    frames received and dropped as damaged or malformed (not own echoes, not other nodes' frames),
    and valid messages it refused (e.g. setpoints while not armed).
    session: u16, the amplifier's current session (amplifier), the session the controller works in
    (controller; 0 before it has one). ack_seq: u16, seq of the last accepted SETPOINT (amplifier)
    or of the last SAMPLE received (controller).
    A Status of another ``version`` is decoded from page 0 alone (see README, negotiation).
    """

    seq: int = 0
    state: State = State.IDLE
    faults: int = 0
    rx_ok: int = 0
    rx_bad: int = 0
    rejected: int = 0
    version: int = PROTOCOL_VERSION
    session: int = 0
    ack_seq: int = 0
    rx_time: float | None = field(default=None, compare=False)


@dataclass(slots=True, eq=True)
class Command:
    """A command from the controller.

    code: :class:`CommandCode`. node: beam node (1-based) for excitation commands, 0 when unused.
    amplitude: force in N (full scale ``COMMAND_AMPLITUDE_FS``). frequency: Hz (0..6553.5, 0.1 Hz steps).
    duration: s (0..65.535, 1 ms steps; 0 means until STOP_EXCITATION). These three travel only
    with excitation codes (16..31).
    session (u16) and key (u16) travel only with state codes (1..15): ARM and CLEAR_FAULT need the
    amplifier's current session; CLEAR_FAULT of an ESTOP latch needs ``key = ESTOP_RELEASE_KEY``.
    """

    code: CommandCode
    node: int = 0
    amplitude: float = 0.0
    frequency: float = 0.0
    duration: float = 0.0
    session: int = 0
    key: int = 0
    rx_time: float | None = field(default=None, compare=False)


@dataclass(slots=True, eq=True)
class Setpoint:
    """Output voltages, controller -> amplifier.

    seq: u16 (modulo 65536). voltages: V per output channel (1..255 channels), each scaled to int16 of
    the output's full scale (from the handshake), saturating at +-full scale. session: u16, the
    amplifier session it belongs to (from the handshake / STATUS_AMP); 0 is never valid.
    """

    seq: int
    voltages: tuple[float, ...]
    session: int = 0
    rx_time: float | None = field(default=None, compare=False)


@dataclass(slots=True, eq=True)
class Sample:
    """Sensor readings, amplifier -> controller.

    seq: u16 (modulo 65536). device_time_us: the device clock at the sample instant, u32 microseconds
    (modulo 2**32, wraps after ~71.6 min). readings: per input channel in SI (strain in m/m,
    displacement in m, see the handshake's input kinds), int16 of the input's full scale.
    """

    seq: int
    device_time_us: int
    readings: tuple[float, ...]
    rx_time: float | None = field(default=None, compare=False)


@dataclass(slots=True, eq=True)
class OutputChannel:
    """One amplifier output: full_scale V (the int16 scaling of setpoints), limit V (the amplifier
    clamps to +-limit; 0 < limit <= full_scale)."""

    full_scale: float
    limit: float


@dataclass(slots=True, eq=True)
class InputChannel:
    """One amplifier input: kind (:class:`InputKind`) and full_scale in its SI unit (the int16 scaling
    of sample readings)."""

    kind: InputKind
    full_scale: float


@dataclass(slots=True, eq=True)
class Handshake:
    """Amplifier description, amplifier -> controller, sent at start-up and on REQUEST_HANDSHAKE.

    seq: u8 (modulo 256, identifies the frames of one handshake). version: PROTOCOL_VERSION.
    node_id: the amplifier's CAN node (0..15). rate_hz: sample rate in Hz (integer, u16).
    outputs / inputs: up to 64 each. Full scales travel as float32, so use float32-exact values
    (e.g. 200.0, 1e-3 is not exact and arrives as 0.0010000000474974513).
    session: u16, the amplifier's current session (1..65535). watchdog_ms: the output watchdog
    period, ms (1..65535). heartbeat_ms: the amplifier's STATUS_AMP period, ms. (The defaults
    are for tests; an amplifier states its own.)
    A handshake of another ``version`` is decoded from its header page alone: no channels.
    """

    outputs: tuple[OutputChannel, ...]
    inputs: tuple[InputChannel, ...]
    rate_hz: int = 5000
    node_id: int = 1
    seq: int = 0
    version: int = PROTOCOL_VERSION
    session: int = 1
    watchdog_ms: int = 200
    heartbeat_ms: int = 20
    rx_time: float | None = field(default=None, compare=False)


Message = Status | Command | Setpoint | Sample | Handshake
