"""Where the gap lies: held-out residuals of the leave-one-out fits, located and described.

For every fold the residual is *measured − predicted* on the left-out embryo's own samples
(held out: its fold never saw it), over its whole curve. :func:`analyze_residuals` then
locates it:

- along deformation (bins of ``bin_um``) and along time since contact (bins of ``bin_s``),
  per speed: the mean residual across embryos with a 95 % confidence band (each embryo
  counts once per bin: its samples in the bin are averaged first, and the band is
  Student's t over embryos). A gap that lines up in deformation across the two speeds
  points to the material; one that lines up in time, to rate or instrument effects;
- per embryo and bin (the heatmap), and per embryo (RMSE);
- in its correlation: the autocorrelation of each embryo's residual (lag in samples) and
  its periodogram (the residual interpolated to a uniform time grid, linear trend removed),
  with the dominant frequency per speed and the strongest peak above ``ripple_above_hz``
  (the slow drift of a smooth misfit dominates the lowest bins; a ripple shows above).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from torchcell.loocv import Fold, Problem, evaluate_folds, fitted_params

_T95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26}


def _t95(dof: int) -> float:
    return _T95.get(dof, 1.96 + 2.5 / max(dof, 1))


@dataclass(frozen=True, eq=False)
class EmbryoResidual:
    """One left-out embryo: ``[sample]`` deformation (µm), time since contact (s), measured
    and predicted force and the residual (mN)."""

    speed: float
    embryo: int
    deformation_um: np.ndarray
    time_s: np.ndarray
    measured_mN: np.ndarray
    predicted_mN: np.ndarray

    @property
    def residual_mN(self) -> np.ndarray:
        return self.measured_mN - self.predicted_mN

    @property
    def rmse_mN(self) -> float:
        r = self.residual_mN[np.isfinite(self.residual_mN)]
        return float(np.sqrt(np.mean(r**2))) if len(r) else math.nan


def held_out_residuals(problem: Problem, rows: Sequence[dict]) -> list[EmbryoResidual]:
    """The held-out residuals of each fold of ``problem`` from the fitted genes in ``rows``
    (``results.json``'s ``folds``, matched by speed and left-out embryo)."""
    tests = evaluate_folds(problem, fitted_params(problem.folds, rows))
    return [_residual(f, t.prediction_mN) for f, t in zip(problem.folds, tests, strict=True)]


def _residual(fold: Fold, prediction: np.ndarray) -> EmbryoResidual:
    s = fold.test
    return EmbryoResidual(
        speed=fold.speed,
        embryo=fold.left_out,
        deformation_um=np.asarray(s.deformation_um, float),
        time_s=np.asarray(s.time_ms, float) / 1000.0,
        measured_mN=np.asarray(s.force_mN, float),
        predicted_mN=np.asarray(prediction, float),
    )


@dataclass
class Binned:
    """Per bin: its edges, the per-embryo means ``[embryo, bin]`` (NaN: no sample), and the
    across-embryo mean with its 95 % band and the number of embryos."""

    edges: np.ndarray
    per_embryo: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    count: np.ndarray

    def as_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self.__dict__.items()}


def _binned(xs: Sequence[np.ndarray], rs: Sequence[np.ndarray], edges: np.ndarray) -> Binned:
    n_bins = len(edges) - 1
    per = np.full((len(xs), n_bins), np.nan)
    for i, (x, r) in enumerate(zip(xs, rs, strict=True)):
        idx = np.digitize(x, edges) - 1
        for b in range(n_bins):
            sel = (idx == b) & np.isfinite(r)
            if sel.any():
                per[i, b] = r[sel].mean()
    count = np.isfinite(per).sum(0)
    mean = np.full(n_bins, np.nan)
    half = np.full(n_bins, np.nan)
    for b in range(n_bins):
        v = per[np.isfinite(per[:, b]), b]
        if len(v):
            mean[b] = v.mean()
        if len(v) > 1:
            half[b] = _t95(len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))
    return Binned(edges, per, mean, mean - half, mean + half, count)


def _autocorrelation(r: np.ndarray, max_lag: int) -> np.ndarray:
    r = r[np.isfinite(r)]
    r = r - r.mean()
    denom = float((r * r).sum())
    lags = min(max_lag, len(r) - 1)
    out = np.full(max_lag + 1, np.nan)
    if denom == 0:
        return out
    for k in range(lags + 1):
        out[k] = float((r[: len(r) - k] * r[k:]).sum()) / denom
    return out


