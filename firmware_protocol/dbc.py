"""DBC export generated from :mod:`layout`: lets cantools, SavvyCAN or candump users read the bus.

A DBC needs a fixed scale per signal, so it describes one amplifier (a :class:`Handshake`): the rig's
(``piezohil dbc RIG``, the very handshake the emulator sends) or, without one, the pre-handshake
defaults (200 V, 1e-3 strain per channel), which its comment says. Channel sets are multiplexed on
their ``first_channel`` byte (SETPOINT: 0, 1, 2, ... on classic CAN, 0, 29, 58 on CAN FD; SAMPLE:
0, 2, 4, ... classic, 0, 30, 60 FD, 255 = the time part), STATUS and HANDSHAKE on their page byte,
COMMAND on its code (extended multiplexing: state codes 1-15 carry session and key, excitation codes
16-31 amplitude, frequency, duration). Frame lengths are what the wire carries: 8 on classic CAN;
on CAN FD every frame of a message is padded to one valid length (:func:`set_frame_len`). Cycle
times (``GenMsgCycleTime``, ms, declared FLOAT because a 5 kHz loop's period is 0.2 ms) come from
the amplifier's rate and heartbeat and the controller's heartbeat.
"""
from __future__ import annotations

import re

from . import layout as L
from .messages import PROTOCOL_VERSION, CommandCode, Handshake, InputChannel, InputKind, OutputChannel, State
from .payload import float32
from .scaling import DEFAULT_INPUT_FS, DEFAULT_OUTPUT_FS

CTRL, AMP = "CONTROLLER", "AMPLIFIER"
UNITS = {InputKind.STRAIN: "m/m", InputKind.DISPLACEMENT: "m"}
_SHORT = {InputKind.STRAIN: "strain", InputKind.DISPLACEMENT: "disp"}
_VFRAME = ('"StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved","reserved",'
           '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
           '"StandardCAN_FD","ExtendedCAN_FD"')
CONTROLLER_HEARTBEAT_MS = 100  #: = controller.runtime.loop.HEARTBEAT_PERIOD (README: 10 Hz)


def default_handshake(n_out: int = 8, n_in: int = 8, output_fs: float = DEFAULT_OUTPUT_FS,
                      input_fs: float = DEFAULT_INPUT_FS, kind: InputKind = InputKind.STRAIN) -> Handshake:
    """The amplifier a DBC describes when no handshake is given: the pre-handshake defaults."""
    return Handshake(tuple(OutputChannel(float32(output_fs), float32(output_fs)) for _ in range(n_out)),
                     tuple(InputChannel(kind, float32(input_fs)) for _ in range(n_in)))


def set_frame_len(function: L.Function, n: int, fd: bool) -> int:
    """Bytes of every frame of a SETPOINT or SAMPLE set of ``n`` channels on the wire: 8 on classic
    CAN; on CAN FD the padded length of its longest frame (the codec pads every part to it)."""
    if not fd:
        return L.CLASSIC_LEN
    if function == L.Function.SETPOINT:
        return L.fd_padded_len(L.SETPOINT_HEADER_LEN + 2 * min(n, L.setpoint_channels_per_frame(L.FD_LEN)))
    return L.fd_padded_len(max(L.SAMPLE_TIME.size, L.SET_HEADER_LEN + 2 * min(n, L.channels_per_frame(L.FD_LEN))))


def ident(text: str) -> str:
    """A DBC identifier from free text ('strain on element 2' -> 'strain_on_element_2')."""
    return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", text)).strip("_")


def _sig(name: str, start: int, size: int, signed: bool, scale: float, lo: float, hi: float, unit: str,
         rx: str, mux: str = "") -> str:
    m = f" {mux}" if mux else ""
    return (f' SG_ {name}{m} : {start}|{size}@1{"-" if signed else "+"} ({scale!r},0) '
            f'[{lo!r}|{hi!r}] "{unit}" {rx}')


def _q(text: str) -> str:
    return text.replace('"', "'")


