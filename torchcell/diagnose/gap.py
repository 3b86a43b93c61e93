"""Which effect causes the gap, and how far it shrinks: refits of the candidate effects.

For every leave-one-out fold the baseline model's prediction (its fitted genes) is
simulated once on a fine time grid. Each effect (:mod:`torchcell.diagnose.effects`; an
output effect transforms that curve, a mechanical one is simulated anew from the fold's
genes) is then refitted on every fold's training target, in one of two ways:

- a *profile* fit (:func:`profile_fit`): its extra genes only, the baseline genes held at
  the fold's fit, by the batched GA, all folds at once; the null individual is in the
  initial population, so the training error never rises. Cheap, but blind to an effect
  the baseline genes have absorbed;
- a *joint* refit (:mod:`torchcell.diagnose.joint`): the baseline genes refitted with it,
  against the baseline refitted alone with the same search.

Either way :func:`assess` judges the result on the fold's left-out embryo.

Criteria, per effect (documented thresholds, :data:`THRESHOLDS`):

(a) held-out gain: mean over folds of the left-out RMSE before and after (before: the
    baseline alone, as fitted or refitted), per speed. A speed *shows* the effect where
    that mean falls by at least ``min_reduction_pct`` and the left-out embryos bear the
    gain out: a one-sided paired sign-flip test of their RMSEs before and after
    (:func:`paired_gain_p`) gives ``p ≤ heldout_alpha``. (Until the validation's seed-2
    stiffening cohort gained 4.2 % where its embryo scatter left room for 3.5 % at most, a
    fixed 5 % was asked instead; the 1 % floor and the test were set before any cohort
    was judged by them.) Then fitting one speed while predicting the other: each fold's
    effect genes are replaced by the median of the folds of the *other* speeds that show
    it (:func:`carried_genes`; the raw transfer below, of every other speed), and for a
    joint refit the fold's baseline genes are refitted under those genes (:func:`torchcell.diagnose.joint.carried_refit`, the
    held-out RMSE read by :func:`with_carried`). Every effect's genes are in units that do
    not depend on the speed (µm of shift, s of lag, Hz and phase at contact), and each
    fold fits a mean over nine embryos, so a real effect carries over; genes that only
    patch one speed's baseline misfit do not (on a null cohort, a joint refit's offset
    gained 25 % held out at one speed and lost 25 % when transferred to it).

    - Every speed shows it: with the carried genes each speed's held-out gain must stay
      at ``min_transfer_pct`` at least. A joint refit refits the baseline genes under
      them; a profile fit holds its baseline genes (the *raw* transfer, which the report
      gives for a joint refit too). (Until the validation's seed-5 cohorts, the raw
      transfer was asked of joint refits as well: there stiffening, the offset and the
      holder compliance lost 7–26 % held out with the other speed's genes on baseline
      genes that had been fitted together with their own, and gained 2–12 % with the
      baseline genes refitted; post hoc, see the README's validation.)
    - Some speeds show it and others not (joint refits only): the others cannot fix its
      genes, and at some strengths they cannot show it at all (a strain-stiffening of
      links the fit there makes soft). Their held-out RMSE under the carried genes, the
      baseline genes refitted, may rise by at most ``max_consistency_loss_pct`` (the
      *consistency refit*), or by more where their left-out embryos do not bear the loss
      out (the paired test of a gain, turned round: ``p > heldout_alpha``, where the test
      can reach it at all; a loss, like a gain, counts only where the embryos agree on
      it; set after the seed-7 stiffening cohort lost 1.4 % at 120 µm/s, before the
      cohorts that checked it); with three or more speeds, each showing speed must also
      keep
      ``min_transfer_pct`` under the other showing speeds' genes; (b), (c) and (e) are then
      asked of the showing speeds' folds.
      (Added after the validation's clear stiffening cohorts, found at 100 µm/s and
      rejected for no gain at 120 µm/s, where the generating genes leave little to
      stiffen: post hoc, see the README's validation.) After a profile fit every speed
      must show the gain;
(b) a comparison that pays for the extra genes: a parametric bootstrap of the likelihood
    ratio. The statistic is ``LR = n ln(MSE_before / MSE_after)`` on the fold's training
    target. Its null distribution comes from replicates of that target made of the
    baseline prediction plus AR(1) noise with the lag-1 autocorrelation and mean square of
    the fold's baseline residual (the residuals are strongly correlated; white noise would
    make any smooth correction look significant), each refitted by a profile fit (all
    replicates of all folds in one batched GA; for a joint refit the baseline genes are
    refitted too, linearised about the refitted baseline, see :func:`assess`; a mechanical
    effect's replicate refits interpolate its curves tabulated at 17 values of its gene,
    :func:`~torchcell.diagnose.effects.tabulate`, where simulating every replicate's every
    candidate would cost some 10⁵ simulations). The fold's
    p-value is
    ``(1 + #{LR_rep ≥ LR}) / (1 + n_rep)``; the effect must reach ``p ≤ alpha`` in a
    majority of folds. The bootstrap needs no χ² calibration, which fails where a null
    sits on a bound (as several do);
(c) residual signature: the held-out residual's structure across embryos (mean absolute
    bin-mean residual along deformation; for an effect at a fixed temporal frequency, the
    residuals' mean amplitude at its fitted frequency, :func:`spectral_signature`) must
    fall by at least ``min_signature_drop_pct``. (The spectral form was added after the
    validation showed bins of 50 µm smearing out a 1.5 Hz disturbance: post hoc, and
    checked on fresh cohorts, see the README.) It is asked at each speed that shows the
    effect, except one whose held-out gain is under ``signature_weak_ratio`` of the largest
    of theirs (:func:`_signature_speeds`): where the effect explains that little, its
    signature cannot fall measurably. (Set in session 25 after the clear stiffening cohorts
    of seed 5 (11.5 / 1.7 %, its signature down 15 % at 120 µm/s) and the seed-27 offset
    beside a ripple (12.0 / 1.6 %, down 1.6 % at 120 µm/s) failed (c) at their weak speed
    alone; before the fresh cohorts that check it, see the README.)
(e) no fitted gene ends at a bound that is the edge of what the effect is (``Gene.edges``):
    its median over the folds the row's genes come from within ``edge_tol`` of its range
    from such a bound. Beyond the disturbance's 0.5 Hz a sine makes under two periods over
    a 4 s curve, a slow trend; beyond its 6 Hz it aliases; beyond the relaxation time's
    bounds the Maxwell arm is a dashpot or a spring, as the baseline's. A fit that ends
    there is pulled by something the effect is not. A bound that only caps how large an
    effect may be (an amplitude's, β's) is flagged (``params_at_bound``) but not judged:
    beyond it the effect is the same, larger. (Set in session 26 after the real data's
    smoothed verdict and the disturbance arms of all four session-25 softening cohorts
    ended at f = 0.5 Hz; before the fresh cohorts that check it, see the README.)

Reported beside (a): the held-out error of the curve's *shape*, each prediction first
scaled by the one factor that fits its left-out embryo best (:func:`_heldout_rmse` with
``scaled``), per speed with its paired p. The embryos' own stiffness dominates the plain
held-out error (the report's gap budget) and hides an effect that changes the curve's
shape (added in session 28). By default no criterion reads it. With
``min_shape_reduction_pct`` set (``None``, off, by default; ``--shape-gain`` of
``experiments/diagnose.py``), a speed shows the effect also where its shape gain reaches
that, borne out by the left-out embryos (paired ``p ≤ heldout_alpha``; :func:`shown_at`);
the carried refits, (b), (c) and (e) then apply to the speeds so shown, unchanged (the
carried and consistency checks read the plain gain, the weak ratio of (c) too). (Proposed
in session 30 at 5 %, a figure chosen after seeing the seed-38 and seed-39 stiffening
cohorts and the seed-39 nulls; built in session 31 and judged there at 5 % on one
re-judged and seven fresh cohorts, on which it changed no verdict: kept off by default.)

Verdict: ``accepted`` for the effect with the largest held-out gain among those where (a),
(b), (c) and (e) hold; ``rejected`` naming the first failed criterion, or (d) when an effect
passes but explains clearly less than the top one. *Speed-specific* (``speed_specific``):
shown at some speeds, passing (b), (c) and (e) there, and refuted at others (a carried loss
over ``max_consistency_loss_pct`` that their left-out embryos bear out, :func:`_refuted_at`).
Such an effect of the setup (``Effect.origin``: the instrument, the pipettes, the
recording), refuted at every speed that does not show it, is ``accepted`` at the showing
speeds (``accepted_at_speeds``): the speeds were recorded in separate sessions (the
thesis's two cohorts of ten), which need not share an instrument's faults. Its held-out
RMSE after and its gain are then those of the effect at those speeds and the before model
at the others (``gain_at_speeds`` names them, whatever the final verdict); ``shared_*``
keep the one model for every speed, and ``shared_failed`` the criterion it fails. An
effect accepted at every speed comes first: where one is, the speed-specific ones are
rejected by (d) (a later round may take one on top of it); among the speed-specific ones
(d) and the ambiguity margin go by their gain. An effect of the embryo cannot differ by
session, so it stays rejected. (Rule set after the real 120 µm/s ripple and one cohort
carrying it at 120 µm/s only were found speed-specific, before the cohorts that checked
it; see the README.) An effect whose gain is within ``ambiguity_ratio`` (relative) of the
top one's makes both ``ambiguous``, each naming the other and the experiment that would
separate them. An accepted or ambiguous effect's ``scope`` says where it acts as far as
the data say (:func:`_scope`): ``"every speed"``, ``"some speeds"`` (the speed-specific
acceptance), or ``"undetermined"`` for an effect of the setup shown at some speeds and
neither shown nor refuted at the others, which one model for every speed and one for the
showing speeds fit alike (the seed-17 one-speed offset cohort; words only, set before the
cohorts that use it; given for ambiguous rows too since session 25, after the seed-26
cohort's ambiguous pair, each shown at 120 µm/s only, was left without one). A rejection by
(a) alone that turns on a failed simulation (a carried prediction that failed on some
embryo, and (a) passed over the others) is flagged, ``rests_on_failed_simulation``
(:func:`rests_on_failed_simulation`; added in session 46 after seed 72's null1), and not
changed. :func:`judge`
is one round; the report re-judges what remains on top of the accepted effect (one accepted at some speeds only acting at those speeds only,
:func:`torchcell.diagnose.effects.at_speeds`; :func:`torchcell.diagnose.report._joint_rounds`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from torchcell import ga
from torchcell.data import median_interval_s, moving_average_gain
from torchcell.diagnose.effects import Curve, Effect, _interp, acts_at, evaluate, tabulate
from torchcell.diagnose.residuals import _binned
from torchcell.loocv import Problem, fitted_params
from torchcell.polish import forward_jacobian

THRESHOLDS = {
    "min_reduction_pct": 1.0,
    "heldout_alpha": 0.05,
    "min_transfer_pct": 0.0,
    "max_consistency_loss_pct": 1.0,
    "alpha": 0.05,
    "min_signature_drop_pct": 20.0,
    "signature_weak_ratio": 0.25,
    "ambiguity_ratio": 0.25,
    "edge_tol": 0.01,
    # None: the shape's held-out gain is reported, not judged (see the module docstring)
    "min_shape_reduction_pct": None,
}


def with_shape_gain(pct: float | None, thresholds=THRESHOLDS) -> dict:
    """``thresholds`` with criterion (a) read on the curve's shape as well, a speed showing
    the effect where its shape gain reaches ``pct`` (%; ``None``: off, the default)."""
    if pct is not None and not (math.isfinite(pct) and pct > 0):
        raise ValueError(f"the shape gain must be a finite percentage > 0, or None; got {pct}")
    return {**thresholds, "min_shape_reduction_pct": pct}


SEPARATING_EXPERIMENT = {
    frozenset({"offset", "sensor_filter"}): "indent at several speeds: a filter's lag in "
    "deformation grows with speed (speed × tau), a touch-point offset does not",
    frozenset({"offset", "periodic_disturbance"}): "repeat an embryo with a shifted start "
    "time: a disturbance moves with the clock, an offset with the contact",
    frozenset({"sensor_filter", "periodic_disturbance"}): "record the load cell unloaded "
    "while the stage moves: a stage or sensor disturbance shows there, a filter does not",
    frozenset({"stiffening", "prestress"}): "indent to several depths: a prestress stiffens "
    "the cell from the first contact, strain-stiffening only once the membrane stretches",
    frozenset({"holder_compliance", "offset"}): "film the holding pipette during the "
    "indentation: a compliant holder moves in proportion to the force, an offset not at all",
    frozenset({"holder_compliance", "sensor_filter"}): "indent at several speeds: a filter's "
    "lag in deformation grows with speed, a holder's give (c_h F) does not",
    frozenset({"holder_compliance", "stiffening"}): "film the holding pipette: its give "
    "softens the curve, while stiffening is in the cell's own strain",
    frozenset({"prestress", "offset"}): "resolve the first 20 µm of contact: a prestress "
    "raises the initial slope, a touch-point offset shifts the curve's start",
    frozenset({"stiffening", "offset"}): "image the touch point from the side to fix the "
    "contact: an offset moves the whole curve along the deformation axis, strain-stiffening "
    "steepens it more the deeper the indentation",
}


@dataclass(frozen=True, eq=False)
class Baseline:
    """The baseline prediction of every fold: ``force_mN [F, T]`` on ``t_s [T]``."""

    problem: Problem
    params: torch.Tensor
    t_s: torch.Tensor
    force_mN: torch.Tensor

    def grid_curves(self, effects=()) -> list[Curve]:
        """Each fold's curve read at its training grid, on the times that a fit of
        ``effects`` reads (:func:`fit_times`; the baseline's own times cover the left-out
        embryos too), and simulated anew, with mechanical effects, only that far."""
        t = fit_times(self, effects)
        sim = functools.partial(simulate_folds, self.problem, until=fit_ends(self.problem, effects))
        return [
            replace(self.curve(k, f.grid), t_s=t, force_mN=self.force_mN[k, : len(t)], simulate=sim)
            for k, f in enumerate(self.problem.folds)
        ]

    def curve(self, k: int, query_d) -> Curve:
        """Fold ``k``'s curve read at ``query_d``; it can be simulated anew with mechanical
        effects (:func:`torchcell.diagnose.effects.evaluate`)."""
        fold = self.problem.folds[k]
        return Curve(
            fold.speed,
            self.t_s,
            self.force_mN[k],
            torch.as_tensor(query_d, dtype=torch.float64),
            genes=None if self.params is None else self.params[k],
            fold=k,
            simulate=functools.partial(simulate_folds, self.problem),
        )


def baseline(problem: Problem, rows) -> Baseline:
    """Simulate each fold's fitted genes (``rows``: results.json's folds) at every step."""
    return predict(problem, fitted_params(problem.folds, rows))


def predict(problem: Problem, params: torch.Tensor) -> Baseline:
    """The :class:`Baseline` of genes ``params [F, 7]``, one row per fold, on a time grid of
    the problem's step that covers every fold's training grid and left-out embryo."""
    dt = problem.dt
    t_end = max(max(f.test.deformation_um[-1], f.grid[-1]) / f.speed for f in problem.folds)
    t = torch.arange(0, math.ceil(t_end / dt) + 1, dtype=torch.float64) * dt
    force = simulate_folds(problem, params, torch.arange(len(problem.folds)), t)
    return Baseline(problem, params, t, force)


def fit_ends(problem, arms) -> torch.Tensor:
    """Per fold the last time ``[F]`` (s) that a refit of ``arms`` reads its model: the end
    of its training grid, and as far beyond as any arm's touch-point shift (a gene ``d0``,
    composed effects included) reads. Each fold's simulations stop there
    (:func:`~torchcell.diagnose.gap.simulate_folds`)."""
    shift = max(
        [max(-g.lower, g.upper) for a in arms if a for g in a.genes if g.name == "d0"] + [0]
    )
    return torch.tensor([(f.grid[-1] + shift) / f.speed for f in problem.folds])


def fit_times(base: Baseline, arms) -> torch.Tensor:
    """The times ``[T]`` the refit simulates: to the last of :func:`fit_ends`, within
    ``base``'s times (which cover the left-out embryos' curves)."""
    t_fit = float(fit_ends(base.problem, arms).max())
    dt = float(base.t_s[1] - base.t_s[0])  # the problem's step
    return base.t_s[base.t_s <= t_fit + dt]


def simulate_folds(
    problem: Problem, params: torch.Tensor, fold: torch.Tensor, t, until=None
) -> torch.Tensor:
    """Force ``[n, T]`` (mN, float64, CPU; NaN after a failure) of genes ``params [n, 7]``
    (or ``[n, 13]`` with mechanical extensions) at the speeds of ``fold [n]``, at increasing
    times ``t [T]`` (s).

    ``until [F]`` (s), if given, is the last time each fold's curve is read: a row is
    simulated one step past the first of ``t`` at or after it (the simulation stops there;
    the step more covers a reader that shifts the curve by up to a step, as a composed
    offset does before the filter or the disturbance reads it), and is NaN beyond, so that
    reading it further cannot pass unseen."""
    t = torch.as_tensor(t, dtype=torch.float64)
    if until is None:
        last = torch.full((len(fold),), len(t) - 1)
    else:
        last = (torch.searchsorted(t, until[fold].to(t)) + 1).clamp(max=len(t) - 1)
    keep = torch.arange(len(t))[None, :] <= last[:, None]  # [n, T]
    d = torch.stack(
        [
            problem.folds[k].speed * torch.where(keep[i], t, t[last[i]])
            for i, k in enumerate(fold.tolist())
        ]
    )
    force = problem.force_mN(params, fold, d).double().cpu()
    return torch.where(keep, force, math.nan)


def fold_targets(folds) -> torch.Tensor:
    """The folds' training targets ``[F, S]`` (mN, float64)."""
    return torch.stack([torch.as_tensor(f.target, dtype=torch.float64) for f in folds])