def _periodogram(t: np.ndarray, r: np.ndarray, n: int = 128) -> tuple[np.ndarray, np.ndarray]:
    ok = np.isfinite(r)
    t, r = t[ok], r[ok]
    grid = np.linspace(t[0], t[-1], n)
    y = np.interp(grid, t, r)
    y = y - np.polyval(np.polyfit(grid, y, 1), grid)
    power = np.abs(np.fft.rfft(y * np.hanning(n))) ** 2
    freq = np.fft.rfftfreq(n, d=grid[1] - grid[0])
    return freq, power / power.sum() if power.sum() > 0 else power


@dataclass
class ResidualReport:
    """Everything :func:`analyze_residuals` found, per speed (keys are speeds)."""

    embryos: list[EmbryoResidual]
    by_deformation: dict = field(default_factory=dict)
    by_time: dict = field(default_factory=dict)
    autocorrelation: dict = field(default_factory=dict)
    spectrum: dict = field(default_factory=dict)
    dominant_hz: dict = field(default_factory=dict)
    ripple: dict = field(default_factory=dict)
    summary: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "embryos": [
                {"speed_um_s": e.speed, "embryo": e.embryo, "rmse_mN": e.rmse_mN}
                for e in self.embryos
            ],
            "by_deformation": {f"{s:g}": b.as_dict() for s, b in self.by_deformation.items()},
            "by_time": {f"{s:g}": b.as_dict() for s, b in self.by_time.items()},
            "autocorrelation": {f"{s:g}": v.tolist() for s, v in self.autocorrelation.items()},
            "dominant_hz": {f"{s:g}": v for s, v in self.dominant_hz.items()},
            "ripple": {f"{s:g}": v for s, v in self.ripple.items()},
            "summary": self.summary,
        }


def analyze_residuals(
    embryos: Sequence[EmbryoResidual],
    bin_um: float = 50.0,
    bin_s: float = 0.5,
    max_lag: int = 15,
    ripple_above_hz: float = 1.0,
) -> ResidualReport:
    """Locate the held-out residuals of ``embryos`` (see the module docstring)."""
    report = ResidualReport(list(embryos))
    for speed in sorted({e.speed for e in embryos}):
        group = [e for e in embryos if e.speed == speed]
        d_max = max(e.deformation_um.max() for e in group)
        t_max = max(e.time_s.max() for e in group)
        d_edges = np.arange(0.0, d_max + bin_um, bin_um)
        t_edges = np.arange(0.0, t_max + bin_s, bin_s)
        report.by_deformation[speed] = _binned(
            [e.deformation_um for e in group], [e.residual_mN for e in group], d_edges
        )
        report.by_time[speed] = _binned(
            [e.time_s for e in group], [e.residual_mN for e in group], t_edges
        )
        acf = np.stack([_autocorrelation(e.residual_mN, max_lag) for e in group])
        report.autocorrelation[speed] = np.nanmean(acf, 0)
        spectra = [_periodogram(e.time_s, e.residual_mN) for e in group]
        freq = spectra[0][0]
        power = np.mean([np.interp(freq, f, p) for f, p in spectra], 0)
        report.spectrum[speed] = (freq, power)
        report.dominant_hz[speed] = float(freq[1:][np.argmax(power[1:])])
        fast = freq > ripple_above_hz
        k = int(np.argmax(np.where(fast, power, -1.0)))
        report.ripple[speed] = {
            "hz": float(freq[k]),
            "power_share": float(power[k]),
            "above_hz": ripple_above_hz,
        }
    report.summary = _summary(report)
    return report


def _summary(report: ResidualReport) -> list[str]:
    lines = []
    for speed, binned in report.by_deformation.items():
        group = [e for e in report.embryos if e.speed == speed]
        # each bin's share of the squared error (0 in a bin no embryo's prediction reaches)
        sq = np.nansum(binned.per_embryo**2, 0)
        share = sq / np.nansum(sq)
        top = np.argsort(-np.nan_to_num(share))[:2]
        regions = ", ".join(
            f"{binned.edges[b]:.0f}–{binned.edges[b + 1]:.0f} µm ({100 * share[b]:.0f} % of the "
            f"squared error, {binned.count[b]} embryos, mean residual {binned.mean[b]:+.3f} mN)"
            for b in top
        )
        worst = sorted(group, key=lambda e: -e.rmse_mN)[:3]
        total = sum(e.rmse_mN**2 for e in group)
        embryos = ", ".join(
            f"{e.embryo} ({e.rmse_mN:.3f} mN, {100 * e.rmse_mN**2 / total:.0f} %)" for e in worst
        )
        biased = [
            f"{binned.edges[b]:.0f}–{binned.edges[b + 1]:.0f}"
            for b in range(len(binned.mean))
            if binned.count[b] > 2 and (binned.low[b] > 0 or binned.high[b] < 0)
        ]
        acf1 = report.autocorrelation[speed][1]
        lines.append(
            f"{speed:g} µm/s: most squared error in {regions}. Worst embryos: {embryos}. "
            + _ended_early(group)
            + f"Bins whose mean residual differs from 0 (95 % band): "
            f"{', '.join(biased) + ' µm' if biased else 'none'}. Lag-1 autocorrelation "
            f"{acf1:.2f}; dominant residual frequency {report.dominant_hz[speed]:.2f} Hz; "
            f"strongest peak above {report.ripple[speed]['above_hz']:g} Hz at "
            f"{report.ripple[speed]['hz']:.2f} Hz ({100 * report.ripple[speed]['power_share']:.1f} % "
            f"of the detrended power)."
        )
    return lines


