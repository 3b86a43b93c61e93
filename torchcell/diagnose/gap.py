"""Which effect causes the gap, and how far it shrinks: refits of the output effects.

For every leave-one-out fold the baseline model's prediction (its fitted genes) is
simulated once on a fine time grid. Each output effect (:mod:`torchcell.diagnose.effects`)
is then fitted on top of it — its extra genes only, the baseline genes held at the fold's
fit (a *profile* fit: the gain it shows is a lower bound on a joint refit's) — by the
batched GA, all folds at once, on the fold's training target; the null individual is in
the initial population, so the training error never rises. The fold's left-out embryo then
judges it.

Criteria, per effect (documented thresholds, :data:`THRESHOLDS`):

(a) held-out gain: mean over folds of the left-out RMSE before and after, per speed; the
    effect must reduce it by at least ``min_reduction_pct`` at every speed;
(b) a comparison that pays for the extra genes: ΔBIC on the training target with the
    *effective* number of points ``n_eff = n (1 − ρ) / (1 + ρ)`` (ρ the lag-1
    autocorrelation of the fold's baseline training residual: the residuals are far from
    independent), ``ΔBIC = n_eff ln(MSE_after / MSE_before) + g ln(n_eff)``; the effect
    must reach ``ΔBIC < −2`` in a majority of folds. Several nulls sit on a bound, where
    the χ² calibration of likelihood-ratio tests fails; BIC is used as a ranking score;
(c) residual signature: the held-out residual's structure across embryos (mean absolute
    bin-mean residual along deformation) must fall by at least ``min_signature_drop_pct``.

Verdict: ``accepted`` for the effect with the largest held-out gain among those where (a),
(b) and (c) hold; ``rejected`` naming the first failed criterion, or (d) when an effect
passes but explains clearly less than the top one. An effect whose gain is within
``ambiguity_ratio`` (relative) of the top one's makes both ``ambiguous``, each naming the
other and the experiment that would separate them. (One round: re-judging what remains
after adding the accepted effect is not done yet.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from torchcell import ga
from torchcell.diagnose.effects import Curve, Effect
from torchcell.diagnose.residuals import _binned
from torchcell.loocv import Problem, fitted_params

THRESHOLDS = {
    "min_reduction_pct": 5.0,
    "bic_margin": -2.0,
    "min_signature_drop_pct": 20.0,
    "ambiguity_ratio": 0.25,
}

SEPARATING_EXPERIMENT = {
    frozenset({"offset", "sensor_filter"}): "indent at several speeds: a filter's lag in "
    "deformation grows with speed (speed × tau), a touch-point offset does not",
    frozenset({"offset", "periodic_disturbance"}): "repeat an embryo with a shifted start "
    "time: a disturbance moves with the clock, an offset with the contact",
    frozenset({"sensor_filter", "periodic_disturbance"}): "record the load cell unloaded "
    "while the stage moves: a stage or sensor disturbance shows there, a filter does not",
}


@dataclass(frozen=True, eq=False)
class Baseline:
    """The baseline prediction of every fold: ``force_mN [F, T]`` on ``t_s [T]``."""

    problem: Problem
    params: torch.Tensor
    t_s: torch.Tensor
    force_mN: torch.Tensor

    def curve(self, k: int, query_d) -> Curve:
        fold = self.problem.folds[k]
        return Curve(
            fold.speed, self.t_s, self.force_mN[k], torch.as_tensor(query_d, dtype=torch.float64)
        )


def baseline(problem: Problem, rows) -> Baseline:
    """Simulate each fold's fitted genes (``rows``: results.json's folds) at every step."""
    params = fitted_params(problem.folds, rows)
    dt = problem.dt
    t_end = max(max(f.test.deformation_um[-1], f.grid[-1]) / f.speed for f in problem.folds)
    t = torch.arange(0, math.ceil(t_end / dt) + 1, dtype=torch.float64) * dt
    d = torch.stack([f.speed * t for f in problem.folds])
    force = problem.force_mN(params, torch.arange(len(problem.folds)), d).double().cpu()
    return Baseline(problem, params, t, force)


def _unit_null(effect: Effect) -> torch.Tensor:
    u = []
    for g in effect.genes:
        if g.log:
            u.append(math.log(g.null / g.lower) / math.log(g.upper / g.lower))
        else:
            u.append((g.null - g.lower) / (g.upper - g.lower))
    return torch.tensor(u, dtype=torch.float64)


def _lag1(r: np.ndarray) -> float:
    r = r - r.mean()
    denom = float((r * r).sum())
    return float((r[:-1] * r[1:]).sum() / denom) if denom > 0 else 0.0


@dataclass(frozen=True)
class EffectFit:
    effect: str
    params: np.ndarray  # [F, genes]
    train_mse_before: np.ndarray
    train_mse_after: np.ndarray
    test_rmse_before: np.ndarray
    test_rmse_after: np.ndarray
    delta_bic: np.ndarray
    residual_before: list
    residual_after: list


def fit_effect(base: Baseline, effect: Effect, config: ga.GAConfig, seed: int) -> EffectFit:
    """Profile-fit ``effect`` on every fold of ``base`` (module docstring)."""
    folds = base.problem.folds
    n = len(folds)
    train = [base.curve(k, f.grid) for k, f in enumerate(folds)]
    targets = [torch.as_tensor(f.target, dtype=torch.float64) for f in folds]

    def objective(u, fold):
        out = torch.empty(len(u), dtype=torch.float64)
        for k in fold.unique().tolist():
            rows = (fold == k).nonzero()[:, 0]
            pred = effect.apply(train[k], effect.decode(u[rows]))
            out[rows] = ((pred - targets[k]) ** 2).mean(1)
        return out

    keys = [f.key for f in folds]
    search = ga.Search(n, len(effect.genes), config, seed, keys)
    search.u[:, 0] = _unit_null(effect)  # the baseline itself competes
    search.run(objective)
    u, after = search.winners()
    values = effect.decode(u)
    null = effect.null(n)
    before = objective(_unit_null(effect).expand(n, -1), torch.arange(n))
    test_before, test_after, dbic, res_b, res_a = [], [], [], [], []
    for k, f in enumerate(folds):
        d, measured = f.test.deformation_um, f.test.force_mN
        inside = (d >= f.grid[0]) & (d <= f.grid[-1])
        curve = base.curve(k, d)
        pb = effect.apply(curve, null[k : k + 1])[0].numpy()
        pa = effect.apply(curve, values[k : k + 1])[0].numpy()
        test_before.append(float(np.sqrt(np.mean((pb - measured)[inside] ** 2))))
        test_after.append(float(np.sqrt(np.mean((pa - measured)[inside] ** 2))))
        res_b.append((d[inside], (measured - pb)[inside]))
        res_a.append((d[inside], (measured - pa)[inside]))
        train_res = (targets[k] - effect.apply(train[k], null[k : k + 1])[0]).numpy()
        rho = min(max(_lag1(train_res), 0.0), 0.95)
        n_eff = len(f.grid) * (1 - rho) / (1 + rho)
        ratio = float(after[k]) / max(float(before[k]), 1e-300)
        dbic.append(n_eff * math.log(max(ratio, 1e-300)) + len(effect.genes) * math.log(n_eff))
    return EffectFit(
        effect=effect.name,
        params=values.numpy(),
        train_mse_before=before.numpy(),
        train_mse_after=after.numpy(),
        test_rmse_before=np.array(test_before),
        test_rmse_after=np.array(test_after),
        delta_bic=np.array(dbic),
        residual_before=res_b,
        residual_after=res_a,
    )


def signature(residuals, bin_um: float = 50.0) -> float:
    """Structure of held-out residuals across embryos: the mean absolute bin-mean residual
    along deformation (mN); 0 for residuals with no shared shape."""
    d_max = max(d.max() for d, _ in residuals)
    edges = np.arange(0.0, d_max + bin_um, bin_um)
    b = _binned([d for d, _ in residuals], [r for _, r in residuals], edges)
    return float(np.nanmean(np.abs(b.mean)))


def judge(fits: list[EffectFit], folds, effects, thresholds=THRESHOLDS) -> list[dict]:
    """Criteria and verdicts of each effect, ranked by held-out gain (module docstring)."""
    speeds = sorted({f.speed for f in folds})
    rows = []
    for fit in fits:
        per_speed = {}
        for s in speeds:
            idx = [k for k, f in enumerate(folds) if f.speed == s]
            b, a = fit.test_rmse_before[idx].mean(), fit.test_rmse_after[idx].mean()
            sig_b = signature([fit.residual_before[k] for k in idx])
            sig_a = signature([fit.residual_after[k] for k in idx])
            per_speed[f"{s:g}"] = {
                "heldout_rmse_before_mN": float(b),
                "heldout_rmse_after_mN": float(a),
                "reduction_pct": float(100 * (b - a) / b),
                "signature_before_mN": sig_b,
                "signature_after_mN": sig_a,
                "signature_drop_pct": float(100 * (sig_b - sig_a) / sig_b) if sig_b > 0 else 0.0,
            }
        before, after = fit.test_rmse_before.mean(), fit.test_rmse_after.mean()
        bic_wins = int((fit.delta_bic < thresholds["bic_margin"]).sum())
        checks = [
            (
                all(
                    v["reduction_pct"] >= thresholds["min_reduction_pct"]
                    for v in per_speed.values()
                ),
                f"(a) held-out gain below {thresholds['min_reduction_pct']:g} % at some speed",
            ),
            (
                bic_wins > len(folds) / 2,
                f"(b) ΔBIC < {thresholds['bic_margin']:g} in only {bic_wins} of {len(folds)} folds",
            ),
            (
                all(
                    v["signature_drop_pct"] >= thresholds["min_signature_drop_pct"]
                    for v in per_speed.values()
                ),
                f"(c) residual signature fell by less than {thresholds['min_signature_drop_pct']:g} %",
            ),
        ]
        failed = [msg for ok, msg in checks if not ok]
        rows.append(
            {
                "effect": fit.effect,
                "verdict": "accepted" if not failed else "rejected",
                "failed": failed[0] if failed else None,
                "heldout_rmse_before_mN": float(before),
                "heldout_rmse_after_mN": float(after),
                "reduction_pct": float(100 * (before - after) / before),
                "per_speed": per_speed,
                "bic_wins": bic_wins,
                "delta_bic_median": float(np.median(fit.delta_bic)),
                "params": {
                    g.name: float(np.median(fit.params[:, i]))
                    for i, g in enumerate(effects[fit.effect].genes)
                },
                "params_interval": {
                    g.name: [float(np.percentile(fit.params[:, i], q)) for q in (5, 95)]
                    for i, g in enumerate(effects[fit.effect].genes)
                },
            }
        )
    rows.sort(key=lambda r: -r["reduction_pct"])
    passing = [r for r in rows if r["verdict"] == "accepted"]
    if passing:
        top = passing[0]
        margin = thresholds["ambiguity_ratio"] * top["reduction_pct"]
        close = [r for r in passing[1:] if top["reduction_pct"] - r["reduction_pct"] <= margin]
        for r in passing[1:]:
            if all(r is not c for c in close):  # passes, but explains clearly less than the top
                r["verdict"] = "rejected"
                r["failed"] = (
                    f"(d) explains less of the gap than {top['effect']} "
                    f"({r['reduction_pct']:.1f} % against {top['reduction_pct']:.1f} %)"
                )
        for r, other in [(top, c) for c in close[:1]] + [(c, top) for c in close]:
            r["verdict"] = "ambiguous"
            r["confused_with"] = other["effect"]
            r["separating_experiment"] = SEPARATING_EXPERIMENT.get(
                frozenset({r["effect"], other["effect"]}), "a targeted experiment"
            )
    return rows