def grid_curve(curve: Curve) -> torch.Tensor:
    """The force ``[Q]`` (mN) of ``curve`` read at its query points."""
    return _interp(curve.query_t[None, :], curve.t_s, curve.force_mN)[0]


def grid_mse(curves: list[Curve], targets: torch.Tensor) -> torch.Tensor:
    """``[n]`` MSE (mN²) of each curve, read at its query points, against ``targets [n, S]``
    (NaN where the curve is)."""
    at_grid = torch.stack([grid_curve(c) for c in curves])
    return ((at_grid - targets) ** 2).mean(1)


def training_mse(base: Baseline) -> torch.Tensor:
    """``[F]`` training MSE (mN²) of each fold's ``base`` curve on its target."""
    return grid_mse(base.grid_curves(), fold_targets(base.problem.folds))


def _unit_null(effect: Effect) -> torch.Tensor:
    """The unit coordinates ``[g]`` of ``effect``'s null."""
    return effect.encode(effect.null())[0]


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
    test_transfer: np.ndarray  # [F] held-out RMSE with the other speed's median effect genes
    # on the fold's own baseline genes (the raw transfer)
    lr: np.ndarray  # [F] the likelihood-ratio statistic on the training target
    p_value: np.ndarray  # [F] its parametric-bootstrap p-value
    residual_before: list
    residual_after: list
    # [F] held-out RMSE with the effect genes carried from the other speeds that show it
    # and the baseline genes refitted under them (:func:`with_carried`); None where no such
    # refit was made (a profile fit, or no speed shows the effect).
    test_carried: np.ndarray | None = None
    # [F] held-out RMSE of the curve's shape (:func:`_heldout_rmse` with ``scaled``), before
    # and after: reported beside criterion (a), not judged. None in fits made without it.
    test_shape_before: np.ndarray | None = None
    test_shape_after: np.ndarray | None = None


