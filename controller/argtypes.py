"""argparse types for the command line's numbers and paths: one place that refuses NaN, infinities,
negative durations and out-of-range rates, and output paths that cannot be written, before any long
work starts. A bad value ends as argparse's one-line error (exit 2) naming the option.

Use: ``p.add_argument("--duration", type=argtypes.seconds(), ...)``;
``argtypes.check_output(path, "--out")`` before the work that produces ``path``.
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

#: loop and emulator rates are whole Hz the handshake carries in a u16
RATE_HZ = (1.0, 65535.0)


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, unit: str = "",
           integer: bool = False):
    """A finite float in [lo, hi] (``lo_open``: (lo, hi]); ``integer``: a whole number."""
    u = f" {unit}" if unit else ""
    lo_s = "(" if lo_open else "["
    what = ("a whole number" if integer else "a number") + (
        f" in {lo_s}{lo:g}, {hi:g}]{u}" if lo is not None and hi is not None
        else f" {'above' if lo_open else 'at least'} {lo:g}{u}" if lo is not None
        else f" at most {hi:g}{u}" if hi is not None else u)

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be {what} (finite), got {text!r}")
        if lo is not None and (v <= lo if lo_open else v < lo) or hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        if integer and not v.is_integer():
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return v

    parse.__name__ = "number"  # argparse names the type in some messages
    return parse


def seconds(hi: float = 1e6):
    """A duration [s]: positive, finite, at most ``hi`` (default 1e6 s, 11.6 days)."""
    return number(0.0, hi, lo_open=True, unit="s")


def rate_hz():
    """A loop rate [Hz]: a whole number in 1..65535 (the handshake's u16)."""
    return number(*RATE_HZ, unit="Hz", integer=True)


def positive(hi: float = 1e12, unit: str = ""):
    return number(0.0, hi, lo_open=True, unit=unit)


def count(lo: int = 1, hi: int = 1_000_000):
    """An integer in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text!r}")
        return v

    parse.__name__ = "integer"
    return parse


#: free space an .rrd needs to start: rerun's file sink blocks for good when the disk fills while it
#: writes the recording's first bytes (the blueprint, some tens of KiB); later it only reports
MIN_FREE_RRD = 1 << 20


def check_output(path: str | os.PathLike, what: str, *, directory: bool = False, min_free: int = 0) -> Path:
    """Refuse an output path that cannot be written, before the work that produces it:
    :class:`~controller.errors.UsageError` naming ``what`` (the option). ``directory``: the path is a
    folder to create (``--out``); else a file whose folder must exist (or be creatable) and which
    must not be a folder itself. Creates missing parent folders, as the writers would."""
    from controller.errors import UsageError

    p = Path(path)
    if str(path) == "" or "\0" in str(path):
        raise UsageError(f"{what}: not a usable path: {str(path)!r}")
    folder = p if directory else p.parent
    if not directory and p.is_dir():
        raise UsageError(f"{what}: {p} is a folder, not a file")
    if directory and p.exists() and not p.is_dir():
        raise UsageError(f"{what}: {p} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{what}: cannot create the folder {folder}: {exc.strerror or exc}") from None
    if not folder.is_dir():
        raise UsageError(f"{what}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"{what}: the folder {folder} is not writable")
    if not directory and p.exists() and not os.access(p, os.W_OK):
        raise UsageError(f"{what}: {p} exists and is not writable")
    # Write access can still be refused (a read-only mount, an odd file system): try it.
    probe = folder / f".piezohil-write-test-{os.getpid()}"
    try:
        with open(probe, "wb"):
            pass
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"{what}: cannot write in {folder}: {exc.strerror or exc}") from None
    if min_free:
        import shutil

        free = shutil.disk_usage(folder).free
        if free < min_free:
            raise UsageError(f"{what}: only {free // 1024} KiB free in {folder}; at least {min_free // 1024} KiB needed")
    return p
