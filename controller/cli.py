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
    ("amp", "controller.commands.amp"),
    ("export", "controller.commands.export"),
    ("dbc", "controller.commands.dbc"),
]


from controller.errors import UsageError  # noqa: E402  (re-exported for the subcommands)


class Parser(argparse.ArgumentParser):
    """argparse with errors on one line (``piezohil CMD: error: ...``, exit 2): the usage block is one
    ``--help`` away and a script reading stderr gets the problem, not the synopsis."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as v

    try:
        return v("piezohil")
    except PackageNotFoundError:  # run from a checkout that is not installed
        return "unknown (not installed)"


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = Parser(
        prog="piezohil",
        description="MIMSC active vibration control of piezo-actuated beams, with a plant emulator "
        "and CAN/serial hardware-in-the-loop runtime.",
    )
    parser.add_argument("--version", action="version", version=f"piezohil {version()}")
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
    except BrokenPipeError:
        # The reader went away (``piezohil ... | head -1``): stop quietly. Point stdout at /dev/null
        # so the interpreter's final flush does not raise again; 141 = 128 + SIGPIPE, as a shell
        # reports a tool killed by the pipe.
        import os

        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        # Rig and design errors are the user's: one line, exit 2. Their classes are looked up only
        # if their modules were loaded, so a bench deployment (`control design.npz`) never imports
        # the FE model just to catch them.
        user = [UsageError, DesignFileError]
        for module, name in (("plant_emulator.model.rig", "RigError"), ("controller.method.laws", "DesignError")):
            if module in sys.modules:
                user.append(getattr(sys.modules[module], name))
        if not isinstance(exc, tuple(user)):
            raise
        print(f"piezohil {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2


def one_line(exc: BaseException) -> str:
    """An error message on one line (a wrapped library message can hold newlines)."""
    return " ".join(str(exc).split())


if __name__ == "__main__":
    # As ``python -m controller.cli`` this file is __main__, while the commands raise
    # controller.cli.UsageError, another class than __main__.UsageError: run that module's main so
    # usage errors exit 2 with one line (found by tests/test_fuzz_design.py; was a traceback, exit 1).
    from controller.cli import main as _main

    sys.exit(_main())
