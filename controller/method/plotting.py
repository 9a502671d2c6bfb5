"""Figures in the paper's style: nodal deflections, then control voltages, uncontrolled beside
controlled, and the time-sharing schedule. Uses matplotlib's Agg backend (no display needed).

The figure functions take :class:`Histories` (plain arrays), so an offline
:class:`~controller.method.simulation.SimResult` and a runtime-design simulation
(:mod:`controller.method.runtime_sim`) draw the same way."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

MAX_POINTS = 1000  # per line: a panel is ~450 px wide; more is invisible and slow to draw
SHOW_CYCLES = 3  # time-sharing cycles drawn in the window panel


@dataclass
class Histories:
    """What the figures draw: sample times ``t`` (N,) [s], deflections ``y`` (N, k) [m] at
    ``nodes`` (k,), voltages ``v`` (N, m) [V] of actuators on ``elements`` (m,), the active window
    ``window`` (N,) (0-based) with a label per window (e.g. "modes 1, 2"), and the steps per window
    ``interval_steps``."""

    t: np.ndarray
    y: np.ndarray
    nodes: list[int]
    v: np.ndarray
    elements: list[int]
    window: np.ndarray
    window_labels: list[str]
    interval_steps: int = 1


def from_sim(r) -> Histories:
    """:class:`Histories` of an offline :class:`~controller.method.simulation.SimResult`."""
    cols = r.translation_columns()
    law = r.member.law
    labels = [mode_label([k + 1 for k in w.modes]) for w in law.windows] if law else ["off"]
    steps = max(1, int(round(law.interval / r.dt))) if law is not None and len(law.windows) > 1 else 1
    return Histories(r.t, r.delta[:, cols], [int(n) for n in r.node_of_column()[cols]], r.v,
                     [a.element for a in r.member.plant.beam.spec.actuators], r.window, labels, steps)


def mode_label(modes) -> str:
    """``mode 1`` / ``modes 1, 2`` (1-based)."""
    modes = list(modes)
    return ("mode " if len(modes) == 1 else "modes ") + ", ".join(map(str, modes))


def _h(r) -> Histories:
    return r if isinstance(r, Histories) else from_sim(r)


def _stride(n: int) -> int:
    return max(1, n // MAX_POINTS)


def _envelope(t: np.ndarray, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ``k``-th time and the sample of largest magnitude in each stride: keeps the envelope
    of signals that switch with the windows."""
    n = len(t) // k * k
    if n == 0:
        return t, x
    seg = x[:n].reshape(-1, k)
    pick = np.argmax(np.abs(seg), axis=1)
    return t[:n:k], seg[np.arange(len(seg)), pick]


def _deflections(ax, h: Histories, title: str) -> None:
    k = _stride(len(h.t))
    n = len(h.nodes)
    # Many nodes: colour runs along the beam (root dark, tip light) so the order reads without a legend.
    colours = plt.cm.viridis(np.linspace(0, 0.9, n)) if n > 4 else [None] * n
    for c, (node, col) in enumerate(zip(h.nodes, colours)):
        ax.plot(h.t[::k] * 1e3, h.y[::k, c] * 1e6, lw=0.8, color=col, label=f"y{node}")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("deflection [um]")
    ax.legend(fontsize=6 if n > 4 else 7, loc="upper right", ncol=int(np.ceil(n / 3)) if n > 4 else 1,
              handlelength=1.2, columnspacing=0.8, framealpha=0.85)
    ax.grid(alpha=0.3)
    ax.tick_params(labelbottom=True)


