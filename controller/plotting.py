"""Figures in the paper's style: nodal deflections, then control voltages, uncontrolled beside
controlled. Uses matplotlib's Agg backend (no display needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .simulation import SimResult  # noqa: E402


MAX_POINTS = 2500  # per line: more is invisible at this size and slow to draw


def _stride(n: int) -> slice:
    return slice(None, None, max(1, n // MAX_POINTS))


def _deflections(ax, r: SimResult, title: str) -> None:
    cols = r.translation_columns()
    nodes = r.node_of_column()[cols]
    k = _stride(len(r.t))
    for c, n in zip(cols, nodes):
        ax.plot(r.t[k] * 1e3, r.delta[k, c] * 1e6, lw=0.8, label=f"y{n}")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("deflection [um]")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)


def time_histories(uncontrolled: SimResult, controlled: SimResult, path: str | Path, title: str = "",
                   clamp_v=None) -> Path:
    """Write a 2x2 figure: deflections (uncontrolled | controlled), voltages below the controlled."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    _deflections(axes[0, 0], uncontrolled, "uncontrolled: nodal deflections")
    _deflections(axes[0, 1], controlled, "controlled: nodal deflections")
    lim = max(np.max(np.abs(a.get_ylim())) for a in axes[0])
    for a in axes[0]:
        a.set_ylim(-lim, lim)
    ax = axes[1, 1]
    k = _stride(len(controlled.t))
    for j in range(controlled.v.shape[1]):
        el = controlled.member.plant.beam.spec.actuators[j].element
        # Voltages switch with the windows: keep their envelope by plotting the peak of each stride.
        n = len(controlled.t) // (k.step or 1) * (k.step or 1)
        v = controlled.v[:n, j].reshape(-1, k.step or 1)
        pick = np.argmax(np.abs(v), axis=1)
        ax.plot(controlled.t[:n:k.step or 1] * 1e3, v[np.arange(len(v)), pick], lw=0.8,
                label=f"actuator on element {el}")
    if clamp_v is not None:
        for c in np.atleast_1d(clamp_v)[:1]:
            if np.max(np.abs(controlled.v)) > 0.3 * c:
                ax.axhline(c, color="r", ls="--", lw=0.7)
                ax.axhline(-c, color="r", ls="--", lw=0.7)
    ax.set_title("controlled: actuator voltages", fontsize=9)
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("voltage [V]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1, 0]
    ax.plot(controlled.t[k] * 1e3, controlled.window[k] + 1, lw=0.6, color="k")
    ax.set_title("time-sharing window (controlled)", fontsize=9)
    ax.set_xlabel("time [ms]")
    ax.set_ylabel("window")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    # Fixed margins: tight_layout costs more than drawing the figure.
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.90, wspace=0.18, hspace=0.32)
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