def _profile_fit(
    train, targets, owner, effect: Effect, config, seed: int, keys, start=None, project=None
):
    """Fit ``effect``'s genes to each target ``[T, S]`` on top of the baseline curve
    ``train[owner[t]]``, every target its own GA fold; return the winners' unit genes
    ``[T, g]``, the MSE after ``[T]`` and at the null ``[T]``. The null competes in every
    first population, and so do the unit genes ``start [T, g]`` if given. With
    ``project [F, S, S]`` the misfit of a target of curve ``k`` is measured after the
    projection ``project[k]`` (see :func:`_bootstrap_lr`)."""
    n = len(targets)

    def objective(u, fold):
        out = torch.empty(len(u), dtype=torch.float64)
        if effect.kind == "mechanical":  # all curves of the generation in one simulation
            curves = [train[k] for k in owner[fold].tolist()]
            misfit = evaluate(effect, curves, effect.decode(u)) - targets[fold]
            if project is not None:
                misfit = torch.einsum("nij,nj->ni", project[owner[fold]], misfit)
            return (misfit**2).mean(1)
        for k in owner[fold].unique().tolist():  # one effect evaluation per baseline curve
            rows = (owner[fold] == k).nonzero()[:, 0]
            misfit = effect.apply(train[k], effect.decode(u[rows])) - targets[fold[rows]]
            if project is not None:
                misfit = misfit @ project[k].T
            out[rows] = (misfit**2).mean(1)
        return out

    search = ga.Search(n, len(effect.genes), config, seed, keys)
    search.u[:, 0] = _unit_null(effect)  # the baseline itself competes
    if start is not None:
        search.u[:, 1] = start
    search.run(objective)
    u, after = search.winners()
    before = objective(_unit_null(effect).expand(n, -1), torch.arange(n))
    return u, after, before


def profile_fit(base: Baseline, effect: Effect, config: ga.GAConfig, seed: int):
    """Fit ``effect``'s genes on top of every fold's ``base`` curve, the baseline genes held:
    the effect genes ``[F, g]`` and the training MSE after and at the null ``[F]``."""
    folds = base.problem.folds
    train, targets = base.grid_curves([effect]), fold_targets(folds)
    owner = torch.arange(len(folds))
    u, after, before = _profile_fit(
        train, targets, owner, effect, config, seed, [f.key for f in folds]
    )
    return effect.decode(u), after, before


def _ar1_replicates(residual: np.ndarray, n_rep: int, gen: np.random.Generator) -> np.ndarray:
    """``[n_rep, S]`` AR(1) series with ``residual``'s lag-1 autocorrelation and mean square."""
    phi = min(max(_lag1(residual), 0.0), 0.95)
    sigma = math.sqrt(float(np.mean(residual**2)))
    out = np.empty((n_rep, len(residual)))
    out[:, 0] = gen.normal(0.0, sigma, n_rep)
    innovation = sigma * math.sqrt(1.0 - phi * phi)
    for i in range(1, len(residual)):
        out[:, i] = phi * out[:, i - 1] + gen.normal(0.0, innovation, n_rep)
    return out


