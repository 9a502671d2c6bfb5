"""Bench commissioning end to end, two real processes over a pty (issue 11): the emulator's plant is
unlike the rig (refine 10, consistent mass, damping 0.003, stiffness -10 %, mass +5 %); `piezohil
sweep` measures it over the link, `piezohil identify` fits its modes, `piezohil design --model`
designs from them, and the loop's tip attenuation on that plant comes back."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import MISMATCH, ROOT

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
RIG = "steel-cantilever"


def cli(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "controller.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=ENV)


class Emulator:
    def __init__(self, plant):
        self.p = subprocess.Popen([sys.executable, "-m", "controller.cli", "emulate", str(plant), "--link", "pty",
                                   "--no-schedule", "--duration", "300"], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
        line = self.p.stdout.readline()
        assert line, self.p.stderr.read()
        self.url = json.loads(line)["peer_url"]

    def stop(self) -> dict:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        out, _ = self.p.communicate(timeout=30)
        return json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])


def truth_model(plant):
    from plant_emulator.model.modal_model import from_truth
    from plant_emulator.model import rig as rigmod, truth as truthmod

    r = rigmod.load(plant)
    return from_truth(truthmod.build(r), r, {"kind": "truth"})


def sampled_poles(tm, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """The truth modes as the sampled loop sees them: a mode above the Nyquist frequency shows at its
    alias ``|f - round(f / rate) rate|`` with the same decay rate ``zeta w`` (the ZOH keeps the pole
    radius ``exp(-zeta w dt)``), so with damping ``zeta w / w_alias``."""
    f, z = tm.frequencies_hz, tm.zeta
    fa = np.abs(f - np.round(f / rate) * rate)
    return fa, z * f / np.maximum(fa, 1e-9)


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory):
    out = tmp_path_factory.mktemp("commission")
    from plant_emulator.model import rig as rigmod

    plant = out / "mismatched.toml"
    plant.write_text(rigmod.builtin_text(RIG) + MISMATCH)
    faults = []
    for _ in range(3):
        emu = Emulator(plant)
        try:
            sw = cli("sweep", RIG, "--link", emu.url, "--json", "-o", out / "sweep.npz")
        finally:
            summary = emu.stop()
        if sw.returncode != 3:
            break
        # A host that stalls the controller past the amplifier's watchdog (0.2 s) ends the sweep on a
        # fault, exit 3, nothing written: the safety path working. Such a stall is the host's, so try
        # again (twice at most), and fail if it never runs through.
        assert summary["max_abs_voltage_v"] <= 0.5 * summary["clamp_v"][0]
        faults.append(sw.stderr.strip())
    assert sw.returncode == 0, f"{sw.stderr}{sw.stdout} (earlier faults: {faults})"
    ident = cli("identify", out / "sweep.npz", "--rig", RIG, "--json", "-o", out / "model.npz",
                "--plot", out / "bode.png", "--csv", out / "bode.csv")
    assert ident.returncode == 0, ident.stderr + ident.stdout
    return {"out": out, "plant": plant, "sweep": json.loads(sw.stdout), "emulator": summary,
            "identify": json.loads(ident.stdout)}


def test_sweep_stays_within_its_level(commissioned):
    """What the amplifier applied (measured in the emulator's process) never exceeded the sweep's
    stated level, itself at most half of the clamp; the run ended at 0 V, disarmed."""
    sw, emu = commissioned["sweep"], commissioned["emulator"]
    assert sw["level_v"] <= 0.5 * min(sw["clamp_v"])
    assert 0.9 * sw["level_v"] <= emu["max_abs_voltage_v"] <= sw["level_v"] + 1e-6
    assert emu["commands"]["ARM"] == 1 and emu["commands"]["DISARM"] >= 1
    assert sw["saturated_samples"] == 0


def test_identified_modes_match_the_truth_model(commissioned):
    """Against the emulator's truth (not the FE model, which is 9-72 % off): every identified mode
    within 1 % of a truth mode's frequency (or of the alias of one above the Nyquist frequency) and,
    when the host served the plant in time (under 10 % of the samples missed), within 25 % of its
    damping ratio. A host that skips many emulator steps also delivers setpoints late at random, an
    input error the fit cannot see: with 60-65 % of the samples missed (a load of 10-17 on 2 cores)
    the damping came out within 10 % in three sweeps and 41 % low on mode 1 in one; the frequencies
    always within 0.1 %."""
    rep = commissioned["identify"]
    sw = commissioned["sweep"]
    in_time = sw["missed_samples"] < 0.1 * sw["samples"]
    tm = truth_model(commissioned["plant"])
    f_t, z_t = sampled_poles(tm, commissioned["sweep"]["rate_hz"])
    visible = z_t < 0.05  # an alias with more damping than that makes no resonance to find
    f_t, z_t = f_t[visible], z_t[visible]  # the first three stay first: they are below the Nyquist frequency
    print("identified", rep["frequencies_hz"], rep["damping"], "time fit", rep["time_fit"])
    assert len(rep["frequencies_hz"]) >= 3, rep
    for f, z in zip(rep["frequencies_hz"], rep["damping"]):
        j = int(np.argmin(np.abs(f_t - f)))
        assert abs(f / f_t[j] - 1) < 0.01, (f, f_t[j])
        if in_time and j < 3:
            assert abs(z / z_t[j] - 1) < 0.25, (f, z, z_t[j])
    # The three modes of the truth model below the Nyquist frequency are all found (aliases of
    # higher ones may be found too: they are the sampled plant's modes as much as these).
    for ft in tm.frequencies_hz[:3]:
        assert min(abs(np.array(rep["frequencies_hz"]) / ft - 1)) < 0.01
    if not in_time:
        pytest.skip(f"damping not judged: the host missed {sw['missed_samples']} of {sw['samples']} samples "
                    f"(damping {rep['damping']}, truth {z_t[:3].tolist()})")


def test_bode_figure_and_csv(commissioned):
    out = commissioned["out"]
    assert (out / "bode.png").stat().st_size > 30_000
    head = (out / "bode.csv").read_text().splitlines()[:2]
    assert head[0] == "curve,sensor,actuator,f_hz,magnitude_db,phase_deg"
    assert head[1].startswith("measured (H1),1,1,")


def test_identify_refuses_another_rig_and_a_noisy_sweep(commissioned, tmp_path):
    out = commissioned["out"]
    p = cli("identify", out / "sweep.npz", "--rig", "aluminium-cantilever", "-o", tmp_path / "m.npz")
    assert p.returncode == 2 and "refusing the sweep" in p.stderr and "aluminium-cantilever" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    with np.load(out / "sweep.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["coherence"] = np.full_like(arrays["coherence"], 0.1)
    np.savez(tmp_path / "noisy.npz", **arrays)
    p = cli("identify", tmp_path / "noisy.npz", "-o", tmp_path / "m.npz")
    assert p.returncode == 2 and "coherence" in p.stderr, p.stderr


@pytest.fixture(scope="module")
def designs(commissioned, tmp_path_factory):
    from controller.runtime.design_file import RuntimeDesign

    from plant_emulator.model import rig as rigmod

    out = tmp_path_factory.mktemp("designs")
    nominal = out / "nominal.toml"  # the FE design with the nominal sampled LQR gains (no model band)
    nominal.write_text(rigmod.builtin_text(RIG)
                       + '\n[observer]\ngains = "discrete"\n')
    for name, rig, extra in (("fe", RIG, []), ("nominal", nominal, []),
                             ("id", RIG, ["--model", commissioned["out"] / "model.npz"])):
        p = cli("design", rig, "-o", out / f"{name}.npz", *extra)
        assert p.returncode == 0, p.stderr
    keys = ("fe", "nominal", "id")
    return {k: out / f"{k}.npz" for k in keys}, {k: RuntimeDesign.load(out / f"{k}.npz") for k in keys}


def test_identified_design_records_its_model_and_range(designs):
    _, d = designs
    assert d["id"].meta["model_source"]["kind"] == "identified"
    assert d["id"].meta["model_source"]["sweep"].endswith("sweep.npz")
    assert d["fe"].meta["model_source"]["kind"] == "fe"
    assert "truth" not in d["fe"].meta["stability"]  # the [emulator] table is not read unless asked
    fr = d["id"].meta["robustness"]["freq_range"]
    assert fr[0] <= 0.9 and fr[1] >= 1.0
    # a measured model's band is the drift allowance, not the FE mesh's error
    from controller.method.runtime_design import IDENTIFIED_TOLERANCE

    bands = [m["model_band"] for m in d["id"].meta["modes"] if m.get("model_band")]
    assert bands and all(b == pytest.approx([1 - IDENTIFIED_TOLERANCE, 1 + IDENTIFIED_TOLERANCE]) for b in bands)
    assert any(m["model_band"][1] > 1.2 for m in d["fe"].meta["modes"] if m.get("model_band"))


def judge(a: dict, exact: bool = True) -> None:
    """The identified design on the mismatched plant against the FE designs, same impulse. Its
    attenuation ratio within 15 % of the matched case's on a plant with the same damping (a damped
    beam's uncontrolled response decays by itself, which shrinks any loop's ratio: 4.8x undamped,
    2.8x with zeta 0.003, for the same FE loop on the same FE plant), and its controlled tip RMS no
    more than 15 % above the undamped matched case's (the same impulse, so directly comparable).
    Against the default FE design on the same mismatched plant (model-robust gains, whose +-10 %
    band covers this plant): better, because the identified model's band is +-3 %
    (IDENTIFIED_TOLERANCE), which lets mode 1 have half of the LQR's authority instead of a
    quarter (measured 3.99x against 3.05x, controlled RMS 1.68 against 2.20 um); in exact simulation
    by 15 % and 10 %, over the link (timing noise) by 5 % in attenuation. The FE design with the
    nominal gains (``gains = "discrete"``, no model band) does worse there too (2.7x)."""
    ident, nominal_mis, fe_mis = a["identified_on_mismatched"], a.get("nominal_on_mismatched"), a["fe_on_mismatched"]
    matched, damped = a["fe_on_matched"], a["fe_on_matched_damped"]
    assert ident["tip_attenuation"] >= 0.85 * damped["tip_attenuation"], a
    assert ident["tip_rms_controlled_m"] <= 1.15 * matched["tip_rms_controlled_m"], a
    if exact:  # over a link the nominal design's margin varies by run; it is simulated only
        assert ident["tip_attenuation"] > 1.05 * nominal_mis["tip_attenuation"], a
        assert ident["tip_rms_controlled_m"] < nominal_mis["tip_rms_controlled_m"], a
        assert ident["tip_attenuation"] >= 1.15 * fe_mis["tip_attenuation"], a
        assert ident["tip_rms_controlled_m"] <= 0.90 * fe_mis["tip_rms_controlled_m"], a
    else:
        assert ident["tip_attenuation"] >= 1.05 * fe_mis["tip_attenuation"], a


def damped_matched_rig(tmp_path) -> Path:
    """The FE plant (the rig as modelled) with the mismatched plant's damping only."""
    from plant_emulator.model import rig as rigmod

    path = tmp_path / "matched-damped.toml"
    path.write_text(rigmod.builtin_text(RIG)
                    + "\n[emulator]\ndamping = 0.003\n")
    return path