def _ended_early(group: Sequence[EmbryoResidual]) -> str:
    """The embryos whose prediction stops short of their curve (the simulated cell failed,
    e.g. collapsed: :mod:`torchcell.integrate`), each with the deformation of its last
    finite prediction; an empty string where none did."""
    ended = []
    for e in group:
        ok = np.isfinite(e.predicted_mN)
        if not ok.all():
            last = e.deformation_um[ok][-1] if ok.any() else math.nan
            ended.append(f"{e.embryo} (after {last:.0f} µm)")
    if not ended:
        return ""
    return (
        f"The model fails before the end of the curve for embryos {', '.join(ended)}: "
        "their residuals stop there. "
    )


# A gap budget (``max_reduction_pct``) under this share of the held-out RMSE leaves an
# effect little room to gain at that speed: the embryos' scatter is nearly all the gap. Set
# between the clear stiffening cohorts' budgets at 100 µm/s in docs/diagnosis-record.md
# (session 32): the one under it was missed (seed 42, 1.6 %); of the 13 over it, 10 were
# found (5.7-15.5 %) and seeds 30, 29 and 36 missed (4.1, 6.1, 7.1 %). Room is needed for
# an effect to be shown, and it is not enough: this is a warning, not a verdict.
LITTLE_ROOM_PCT = 4.0


def gap_budget(rows: Sequence[dict]) -> dict:
    """How much of the held-out error a better model of the *mean* curve could remove.

    Per speed, from a leave-one-out run's fold rows: the model's held-out RMSE, the
    data-only baseline's (the training mean curve itself: what a perfect model of the mean
    would score), and the model's distance to its training mean (√ training MSE). Any
    extension that keeps one parameter set per fold can at best bring the held-out RMSE
    down to about the baseline's; the rest is embryo-to-embryo variability. What the model
    the candidates are compared with leaves of it: :func:`with_before_model`.
    """
    out = {}
    for speed in sorted({float(r["speed_um_s"]) for r in rows}):
        group = [r for r in rows if float(r["speed_um_s"]) == speed]
        model = float(np.mean([r["test_rmse_mN"] for r in group]))
        base = float(np.mean([r["baseline_rmse_mN"] for r in group]))
        to_mean = float(np.mean([math.sqrt(r["train_mse_mN2"]) for r in group]))
        out[f"{speed:g}"] = {
            "heldout_rmse_mN": model,
            "baseline_rmse_mN": base,
            "model_to_training_mean_rmse_mN": to_mean,
            "max_reduction_pct": 100 * (model - base) / model,
        }
    return out


def with_before_model(budget: dict, before: dict[str, float]) -> dict:
    """``budget`` (:func:`gap_budget`'s) with the room left by the *before model*: the
    baseline as the diagnosis refitted it, which every candidate's held-out gain is measured
    against. Its refit (the joint GA and polish) can take much of the leave-one-out fit's
    budget by itself (session 43, seed 67's clear relaxation: 4.9 % at 100 µm/s, 0.9 % left
    after the refit), and what it leaves is about the most a candidate could gain: not a
    bound, since a candidate can predict a left-out embryo better than the training mean
    does (session 45, seed 72's null1: prestress gained 1.08 % at 120 µm/s where 0.66 % was
    left). Per speed in ``before`` (mN): ``before_model_heldout_rmse_mN`` and
    ``before_model_max_reduction_pct``."""
    out = {}
    for s, b in budget.items():
        out[s] = dict(b)
        if s in before:
            rmse = float(before[s])
            out[s]["before_model_heldout_rmse_mN"] = rmse
            out[s]["before_model_max_reduction_pct"] = 100 * (rmse - b["baseline_rmse_mN"]) / rmse
    return out


def has_room(max_reduction_pct: float) -> bool:
    """Whether one speed's gap budget (:func:`gap_budget`'s ``max_reduction_pct``) leaves an
    effect room to gain held out (:data:`LITTLE_ROOM_PCT`)."""
    return max_reduction_pct >= LITTLE_ROOM_PCT
