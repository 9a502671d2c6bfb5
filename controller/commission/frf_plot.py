"""Frequency-response figures, CSV and rerun logging, in python-control / scipy.signal conventions:
magnitude in dB (``20 log10 |H|``) and phase in degrees against frequency in Hz on a log axis, one
column per (sensor, actuator) pair. The figure wraps the phase to (-180, 180] (unwrapping a measured,
noisy phase runs away); the CSV and rerun give it unwrapped, as python-control's bode does.

A curve is a dict ``{"label", "f" [Hz], "H" (nf, p, m) complex, or "mag" (nf, p) for a magnitude-only
response (the force responses: the force is not measured), "style"}``.
"""
from __future__ import annotations

import csv

import numpy as np


def identify_curves(sw, model, fe=None) -> list[dict]:
    """Measured, identified and (when given) FE responses from volts to the sweep's sensors."""
    f = sw.arrays["f"]
    dt = sw.dt
    curves = [{"label": "measured (H1)", "f": f, "H": sw.arrays["H"], "style": {"color": "0.55", "lw": 0.6}}]
    Hm = model.frf(f, dt)
    res = model.meta.get("static_residual")
    if res is not None:  # the fitted quasi-static term of the modes outside the band, held one sample
        Hm = Hm + np.asarray(res, float)[None] * np.exp(-2j * np.pi * f * dt)[:, None, None]
    curves.append({"label": "identified model" + (" + residual" if res is not None else ""), "f": f, "H": Hm,
                   "style": {"color": "tab:blue", "lw": 1.1}})
    if fe is not None:
        curves.append({"label": "FE model", "f": f, "H": fe.frf(f, dt),
                       "style": {"color": "tab:red", "lw": 0.9, "ls": "--"}})
    for name, label in (("force_open", "force, loop open"), ("force_closed", "force, loop closed")):
        if f"{name}_mag" in sw.arrays:
            curves.append({"label": label, "f": sw.arrays[f"{name}_f"], "mag": sw.arrays[f"{name}_mag"],
                           "style": {"color": "tab:orange" if name == "force_open" else "tab:green", "lw": 0.8}})
    return curves


def pair_names(meta: dict) -> tuple[list[str], list[str]]:
    sens = [f"{k} {p}" for k, p in zip(meta["sensor_kinds"], meta["sensor_places"])]
    acts = [f"actuator {e}" for e in meta["actuator_elements"]]
    return sens, acts


def bode_png(path: str, curves: list[dict], title: str, sensors=None, actuators=None) -> None:
    """Bode figure: magnitude [dB] over phase [deg] against Hz (log), a column per sensor (a row
    pair per actuator). Magnitude-only curves get their own panel row, in dB per newton."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    volt = [c for c in curves if "H" in c]
    force = [c for c in curves if "mag" in c]
    p, m = volt[0]["H"].shape[1:]
    rows = 2 * m + (1 if force else 0)
    fig, ax = plt.subplots(rows, p, figsize=(3.6 * p, 2.3 * rows), sharex=True, squeeze=False)
    for j in range(m):
        for i in range(p):
            am, ap = ax[2 * j, i], ax[2 * j + 1, i]
            for c in volt:
                h = c["H"][:, i, j]
                am.semilogx(c["f"], 20 * np.log10(np.abs(h) + 1e-300), label=c["label"], **c["style"])
                ap.semilogx(c["f"], np.degrees(np.angle(h)), **c["style"])
            name = sensors[i] if sensors else f"sensor {i + 1}"
            am.set_title(f"{name} / {actuators[j] if actuators else f'actuator {j + 1}'}", fontsize=8)
            am.grid(True, which="both", alpha=0.3)
            ap.grid(True, which="both", alpha=0.3)
            if i == 0:
                am.set_ylabel("magnitude [dB re 1/V]", fontsize=8)
                ap.set_ylabel("phase [deg]", fontsize=8)
            lo = np.percentile(20 * np.log10(np.abs(volt[0]["H"][:, i, j]) + 1e-300), 1)
            hi = np.max(20 * np.log10(np.abs(volt[0]["H"][:, i, j]) + 1e-300))
            am.set_ylim(lo - 10, hi + 10)
            ap.set_ylim(-185, 185)
            ap.set_yticks([-180, -90, 0, 90, 180])
    if force:
        for i in range(p):
            a = ax[-1, i]
            for c in force:
                a.semilogx(c["f"], 20 * np.log10(c["mag"][:, i] + 1e-300), label=c["label"], **c["style"])
            a.grid(True, which="both", alpha=0.3)
            if i == 0:
                a.set_ylabel("|H| from force [dB re 1/N]", fontsize=8)
        ax[-1, 0].legend(fontsize=7, loc="lower left")
    for a in ax[-1]:
        a.set_xlabel("frequency [Hz]", fontsize=8)
    for a in ax.flat:
        a.tick_params(labelsize=7)
    ax[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_csv(path: str, curves: list[dict]) -> None:
    """Long format: ``curve, sensor, actuator, f_hz, magnitude_db, phase_deg`` (phase empty when
    only the magnitude is known)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["curve", "sensor", "actuator", "f_hz", "magnitude_db", "phase_deg"])
        for c in curves:
            if "H" in c:
                p, m = c["H"].shape[1:]
                for j in range(m):
                    for i in range(p):
                        h = c["H"][:, i, j]
                        ph = np.degrees(np.unwrap(np.angle(h)))
                        for f, mag, a in zip(c["f"], 20 * np.log10(np.abs(h) + 1e-300), ph):
                            w.writerow([c["label"], i + 1, j + 1, f"{f:.6g}", f"{mag:.6g}", f"{a:.6g}"])
            else:
                for i in range(c["mag"].shape[1]):
                    for f, mag in zip(c["f"], 20 * np.log10(c["mag"][:, i] + 1e-300)):
                        w.writerow([c["label"], i + 1, "force", f"{f:.6g}", f"{mag:.6g}", ""])


def log_rerun(path: str, curves: list[dict], app_id: str = "piezohil-frf") -> None:
    """Each curve's magnitude [dB] and phase [deg] as series on the ``frequency_mhz`` timeline
    (rerun plots a series against a timeline; in mHz, as sequences are integers): ``/frf/<curve>/<sensor>_<actuator>/{magnitude_db,phase_deg}``."""
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    rec.save(path)
    for c in curves:
        key = c["label"].replace(" ", "_").replace(",", "").replace("(", "").replace(")", "")
        if "H" in c:
            p, m = c["H"].shape[1:]
            series = [(f"{i + 1}_{j + 1}", c["H"][:, i, j]) for j in range(m) for i in range(p)]
        else:
            series = [(f"{i + 1}_force", c["mag"][:, i]) for i in range(c["mag"].shape[1])]
        for name, h in series:
            mag = 20 * np.log10(np.abs(h) + 1e-300)
            cols = [("magnitude_db", mag)]
            if np.iscomplexobj(h):
                cols.append(("phase_deg", np.degrees(np.unwrap(np.angle(h)))))
            for what, vals in cols:
                rec.send_columns(f"/frf/{key}/{name}/{what}",
                                 indexes=[rr.TimeColumn("frequency_mhz", sequence=np.round(c["f"] * 1000).astype(np.int64))],
                                 columns=rr.Scalars.columns(scalars=vals))
    rec.flush()
