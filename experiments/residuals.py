"""Where the gap lies: held-out residuals of a leave-one-out run (issue: sim-to-real gap, part 1).

    python experiments/residuals.py --loocv logs/loocv --out logs/residuals

Reads LOOCV/results.json (the fitted genes and the run's settings), re-simulates each
fold's prediction of its left-out embryo, and writes OUT/residuals.json, OUT/residuals.md
and OUT/*.png: residual vs deformation and vs time since contact (mean across embryos with
95 % bands, per speed), the embryos × deformation heatmap, held-out RMSE per embryo, and
the residuals' autocorrelation and spectrum; and the ripple of the raw records, before the
pre-processing's moving average (torchcell/diagnose/ripple.py: its frequency, size, and
whether its phase is locked to contact across embryos).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchcell import figures
from torchcell.diagnose import analyze_residuals, held_out_residuals, ripple
from torchcell.runner import load_run


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--loocv", default="logs/loocv", help="a finished fit_loocv.py logdir")
    p.add_argument("--out", default="logs/residuals")
    p.add_argument("--bin-um", type=float, default=50.0, help="deformation bin (µm)")
    p.add_argument("--bin-s", type=float, default=0.5, help="time bin (s)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    if not (args.bin_um > 0 and args.bin_s > 0):
        p.error("--bin-um and --bin-s must be > 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    path = Path(args.loocv) / "results.json"
    try:
        results, problem = load_run(args.loocv, args.device)
    except ValueError as e:
        print(f"error: --loocv: {e}", file=sys.stderr)
        return 2
    report = analyze_residuals(
        held_out_residuals(problem, results["folds"]), args.bin_um, args.bin_s
    )
    settings = results["settings"]
    try:
        raw = ripple.scan_file(
            settings["data"], settings.get("smooth_window", 5), settings["speeds"]
        )
    except (ValueError, OSError) as e:
        print(f"error: the run's data file {settings['data']}: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {**report.as_dict(), "raw_ripple": [s.as_dict() for s in raw]}
    (out / "residuals.json").write_text(json.dumps(payload, indent=2))
    figures.residual_figures(report, out)
    figures.ripple_figure(raw, out / "raw_ripple.png")
    lines = ["# Where the gap lies: held-out residuals", "", f"From `{path}`.", ""]
    lines += [f"- {line}" for line in report.summary + [ripple.summary(s) for s in raw]]
    lines += ["", "| speed | embryo | held-out RMSE (mN) |", "|---|---|---|"]
    lines += [f"| {e.speed:g} | {e.embryo} | {e.rmse_mN:.4f} |" for e in report.embryos]
    (out / "residuals.md").write_text("\n".join(lines) + "\n")
    print("\n".join(report.summary + [ripple.summary(s) for s in raw]))
    print(f"wrote {out}/residuals.md, residuals.json and figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
