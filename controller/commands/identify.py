"""``piezohil identify SWEEP.npz [--rig RIG] [--modes K] [--json] -o MODEL.npz``: the modal model
of a measured beam (frequencies, damping, per-mode actuator and sensor gains), printed beside the
FE model's with a fit quality (:mod:`controller.commission.identify`)."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("identify", help="fit a modal model to a sweep (LSCF + time-domain refinement)")
    p.add_argument("sweep", help="sweep file from `piezohil sweep`")
    p.add_argument("--rig", default=None, help="the rig the sweep is of (checked; its FE model is shown beside)")
    p.add_argument("--modes", type=int, default=None, metavar="K",
                   help="identify the K most prominent modes (default: every peak 20 dB above its surroundings)")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="Bode figure: FE vs identified vs measured")
    p.add_argument("--csv", default=None, metavar="FILE.csv", help="the same curves as CSV")
    p.add_argument("--rrd", default=None, metavar="FILE.rrd", help="the same curves to a rerun recording")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="modal model to write (.npz)")
    p.set_defaults(func=run)


def run(args) -> int:
    from controller.commission import identify as idm
    from controller.errors import UsageError
    from plant_emulator.model.modal_model import fe_model

    if args.modes is not None and not 1 <= args.modes <= 50:
        raise UsageError(f"--modes must be 1..50, got {args.modes}")
    try:
        sw = idm.load_sweep(args.sweep)
    except idm.IdentifyError as exc:
        raise UsageError(str(exc)) from None
    fe = None
    rig = None
    if args.rig:
        from plant_emulator.model import rig as rigmod

        rig = rigmod.load(args.rig)
        try:
            idm.check_rig(sw, rig)
        except idm.IdentifyError as exc:
            raise UsageError(str(exc)) from None
        fe = fe_model(rig)
    try:
        model, rep = idm.identify(sw, args.modes, fe)
    except idm.IdentifyError as exc:
        raise UsageError(str(exc)) from None
    model.save(args.output)
    rep["file"] = args.output
    if args.plot or args.csv or args.rrd:
        from controller.commission import frf_plot

        curves = frf_plot.identify_curves(sw, model, fe)
        if args.plot:
            sens, acts = frf_plot.pair_names(sw.meta)
            frf_plot.bode_png(args.plot, curves, f"{sw.meta['rig']}: measured (H1), identified and FE model, "
                              f"volts to readings", sens, acts)
            rep["plot"] = args.plot
        if args.csv:
            frf_plot.write_csv(args.csv, curves)
            rep["csv"] = args.csv
        if args.rrd:
            frf_plot.log_rerun(args.rrd, curves)
            rep["rrd"] = args.rrd
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    print(f"identified {len(rep['modes'])} mode(s) of {rep['rig']} from {args.sweep} "
          f"(band {rep['band_hz'][0]:g}-{rep['band_hz'][1]:g} Hz; time-domain fit {rep['time_fit']:.4f}, "
          f"median coherence near the modes {rep['median_coherence_near_modes']:.3f})")
    print("  mode   f [Hz]    zeta      FE mode  f_FE [Hz]  f/f_FE   FRF fit  coherence  LSCF f [Hz]")
    for md in rep["modes"]:
        fe_txt = (f"{md['fe_mode']:>7d}  {md['fe_frequency_hz']:9.2f}  {md['frequency_hz'] / md['fe_frequency_hz']:6.3f}"
                  if md["fe_mode"] else f"{'-':>7}  {'-':>9}  {'-':>6}")
        lscf = f"{md['lscf_frequency_hz']:.2f}" if md["lscf_frequency_hz"] else "-"
        coh = f"{md['coherence']:.3f}" if md["coherence"] is not None else "-"
        print(f"  {md['mode']:>4d}  {md['frequency_hz']:8.2f}  {md['damping']:.5f}  {fe_txt}  "
              f"{md['frf_fit']:7.3f}  {coh:>9}  {lscf:>11}")
    for dm in rep.get("dropped_modes", []):
        print(f"  dropped a peak at {dm['frequency_hz']:.1f} Hz: it explains {dm['contribution']:.1e} of the signal (noise)")
    if rep["time_fit"] < 0.9:
        print(f"  warning: the modes explain {rep['time_fit']:.2f} of the measured signal (a clean sweep: > 0.99); "
              "samples lost or setpoints late on the link add an input error the fit cannot see, which biases "
              "the damping (frequencies stay within 0.1 %): sweep again on a quieter host or link")
    for k in ("plot", "csv", "rrd"):
        if k in rep:
            print(f"  {k}: {rep[k]}")
    print(f"  written to {args.output}")
    return 0
