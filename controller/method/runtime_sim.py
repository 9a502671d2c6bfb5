"""Offline simulation of a saved runtime design (``piezohil simulate DESIGN.npz``): the controller
the bench runs, against the rig's truth model, so that ``simulate`` predicts what ``design``
deploys.

What is simulated, at the design's loop step ``dt`` (``meta["dt"]``):
- the plant: the rig's ``[emulator]`` truth model (refinement, damping, parameter errors), stepped
  exactly with a zero-order hold (:class:`plant_emulator.model.truth.Stepper`, the emulator's own), the
  rig's ``[excitation]`` as the emulator schedules it, the amplifier's clamp, slew and bandwidth
  (:class:`plant_emulator.amplifier.Amplifier`); sensors ideal (no noise, no ADC) unless
  ``noise`` (then the emulator's ADC model, seeded);
- the controller, from the design file's arrays only: after sample ``y_k`` the observer's fused
  update and prediction ``x+ = (A - A L C) x + A L y_k + B v_k``, the command
  ``-K[w(k+1)] x+`` of the window active at ``k + 1``, clipped to ``clamp`` (NaN to 0 V) as
  :func:`controller.runtime.loop.clamp`, held from ``t_k+1`` on: the one-sample delay of the runtime
  (``controller.method.runtime_design`` docstring).

Indices and histories are those of the offline study (eqs. 26-28 over the rig's free nodal DOFs,
the actuators' nodal couples), so both commands print comparable numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_emulator.model import beam as beammod, rig as rigmod, truth as truthmod

from plant_emulator import excitation as exmod
from plant_emulator.amplifier import Amplifier
from plant_emulator.model.sensors import SensorBank, output_matrix

from controller.runtime.design_file import RuntimeDesign


@dataclass
class RuntimeRun:
    """Sampled histories of one run at ``t`` (N,) [s]: truth modal state ``q``, ``qd`` (N, n);
    nodal DOFs ``delta``, ``delta_dot`` (N, n_free) of the rig; voltages held ``v`` (N, m) [V],
    commands before the clamp ``v_cmd`` (N, m); window ``window`` (N,); clamped commands per
    actuator ``clamped`` (m,)."""

    t: np.ndarray
    dt: float
    q: np.ndarray
    qd: np.ndarray
    delta: np.ndarray
    delta_dot: np.ndarray
    v: np.ndarray
    v_cmd: np.ndarray
    window: np.ndarray
    clamped: np.ndarray
    loads: np.ndarray  # (N, n_free) actuators' nodal loads [N m]
    clipped: np.ndarray  # (N,) the command after sample k was clipped on some channel


def rig_of(d: RuntimeDesign, rig: str | None = None) -> rigmod.Rig:
    """The rig a design was built from (``meta["rig_source"]``), or ``rig`` when given."""
    src = rig or d.meta.get("rig_source") or d.meta.get("rig")
    if isinstance(src, str) and src.startswith("builtin:"):
        src = src[len("builtin:"):]
    return rigmod.load(src)


class Plant:
    """The rig's truth model and what the indices need, at the design's step."""

    def __init__(self, d: RuntimeDesign, rig: rigmod.Rig):
        self.d, self.rig = d, rig
        self.truth = truthmod.build(rig)
        self.C = output_matrix(self.truth, rig.sensors)
        if self.C.shape[0] != d.C.shape[0]:
            raise ValueError(f"the rig has {self.C.shape[0]} sensor(s), the design {d.C.shape[0]}")
        if self.truth.Bv.shape[1] != d.B.shape[1]:
            raise ValueError(f"the rig has {self.truth.Bv.shape[1]} actuator(s), the design {d.B.shape[1]}")
        design = beammod.build(rig.beam)
        self.design_beam = design
        free = design.free
        # Rig nodal DOFs (design numbering) from the truth model's nodes.
        rows = []
        for dof in free:
            node, kind = dof // 2, dof % 2
            rows.append(self.truth.Y[node] if kind == 0 else self.truth.Theta[node])
        self.Phi = np.array(rows).reshape(len(free), self.truth.n_modes)
        self.free = free
        self.loads_per_volt = design.actuator_loads_free * design.moment_per_volt[None, :]  # (n_free, m)
        cfg = rig.emulator_config
        self.amp_limits = [float(v) for v in beammod.voltage_clamp(design.material_clamp, rig.limits.voltage)]
        self.slew = cfg.slew_rate if cfg.slew_rate >= 0 else rig.limits.slew_rate
        self.bandwidth = cfg.bandwidth

    @property
    def frequencies_hz(self) -> np.ndarray:
        return self.truth.omega / (2 * np.pi)


def simulate(d: RuntimeDesign, plant: Plant, horizon: float, controlled: bool = True,
             noise: bool = False, excitation: bool = True, q0=None, qd0=None) -> RuntimeRun:
    """Run the design (or, ``controlled=False``, 0 V) on ``plant`` for ``horizon`` [s], with the
    rig's excitation (unless ``excitation`` is False) from the truth modal state ``q0``, ``qd0``
    (default rest)."""
    dt = d.dt
    N = int(round(horizon / dt))
    if N < 1:
        raise ValueError("horizon shorter than one loop step")
    truth, rig = plant.truth, plant.rig
    st = truthmod.Stepper(truth, dt)
    if q0 is not None or qd0 is not None:
        z = np.zeros(truth.n_modes)
        st.set_state(z if q0 is None else np.asarray(q0, float), z if qd0 is None else np.asarray(qd0, float))
    amp = Amplifier(plant.amp_limits, dt, slew_rate=plant.slew, bandwidth=plant.bandwidth)
    ex = exmod.Excitation(truth.n_nodes, dt)
    src = exmod.from_rig(rig.excitation, rig.excitation_node, dt)
    if src is not None and excitation:
        ex.add(src)
    adc = SensorBank(truth, seed=rig.emulator_config.seed).adc if noise else None
    S, m = d.n_states, d.n_outputs
    AL = d.A @ d.L
    Mx, My, Mv = d.A - AL @ d.C, AL, d.B
    lim = d.clamp
    n = truth.n_modes
    q, qd = np.zeros((N, n)), np.zeros((N, n))
    V, Vc, win = np.zeros((N, m)), np.zeros((N, m)), np.zeros(N, dtype=int)
    clamped = np.zeros(m, dtype=int)
    clipped = np.zeros(N, dtype=bool)
    forces = np.zeros(truth.n_nodes)
    x = np.zeros(S)
    v_sent = np.zeros(m)  # the setpoint the amplifier holds from this sample on (0 V at arm)
    for k in range(N):
        q[k], qd[k] = st.q, st.qd
        y = plant.C @ st.q
        if adc is not None:
            y = np.asarray(adc.convert(y))
        if controlled:
            x = Mx @ x + My @ y + Mv @ v_sent
            w = d.window_at(k + 1)
            cmd = -(d.K[w] @ x)
            nxt = np.where(np.isnan(cmd), 0.0, np.clip(cmd, -lim, lim))
            over = ~(np.abs(cmd) <= lim)
            clamped += over
            clipped[k] = over.any()
            win[k] = d.window_at(k)
        else:
            cmd = nxt = np.zeros(m)
        applied = amp.update(v_sent.tolist())
        V[k] = applied
        ex.forces(k * dt, forces)
        st.set_inputs(applied, forces)
        st.step()
        Vc[k] = cmd
        v_sent = nxt
    delta, delta_dot = q @ plant.Phi.T, qd @ plant.Phi.T
    return RuntimeRun(np.arange(N) * dt, dt, q, qd, delta, delta_dot, V, Vc, win, clamped,
                      V @ plant.loads_per_volt.T, clipped)


def summary(r: RuntimeRun, plant: Plant) -> dict:
    """Indices of eqs. (26)-(28), peaks and clamp counts, as :func:`controller.method.indices.summary`."""
    ycols = np.flatnonzero(plant.free % 2 == 0)
    return {
        "U_d": float(np.sum(r.delta**2) * r.dt),
        "U_c": float(np.sum(r.loads**2) * r.dt),
        "U_E": float(np.sum(np.abs(r.delta_dot * r.loads)) * r.dt),
        "peak_displacement_m": float(np.max(np.abs(r.delta[:, ycols]))) if ycols.size else 0.0,
        "peak_voltage_v": np.max(np.abs(r.v), axis=0).tolist(),
        "clamped_samples": int(np.sum(r.clamped)),
        "clamped_per_actuator": r.clamped.tolist(),
        "longest_clamped_run_s": longest_clamped_run(r) * r.dt,
    }


def longest_clamped_run(r: RuntimeRun) -> int:
    """Most consecutive steps whose command was clipped on some channel (the runtime stops as
    ``saturated`` when that lasts ``Options.saturation_time``)."""
    best = run = 0
    for o in r.clipped:
        run = run + 1 if o else 0
        best = max(best, run)
    return best


def mode_tip_rms(r: RuntimeRun, plant: Plant, node: int | None = None) -> np.ndarray:
    """Per truth mode: its RMS contribution to the deflection at ``node`` (default the rig's
    excitation node) over the last quarter of the run [m]. A ratio would mislead: a mode the load hardly
    excites has a tiny uncontrolled amplitude."""
    node = plant.rig.excitation_node if node is None else node
    late = slice(3 * len(r.t) // 4, None)
    return np.sqrt(np.mean(r.q[late] ** 2, axis=0)) * np.abs(plant.truth.Y[node - 1])


def histories(r: RuntimeRun, plant: Plant, d: RuntimeDesign):
    """What the figures draw, a :class:`controller.method.plotting.Histories` (deflections at the rig's
    free translation DOFs)."""
    from controller.method.plotting import Histories, mode_label  # matplotlib only when drawing

    ycols = np.flatnonzero(plant.free % 2 == 0)
    nodes = [int(plant.free[c] // 2 + 1) for c in ycols]
    W = d.n_windows
    wins = d.meta.get("windows")
    if isinstance(wins, list) and len(wins) == W:
        labels = [mode_label(w) for w in wins]
    else:
        labels = [f"window {i + 1}" for i in range(W)]
    return Histories(r.t, r.delta[:, ycols], nodes, r.v, [a.element for a in plant.rig.beam.actuators],
                     r.window, labels, d.interval_steps)