def test_identified_design_restores_the_loop_exactly(commissioned, designs, tmp_path):
    """On an ideal host: exact ZOH simulation of each plant with the runtime's observer and law
    (measured with the model-robust default: FE design 4.8x on its plant, 2.8x with zeta 0.003,
    3.05x on the mismatched plant; the nominal-gain FE design 2.7x there; identified design 3.99x,
    controlled tip RMS 1.68 um against 2.24 um matched)."""
    from controller.commission.impulse_check import simulate_attenuation
    from plant_emulator.model import rig as rigmod, truth as truthmod

    _, d = designs
    plants = {"mismatched": truthmod.build(rigmod.load(commissioned["plant"])),
              "matched": truthmod.build(rigmod.load(RIG)),
              "matched_damped": truthmod.build(rigmod.load(damped_matched_rig(tmp_path)))}
    a = {f"{k}_on_{p}": simulate_attenuation(d["id" if k == "identified" else k], plants[p], 4, 4, 0.1, 1e-3)
         for k, p in (("fe", "matched"), ("fe", "matched_damped"), ("fe", "mismatched"), ("nominal", "mismatched"),
                      ("identified", "mismatched"))}
    print("simulated:", {k: (round(v["tip_attenuation"], 2), round(v["tip_rms_controlled_m"] * 1e6, 3)) for k, v in a.items()})
    judge(a)


