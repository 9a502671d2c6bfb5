"""The tip attenuation of a design on whatever plant serves a link: the demo's measurement (impulse
at the rig's excitation node with the loop off, then calm the beam, then the impulse with the loop
on; uncontrolled over controlled tip RMS over ``duration`` s, :func:`controller.commands.demo.metrics`),
run on the runtime loop with :class:`controller.commission.sweep.SweepController` recording every sample."""
from __future__ import annotations

import numpy as np

from firmware_protocol.messages import CommandCode

from controller.runtime import loop as runtime
from controller.commission.sweep import SweepController


def impulse_attenuation(d, link, duration: float = 0.6, settle: float = 1.0) -> dict:
    """Attenuation metrics of design ``d`` on ``link`` (connected to an amplifier/emulator at rest)."""
    from controller.commands.demo import metrics

    tips = [i for i, k in enumerate(d.meta["sensor_kinds"]) if k == "displacement"]
    if not tips:
        raise ValueError("the attenuation needs a displacement sensor (the tip)")
    tip = tips[-1]
    ex = d.meta["excitation"]
    m = d.n_outputs
    phases, reasons, peak_v = {}, {}, 0.0
    c = SweepController(d, link, np.zeros((1, m)), law=True)
    c.connect()
    for name, control, secs, hit in (("off", False, duration, True), ("settle", True, settle, False),
                                     ("on", True, duration, True)):
        c.reset(np.zeros((int(round(secs / d.dt)), m)))
        c.o = runtime.Options(control=control)
        start = (lambda: c.command(CommandCode.IMPULSE, node=ex["node"], amplitude=ex["amplitude"],
                                       duration=ex["duration"])) if hit else None
        reasons[name] = c.run(stop=lambda: c.done, on_start=start)
        rec = c.record()
        phases[name] = (rec["y"][:, tip], rec["ok"])
        peak_v = max(peak_v, c.stats.max_sent_v)
        if reasons[name] != "stopped":
            break
    out = {"phases": reasons, "peak_voltage_v": peak_v}
    if "on" in phases:
        yu, oku = phases["off"]
        yc, okc = phases["on"]
        n = min(len(yu), len(yc))
        both = oku[:n] & okc[:n]
        t = np.arange(n)[both] * d.dt
        out.update(metrics(t, yu[:n][both], t, yc[:n][both], duration))
        out["samples_compared"] = int(both.sum())
    return out


def simulate_attenuation(d, truth, tip_node: int, node: int, amplitude: float, pulse: float,
                         duration: float = 0.6) -> dict:
    """The same measurement on an ideal host, by exact simulation: the truth model
    (:class:`plant_emulator.model.truth.TruthModel`) stepped by ZOH, the runtime's observer and law as
    :meth:`controller.runtime.loop.Controller.update` runs them (voltage held from the sample after),
    an impulse of ``amplitude`` N for ``pulse`` s at rig ``node``; the tip deflection at rig node
    ``tip_node``. Returns the attenuation metrics (uncontrolled over controlled, the demo's)."""
    from controller.commands.demo import metrics

    from plant_emulator.model.discretize import modal_input_matrix, modal_state_matrix, zoh
    from plant_emulator.model.sensors import output_matrix

    dt = d.dt
    n = truth.n_modes
    Ap, Bpf = zoh(modal_state_matrix(truth.omega, truth.zeta),
                  modal_input_matrix(np.hstack([truth.Bv, truth.Bn[:, [node - 1]]])), dt)
    m = truth.Bv.shape[1]
    Bp, Bf = Bpf[:, :m], Bpf[:, m]
    Cs = np.hstack([output_matrix(truth, truth.rig.sensors), np.zeros((len(truth.rig.sensors), n))])
    ytip = np.concatenate([truth.Y[tip_node - 1], np.zeros(n)])
    AL = d.A @ d.L
    M = np.hstack([d.A - AL @ d.C, AL, d.B])
    steps = int(round(duration / dt))
    pulse_steps = max(1, int(round(pulse / dt)))
    tips = {}
    for control in (False, True):
        xp = np.zeros(2 * n)
        xh = np.zeros(d.n_states)
        v_held = np.zeros(m)  # over the current interval
        v_next = np.zeros(m)  # commanded after the last sample, held from the next one
        tip = np.zeros(steps)
        for k in range(steps):
            y = Cs @ xp
            tip[k] = ytip @ xp
            v_held = v_next
            xh = M @ np.concatenate([xh, y, v_held])
            v_next = np.clip(-(d.K[d.window_at(k + 1)] @ xh), -d.clamp, d.clamp) if control else np.zeros(m)
            f = amplitude if k < pulse_steps else 0.0
            xp = Ap @ xp + Bp @ v_held + Bf * f
        tips[control] = tip
    t = np.arange(steps) * dt
    return metrics(t, tips[False], t, tips[True], duration)
