"""Excitation commands CHIRP and RANDOM reach the emulator's loads (in process; the wire is covered
by the protocol tests, which generate vectors for every command code)."""
from __future__ import annotations

import math

import numpy as np

from firmware_protocol.messages import CommandCode
from plant_emulator.model import rig as rigmod
from plant_emulator.emulator import Emulator, Options


def forces(emu: Emulator, steps: int) -> np.ndarray:
    out = np.empty(steps)
    for k in range(steps):
        emu.step()
        out[k] = emu.force_total
    return out


def test_chirp_command_sweeps_for_its_duration():
    emu = Emulator(rigmod.load("steel-cantilever"), Options(schedule=False))
    assert emu.command(int(CommandCode.CHIRP), node=4, amplitude=0.2, frequency=500.0, duration=0.1)
    f = forces(emu, int(0.15 * emu.rate))
    on = f[: int(0.1 * emu.rate)]
    assert np.max(np.abs(on)) <= 0.2 + 1e-12 and np.max(np.abs(on)) > 0.19
    assert np.all(f[int(0.1 * emu.rate) + 1:] == 0.0)
    # Zero crossings of a 0 -> 500 Hz linear sweep over 0.1 s: 2 * (mean frequency 250 Hz) * 0.1 s = 50.
    crossings = np.sum(np.diff(np.sign(on[on != 0])) != 0)
    assert 45 <= crossings <= 55
    assert not emu.command(int(CommandCode.CHIRP), node=4, amplitude=0.2, frequency=500.0, duration=0.0)


def test_random_command_has_the_stated_rms():
    emu = Emulator(rigmod.load("steel-cantilever"), Options(schedule=False))
    assert emu.command(int(CommandCode.RANDOM), node=4, amplitude=0.05, frequency=200.0, duration=2.0)
    f = forces(emu, int(2.0 * emu.rate))
    rms = float(np.sqrt(np.mean(f**2)))
    # 2 s of noise band-limited to 200 Hz holds about 800 independent samples: the RMS estimate's
    # relative spread is about 1/sqrt(2 * 800) = 2.5 %; allow 10 %.
    assert math.isclose(rms, 0.05, rel_tol=0.10), rms
    assert not emu.command(int(CommandCode.RANDOM), node=4, amplitude=0.05, frequency=5000.0)
