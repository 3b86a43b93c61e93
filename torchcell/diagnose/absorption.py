"""How much of an effect the baseline model absorbs: which effects the data can show at all.

The baseline's seven genes are fitted per speed to one smooth curve, so they can mimic
much of what an unmodelled effect does to that curve. What they cannot mimic is all that
any fit, and so any diagnosis, can see. For a cohort made from given genes with an effect
at given values, and no scatter or noise (:func:`torchcell.diagnose.synthetic.make_dataset`),
this fits the baseline alone to each speed's training target, as the diagnosis's baseline
fit does (``restarts`` GAs, each winner polished by Levenberg–Marquardt), and also polishes
from the generating genes, keeping the better. Per target it reports

- ``change_mN``: the RMS change the effect makes to the target (the generating genes
  without the effect against the target);
- ``left_mN``: the RMS of what the best baseline fit leaves: the part of the effect the
  baseline cannot absorb.

All targets of a study are fitted in one batch (every restart of every target). With
``shared``, each case is also fitted with one gene set for all its speeds at once: what a
diagnosis that shares the baseline genes across speeds could see. :func:`detectability`
asks the question of a user's data, for the diagnosis report.

Where ``left_mN`` is small against the embryo-to-embryo scatter that sets the held-out
error, no criterion of the held-out gain can accept the effect, whatever the refit does:
removing a bias ``b`` from a held-out error of scatter ``s`` gains ``1 − s / √(s² + b²)``:
criterion (a)'s floor of 1 % at ``b ≈ 0.14 s`` (:func:`visible_ratio`). That is necessary,
not enough: (a) also asks that the left-out embryos bear the gain out.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from torchcell import ga
from torchcell.data import preprocess, to_series
from torchcell.diagnose import gap
from torchcell.diagnose.synthetic import LADDER, make_dataset
from torchcell.loocv import Fold, Problem, make_folds
from torchcell.mesh import Mesh
from torchcell.params import GENES
from torchcell.polish import levenberg_marquardt
from torchcell.runner import polish_winners


@dataclass(frozen=True)
class Absorption:
    """One target's result (module docstring); ``genes`` the best baseline fit's.
    ``left_shared_mN``: what a fit sharing its genes with the other speeds' targets leaves
    of this one (``None`` unless asked for)."""

    speed: float
    change_mN: float
    left_mN: float
    genes: dict[str, float]
    left_shared_mN: float | None = None

    @property
    def absorbed_pct(self) -> float:
        """How much of the effect's RMS change the baseline fit takes up (%)."""
        if self.change_mN == 0.0:
            return math.nan
        return 100.0 * (1.0 - self.left_mN / self.change_mN)