def carried_genes(
    effect: Effect, values: torch.Tensor, speeds: list[float], shown: list[float], given=None
) -> torch.Tensor:
    """Per fold, ``values [F, g]`` with the candidate's genes replaced by their median over
    the folds of the speeds in ``shown`` other than the fold's own (fit one speed, predict
    another); a fold keeps its own genes where there is no such speed. A given effect's
    genes, the first ``len(given.genes)``, stay the fold's."""
    out = values.clone()
    speeds_t = torch.tensor(speeds)
    showing = torch.isin(speeds_t, torch.tensor(shown, dtype=speeds_t.dtype))
    for s in speeds_t.unique():
        other = showing & (speeds_t != s)
        if other.any():
            out[speeds_t == s] = effect.median(values[other]).to(values)
    if given is not None:
        out[:, : len(given.genes)] = values[:, : len(given.genes)]
    return out


def receiving_speeds(speeds, shown: list[float]) -> list[float]:
    """The speeds that :func:`carried_genes` carries genes to: those with another speed in
    ``shown``."""
    return [s for s in sorted(set(speeds)) if any(x != s for x in shown)]


def fit_effect(
    base: Baseline, effect: Effect, config: ga.GAConfig, seed: int, n_rep: int = 39
) -> EffectFit:
    """Profile-fit ``effect`` on every fold of ``base`` and judge it (:func:`assess`)."""
    values, after, before = profile_fit(base, effect, config, seed)
    return assess(base, base, effect, values, before, after, config, seed, n_rep)


def baseline_jacobian(
    base: Baseline, h: float = 1e-3, effect: Effect | None = None, values=None
) -> torch.Tensor:
    """``[F, S, 7]`` derivative of each fold's curve at its training grid with respect to
    its baseline genes in the GA's unit coordinates, by forward differences (a step ``h``,
    backwards at the upper bound): 7 simulations per fold, one batch. With ``effect`` (its
    genes ``values [F, g]``) the curve is the one the effect makes of the simulation."""
    problem = base.problem
    folds = problem.folds

    def read(curves, fold):
        if effect is None:
            return torch.stack([grid_curve(c) for c in curves])
        return evaluate(effect, curves, values[fold])

    train, ends = base.grid_curves([effect]), fit_ends(problem, [effect])

    def curves(u, fold):  # [n, S]: the curves of unit genes u [n, 7] of the folds fold [n]
        params = problem.params(u)
        force = simulate_folds(problem, params, fold, train[0].t_s, ends)
        made = [
            replace(train[k], force_mN=force[i], genes=params[i])
            for i, k in enumerate(fold.tolist())
        ]
        return read(made, fold)

    u = ga.encode(base.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    at = read(train, torch.arange(len(folds)))  # [F, S]
    return forward_jacobian(curves, u, torch.arange(len(folds)), at, h)


def _complement(jacobian: torch.Tensor, rtol: float = 1e-8) -> torch.Tensor:
    """``[F, S, S]`` orthogonal projectors onto the complement of each Jacobian's columns
    (directions the baseline genes cannot follow, to first order)."""
    out = []
    for j in jacobian:
        q, s, _ = torch.linalg.svd(j, full_matrices=False)
        q = q[:, s > rtol * s.max().clamp_min(1e-300)]
        out.append(torch.eye(j.shape[0], dtype=j.dtype) - q @ q.T)
    return torch.stack(out)


def _bootstrap_lr(
    before: Baseline,
    effect: Effect,
    config,
    seed: int,
    n_rep: int,
    jacobian=None,
    given: Effect | None = None,
    values_before: torch.Tensor | None = None,
) -> np.ndarray:
    """``[F, n_rep]`` likelihood ratios of ``effect`` profile-fitted to replicates made of
    each fold's ``before`` prediction plus AR(1) noise like its misfit (module docstring).

    With the baseline's ``jacobian [F, S, 7]`` (:func:`baseline_jacobian`; for joint
    refits) the baseline genes are refitted to each replicate too, to first order: both
    fits are measured in the complement of the Jacobian's columns, where the baseline
    genes cannot follow, so the effect gets no credit for what they would fit anyway.

    With an effect already accepted (``given``; ``effect`` is then ``given`` composed with
    the candidate, and ``values_before [F, g]`` its genes with the candidate at its null),
    the replicates are made about that model, and each is fitted twice, with ``given``
    alone and with ``effect``, each started from the fitted genes."""
    folds = before.problem.folds
    n = len(folds)
    train, targets = before.grid_curves([effect]), fold_targets(folds)
    if effect.kind == "mechanical":  # thousands of refits: interpolate a table of curves
        train = tabulate(effect, train)
    null = effect.null(n) if values_before is None else values_before
    null_pred = torch.stack([effect.apply(train[k], null[k : k + 1])[0] for k in range(n)])
    gen = np.random.default_rng(seed)
    residual = (targets - null_pred).numpy()
    noise = np.concatenate([_ar1_replicates(r, n_rep, gen) for r in residual])
    replicates = null_pred.repeat_interleave(n_rep, 0) + torch.from_numpy(noise)
    owner = torch.arange(n).repeat_interleave(n_rep)
    keys = [f.key * 100 + j + 1 for f in folds for j in range(n_rep)]
    project = None if jacobian is None else _complement(jacobian)
    fit = dict(config=config, seed=seed, keys=keys, project=project)
    if given is None:
        _, after, null_mse = _profile_fit(train, replicates, owner, effect, **fit)
    else:  # the model without the candidate is refitted to each replicate first
        g = len(given.genes)
        start = effect.encode(null).clamp(0, 1)[owner]
        u_given, null_mse, _ = _profile_fit(
            train, replicates, owner, given, start=start[:, :g], **fit
        )
        start = torch.cat([u_given, start[:, g:]], 1)  # then with it, from that fit
        _, after, _ = _profile_fit(train, replicates, owner, effect, start=start, **fit)
    lr = targets.shape[1] * torch.log(null_mse.clamp_min(1e-300) / after.clamp_min(1e-300))
    return lr.reshape(n, n_rep).numpy()


def assess(
    before: Baseline,
    after: Baseline,
    effect: Effect,
    values: torch.Tensor,
    mse_before: torch.Tensor,
    mse_after: torch.Tensor,
    config: ga.GAConfig,
    seed: int,
    n_rep: int = 39,
    jacobian: torch.Tensor | None = None,
    given: Effect | None = None,
    values_before: torch.Tensor | None = None,
) -> EffectFit:
    """The evidence for ``effect`` on each fold: the model without it is ``before`` (its
    training MSE ``mse_before [F]``), with it ``after``'s genes plus the effect genes
    ``values [F, g]`` (``mse_after [F]``). A profile fit has ``after`` = ``before``; a
    joint refit (:mod:`torchcell.diagnose.joint`) its own baseline genes.

    The likelihood ratio's null distribution is bootstrapped about ``before``, with the
    effect genes profile-fitted to each replicate (module docstring). For a joint refit
    pass ``jacobian`` (:func:`baseline_jacobian` of ``before``): the replicates then refit
    the baseline genes too, linearised (:func:`_bootstrap_lr`), where a full refit per
    replicate would cost a baseline fit each. Without it the null distribution ignores
    what the refitted baseline genes absorb, and the test is too lenient.

    After an effect is accepted, ``given`` is that effect, ``effect`` the composition of it
    and the candidate (:func:`torchcell.diagnose.effects.compose`), ``before`` the refit
    with ``given`` alone and ``values_before [F, g]`` its genes in ``effect``'s layout
    (``given``'s fitted genes, the candidate's at its null)."""
    folds = before.problem.folds
    n_pts = len(folds[0].grid)
    lr = (n_pts * torch.log(mse_before.clamp_min(1e-300) / mse_after.clamp_min(1e-300))).numpy()
    lr_rep = _bootstrap_lr(before, effect, config, seed, n_rep, jacobian, given, values_before)
    p_value = (1 + (lr_rep >= lr[:, None]).sum(1)) / (1 + n_rep)
    null = effect.null(len(folds)) if values_before is None else values_before
    speeds = [f.speed for f in folds]
    transferred = carried_genes(effect, values, speeds, sorted(set(speeds)), given)
    pairs = [(before, null), (after, values), (after, transferred)]
    test_before, test_after, test_transfer, res_b, res_a = [], [], [], [], []
    shape_before, shape_after = [], []
    for f, (pb, pa, pt) in zip(folds, _heldout_predictions(effect, pairs), strict=True):
        d, measured = f.test.deformation_um, f.test.force_mN
        inside = (d >= f.grid[0]) & (d <= f.grid[-1])
        test_before.append(_heldout_rmse(f, pb))
        test_after.append(_heldout_rmse(f, pa))
        shape_before.append(_heldout_rmse(f, pb, scaled=True))
        shape_after.append(_heldout_rmse(f, pa, scaled=True))
        test_transfer.append(_heldout_rmse(f, pt))
        res_b.append((d[inside], (measured - pb)[inside]))
        res_a.append((d[inside], (measured - pa)[inside]))
    return EffectFit(
        effect=effect.name,
        params=values.numpy(),
        train_mse_before=mse_before.numpy(),
        train_mse_after=mse_after.numpy(),
        test_rmse_before=np.array(test_before),
        test_rmse_after=np.array(test_after),
        test_transfer=np.array(test_transfer),
        lr=lr,
        p_value=p_value,
        residual_before=res_b,
        residual_after=res_a,
        test_shape_before=np.array(shape_before),
        test_shape_after=np.array(shape_after),
    )


def _heldout_predictions(effect, pairs) -> list:
    """Per fold, the force (mN) at its left-out embryo's deformations of each of ``pairs``
    (a :class:`Baseline` and the effect genes ``[F, g]`` that go with it), as a tuple in
    their order. A mechanical effect's curves are simulated in one batch on the fine time
    grid (then read at each embryo's samples: linear between steps, as the simulator
    reads them)."""
    folds = pairs[0][0].problem.folds
    if effect.kind != "mechanical":
        return [
            tuple(
                effect.apply(base.curve(k, f.test.deformation_um), genes[k : k + 1]).numpy()[0]
                for base, genes in pairs
            )
            for k, f in enumerate(folds)
        ]
    fine = [b.curve(k, b.t_s * f.speed) for k, f in enumerate(folds) for b, _ in pairs]
    rows = torch.stack([genes[k] for k in range(len(folds)) for _, genes in pairs])
    force = evaluate(effect, fine, rows.to(torch.float64)).numpy()
    n = len(pairs)
    return [
        tuple(
            np.interp(f.test.deformation_um, fine[n * k + j].query_d.numpy(), force[n * k + j])
            for j in range(n)
        )
        for k, f in enumerate(folds)
    ]


def _heldout_rmse(fold, predicted: np.ndarray, scaled: bool = False) -> float:
    """RMSE (mN) of ``predicted`` at the left-out embryo of ``fold``, inside its grid.

    With ``scaled``, of the shape only: the prediction is first multiplied by the one
    factor that fits the embryo best (least squares), so that the embryo's own stiffness,
    which no model of the training mean can know, is set aside. The embryos' scatter
    dominates the plain held-out error (the report's gap budget); what an effect changes
    in the curve's shape stays in this one."""
    d, measured = fold.test.deformation_um, fold.test.force_mN
    inside = (d >= fold.grid[0]) & (d <= fold.grid[-1])
    p, y = predicted[inside], measured[inside]
    if scaled:
        norm = float(p @ p)
        p = p * (float(p @ y) / norm if norm > 0 else 1.0)
    return float(np.sqrt(np.mean((p - y) ** 2)))


def paired_gain_p(before, after, exact_up_to: int = 16, draws: int = 2**16) -> float:
    """One-sided p-value of the mean per-embryo fall ``before − after`` (``[n]`` held-out
    RMSEs of the same left-out embryos) under the hypothesis that the effect does not
    improve the prediction of a new embryo, so that each fall is as likely to have the
    other sign: the share of the ``2ⁿ`` sign flips whose mean is at least the one seen
    (exact up to ``exact_up_to`` embryos, else ``draws`` seeded random flips,
    ``(1 + hits) / (1 + draws)``). The smallest p of ``n`` embryos is ``2⁻ⁿ``: four left-out
    embryos can never reach 0.05. NaN where any RMSE is."""
    if exact_up_to > 24:  # 2ⁿ flips × n: a memory of gigabytes beyond
        raise ValueError(f"paired_gain_p: exact_up_to must be ≤ 24; got {exact_up_to}")
    fall = np.asarray(before, dtype=float) - np.asarray(after, dtype=float)
    if fall.ndim != 1 or len(fall) == 0:
        raise ValueError(f"paired_gain_p: expected [n] RMSEs, n ≥ 1; got shape {fall.shape}")
    if not np.isfinite(fall).all():
        return float("nan")
    n, seen = len(fall), fall.mean()
    tol = 1e-12 * max(float(np.abs(fall).max()), 1e-300)  # a flip equal to the seen mean counts
    if n <= exact_up_to:
        signs = 1.0 - 2.0 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1)
        return float(((signs @ fall) / n >= seen - tol).mean())
    signs = np.random.default_rng(0).choice([-1.0, 1.0], size=(draws, n))
    return float((1 + ((signs @ fall) / n >= seen - tol).sum()) / (1 + draws))


