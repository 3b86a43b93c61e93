"""The thesis's chapter-5 figures from a leave-one-out run (matplotlib, Agg backend)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def fitness_history(
    best: Sequence[Sequence[float]], mean: Sequence[Sequence[float]], labels, title
):
    """Best and mean fitness per generation of each fold (figures 5.1–5.4 in one)."""
    fig, (ax_all, ax_best) = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    for k, (b, m, label) in enumerate(zip(best, mean, labels, strict=True)):
        c = colors[k % 10]
        gens = np.arange(1, len(b) + 1)
        ax_all.semilogy(gens, m, color=c, lw=0.8, ls="--")
        ax_all.semilogy(gens, b, color=c, lw=1.2, label=label)
        ax_best.semilogy(gens, b, color=c, lw=1.2, label=label)
    ax_all.set(
        xlabel="generation",
        ylabel="fitness (MSE, mN²)",
        title=f"{title}: best (solid), mean (dashed)",
    )
    ax_best.set(
        xlabel="generation", ylabel="best fitness (MSE, mN²)", title=f"{title}: best, closer view"
    )
    ax_best.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def fold_prediction(ax, fold, test) -> None:
    """Measured left-out curve (dots) and the fold's prediction (line) on one axis."""
    d = fold.test.deformation_um
    ax.plot(d, fold.test.force_mN, ".", ms=3, color="tab:blue", label="measured")
    ax.plot(d, test.prediction_mN, "-", color="tab:red", lw=1.2, label="model")
    ax.axvspan(fold.grid[0], fold.grid[-1], color="0.92", zorder=0)
    ax.set_title(f"embryo {fold.left_out}: RMSE {test.test_rmse_mN:.3f} mN", fontsize=8)


def predictions(folds, tests, title):
    """Predicted vs measured force–deformation per left-out embryo (figures 5.5–5.6); the
    grey band is the training grid's range."""
    n = len(folds)
    cols = 5
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
    for ax, fold, test in zip(axes.flat, folds, tests, strict=False):
        fold_prediction(ax, fold, test)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("deformation (µm)")
    for ax in axes[:, 0]:
        ax.set_ylabel("force (mN)")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def mean_curves(grid, measured_mean, measured_sd, predicted_mean, title):
    """Mean of the measured curves (± sd) and mean of the fold predictions (5.7–5.8)."""
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.fill_between(
        grid, measured_mean - measured_sd, measured_mean + measured_sd, color="tab:blue", alpha=0.2
    )
    ax.plot(grid, measured_mean, ".", color="tab:blue", label="measured mean ± sd")
    ax.plot(grid, predicted_mean, "-", color="tab:red", label="model (mean over folds)")
    ax.set(xlabel="deformation (µm)", ylabel="force (mN)", title=title)
    ax.legend()
    fig.tight_layout()
    return fig