def test_identified_design_restores_the_loop_over_the_link(commissioned, designs, tmp_path):
    """The same, measured like the demo in two processes over a pty, when the host served the
    emulator in time (under 10 % of its steps skipped; a loaded host skips steps and delivers
    setpoints late, which slows every loop and made the FE loop saturate on its own plant at a load
    of 13 on 2 cores, and once put the identified design's controlled RMS 8 % above the FE design's
    with 23-31 % of the steps skipped). Every run, loaded or not, ends as planned, within the clamp."""
    from controller.commission.impulse_check import impulse_attenuation
    from firmware_protocol.links import open_link

    paths, d = designs

    def att(key, plant):
        emu = Emulator(plant)
        try:
            link = open_link(emu.url, role="controller", node=1)
            try:
                res = impulse_attenuation(d[key], link)
            finally:
                link.close()
        finally:
            s = emu.stop()
        assert set(res["phases"].values()) == {"stopped"}, res
        assert s["max_abs_voltage_v"] <= d[key].clamp.max()
        res["skipped"] = s["missed_steps"] / max(1, s["missed_steps"] + s["steps"])
        return res

    a = {"fe_on_matched": att("fe", RIG), "fe_on_matched_damped": att("fe", damped_matched_rig(tmp_path)),
         "fe_on_mismatched": att("fe", commissioned["plant"]),
         "identified_on_mismatched": att("id", commissioned["plant"])}
    summary = {k: (round(v["tip_attenuation"], 2), round(v["tip_rms_controlled_m"] * 1e6, 3), round(v["skipped"], 3))
               for k, v in a.items()}
    print("over the link (attenuation, controlled tip RMS um, fraction of emulator steps skipped):", summary)
    if max(v["skipped"] for v in a.values()) > 0.10:
        pytest.skip(f"the host skipped too many emulator steps to judge 15 %: {summary}")
    judge(a, exact=False)


