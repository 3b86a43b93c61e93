"""Where the gap lies: held-out residuals of a leave-one-out run (issue: sim-to-real gap, part 1).

    python experiments/residuals.py --loocv logs/loocv --out logs/residuals

Reads LOOCV/results.json (the fitted genes and the run's settings), re-simulates each
fold's prediction of its left-out embryo, and writes OUT/residuals.json, OUT/residuals.md
and OUT/*.png: residual vs deformation and vs time since contact (mean across embryos with
95 % bands, per speed), the embryos × deformation heatmap, held-out RMSE per embryo, and
the residuals' autocorrelation and spectrum.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchcell.diagnose import analyze_residuals, held_out_residuals  # noqa: E402
from torchcell.loocv import Problem  # noqa: E402
from torchcell.mesh import build_mesh, parse_mesh_spec  # noqa: E402
from torchcell.runner import RunSettings, load_folds  # noqa: E402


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
    if not path.exists():
        print(
            f"error: --loocv: {path} not found (run experiments/fit_loocv.py first)",
            file=sys.stderr,
        )
        return 2
    results = json.loads(path.read_text())
    s = results["settings"]
    settings = RunSettings(**{**s, "speeds": tuple(s["speeds"]), "ga": None})
    folds = load_folds(settings)
    mesh = build_mesh(
        *parse_mesh_spec(s["mesh"]),
        centre=s["centre"],
        dtype=getattr(torch, s["dtype"]),
        device=args.device,
    )
    problem = Problem(folds, mesh, dt=s["dt"])
    report = analyze_residuals(
        held_out_residuals(problem, results["folds"]), args.bin_um, args.bin_s
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "residuals.json").write_text(json.dumps(report.as_dict(), indent=2))
    _figures(report, out)
    lines = ["# Where the gap lies: held-out residuals", "", f"From `{path}`.", ""]
    lines += [f"- {line}" for line in report.summary]
    lines += ["", "| speed | embryo | held-out RMSE (mN) |", "|---|---|---|"]
    lines += [f"| {e.speed:g} | {e.embryo} | {e.rmse_mN:.4f} |" for e in report.embryos]
    (out / "residuals.md").write_text("\n".join(lines) + "\n")
    print("\n".join(report.summary))
    print(f"wrote {out}/residuals.md, residuals.json and figures")
    return 0


def _band(ax, binned, label):
    centres = 0.5 * (binned.edges[:-1] + binned.edges[1:])
    ax.plot(centres, binned.mean, "o-", label=label)
    ax.fill_between(centres, binned.low, binned.high, alpha=0.2)


def _figures(report, out: Path) -> None:
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for speed in report.by_deformation:
        _band(a, report.by_deformation[speed], f"{speed:g} µm/s")
        _band(b, report.by_time[speed], f"{speed:g} µm/s")
    for ax, xl in ((a, "deformation (µm)"), (b, "time since contact (s)")):
        ax.axhline(0, color="k", lw=0.8)
        ax.set(xlabel=xl, ylabel="held-out residual, measured − model (mN)")
        ax.legend()
    a.set_title("Residual along deformation (mean, 95 % band)")
    b.set_title("Residual along time")
    fig.tight_layout()
    fig.savefig(out / "residual_bins.png", dpi=120)
    plt.close(fig)

    speeds = list(report.by_deformation)
    fig, axes = plt.subplots(1, len(speeds), figsize=(5.5 * len(speeds), 3.8), squeeze=False)
    for ax, speed in zip(axes[0], speeds, strict=True):
        binned = report.by_deformation[speed]
        lim = np.nanmax(np.abs(binned.per_embryo))
        im = ax.imshow(
            binned.per_embryo,
            aspect="auto",
            cmap="RdBu_r",
            vmin=-lim,
            vmax=lim,
            extent=[binned.edges[0], binned.edges[-1], binned.per_embryo.shape[0] + 0.5, 0.5],
        )
        ax.set(xlabel="deformation (µm)", ylabel="embryo", title=f"{speed:g} µm/s: residual (mN)")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(out / "residual_heatmap.png", dpi=120)
    plt.close(fig)

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 3.8))
    for k, speed in enumerate(speeds):
        group = [e for e in report.embryos if e.speed == speed]
        a.bar(
            np.arange(len(group)) + 0.4 * k,
            [e.rmse_mN for e in group],
            width=0.4,
            label=f"{speed:g} µm/s",
        )
        acf = report.autocorrelation[speed]
        b.plot(np.arange(len(acf)), acf, "o-", label=f"{speed:g} µm/s")
        freq, power = report.spectrum[speed]
        c.plot(freq, power, label=f"{speed:g} µm/s (peak {report.dominant_hz[speed]:.2f} Hz)")
    a.set(xlabel="embryo", ylabel="held-out RMSE (mN)", title="Held-out error per embryo")
    a.set_xticks(np.arange(10) + 0.2, [str(i) for i in range(1, 11)])
    b.axhline(0, color="k", lw=0.8)
    b.set(
        xlabel="lag (samples)",
        ylabel="autocorrelation",
        title="Residual autocorrelation (mean over embryos)",
    )
    c.set(xlabel="frequency (Hz)", ylabel="normalised power", title="Residual spectrum (detrended)")
    for ax in (a, b, c):
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "residual_correlation.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
