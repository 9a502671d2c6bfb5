"""The ``piezohil`` command line: one console script, one subcommand per job.

Each subcommand lives in the module that owns the job and exposes
``register(subparsers)`` which adds its parser and sets ``func``; the func returns an exit code.
Modules are imported lazily so that ``piezohil dbc`` does not pay for scipy and a broken
optional part cannot take the whole command line down.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# (subcommand, module that registers it). Keep sorted by the order a user meets them.
COMMANDS: list[tuple[str, str]] = [
    ("modes", "controller.commands.modes"),
    ("emulate", "controller.commands.emulate"),
    ("rig", "controller.commands.rig"),
    ("simulate", "controller.commands.simulate"),
    ("place", "controller.commands.place"),
    ("study", "controller.commands.study"),
    ("sweep", "controller.commands.sweep"),
    ("identify", "controller.commands.identify"),
    ("design", "controller.commands.design"),
    ("control", "controller.commands.control"),
    ("demo", "controller.commands.demo"),
    ("dbc", "controller.commands.dbc"),
]


from controller.errors import UsageError  # noqa: E402  (re-exported for the subcommands)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="piezohil",
        description="MIMSC active vibration control of piezo-actuated beams, with a plant emulator "
        "and CAN/serial hardware-in-the-loop runtime.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module in COMMANDS:
        if only is not None and name != only:
            # Still list it in --help without importing its module.
            sub.add_parser(name, help=f"(see piezohil {name} --help)")
            continue
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    known = {name for name, _ in COMMANDS}
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in known else None)
    args = parser.parse_args(argv)
    from controller.errors import DesignFileError

    try:
        return int(args.func(args) or 0)
    except Exception as exc:
        # Rig and design errors are the user's: one line, exit 2. Their classes are looked up only
        # if their modules were loaded, so a bench deployment (`control design.npz`) never imports
        # the FE model just to catch them.
        user = [UsageError, DesignFileError]
        for module, name in (("plant_emulator.rig", "RigError"), ("controller.laws", "DesignError")):
            if module in sys.modules:
                user.append(getattr(sys.modules[module], name))
        if not isinstance(exc, tuple(user)):
            raise
        print(f"piezohil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    # As ``python -m controller.cli`` this file is __main__, while the commands raise
    # controller.cli.UsageError, another class than __main__.UsageError: run that module's main so
    # usage errors exit 2 with one line (found by tests/test_fuzz_design.py; was a traceback, exit 1).
    from controller.cli import main as _main

    sys.exit(_main())