def test_control_refuses_a_design_whose_range_excludes_the_measured_plant(commissioned, designs, tmp_path):
    """The nominal-gain FE design's stable range excludes the mismatched plant (identified); the
    default FE design's model band covers it, and so does the identified design's."""
    out = commissioned["out"]
    paths, _ = designs
    p = cli("control", paths["nominal"], "--link", "serial:///dev/null-nothing", "--model", out / "model.npz")
    assert p.returncode == 2 and "outside the design's stable range" in p.stderr, p.stderr
    for key in ("fe", "id"):
        p = cli("control", paths[key], "--link", "serial:///dev/null-nothing", "--model", out / "model.npz")
        assert p.returncode == 2 and "stable range" not in p.stderr and "cannot open link" in p.stderr, (key, p.stderr)
    p = cli("control", paths["id"], "--link", "serial:///dev/null-nothing", "--model", out / "model.npz")
    assert p.returncode == 2 and "stable range" not in p.stderr and "cannot open link" in p.stderr, p.stderr


def test_sweep_with_the_loop_closed(commissioned, designs, tmp_path):
    """`sweep --control on` with the identified design: the emulator's random tip force with the loop
    open, then closed; the closed loop's tip response is far smaller (measured 15.6 -> 3.2 um RMS, 0.2)
    and its force-to-tip magnitude at the first mode far lower (about 25 dB). A host stall past the
    amplifier's watchdog ends a run on a fault (exit 3): retried twice. Judged when the emulator
    skipped at most 10 % of its steps (a CI run at 31-40 % skipped gave 23.5 um closed against
    14.2 um open: the amplifier held each setpoint over several steps)."""
    paths, _ = designs
    for _ in range(3):
        emu = Emulator(commissioned["plant"])
        try:
            p = cli("sweep", paths["id"], "--link", emu.url, "--control", "on", "--duration", "6", "--period", "1",
                    "--settle", "1", "--force-duration", "3", "--json", "-o", tmp_path / "closed.npz")
        finally:
            s = emu.stop()
        assert s["max_abs_voltage_v"] <= 4200
        if p.returncode != 3:
            break
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    tip_open, tip_closed = out["force_open"]["rms"][3], out["force_closed"]["rms"][3]
    skipped = s["missed_steps"] / max(1, s["missed_steps"] + s["steps"])
    print(f"closed-loop sweep: tip RMS open {tip_open * 1e6:.2f} um, closed {tip_closed * 1e6:.2f} um; "
          f"emulator skipped {100 * skipped:.1f} % of its steps")
    if skipped > 0.10:  # as the attenuation tests: a host this late holds voltages for many steps
        pytest.skip(f"the host skipped {100 * skipped:.1f} % of the emulator's steps: tip RMS open "
                    f"{tip_open * 1e6:.2f} um, closed {tip_closed * 1e6:.2f} um not judged")
    assert tip_closed < 0.7 * tip_open, out
    with np.load(tmp_path / "closed.npz") as z:
        f, mo, mc = z["force_open_f"], z["force_open_mag"][:, 3], z["force_closed_mag"][:, 3]
    near = np.abs(f - 150.4) < 3
    assert 20 * np.log10(mo[near].max() / mc[near].max()) > 10
