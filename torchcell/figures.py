"""The thesis's chapter-5 figures from a leave-one-out run, and the residual figures.

Built on :class:`matplotlib.figure.Figure` directly, not pyplot: no global backend or
figure state is touched, so importing torchcell leaves a notebook's matplotlib alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from torchcell.data import moving_average_gain


def subplots(*args, figsize=None, **kwargs):
    """``(figure, axes)`` like ``pyplot.subplots``, without pyplot."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


def fitness_history(
    best: Sequence[Sequence[float]], mean: Sequence[Sequence[float]], labels, title
):
    """Best and mean fitness per generation of each fold (figures 5.1–5.4 in one)."""
    fig, (ax_all, ax_best) = subplots(1, 2, figsize=(11, 4))
    colors = matplotlib.colormaps["tab10"](np.linspace(0, 1, 10))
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
    fig, axes = subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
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
    fig, ax = subplots(figsize=(5.5, 4))
    ax.fill_between(
        grid, measured_mean - measured_sd, measured_mean + measured_sd, color="tab:blue", alpha=0.2
    )
    ax.plot(grid, measured_mean, ".", color="tab:blue", label="measured mean ± sd")
    ax.plot(grid, predicted_mean, "-", color="tab:red", label="model (mean over folds)")
    ax.set(xlabel="deformation (µm)", ylabel="force (mN)", title=title)
    ax.legend()
    fig.tight_layout()
    return fig


def _band(ax, binned, label):
    centres = 0.5 * (binned.edges[:-1] + binned.edges[1:])
    ax.plot(centres, binned.mean, "o-", label=label)
    ax.fill_between(centres, binned.low, binned.high, alpha=0.2)


def residual_figures(report, out) -> None:
    """The held-out residual figures of a :class:`~torchcell.diagnose.ResidualReport` into
    folder ``out``: residual_bins.png, residual_heatmap.png, residual_correlation.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig, (a, b) = subplots(1, 2, figsize=(11, 4))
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

    speeds = list(report.by_deformation)
    fig, axes = subplots(1, len(speeds), figsize=(5.5 * len(speeds), 3.8), squeeze=False)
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

    fig, (a, b, c) = subplots(1, 3, figsize=(15, 3.8))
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


def ripple_figure(scans, path) -> None:
    """The raw records' ripple (:func:`torchcell.diagnose.ripple.scan_ripple`'s scans) into
    ``path``: per speed, the pooled spectrum with the moving average's gain beside it, and
    each embryo's amplitude and phase at the peak (locked phases point one way)."""
    fig = Figure(figsize=(11, 4.2))
    a = fig.add_subplot(1, 2, 1)
    b = fig.add_subplot(1, 2, 2, projection="polar")
    for scan in scans:
        (line,) = a.plot(
            scan.freq_hz,
            np.sqrt(scan.power / len(scan.embryos)),
            label=f"{scan.speed:g} µm/s (peak {scan.peak_hz:.2f} Hz)",
        )
        b.plot(
            scan.phase_rad,
            scan.amplitude_mN,
            "o",
            color=line.get_color(),
            label=f"{scan.speed:g} µm/s, R {scan.resultant:.2f}, Rayleigh p {scan.rayleigh_p:.2g}",
        )
    window = scans[0].smooth_window if scans else 1
    if window > 1:
        g = a.twinx()
        freq = scans[0].freq_hz
        g.plot(
            freq,
            [abs(moving_average_gain(f, scans[0].interval_s, window)) for f in freq],
            "k:",
            label=f"{window}-sample moving average's gain",
        )
        g.set(ylabel="gain of the smoothing", ylim=(0, 1.05))
        g.legend(loc="center right", fontsize=8)
    a.set(
        xlabel="frequency (Hz)",
        ylabel="ripple amplitude, RMS over embryos (mN)",
        title="Raw force, detrended: pooled spectrum",
    )
    a.legend(loc="upper right", fontsize=8)
    top = max((float(s.amplitude_mN.max()) for s in scans), default=1.0)
    b.set_rticks(np.round(np.linspace(0, top, 4)[1:], 3))
    b.set_rlabel_position(100)
    b.set_title("Each embryo at its peak: amplitude (mN), phase at contact", fontsize=10)
    b.legend(loc="lower left", bbox_to_anchor=(-0.1, -0.25), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def profile_figure(p, path) -> None:
    """An effect gene's profile (:class:`torchcell.diagnose.profile.Profile`) into ``path``:
    per speed, each fold's training MSE over the arm's own fit against the held gene (under
    1: the profile fits better than the search did; the arm's own value marked), and the
    mean held-out RMSE with the before arm's and the arm's own beside it."""
    speeds = sorted(set(p.speeds))
    fig, axes = subplots(2, len(speeds), figsize=(5.5 * len(speeds), 7), squeeze=False)
    x = p.values
    for j, s in enumerate(speeds):
        idx = p.folds_at(s)
        top, bottom = axes[0, j], axes[1, j]
        ratio = p.train_mse[:, idx] / p.fit["train_mse"][idx]
        top.plot(x, ratio, color="0.6", lw=0.8)
        top.plot(p.fit["value"][idx], np.ones(len(idx)), "kx", label="the arm's own fit")
        top.axhline(1 - 0.01 * p.beats_pct, color="C3", ls=":", label="beats it")
        top.set(yscale="log", ylabel="training MSE / the arm's own", title=f"{s:g} µm/s")
        bottom.plot(x, p.heldout_rmse[:, idx].mean(1), "o-", label="profile")
        bottom.axhline(p.before["heldout"][idx].mean(), color="0.4", ls="--", label="before")
        bottom.plot(
            np.median(p.fit["value"][idx]), p.fit["heldout"][idx].mean(), "kx", ms=9,
            label="the arm's own fit (median gene)",
        )  # fmt: skip
        bottom.set(
            xlabel=f"{p.effect}: {p.gene} (held on every fold)", ylabel="held-out RMSE, mean (mN)"
        )
        positive = x[x > 0]
        for ax in (top, bottom):  # linear up to the grid's smallest positive value
            ax.set_xscale("symlog", linthresh=float(positive.min()) if len(positive) else 1.0)
            if len(x) > 1:
                ax.set_xlim(float(x.min()), float(x.max()))
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
