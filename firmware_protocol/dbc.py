"""DBC export generated from :mod:`layout`: lets cantools, SavvyCAN or candump users read the bus.

Channel sets are multiplexed on their ``first_channel`` byte (values 0, 2, 4, ... on classic CAN;
0, 30, 60, ... on CAN FD; 255 = the sample time part), status pages and handshake pages on their page
byte. A DBC needs a fixed scale per signal, so it is generated for one amplifier description (a
:class:`Handshake`); the default is 8 outputs of 200 V and 8 strain inputs of 1e-3.
"""
from __future__ import annotations

from . import layout as L
from .messages import CommandCode, Handshake, InputChannel, InputKind, OutputChannel, State
from .payload import float32
from .scaling import DEFAULT_INPUT_FS, DEFAULT_OUTPUT_FS

CTRL, AMP = "CONTROLLER", "AMPLIFIER"
_UNITS = {InputKind.STRAIN: "m/m", InputKind.DISPLACEMENT: "m"}
_VFRAME = ('"StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved","reserved",'
           '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
           '"StandardCAN_FD","ExtendedCAN_FD"')


def default_handshake(n_out: int = 8, n_in: int = 8, output_fs: float = DEFAULT_OUTPUT_FS,
                      input_fs: float = DEFAULT_INPUT_FS, kind: InputKind = InputKind.STRAIN) -> Handshake:
    """The amplifier a DBC describes when no handshake is given."""
    return Handshake(tuple(OutputChannel(float32(output_fs), float32(output_fs)) for _ in range(n_out)),
                     tuple(InputChannel(kind, float32(input_fs)) for _ in range(n_in)))


def _sig(name: str, start: int, size: int, signed: bool, scale: float, lo: float, hi: float, unit: str,
         rx: str, mux: str = "") -> str:
    m = f" {mux}" if mux else ""
    return (f' SG_ {name}{m} : {start}|{size}@1{"-" if signed else "+"} ({scale!r},0) '
            f'[{lo!r}|{hi!r}] "{unit}" {rx}')


def _set_message(cid: int, name: str, sender: str, rx: str, prefix: str, fs: list[float], units: list[str],
                 size: int, timed: bool) -> list[str]:
    cpp = L.channels_per_frame(size)
    lines = [f"BO_ {cid} {name}: {size} {sender}",
             _sig("seq", 0, 16, False, 1, 0, 65535, "", rx),
             _sig("first_channel", 16, 8, False, 1, 0, 255, "", rx, "M"),
             _sig("n_channels", 24, 8, False, 1, 0, 255, "", rx)]
    if timed:
        lines.append(_sig("device_time_us", 32, 32, False, 1, 0, 4294967295, "us", rx, f"m{L.TIME_PART}"))
    for first in range(0, len(fs), cpp):
        for j in range(min(cpp, len(fs) - first)):
            i = first + j
            lines.append(_sig(f"{prefix}{i}", 32 + 16 * j, 16, True, fs[i] / L.Q15, -fs[i], fs[i], units[i], rx,
                              f"m{first}"))
    return lines


