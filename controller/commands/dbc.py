"""``piezohil dbc [RIG|DESIGN.npz] [--fd]``: the DBC of the wire protocol (firmware_protocol.dbc).

With a rig (or a design file made from one) the DBC describes that rig's amplifier exactly as its
handshake does (plant_emulator.wire.describe, the function the emulator builds its handshake with):
per-channel factor, unit and range, each sensor and actuator named, the loop rate's cycle times.
Without one it holds the pre-handshake defaults, and says so in its comment.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from firmware_protocol.dbc import default_handshake, generate_dbc
from firmware_protocol.layout import MAX_NODE
from firmware_protocol.messages import SENSOR_KINDS
from firmware_protocol.scaling import DEFAULT_INPUT_FS, DEFAULT_OUTPUT_FS


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "dbc", help="print a DBC file describing the CAN protocol (of a rig, or the defaults)",
        description="Print a DBC (for cantools, SavvyCAN, candump users) generated from the protocol "
                    "definitions, scaled for the rig's amplifier (RIG or DESIGN.npz), else for the "
                    "pre-handshake defaults the options describe.")
    p.add_argument("rig", nargs="?", default=None,
                   help="rig file, built-in rig name or design file (.npz): the DBC of its amplifier")
    p.add_argument("--fd", action="store_true", help="CAN FD layout (frames up to 64 bytes)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="loop rate for a rig (default its own)")
    p.add_argument("--node", type=int, default=None, help=f"amplifier node id 0..{MAX_NODE} (default the rig's, else 1)")
    p.add_argument("--outputs", type=int, default=8, help="without a rig: output channels (default 8)")
    p.add_argument("--inputs", type=int, default=8, help="without a rig: input channels (default 8)")
    p.add_argument("--output-fs", type=float, default=DEFAULT_OUTPUT_FS, help="without a rig: output full scale, V")
    p.add_argument("--input-fs", type=float, default=DEFAULT_INPUT_FS, help="without a rig: input full scale, SI")
    p.add_argument("--input-kind", choices=list(SENSOR_KINDS), default="strain",
                   help="without a rig: the kind of every input")
    p.set_defaults(func=run)


def amplifier_of(ref: str, rate: float | None):
    """(AmplifierSpec, rig name) of a rig or a design file; UsageError when there is none."""
    from controller.errors import UsageError
    from plant_emulator.wire import AmplifierSpec

    p = Path(ref)
    if p.suffix == ".npz" or (p.is_file() and p.read_bytes()[:2] == b"PK"):
        from controller.runtime.design_file import RuntimeDesign

        d = RuntimeDesign.load(p)
        amp = d.meta.get("amplifier")
        if not isinstance(amp, dict):
            raise UsageError(f"{ref}: the design file records no amplifier description (made before protocol "
                             "v2, or at a fractional rate): give the rig instead")
        try:
            return AmplifierSpec.from_dict(amp), str(d.meta.get("rig", ref))
        except ValueError as exc:
            raise UsageError(f"{ref}: {exc}") from None
    from plant_emulator.model import rig as rigmod
    from plant_emulator.wire import describe

    r = rigmod.load(ref)
    try:
        return describe(r, rate or 0.0), r.name
    except ValueError as exc:
        raise UsageError(f"{ref}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    from controller.errors import UsageError

    if args.node is not None and not 0 <= args.node <= MAX_NODE:
        raise UsageError(f"--node must be 0..{MAX_NODE}")
    if args.rig is not None:
        spec, name = amplifier_of(args.rig, args.rate)
        node = spec.node_id if args.node is None else args.node
        text = generate_dbc(fd=args.fd, node=node, handshake=spec.handshake(), output_names=spec.output_names,
                            input_names=spec.input_names, title=name)
    else:
        if not (0 <= args.outputs <= 64 and 0 <= args.inputs <= 64):
            raise UsageError("at most 64 outputs and 64 inputs")
        for name, v in (("--output-fs", args.output_fs), ("--input-fs", args.input_fs)):
            if not v > 0 or v == float("inf"):
                raise UsageError(f"{name} must be a positive finite number")
        hs = default_handshake(args.outputs, args.inputs, args.output_fs, args.input_fs,
                               SENSOR_KINDS[args.input_kind])
        text = generate_dbc(fd=args.fd, node=1 if args.node is None else args.node, handshake=hs)
    sys.stdout.write(text)
    return 0
