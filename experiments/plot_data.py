"""Plot the indentation curves: raw force vs deformation, penetration points, smoothed cuts.

    python experiments/plot_data.py --out DIR [--data CSV] [--force] [--dpi N]

Writes, under DIR (created if needed):
  indentation_<speed>um_s.png  one per speed: 2 x 5 panels, one per embryo
  mean_curves.png              per speed, the mean pre-processed curve ± sd over embryos
A file of those names that this script did not write before (it keeps a list in
DIR/.plot_data_outputs) is not overwritten unless --force is given.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchcell.data import (  # noqa: E402
    common_grid,
    load_indentation_series,
    mean_curve,
    preprocess,
)

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "data" / "zebrafish_indentation.csv"
MANIFEST = ".plot_data_outputs"


def _plot_speed(items, speed: float):
    n = len(items)
    cols = min(5, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.2 * cols, 2.8 * rows), sharex=True, sharey=True, squeeze=False
    )
    for ax, p in zip(axes.flat, items, strict=False):
        raw, pen = p.raw, p.penetration
        ax.plot(raw.deformation_um, raw.force_mN, ".", color="0.6", ms=3, label="raw")
        # The smoothed cut is in touch-point coordinates; shift back to the raw axis.
        d0 = float(np.interp(p.touch_time_ms, raw.time_ms, raw.deformation_um))
        ax.plot(p.series.deformation_um + d0, p.series.force_mN, "-", color="C0", label="smoothed")
        if pen is not None:
            # The last loaded raw sample, and the penetration force (the smoothed peak,
            # drawn from where it is reached to the penetration point).
            i = pen.index + p.n_before_touch
            d_peak = raw.deformation_um[pen.peak_index + p.n_before_touch]
            ax.plot(
                raw.deformation_um[i],
                raw.force_mN[i],
                "x",
                color="C3",
                ms=9,
                mew=2,
                label="penetration",
            )
            ax.plot(
                [d_peak, raw.deformation_um[i]],
                [pen.force_mN] * 2,
                "-",
                color="C1",
                lw=2,
                label="F_pen",
            )
            ax.axvline(raw.deformation_um[i], color="C3", lw=0.6, ls=":")
            title = f"embryo {raw.embryo}: {pen.force_mN:.2f} mN @ {pen.depth_um:.0f} µm"
        else:
            title = f"embryo {raw.embryo}: no penetration"
        ax.set_title(title, fontsize=9)
        ax.axhline(0, color="k", lw=0.4)
        ax.grid(alpha=0.3)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("deformation (µm)")
    for ax in axes[:, 0]:
        ax.set_ylabel("force (mN)")
    axes.flat[0].legend(fontsize=7, loc="upper left")
    kept = sum(p.n_kept for p in items)
    fig.suptitle(f"Indentation at {speed:g} µm/s: {n} embryos, {kept} samples kept (blue)")
    fig.tight_layout()
    return fig


def _plot_means(by_speed):
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, (speed, items) in enumerate(by_speed.items()):
        cut = [p.series for p in items]
        grid = common_grid(cut, step=2.0)
        mean, sd = mean_curve(cut, grid)
        ax.plot(grid, mean, color=f"C{k}", label=f"{speed:g} µm/s (n={len(cut)})")
        ax.fill_between(grid, mean - sd, mean + sd, color=f"C{k}", alpha=0.2)
    ax.set_xlabel("deformation (µm)")
    ax.set_ylabel("force (mN)")
    ax.set_title("Mean pre-processed curve ± sd over embryos", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="CSV (default: bundled)")
    parser.add_argument("--force", action="store_true", help="overwrite files not written here")
    parser.add_argument("--dpi", type=int, default=110, help="PNG resolution (default 110)")
    args = parser.parse_args(argv)
    if not args.data.is_file():
        parser.error(f"no such file: {args.data}")
    try:
        series = load_indentation_series(args.data)
    except ValueError as err:
        parser.error(str(err))
    items = preprocess(series, warn=False)
    by_speed: dict[float, list] = {}
    for p in items:
        by_speed.setdefault(p.raw.speed_um_s, []).append(p)

    names = [f"indentation_{speed:g}um_s.png" for speed in by_speed] + ["mean_curves.png"]
    args.out.mkdir(parents=True, exist_ok=True)
    manifest = args.out / MANIFEST
    ours = set(manifest.read_text().split()) if manifest.is_file() else set()
    foreign = [n for n in names if (args.out / n).exists() and n not in ours]
    if foreign and not args.force:
        print(
            f"{args.out}: {', '.join(foreign)} exist and were not written by this script; "
            "not overwritten (pass --force, or choose another --out)",
            file=sys.stderr,
        )
        return 1
    manifest.write_text("\n".join(sorted(ours | set(names))) + "\n")
    figures = [_plot_speed(v, s) for s, v in by_speed.items()] + [_plot_means(by_speed)]
    for name, fig in zip(names, figures, strict=True):
        fig.savefig(args.out / name, dpi=args.dpi)
        plt.close(fig)
        print(f"wrote {args.out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