def generate_dbc(fd: bool = False, node: int = 1, handshake: Handshake | None = None) -> str:
    """DBC text for ``node``, classic CAN or CAN FD, scaled for ``handshake``'s channels."""
    hs = handshake or default_handshake()
    ids = {f: L.can_id(f, node) for f in L.Function}
    size = L.FD_LEN if fd else L.CLASSIC_LEN
    out_fs = [o.full_scale for o in hs.outputs]
    in_fs = [i.full_scale for i in hs.inputs]
    msgs: list[list[str]] = []
    msgs.append([
        f"BO_ {ids[L.Function.COMMAND]} COMMAND: 8 {CTRL}",
        _sig("code", 0, 8, False, 1, 0, 255, "", AMP),
        _sig("node", 8, 8, False, 1, 0, 255, "", AMP),
        _sig("amplitude", 16, 16, True, L.COMMAND_AMPLITUDE_FS / L.Q15, -L.COMMAND_AMPLITUDE_FS,
             L.COMMAND_AMPLITUDE_FS, "N", AMP),
        _sig("frequency", 32, 16, False, L.COMMAND_FREQUENCY_LSB, 0, 6553.5, "Hz", AMP),
        _sig("duration", 48, 16, False, L.COMMAND_DURATION_LSB, 0, 65.535, "s", AMP),
    ])
    if out_fs:
        msgs.append(_set_message(ids[L.Function.SETPOINT], "SETPOINT", CTRL, AMP, "V", out_fs,
                                 ["V"] * len(out_fs), size, timed=False))
    if in_fs:
        msgs.append(_set_message(ids[L.Function.SAMPLE], "SAMPLE", AMP, CTRL, "R", in_fs,
                                 [_UNITS[i.kind] for i in hs.inputs], size, timed=True))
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
        ])
    hs_lines = [
        f"BO_ {ids[L.Function.HANDSHAKE]} HANDSHAKE: 8 {AMP}",
        _sig("page", 0, 8, False, 1, 0, 255, "", CTRL, "M"),
        _sig("seq", 8, 8, False, 1, 0, 255, "", CTRL),
        _sig("version", 16, 8, False, 1, 0, 255, "", CTRL, "m0"),
        _sig("node_id", 24, 8, False, 1, 0, 15, "", CTRL, "m0"),
        _sig("n_outputs", 32, 8, False, 1, 0, 64, "", CTRL, "m0"),
        _sig("n_inputs", 40, 8, False, 1, 0, 64, "", CTRL, "m0"),
        _sig("rate", 48, 16, False, 1, 0, 65535, "Hz", CTRL, "m0"),
    ]
    floats = []
    for i in range(len(out_fs)):
        p = L.HS_PAGE_OUTPUT + i
        hs_lines.append(_sig(f"out{i}_limit", 16, 16, False, 1 / L.HS_LIMIT_FULL, 0, 1, "FS", CTRL, f"m{p}"))
        hs_lines.append(_sig(f"out{i}_full_scale", 32, 32, False, 1, 0, 3.4e38, "V", CTRL, f"m{p}"))
        floats.append(f"out{i}_full_scale")
    for i, ch in enumerate(hs.inputs):
        p = L.HS_PAGE_INPUT + i
        hs_lines.append(_sig(f"in{i}_kind", 16, 8, False, 1, 0, 255, "", CTRL, f"m{p}"))
        hs_lines.append(_sig(f"in{i}_full_scale", 32, 32, False, 1, 0, 3.4e38, _UNITS[ch.kind], CTRL, f"m{p}"))
        floats.append(f"in{i}_full_scale")
    msgs.append(hs_lines)

    out = ['VERSION ""', "", "NS_ :", "    BA_DEF_", "    BA_", "    VAL_", "    SIG_VALTYPE_", "",
           "BS_:", "", f"BU_: {CTRL} {AMP}", ""]
    for m in msgs:
        out.extend(m)
        out.append("")
    hid = ids[L.Function.HANDSHAKE]
    out.append(f'CM_ "piezohil wire protocol v{hs.version}, node {node}, {"CAN FD" if fd else "classic CAN"}; '
               f'generated by firmware_protocol.dbc. Little-endian; channel sets multiplexed on first_channel '
               f'(255 = sample time part); see firmware_protocol/README.md.";')
    out.append(f'BA_DEF_ BO_ "VFrameFormat" ENUM {_VFRAME};')
    out.append('BA_DEF_DEF_ "VFrameFormat" "StandardCAN";')
    if fd:
        for f in L.Function:
            out.append(f'BA_ "VFrameFormat" BO_ {ids[f]} 14;')
    codes = " ".join(f'{int(c)} "{c.name}"' for c in CommandCode)
    out.append(f"VAL_ {ids[L.Function.COMMAND]} code {codes} ;")
    states = " ".join(f'{int(s)} "{s.name}"' for s in State)
    kinds = " ".join(f'{int(k)} "{k.name}"' for k in InputKind)
    for fn in (L.Function.STATUS_CTRL, L.Function.STATUS_AMP):
        out.append(f"VAL_ {ids[fn]} state {states} ;")
    for i in range(len(hs.inputs)):
        out.append(f"VAL_ {hid} in{i}_kind {kinds} ;")
    for name in floats:
        out.append(f"SIG_VALTYPE_ {hid} {name} : 1;")
    return "\n".join(out) + "\n"