def _voltages(fig, spec, h: Histories, clamp_v, sharex) -> list:
    """One panel per actuator (stacked), so two traces never hide each other; clamp lines drawn
    when the trace comes near them, and always named in the legend."""
    m = max(1, h.v.shape[1])
    sub = spec.subgridspec(m, 1, hspace=0.08)
    axes = []
    k = _stride(len(h.t))
    clamp = np.atleast_1d(clamp_v) if clamp_v is not None else None
    for j in range(m):
        ax = fig.add_subplot(sub[j], sharex=sharex)
        axes.append(ax)
        handles = []
        if h.v.shape[1]:
            tt, vv = _envelope(h.t, h.v[:, j], k)
            (ln,) = ax.plot(tt * 1e3, vv, lw=0.8, color=f"C{j}", label=f"actuator on element {h.elements[j]}")
            handles.append(ln)
            peak = float(np.max(np.abs(h.v[:, j])))
        else:
            peak = 0.0
        if clamp is not None:
            c = float(clamp[min(j, len(clamp) - 1)])
            if peak > 0.3 * c:
                ax.axhline(c, color="r", ls="--", lw=0.8)
                ax.axhline(-c, color="r", ls="--", lw=0.8)
                handles.append(Line2D([], [], color="r", ls="--", lw=0.8, label=f"clamp ±{c:.0f} V"))
            else:
                handles.append(Line2D([], [], color="r", ls="--", lw=0.8,
                                      label=f"clamp ±{c:.0f} V (off scale; peak {peak:.3g} V)"))
        ax.set_ylabel("voltage [V]", fontsize=8 if m > 1 else 10)
        ax.legend(handles=handles, fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        if j < m - 1:
            ax.tick_params(labelbottom=False)
    axes[0].set_title("controlled: actuator voltages", fontsize=9)
    axes[-1].set_xlabel("time [ms]")
    return axes


def _windows(ax, h: Histories) -> None:
    """The first few time-sharing cycles as a step plot: with a switch every step a whole run is
    a solid block, so the panel zooms in to where the sequence can be read."""
    W = len(h.window_labels)
    dt = float(h.t[1] - h.t[0]) if len(h.t) > 1 else 1.0
    if W <= 1:
        n = len(h.t)
        ax.set_title(f"time-sharing: one window ({h.window_labels[0]}) all the time", fontsize=9)
    else:
        n = min(len(h.t), SHOW_CYCLES * W * h.interval_steps + 1)
        ax.set_title(f"time-sharing window: first {SHOW_CYCLES} cycles of {W} windows x {h.interval_steps} "
                     f"step(s) = {W * h.interval_steps * dt * 1e3:.3g} ms", fontsize=9)
    t = h.t[:n] * 1e3
    ax.step(t, h.window[:n] + 1, where="post", lw=1.0, color="k")
    if n < 200:
        ax.plot(t, h.window[:n] + 1, ".", ms=3, color="k")
    ax.set_yticks(range(1, W + 1))
    ax.set_yticklabels([f"{i + 1}: {lab}" for i, lab in enumerate(h.window_labels)], fontsize=7)
    ax.set_ylim(0.5, W + 0.5)
    ax.set_xlabel("time [ms]")
    ax.grid(alpha=0.3)


def time_histories(uncontrolled, controlled, path: str | Path, title: str = "", clamp_v=None) -> Path:
    """Write a 2x2 figure: deflections (uncontrolled | controlled) on one scale, the time-sharing
    windows and the voltages (one panel per actuator) below. Takes :class:`Histories` or
    :class:`~controller.method.simulation.SimResult`."""
    u, c = _h(uncontrolled), _h(controlled)
    fig = plt.figure(figsize=(11, 6.8))
    gs = fig.add_gridspec(2, 2, left=0.09, right=0.98, bottom=0.08, top=0.90, wspace=0.22, hspace=0.38)
    a0 = fig.add_subplot(gs[0, 0])
    a1 = fig.add_subplot(gs[0, 1], sharex=a0)
    _deflections(a0, u, "uncontrolled: nodal deflections")
    _deflections(a1, c, "controlled: nodal deflections")
    lim = max(np.max(np.abs(a.get_ylim())) for a in (a0, a1))
    for a in (a0, a1):
        a.set_ylim(-lim, lim)
    _windows(fig.add_subplot(gs[1, 0]), c)
    _voltages(fig, gs[1, 1], c, clamp_v, a1)
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def attenuation(freqs_hz: np.ndarray, db: np.ndarray, labels: list[str], path: str | Path, title: str) -> Path:
    """Controlled/uncontrolled amplitude ratio in dB against excitation frequency, one line per DOF."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, lab in enumerate(labels):
        ax.semilogx(freqs_hz, db[:, k], marker=".", lw=0.8, label=lab)
    ax.set_xlabel("excitation frequency [Hz]")
    ax.set_ylabel("controlled / uncontrolled amplitude [dB]")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.13, top=0.91)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