def _gain(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """The gain (%) of the mean of ``after`` over that of ``before`` (RMSE per fold) and its
    paired sign-flip p-value (:func:`paired_gain_p`)."""
    return float(100 * (before.mean() - after.mean()) / before.mean()), paired_gain_p(before, after)


def _speed_gain(fit: EffectFit, idx: list[int]) -> tuple[float, float]:
    """The held-out gain (%) of the folds ``idx`` and its paired p (:func:`_gain`)."""
    return _gain(fit.test_rmse_before[idx], fit.test_rmse_after[idx])


def shown_at(fit: EffectFit, folds, thresholds=THRESHOLDS) -> list[float]:
    """The speeds whose left-out embryos ``fit``'s effect improves by criterion (a): a gain
    of the mean held-out RMSE over their folds of ``min_reduction_pct`` at least, that
    the embryos bear out (paired sign-flip ``p ≤ heldout_alpha``), or, where
    ``min_shape_reduction_pct`` is set, such a gain of the shape's (:func:`shape_shows`)."""
    out = []
    for s in sorted({f.speed for f in folds}):
        idx = [k for k, f in enumerate(folds) if f.speed == s]
        if _borne_out(*_speed_gain(fit, idx), "min_reduction_pct", thresholds) or shape_shows(
            fit, idx, thresholds
        ):
            out.append(s)
    return out


def _borne_out(gain: float, p: float, need: str, thresholds) -> bool:
    """A gain (%) of at least ``thresholds[need]`` whose paired p is ``≤ heldout_alpha``."""
    return gain >= thresholds[need] and p <= thresholds["heldout_alpha"]


def shape_shows(fit: EffectFit, idx: list[int], thresholds=THRESHOLDS) -> bool:
    """Whether the folds ``idx`` (one speed's) show ``fit``'s effect by the shape's
    held-out gain: at least ``min_shape_reduction_pct``, with the shape's paired
    ``p ≤ heldout_alpha``. Never where that threshold is ``None`` (the default) or the fit
    has no shape errors."""
    if thresholds.get("min_shape_reduction_pct") is None or fit.test_shape_before is None:
        return False
    gain = _gain(fit.test_shape_before[idx], fit.test_shape_after[idx])
    return _borne_out(*gain, "min_shape_reduction_pct", thresholds)


def with_carried(fit: EffectFit, effect: Effect, refit: Baseline, held: torch.Tensor):
    """``fit`` with the held-out RMSE on every fold of ``refit``, the baseline genes refitted
    with ``effect``'s genes held at ``held [F, g]`` (:func:`carried_genes`;
    :func:`torchcell.diagnose.joint.carried_refit`), as ``test_carried``. :func:`judge`
    reads it at the speeds the genes were carried to (:func:`receiving_speeds`)."""
    predicted = _heldout_predictions(effect, [(refit, held)])
    rmse = [_heldout_rmse(f, p) for f, (p,) in zip(refit.problem.folds, predicted, strict=True)]
    return replace(fit, test_carried=np.array(rmse))


def signature(residuals, bin_um: float = 50.0) -> float:
    """Structure of held-out residuals across embryos: the mean absolute bin-mean residual
    along deformation (mN); 0 for residuals with no shared shape."""
    d_max = max(d.max() for d, _ in residuals)
    edges = np.arange(0.0, d_max + bin_um, bin_um)
    b = _binned([d for d, _ in residuals], [r for _, r in residuals], edges)
    return float(np.nanmean(np.abs(b.mean)))


def spectral_signature(residuals, freq: float, speed: float) -> float:
    """The held-out residuals' amplitude (mN) at the temporal frequency ``freq`` (Hz), mean
    over embryos: where a disturbance at that frequency shows. (Bin means along deformation,
    :func:`signature`, smear it out: at 100 µm/s a 50 µm bin spans 0.75 periods of 1.5 Hz.)"""
    amps = []
    for d, r in residuals:
        t, r = np.asarray(d) / speed, np.asarray(r) - np.mean(r)
        amps.append(2.0 * abs(np.sum(r * np.exp(-2j * np.pi * freq * t))) / len(r))
    return float(np.mean(amps))


def _signatures(fit: EffectFit, effect: Effect, idx: list[int], speed: float):
    """Criterion (c)'s signature of ``fit``'s held-out residuals before and after, on the
    folds ``idx`` of one speed, as ``effect`` declares it."""
    before = [fit.residual_before[k] for k in idx]
    after = [fit.residual_after[k] for k in idx]
    if effect.signature == "spectral":
        column = [g.name for g in effect.genes].index("f")
        freq = float(np.median(fit.params[idx, column]))
        return spectral_signature(before, freq, speed), spectral_signature(after, freq, speed)
    return signature(before), signature(after)


def _unsmoothed_amplitude(fit: EffectFit, genes, folds, at) -> float | None:
    """The median over the folds ``at`` (those whose genes the row reports) of a
    disturbance's amplitude before the pre-processing's moving average: the fit compares
    the model's ripple with the smoothed data, so its ``A`` is the amplitude as smoothed
    (:func:`torchcell.data.moving_average_gain`). Folds whose frequency the average all
    but removes (gain under 0.1) are left out; ``None`` if that is every fold."""
    names = [g.name for g in genes]
    interval = median_interval_s([f.test for f in folds])
    window = folds[0].smooth_window
    amp, freq = fit.params[at, names.index("A")], fit.params[at, names.index("f")]
    gains = np.abs([moving_average_gain(float(f), interval, window) for f in freq])
    keep = gains >= 0.1
    return float(np.median(amp[keep] / gains[keep])) if keep.any() else None


def _refuted_at(per_speed: dict, thresholds) -> list[float]:
    """The speeds that do not show an effect and lose under the genes carried from those
    that do, their baseline genes refitted: more than the consistency limit, a loss their
    left-out embryos bear out, or any such loss where they are too few for the test to
    reach ``heldout_alpha`` (criterion (a)'s refutation, :func:`_criterion_a`)."""
    loss, alpha = thresholds["max_consistency_loss_pct"], thresholds["heldout_alpha"]
    return [
        float(s)
        for s, v in per_speed.items()
        if not v["shows_effect"]
        and "carried_reduction_pct" in v
        and v["carried_reduction_pct"] < -loss
        and (v["carried_loss_p_value"] <= alpha or 2.0 ** -len(v["embryos"]) > alpha)
    ]


def _after_where_shown(fit: EffectFit, folds, shown) -> float:
    """The mean held-out RMSE over every fold with the effect taken at the speeds in
    ``shown`` only (the others keep their before prediction)."""
    there = np.array([f.speed in shown for f in folds])
    return float(np.where(there, fit.test_rmse_after, fit.test_rmse_before).mean())


def _criterion_a(per_speed: dict, refitted: bool, thresholds) -> tuple[bool, str]:
    """Criterion (a)'s check ``(passed, why not)`` (module docstring); ``refitted``: the
    baseline genes were refitted under the carried genes (a joint refit,
    :func:`with_carried`), whose gains ``per_speed`` then gives as
    ``carried_reduction_pct`` at the speeds they were carried to."""
    need = thresholds["min_reduction_pct"]
    if not all(math.isfinite(v["reduction_pct"]) for v in per_speed.values()):
        return False, "(a) the held-out prediction failed at some speed"
    shows = [v["shows_effect"] for v in per_speed.values()]
    if not any(shows) or (not all(shows) and not refitted):
        shape = thresholds.get("min_shape_reduction_pct")
        return False, (
            f"(a) at some speed no held-out gain of {need:g} % "
            + ("" if shape is None else f"(nor of {shape:g} % of the shape) ")
            + f"that its left-out embryos bear out (paired sign-flip p ≤ "
            f"{thresholds['heldout_alpha']:g})"
        )
    floor = thresholds["min_transfer_pct"]
    if not refitted:  # a profile fit that every speed shows: the raw transfer
        return _reach_floor(
            list(per_speed.items()),
            "transfer",
            floor,
            "(a) with the other speed's effect genes the prediction failed at some speed",
            f"(a) with the other speed's effect genes the held-out gain falls below {floor:g} % "
            "at some speed",
        )
    # The baseline genes refitted under the carried genes, at every speed they went to: a
    # speed that does not show the effect may lose a little, or more where its embryos do
    # not bear the loss out; one that shows it may lose nothing.
    loss, alpha = thresholds["max_consistency_loss_pct"], thresholds["heldout_alpha"]
    carried = [(s, v) for s, v in per_speed.items() if "carried_reduction_pct" in v]
    borne_out = [
        (s, v)
        for s, v in carried
        if not v["shows_effect"]
        and not (v["carried_loss_p_value"] > alpha and 2.0 ** -len(v["embryos"]) <= alpha)
    ]  # (NaN where a prediction failed: kept, and named as failed; too few embryos for the
    # test to reach alpha: every loss over the limit refutes)
    checks = [
        (
            borne_out,
            -loss,
            "(a) shown at some speeds only, and at another the prediction with their effect "
            "genes failed",
            f"(a) shown at some speeds only, and at another the held-out RMSE rises by more "
            f"than {loss:g} % with their effect genes, its baseline genes refitted, a loss its "
            f"embryos bear out (paired sign-flip p ≤ {alpha:g})",
        ),
        (
            [(s, v) for s, v in carried if v["shows_effect"]],
            floor,
            "(a) with another showing speed's effect genes the prediction failed at some speed",
            "(a) with another showing speed's effect genes, its baseline genes refitted under "
            f"them, the held-out gain falls below {floor:g} % at some speed",
        ),
    ]
    for rows, at_least, failed, fell in checks:
        passed, why = _reach_floor(rows, "carried", at_least, failed, fell)
        if not passed:
            return passed, why
    return True, ""


def _signature_speeds(per_speed: dict, partial: bool, thresholds) -> list[str]:
    """The speeds criterion (c) is asked at: those that show the effect (every speed where
    it is not shown at some speeds only), less those whose held-out gain is under
    ``signature_weak_ratio`` of the largest among them. There the effect's own share of the
    residual is too small for its signature to fall measurably (the clear stiffening's
    1.7 % at 120 µm/s beside 11.5 % at 100): their signature is reported, not judged."""
    showing = {s: v for s, v in per_speed.items() if v["shows_effect"] or not partial}
    gains = [v["reduction_pct"] for v in showing.values()]
    top = max((g for g in gains if math.isfinite(g)), default=0.0)
    if not top > 0:  # nowhere a gain (a failed (a)): every showing speed is asked
        return list(showing)
    weak = thresholds["signature_weak_ratio"]
    return [s for s, v in showing.items() if v["reduction_pct"] >= weak * top]


def _criterion_c(per_speed: dict, asked: list[str], thresholds) -> tuple[bool, str]:
    """Criterion (c)'s check ``(passed, why not)``: the signature falls by
    ``min_signature_drop_pct`` at every speed of ``asked``, the failure naming those
    where it does not."""
    need = thresholds["min_signature_drop_pct"]
    short = [s for s in asked if not per_speed[s]["signature_drop_pct"] >= need]
    where = ", ".join(f"{s} µm/s" for s in short)
    return not short, f"(c) residual signature fell by less than {need:g} % at {where}"


def _acting(gene, folds, at: list[int]) -> list[int]:
    """The folds of ``at`` whose speed ``gene`` acts at (a given effect's, accepted at some
    speeds only, :func:`torchcell.diagnose.effects.at_speeds`, is idle at the others); all
    the folds it acts at where none of ``at`` is one (the candidate beside it shown at other
    speeds only)."""
    if gene.speeds is None:
        return at
    acts = [k for k, f in enumerate(folds) if acts_at(f.speed, gene.speeds)]
    return [k for k in at if k in acts] or acts


def _at_bound(genes, medians, tol: float) -> dict[str, str]:
    """``{name: "lower" | "upper"}`` of the genes whose median lies within ``tol`` of their
    range (unit coordinates) from a bound that is not their null: there the bound, not the
    data, holds the fitted value (the real data's disturbance, f at 0.5 Hz)."""
    out = {}
    for g, m in zip(genes, medians, strict=True):
        if g.circular:
            continue
        u = float(g.encode(torch.tensor([m], dtype=torch.float64))[0])
        for side, edge, value in (("lower", 0.0, g.lower), ("upper", 1.0, g.upper)):
            if abs(u - edge) <= tol and g.null != value:
                out[g.name] = side
    return out


def _criterion_e(genes, at_bound: dict[str, str]) -> tuple[bool, str]:
    """``(passed, why not)`` of criterion (e): no gene ends at a bound that is the edge of
    what the effect is (``Gene.edges``), beyond which it would be another thing."""
    for g in genes:
        beyond = dict(g.edges).get(at_bound.get(g.name))
        if beyond:
            side = at_bound[g.name]
            value = g.lower if side == "lower" else g.upper
            return False, f"(e) {g.name} ended at its {side} bound, {value:g} {g.unit}: {beyond}"
    return True, ""


def _reach_floor(rows, kind: str, floor: float, failed: str, fell: str) -> tuple[bool, str]:
    """``(passed, why not)`` of the held-out gains (%) with carried effect genes at the
    speeds of ``rows`` (``(speed, per-speed entry)`` pairs; ``kind`` names the entry's
    gain, ``"transfer"`` or ``"carried"``), each of which must reach ``floor``:
    ``failed`` where a prediction failed (NaN), with the embryos it failed on, ``fell``
    where a gain falls short."""
    lost = [(s, v) for s, v in rows if not math.isfinite(v[f"{kind}_reduction_pct"])]
    if lost:
        where = "; ".join(_failed_embryos(s, v, kind) for s, v in lost)
        return False, (
            f"{failed} (a simulation failed {where}: it collapsed, exploded or went non-finite)"
        )
    return all(v[f"{kind}_reduction_pct"] >= floor for _, v in rows), fell


def rests_on_failed_simulation(row: dict, thresholds=THRESHOLDS) -> bool:
    """Whether a judged ``row``'s rejection rests on a failed simulation: it fails
    criterion (a) alone, and (a) passes over the left-out embryos whose predictions with
    carried effect genes (or, after a profile fit, transferred ones) simulated. There the
    rule counts a candidate that cannot simulate an embryo as refuted by it (seed 72's
    null1, session 45: prestress shown at 120 µm/s and passing (b) and (c), its carried
    cell folding under the point load on one embryo of ten at 100 µm/s), so its verdict
    turns on that embryo alone; reported beside the verdict, which it does not change.
    Rows of reports from before ``failed_criteria`` was kept: False."""
    if row.get("failed_criteria") != ["a"]:
        return False
    # Carried figures exist only where a joint refit's genes went to another speed: as
    # judge's ``refitted`` wherever (a) can fail on a carried or transferred prediction.
    refitted = any("carried_reduction_pct" in v for v in row["per_speed"].values())
    held = {s: _without_failed(v) for s, v in row["per_speed"].items()}
    return _criterion_a(held, refitted, thresholds)[0]


def _without_failed(entry: dict) -> dict:
    """A per-speed entry of :func:`judge` cut to the left-out embryos whose carried and
    transferred predictions all simulated: ``embryos`` and every per-embryo list, and the
    carried and transferred gains (with the carried loss's paired p) taken over them; the
    held-out gain and its p, which decided where the effect is shown, as judged. The entry
    itself where every simulation held, or none did."""
    kinds = [k for k in ("carried", "transfer") if f"{k}_rmse_after_per_embryo_mN" in entry]
    after = {k: np.asarray(entry[f"{k}_rmse_after_per_embryo_mN"], dtype=float) for k in kinds}
    keep = np.logical_and.reduce([np.isfinite(a) for a in after.values()])
    if keep.all() or not keep.any():
        return entry
    out = {
        key: [x for x, k in zip(value, keep, strict=True) if k]
        if key == "embryos" or key.endswith("_per_embryo_mN")
        else value
        for key, value in entry.items()
    }
    before = np.asarray(entry["heldout_rmse_before_per_embryo_mN"])[keep]
    held = {k: a[keep] for k, a in after.items()}
    for kind, a in held.items():
        out[f"{kind}_rmse_after_mN"] = float(a.mean())
        out[f"{kind}_reduction_pct"] = float(100 * (before.mean() - a.mean()) / before.mean())
    if "carried" in held:
        out["carried_loss_p_value"] = paired_gain_p(held["carried"], before)
    return out


def _failed_embryos(speed: str, entry: dict, kind: str) -> str:
    """Where a ``kind`` prediction failed at one speed: ``"at 100 µm/s on embryos 3, 7 of
    10"``."""
    per_embryo = entry[f"{kind}_rmse_after_per_embryo_mN"]
    lost = [e for e, r in zip(entry["embryos"], per_embryo, strict=True) if not math.isfinite(r)]
    if not lost:  # (the mean is NaN, but no embryo's: none to name)
        return f"at {speed} µm/s"
    noun = "embryo" if len(lost) == 1 else "embryos"
    return f"at {speed} µm/s on {noun} {', '.join(map(str, lost))} of {len(per_embryo)}"


def judge(fits: list[EffectFit], folds, effects, thresholds=THRESHOLDS) -> list[dict]:
    """Criteria and verdicts of each effect, ranked by held-out gain (module docstring).
    A fit's ``test_carried`` must have been made for the speeds that show it under these
    ``thresholds`` (:func:`torchcell.diagnose.report._carried` is given the same)."""
    speeds = sorted({f.speed for f in folds})
    rows = []
    for fit in fits:
        shown = shown_at(fit, folds, thresholds)
        refitted = bool(shown) and fit.test_carried is not None
        receiving = receiving_speeds(speeds, shown) if refitted else []
        # Shown at some speeds only, and refitted at the others: (b), (c) and the fitted
        # genes on the showing speeds' folds (the others cannot fix its genes); else all.
        partial = refitted and len(shown) < len(speeds)
        per_speed = {}
        for s in speeds:
            idx = [k for k, f in enumerate(folds) if f.speed == s]
            b, a = fit.test_rmse_before[idx].mean(), fit.test_rmse_after[idx].mean()
            gain, p = _speed_gain(fit, idx)
            sig_b, sig_a = _signatures(fit, effects[fit.effect], idx, s)
            per_speed[f"{s:g}"] = {
                "heldout_rmse_before_mN": float(b),
                "heldout_rmse_after_mN": float(a),
                "reduction_pct": gain,
                "heldout_p_value": p,
                "embryos": [int(folds[k].left_out) for k in idx],
                "heldout_rmse_before_per_embryo_mN": fit.test_rmse_before[idx].tolist(),
                "heldout_rmse_after_per_embryo_mN": fit.test_rmse_after[idx].tolist(),
                "shows_effect": s in shown,
                "transfer_rmse_after_mN": float(fit.test_transfer[idx].mean()),
                "transfer_rmse_after_per_embryo_mN": fit.test_transfer[idx].tolist(),
                "transfer_reduction_pct": float(100 * (b - fit.test_transfer[idx].mean()) / b),
                "signature_before_mN": sig_b,
                "signature_after_mN": sig_a,
                "signature_drop_pct": float(100 * (sig_b - sig_a) / sig_b) if sig_b > 0 else 0.0,
            }
            if fit.test_shape_before is not None:  # judged where the threshold is set
                sb, sa = fit.test_shape_before[idx], fit.test_shape_after[idx]
                shape_gain, shape_p = _gain(sb, sa)
                per_speed[f"{s:g}"].update(
                    shape_rmse_before_mN=float(sb.mean()),
                    shape_rmse_after_mN=float(sa.mean()),
                    shape_reduction_pct=shape_gain,
                    shape_p_value=shape_p,
                    shape_rmse_before_per_embryo_mN=sb.tolist(),
                    shape_rmse_after_per_embryo_mN=sa.tolist(),
                    # shown by the shape's gain where the plain one does not show it
                    shown_by_shape=s in shown
                    and not _borne_out(gain, p, "min_reduction_pct", thresholds),
                )
            if s in receiving:
                c = fit.test_carried[idx]
                per_speed[f"{s:g}"]["carried_rmse_after_mN"] = float(c.mean())
                per_speed[f"{s:g}"]["carried_rmse_after_per_embryo_mN"] = c.tolist()
                per_speed[f"{s:g}"]["carried_reduction_pct"] = float(100 * (b - c.mean()) / b)
                # One-sided: the embryos bear out a loss under the carried genes.
                loss_p = paired_gain_p(c, fit.test_rmse_before[idx])
                per_speed[f"{s:g}"]["carried_loss_p_value"] = loss_p
        before, after = fit.test_rmse_before.mean(), fit.test_rmse_after.mean()
        genes = effects[fit.effect].genes
        asked = _signature_speeds(per_speed, partial, thresholds)
        for s, v in per_speed.items():
            v["signature_asked"] = s in asked
        at = [k for k, f in enumerate(folds) if f.speed in shown or not partial]
        summaries = [
            g.summary(torch.from_numpy(fit.params[_acting(g, folds, at), i]))
            for i, g in enumerate(genes)
        ]
        at_bound = _at_bound(genes, [s[0] for s in summaries], thresholds["edge_tol"])
        lr_wins = int((fit.p_value[at] <= thresholds["alpha"]).sum())
        checks = [
            _criterion_a(per_speed, refitted, thresholds),
            (
                lr_wins > len(at) / 2,
                f"(b) bootstrap p ≤ {thresholds['alpha']:g} in only {lr_wins} of "
                f"{len(at)} folds"
                + ("" if len(at) == len(folds) else " of the speeds that show it"),
            ),
            _criterion_c(per_speed, asked, thresholds),
            _criterion_e(genes, at_bound),
        ]
        failed = [msg for ok, msg in checks if not ok]
        failed_criteria = [c for c, (ok, _) in zip("abce", checks, strict=True) if not ok]
        refuted = _refuted_at(per_speed, thresholds)
        specific = bool(shown) and bool(refuted) and all(ok for ok, _ in checks[1:])
        # Accepted at the showing speeds only: an effect of the setup, which may differ
        # between the sessions that recorded the speeds, refuted at every other speed.
        at_speeds = (
            specific
            and effects[fit.effect].origin == "setup"
            and set(shown) | set(refuted) == set(speeds)
        )
        shared_after = float(after)
        where_shown = _after_where_shown(fit, folds, shown) if specific else None
        if at_speeds:
            after = where_shown
        rows.append(
            {
                "effect": fit.effect,
                "origin": effects[fit.effect].origin,
                "kind": effects[fit.effect].kind,
                "verdict": "accepted" if not failed or at_speeds else "rejected",
                "failed": failed[0] if failed and not at_speeds else None,
                # the speeds its held-out gain below is taken at (a speed-specific effect of
                # the setup; None: every speed), and those it is accepted at (set below)
                "gain_at_speeds": shown if at_speeds else None,
                "accepted_at_speeds": None,
                "heldout_rmse_before_mN": float(before),
                "heldout_rmse_after_mN": float(after),
                "reduction_pct": float(100 * (before - after) / before),
                # The one model for every speed (as the other rows): what the rule asks of it.
                "shared_heldout_rmse_after_mN": shared_after,
                "shared_reduction_pct": float(100 * (before - shared_after) / before),
                "shared_failed": failed[0] if failed else None,
                # the letters of the criteria (a), (b), (c), (e) it fails (before (d) ranks it)
                "failed_criteria": failed_criteria,
                "per_speed": per_speed,
                "shown_at_speeds": shown,
                "lr_wins": lr_wins,
                "lr_folds": len(at),
                "p_value_median": float(np.median(fit.p_value)),
                "params": {g.name: s[0] for g, s in zip(genes, summaries, strict=True)},
                "params_interval": {
                    g.name: [s[1], s[2]] for g, s in zip(genes, summaries, strict=True)
                },
                "params_at_bound": at_bound,
                "refuted_at_speeds": refuted,
                # shown at some speeds, passing (b), (c) and (e) there, refuted at the others
                "speed_specific": specific,
                "speed_specific_reduction_pct": float(100 * (before - where_shown) / before)
                if specific
                else None,
            }
        )
        rows[-1]["rests_on_failed_simulation"] = rests_on_failed_simulation(rows[-1], thresholds)
        if effects[fit.effect].signature == "spectral":
            rows[-1]["amplitude_before_smoothing_mN"] = _unsmoothed_amplitude(fit, genes, folds, at)
    rows.sort(key=lambda r: -r["reduction_pct"])
    passing = [r for r in rows if r["verdict"] == "accepted"]
    whole = [r for r in passing if r["gain_at_speeds"] is None]
    if whole:  # one model for every speed comes first; an effect at some speeds only is
        for r in passing:  # judged where none passes (and may be, on top of it, in a later round)
            if r["gain_at_speeds"] is not None:
                r["verdict"] = "rejected"
                r["failed"] = (
                    f"(d) {whole[0]['effect']} is accepted at every speed, which comes before "
                    "an effect at some speeds only"
                )
        passing = whole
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
    for r in rows:
        r["scope"] = _scope(r, speeds) if r["verdict"] in ("accepted", "ambiguous") else None
        if r["verdict"] == "accepted":
            r["accepted_at_speeds"] = r["gain_at_speeds"]
    return rows


def _scope(row: dict, speeds) -> str:
    """Where an accepted effect acts, as far as the data say: ``"every speed"`` (shown at
    every speed, or an effect of the embryo, whose mechanics do not change with the
    recording session), ``"some speeds"`` (an effect of the setup refuted at the others:
    ``gain_at_speeds``), or ``"undetermined"``: of the setup, shown at some speeds, and at
    the others neither shown nor refuted (their baseline genes take it up at the strength
    the showing speeds found), so that one model for every speed and one for the showing
    speeds alone fit these data alike. The verdict does not depend on it."""
    if row["gain_at_speeds"]:
        return "some speeds"
    if len(row["shown_at_speeds"]) == len(speeds) or row["origin"] == "embryo":
        return "every speed"
    return "undetermined"
