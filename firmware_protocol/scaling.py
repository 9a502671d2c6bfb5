"""Scaled integers: SI value <-> int16 of a declared full scale, saturating (never wrapping).

Rounding is half away from zero (``raw = trunc(x + 0.5)`` for x >= 0) so the C side, which has no
``round`` without libm, gets the same integers from the same doubles: ``x = value * (32767.0 / fs)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from .layout import Q15

#: Full scales used until a handshake declares the real ones.
DEFAULT_OUTPUT_FS = 200.0  #: V
DEFAULT_INPUT_FS = 1e-3  #: m/m or m


def round_sat(x: float, lim: int) -> int:
    """Round half away from zero and clamp to [-lim, lim]; NaN -> 0 (the safe output)."""
    if x >= 0.0:
        return int(x + 0.5) if x < lim else lim
    if x < 0.0:
        return -int(0.5 - x) if x > -lim else -lim
    return 0  # NaN


def round_sat_u(x: float, lim: int) -> int:
    """Unsigned variant: clamp to [0, lim]; NaN -> 0."""
    if x > 0.0:
        return int(x + 0.5) if x < lim else lim
    return 0


def encode_q15(values: Iterable[float], gains: Sequence[float]) -> list[int]:
    """SI values -> int16 counts; ``gains[i] = 32767 / full_scale[i]``."""
    out = []
    for v, g in zip(values, gains):
        x = v * g
        if x >= 0.0:
            out.append(int(x + 0.5) if x < Q15 else Q15)
        elif x < 0.0:
            out.append(-int(0.5 - x) if x > -Q15 else -Q15)
        else:
            out.append(0)
    return out


@dataclass(slots=True)
class ChannelScales:
    """Per-channel full scales that both ends must agree on (the handshake carries them).

    ``output_fs[i]`` V for setpoint channel i, ``input_fs[i]`` SI for sample channel i; channels beyond
    the lists use the defaults. Kept with precomputed gains because the codecs use them per frame.
    """

    output_fs: tuple[float, ...] = ()
    input_fs: tuple[float, ...] = ()
    default_output_fs: float = DEFAULT_OUTPUT_FS
    default_input_fs: float = DEFAULT_INPUT_FS
    # gains for encode (32767/fs) and steps for decode (fs/32767), padded to 255 channels
    out_gain: list[float] = field(default_factory=list, repr=False)
    out_step: list[float] = field(default_factory=list, repr=False)
    in_gain: list[float] = field(default_factory=list, repr=False)
    in_step: list[float] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self.set(self.output_fs, self.input_fs)

    def set(self, output_fs: Sequence[float], input_fs: Sequence[float]) -> None:
        """Replace the full scales (e.g. from a received :class:`Handshake`)."""
        for fs in (*output_fs, *input_fs, self.default_output_fs, self.default_input_fs):
            if not (math.isfinite(fs) and fs > 0.0):
                raise ValueError(f"full scale must be finite and > 0, got {fs!r}")
        self.output_fs = tuple(float(f) for f in output_fs)
        self.input_fs = tuple(float(f) for f in input_fs)
        pad_out = 255 - len(self.output_fs)
        pad_in = 255 - len(self.input_fs)
        do, di = self.default_output_fs, self.default_input_fs
        self.out_gain = [Q15 / f for f in self.output_fs] + [Q15 / do] * pad_out
        self.out_step = [f / Q15 for f in self.output_fs] + [do / Q15] * pad_out
        self.in_gain = [Q15 / f for f in self.input_fs] + [Q15 / di] * pad_in
        self.in_step = [f / Q15 for f in self.input_fs] + [di / Q15] * pad_in
