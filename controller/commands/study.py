"""``piezohil study paper [--out DIR]``: every numerical study of the report."""
from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("study", help="reproduce the paper's numerical studies (tables and figures)")
    p.add_argument("which", choices=["paper"], help="the study set to run")
    p.add_argument("--out", default="out/study", help="output folder (default out/study)")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no tables on stdout")
    p.set_defaults(func=run)


def run(args) -> int:
    from controller.method import study

    from controller.argtypes import check_output

    check_output(args.out, "--out", directory=True)  # before a study of many seconds
    tables, secs = study.run(Path(args.out), figures=not args.no_figures, progress=not args.quiet)
    if not args.quiet:
        for t in tables:
            print(t.markdown())
    print(f"study paper: {len(tables)} tables in {secs:.1f} s -> {args.out}/study.md, study.json"
          + ("" if args.no_figures else ", *.png"))
    return 0