def generate_dbc(fd: bool = False, node: int = 1, handshake: Handshake | None = None,
                 output_names: tuple[str, ...] = (), input_names: tuple[str, ...] = (),
                 title: str = "") -> str:
    """DBC text for ``node``, classic CAN or CAN FD, scaled for ``handshake``'s channels (None: the
    pre-handshake defaults; without a ``title`` the comment says the DBC holds them). ``output_names`` / ``input_names`` say what each channel is on the rig
    (signal names and comments); ``title`` names the rig."""
    hs = handshake or default_handshake()
    ids = {f: L.can_id(f, node) for f in L.Function}
    n_out, n_in = len(hs.outputs), len(hs.inputs)
    comments: list[str] = []
    out_names, in_names = [], []
    for i, o in enumerate(hs.outputs):
        what = output_names[i] if i < len(output_names) else ""
        short = "_act_e" + re.search(r"element (\d+)", what)[1] if re.search(r"element (\d+)", what) else ""
        out_names.append(f"V{i}{short}")
        comments.append((ids[L.Function.SETPOINT], out_names[-1],
                         f"output {i}{': ' + what if what else ''}; V, int16 of full scale {o.full_scale:.9g} V; "
                         f"the amplifier rejects beyond its limit {o.limit:.6g} V"))
    for i, ch in enumerate(hs.inputs):
        what = input_names[i] if i < len(input_names) else ""
        place = re.search(r"(element|node) (\d+)", what)
        short = f"_{_SHORT[ch.kind]}_{place[1][0]}{place[2]}" if place else ""
        in_names.append(f"R{i}{short}")
        comments.append((ids[L.Function.SAMPLE], in_names[-1],
                         f"input {i}: {what or ch.kind.name.lower()}; {UNITS[ch.kind]}, int16 of full scale "
                         f"{ch.full_scale:.9g}"))

    msgs: list[list[str]] = []
    cmd_id = ids[L.Function.COMMAND]
    msgs.append([
        f"BO_ {cmd_id} COMMAND: 8 {CTRL}",
        _sig("code", 0, 8, False, 1, 0, 255, "", AMP, "M"),
        _sig("node", 8, 8, False, 1, 0, 255, "", AMP),
        _sig("session", 16, 16, False, 1, 0, 65535, "", AMP, "m1"),
        _sig("key", 32, 16, False, 1, 0, 65535, "", AMP, "m1"),
        _sig("amplitude", 16, 16, True, L.COMMAND_AMPLITUDE_FS / L.Q15, -L.COMMAND_AMPLITUDE_FS,
             L.COMMAND_AMPLITUDE_FS, "N", AMP, "m16"),
        _sig("frequency", 32, 16, False, L.COMMAND_FREQUENCY_LSB, 0, 6553.5, "Hz", AMP, "m16"),
        _sig("duration", 48, 16, False, L.COMMAND_DURATION_LSB, 0, 65.535, "s", AMP, "m16"),
    ])
    lengths = {}
    if n_out:
        sid = ids[L.Function.SETPOINT]
        size = lengths[sid] = set_frame_len(L.Function.SETPOINT, n_out, fd)
        cpp = L.setpoint_channels_per_frame(size)
        lines = [f"BO_ {sid} SETPOINT: {size} {CTRL}",
                 _sig("seq", 0, 16, False, 1, 0, 65535, "", AMP),
                 _sig("session", 16, 16, False, 1, 0, 65535, "", AMP),
                 _sig("first_channel", 32, 8, False, 1, 0, 255, "", AMP, "M"),
                 _sig("n_channels", 40, 8, False, 1, 0, 255, "", AMP)]
        for first in range(0, n_out, cpp):
            for j in range(min(cpp, n_out - first)):
                i = first + j
                fs = hs.outputs[i].full_scale
                lines.append(_sig(out_names[i], 48 + 16 * j, 16, True, fs / L.Q15, -fs, fs, "V", AMP, f"m{first}"))
        msgs.append(lines)
    if n_in:
        aid = ids[L.Function.SAMPLE]
        size = lengths[aid] = set_frame_len(L.Function.SAMPLE, n_in, fd)
        cpp = L.channels_per_frame(size)
        lines = [f"BO_ {aid} SAMPLE: {size} {AMP}",
                 _sig("seq", 0, 16, False, 1, 0, 65535, "", CTRL),
                 _sig("first_channel", 16, 8, False, 1, 0, 255, "", CTRL, "M"),
                 _sig("n_channels", 24, 8, False, 1, 0, 255, "", CTRL),
                 _sig("device_time_us", 32, 32, False, 1, 0, 4294967295, "us", CTRL, f"m{L.TIME_PART}")]
        for first in range(0, n_in, cpp):
            for j in range(min(cpp, n_in - first)):
                i = first + j
                ch = hs.inputs[i]
                fs = ch.full_scale
                lines.append(_sig(in_names[i], 32 + 16 * j, 16, True, fs / L.Q15, -fs, fs, UNITS[ch.kind], CTRL,
                                  f"m{first}"))
        msgs.append(lines)
    for fn, name, sender, rx in ((L.Function.STATUS_CTRL, "STATUS_CTRL", CTRL, AMP),
                                 (L.Function.STATUS_AMP, "STATUS_AMP", AMP, CTRL)):
        msgs.append([
            f"BO_ {ids[fn]} {name}: 8 {sender}",
            _sig("page", 0, 8, False, 1, 0, 255, "", rx, "M"),
            _sig("seq", 8, 8, False, 1, 0, 255, "", rx),
            _sig("version", 16, 8, False, 1, 0, 255, "", rx, "m0"),
            _sig("state", 24, 8, False, 1, 0, 255, "", rx, "m0"),
            _sig("faults", 32, 32, False, 1, 0, 4294967295, "", rx, "m0"),
            _sig("rx_ok", 16, 16, False, 1, 0, 65535, "", rx, "m1"),
            _sig("rx_bad", 32, 16, False, 1, 0, 65535, "", rx, "m1"),
            _sig("rejected", 48, 16, False, 1, 0, 65535, "", rx, "m1"),
            _sig("session", 16, 16, False, 1, 0, 65535, "", rx, "m2"),
            _sig("ack_seq", 32, 16, False, 1, 0, 65535, "", rx, "m2"),
        ])
    hid = ids[L.Function.HANDSHAKE]
    hs_lines = [
        f"BO_ {hid} HANDSHAKE: 8 {AMP}",
        _sig("page", 0, 8, False, 1, 0, 255, "", CTRL, "M"),
        _sig("seq", 8, 8, False, 1, 0, 255, "", CTRL),
        _sig("version", 16, 8, False, 1, 0, 255, "", CTRL, "m0"),
        _sig("node_id", 24, 8, False, 1, 0, 15, "", CTRL, "m0"),
        _sig("n_outputs", 32, 8, False, 1, 0, 64, "", CTRL, "m0"),
        _sig("n_inputs", 40, 8, False, 1, 0, 64, "", CTRL, "m0"),
        _sig("rate", 48, 16, False, 1, 0, 65535, "Hz", CTRL, "m0"),
        _sig("session", 16, 16, False, 1, 0, 65535, "", CTRL, f"m{L.HS_PAGE_LINK}"),
        _sig("watchdog_ms", 32, 16, False, 1, 0, 65535, "ms", CTRL, f"m{L.HS_PAGE_LINK}"),
        _sig("heartbeat_ms", 48, 16, False, 1, 0, 65535, "ms", CTRL, f"m{L.HS_PAGE_LINK}"),
    ]
    floats = []
    for i in range(n_out):
        p = L.HS_PAGE_OUTPUT + i
        hs_lines.append(_sig(f"out{i}_limit", 16, 16, False, 1 / L.HS_LIMIT_FULL, 0, 1, "FS", CTRL, f"m{p}"))
        hs_lines.append(_sig(f"out{i}_full_scale", 32, 32, False, 1, 0, 3.4e38, "V", CTRL, f"m{p}"))
        floats.append(f"out{i}_full_scale")
    for i, ch in enumerate(hs.inputs):
        p = L.HS_PAGE_INPUT + i
        hs_lines.append(_sig(f"in{i}_kind", 16, 8, False, 1, 0, 255, "", CTRL, f"m{p}"))
        hs_lines.append(_sig(f"in{i}_full_scale", 32, 32, False, 1, 0, 3.4e38, UNITS[ch.kind], CTRL, f"m{p}"))
        floats.append(f"in{i}_full_scale")
    msgs.append(hs_lines)

    out = ['VERSION ""', "", "NS_ :", "    CM_", "    BA_DEF_", "    BA_", "    VAL_", "    SIG_VALTYPE_",
           "    SG_MUL_VAL_", "", "BS_:", "", f"BU_: {CTRL} {AMP}", ""]
    for m in msgs:
        out.extend(m)
        out.append("")
    uniform = (f"{n_out} outputs of {hs.outputs[0].full_scale if n_out else DEFAULT_OUTPUT_FS:g} V, {n_in} "
               f"{hs.inputs[0].kind.name.lower() if n_in else 'strain'} inputs of "
               f"{hs.inputs[0].full_scale if n_in else DEFAULT_INPUT_FS:.6g}")
    what = (f"the PRE-HANDSHAKE DEFAULTS ({uniform}), not any rig's: a real amplifier's handshake replaces "
            f"them, so scale with the DBC of your rig (piezohil dbc RIG) instead" if not title else
            f"the amplifier of {title} as its handshake declares it ({n_out} outputs, {n_in} inputs, "
            f"{hs.rate_hz} Hz)")
    out.append(f'CM_ "piezohil wire protocol v{PROTOCOL_VERSION}, node {node}, {"CAN FD" if fd else "classic CAN"}; '
               f'{_q(what)}. Generated by firmware_protocol.dbc. Little-endian; channel sets multiplexed on '
               f'first_channel (255 = sample time part); a set of several frames is complete only with all '
               f'of them (one seq, and for SETPOINT one session): see firmware_protocol/README.md.";')
    out.append(f'CM_ BO_ {cmd_id} "state codes 1-15 carry session and key, excitation codes 16-31 amplitude, '
               f'frequency and duration; ARM and CLEAR_FAULT need the current session, CLEAR_FAULT of an '
               f'ESTOP latch key {L.ESTOP_RELEASE_KEY}";')
    if n_out:
        out.append(f'CM_ BO_ {ids[L.Function.SETPOINT]} "one frame per {L.setpoint_channels_per_frame(lengths[ids[L.Function.SETPOINT]])} '
                   f'channel(s); accepted only with the amplifier\'s current session";')
    for cid, name, text in comments:
        out.append(f'CM_ SG_ {cid} {name} "{_q(text)}";')
    out.append(f'BA_DEF_ BO_ "VFrameFormat" ENUM {_VFRAME};')
    out.append('BA_DEF_DEF_ "VFrameFormat" "StandardCAN";')
    out.append('BA_DEF_ BO_ "GenMsgCycleTime" FLOAT 0 65535;')
    out.append('BA_DEF_DEF_ "GenMsgCycleTime" 0;')
    if fd:
        for f in L.Function:
            out.append(f'BA_ "VFrameFormat" BO_ {ids[f]} 14;')
    period_ms = 1000.0 / hs.rate_hz if hs.rate_hz else 0.0
    cycles = {ids[L.Function.STATUS_CTRL]: CONTROLLER_HEARTBEAT_MS, ids[L.Function.STATUS_AMP]: hs.heartbeat_ms}
    if n_out:
        cycles[ids[L.Function.SETPOINT]] = period_ms
    if n_in:
        cycles[ids[L.Function.SAMPLE]] = period_ms
    for cid, ms in cycles.items():
        out.append(f'BA_ "GenMsgCycleTime" BO_ {cid} {float(ms)!r};')
    out.append(f"VAL_ {cmd_id} code " + " ".join(f'{int(c)} "{c.name}"' for c in CommandCode) + " ;")
    states = " ".join(f'{int(s)} "{s.name}"' for s in State)
    kinds = " ".join(f'{int(k)} "{k.name}"' for k in InputKind)
    for fn in (L.Function.STATUS_CTRL, L.Function.STATUS_AMP):
        out.append(f"VAL_ {ids[fn]} state {states} ;")
    for i in range(n_in):
        out.append(f"VAL_ {hid} in{i}_kind {kinds} ;")
    for name in floats:
        out.append(f"SIG_VALTYPE_ {hid} {name} : 1;")
    for name in ("session", "key"):
        out.append(f"SG_MUL_VAL_ {cmd_id} {name} code 1-15;")
    for name in ("amplitude", "frequency", "duration"):
        out.append(f"SG_MUL_VAL_ {cmd_id} {name} code 16-31;")
    return "\n".join(out) + "\n"