def clean_targets(
    base_genes: dict[float, torch.Tensor],
    mesh: Mesh,
    effect: str | None,
    values: dict[str, float] | None,
    seed: int,
    dt: float = 2.5e-3,
    depth_um: dict[float, tuple[float, float]] | None = None,
    smooth_window: int = 5,
) -> list[Fold]:
    """The first leave-one-out fold of each speed of a cohort without scatter or noise: its
    training target is what the diagnosis would fit, had the data no noise. ``depth_um``:
    as :func:`~torchcell.diagnose.synthetic.make_dataset`'s; ``smooth_window``: the
    pre-processing's moving average, as the diagnosed data's."""
    frame = make_dataset(
        base_genes,
        mesh,
        effect,
        values,
        seed=seed,
        scatter=0.0,
        noise_mN=0.0,
        dt=dt,
        depth_um=depth_um,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the pre-processing's notes on cut samples
        curves = [p.series for p in preprocess(to_series(frame), smooth_window=smooth_window)]
    speeds = sorted(base_genes)
    folds = make_folds(curves, speeds, smooth_window=smooth_window)
    return [next(f for f in folds if f.speed == s) for s in speeds]


class _Groups:
    """Fits of one gene set each to a group of targets of ``problem`` (``groups [m, k]``:
    target indices), their residuals laid end to end."""

    def __init__(self, problem: Problem, groups: torch.Tensor):
        self.problem, self.groups = problem, groups

    def residual(self, u: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
        k = self.groups.shape[1]
        targets = self.groups[group].reshape(-1)
        r = self.problem.residual(u.repeat_interleave(k, 0), targets)
        return r.reshape(len(u), -1)

    def __call__(self, u: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
        return (self.residual(u, group) ** 2).mean(1)


def _best_fits(groups: _Groups, u_start, config, restarts, polish, seed, log):
    """Each group's best baseline genes ``u [m, 7]``: ``restarts`` GAs, their winners
    polished, and a polish from ``u_start [m, 7]``, keeping the best."""
    m = len(groups.groups)
    owner = torch.arange(m).repeat(restarts)  # the group of each GA run
    search = ga.Search(len(owner), len(GENES), config, seed)
    while not search.done:
        search.generation(lambda u, k: groups(u, owner[k]))
        gen = max(len(b) for b in search.best)
        log(f"  generation {gen}: median best RMS {search.winners()[1].sqrt().median():.4f} mN")
    log(f"polishing ({polish} Levenberg–Marquardt iterations, from the GA and the truth) ...")
    fitted = polish_winners(search, groups, owner, polish, log=lambda *_: None)
    from_start = levenberg_marquardt(groups.residual, u_start, iterations=polish)
    better = from_start.cost < fitted["train_mse"]
    return torch.where(better[:, None], from_start.u, fitted["u"])


def absorption(
    cases: list[tuple[str | None, dict[str, float] | None]],
    base_genes: dict[float, torch.Tensor],
    mesh: Mesh,
    config: ga.GAConfig,
    restarts: int = 4,
    polish: int = 10,
    seed: int = 0,
    dt: float = 2.5e-3,
    shared: bool = False,
    depth_um: dict[float, tuple[float, float]] | None = None,
    smooth_window: int = 5,
    log=print,
) -> list[list[Absorption]]:
    """Per case ``(effect, values)`` (``effect`` a catalogue name or ``"softening"``), one
    :class:`Absorption` per speed of ``base_genes`` (module docstring). ``shared``: also fit
    one gene set to every speed's target of a case at once (``left_shared_mN``).
    ``depth_um``, ``smooth_window``: :func:`clean_targets`'s."""
    if restarts < 1 or polish < 0:
        raise ValueError(
            f"absorption: need restarts >= 1 and polish >= 0; got {restarts}, {polish}"
        )
    folds = [
        f
        for e, v in cases
        for f in clean_targets(base_genes, mesh, e, v, seed, dt, depth_um, smooth_window)
    ]
    problem = Problem(folds, mesh, dt=dt)
    n, per_case = len(folds), len(base_genes)
    truth = torch.stack([base_genes[f.speed].to(torch.float64) for f in folds])
    u_truth = ga.encode(truth, problem.lower, problem.upper)
    single = torch.arange(n)[:, None]
    layouts = [single] + ([torch.arange(n).reshape(-1, per_case)] if shared else [])
    fits = []
    for layout in layouts:
        g = _Groups(problem, layout)
        log(
            f"fitting the baseline to {len(layout)} groups of {layout.shape[1]} clean targets "
            f"({restarts} GAs each) ..."
        )
        u = _best_fits(g, u_truth[layout[:, 0]], config, restarts, polish, seed, log)
        r = problem.residual(u.repeat_interleave(layout.shape[1], 0), layout.reshape(-1))
        fits.append((u, (r**2).mean(1).sqrt()))  # per target
    change = problem(u_truth, torch.arange(n)).sqrt()
    genes = problem.params(fits[0][0])
    per_target = [
        Absorption(
            speed=f.speed,
            change_mN=float(change[k]),
            left_mN=float(fits[0][1][k]),
            genes={g: float(genes[k, j]) for j, g in enumerate(GENES)},
            left_shared_mN=float(fits[1][1][k]) if shared else None,
        )
        for k, f in enumerate(folds)
    ]
    return [per_target[i : i + per_case] for i in range(0, n, per_case)]


def visible_ratio(gain_pct: float) -> float:
    """The bias ``b / s`` whose removal from a held-out error of scatter ``s`` gains
    ``gain_pct`` %: ``1 − s / √(s² + b²)`` is that gain."""
    return math.sqrt(1.0 / (1.0 - gain_pct / 100.0) ** 2 - 1.0)


# criterion (a)'s floor: 1 % from b = 0.142 s
VISIBLE_RATIO = visible_ratio(gap.THRESHOLDS["min_reduction_pct"])


def detectability(
    names: list[str],
    base_genes: dict[float, torch.Tensor],
    folds: list[Fold],
    heldout_mN: dict[float, float],
    mesh: Mesh,
    config: ga.GAConfig,
    restarts: int = 4,
    polish: int = 10,
    seed: int = 0,
    dt: float = 2.5e-3,
    log=print,
) -> list[dict]:
    """Could data like ``folds`` show each effect of ``names`` at all? Each is probed at the
    strongest strength of :data:`~torchcell.diagnose.synthetic.LADDER` (at or near the edge
    of its bounds), on clean cohorts made from ``base_genes`` with the penetration depths
    and the smoothing of ``folds``, and the baseline refitted to them (:func:`absorption`).
    It is *visible* at a speed where what the baseline leaves of it, removed, would gain
    criterion (a)'s floor (``min_reduction_pct``) of that speed's held-out RMSE
    ``heldout_mN`` (a bias
    ``≥ VISIBLE_RATIO ×`` the held-out RMSE, the two added in quadrature: an estimate, and
    necessary only); the effect is ``visible`` if it is at some speed (``visible_at``)."""
    cases = [(n, LADDER[n][-1]) for n in names if n in LADDER]
    depth = {}
    for speed in base_genes:
        ends = [f.test.deformation_um[-1] for f in folds if f.speed == speed]
        depth[speed] = (float(np.mean(ends)), float(np.std(ends, ddof=1)) if len(ends) > 1 else 0.0)
    results = absorption(
        cases,
        base_genes,
        mesh,
        config,
        restarts,
        polish,
        seed,
        dt,
        depth_um=depth,
        smooth_window=folds[0].smooth_window,
        log=log,
    )
    rows = []
    for (name, values), per_speed in zip(cases, results, strict=True):
        speeds = {
            f"{a.speed:g}": {
                "change_mN": a.change_mN,
                "left_mN": a.left_mN,
                "needed_mN": VISIBLE_RATIO * heldout_mN[a.speed],
                "visible": a.left_mN >= VISIBLE_RATIO * heldout_mN[a.speed],
            }
            for a in per_speed
        }
        rows.append(
            {
                "effect": name,
                "probe": values,
                "per_speed": speeds,
                # criterion (a) asks for the gain at one speed at least (the others
                # need only take the effect's genes)
                "visible": any(v["visible"] for v in speeds.values()),
                "visible_at": [float(s) for s, v in speeds.items() if v["visible"]],
            }
        )
    return rows
