"""Joint refits: each fold's baseline genes and an effect's genes fitted together.

A profile fit (:func:`torchcell.diagnose.gap.profile_fit`) holds the baseline genes at
the fold's fit and fits only the effect's. It cannot see an effect that the baseline genes
have already mimicked: a blind baseline fit absorbs a touch-point offset into its
stiffness genes, and the profile fit then finds almost nothing left to explain. A joint
refit frees both.

The output effects act on the simulated curve, so the joint problem separates
(*variable projection*): an outer GA searches the baseline genes (each individual one
simulation), and for every simulated curve an inner GA fits the effect genes on top of it
(cheap: no simulation). The outer fitness is the inner fit's training MSE. Each inner fit
starts from the null and from the effect genes of its fold's best individual so far, so
that it refines rather than searches afresh.

For a fair comparison the baseline alone is refitted the same way: one more *arm* with
the effect switched off. Every arm starts from the fold's fitted genes (the first member)
and a cloud around them, and the arms share their random numbers (the same GA keys and
the same start), so the gain an effect shows is not a luckier search. All arms' pending
individuals of a generation are simulated in one batch.

A refit writes a checkpoint after every generation and resumes from it.

Limits (measured, see the README): the outer GA is a local search from the fold's fit. On
a cohort whose converged blind fit had absorbed an injected 20 µm offset, it stayed at the
absorbed fit (d0 ≈ 0): where an effect and the baseline genes are nearly exchangeable at
the data's noise level, several starts or a global search would be needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from torchcell import ga
from torchcell.diagnose.effects import Curve, Effect
from torchcell.diagnose.gap import (
    Baseline,
    _profile_fit,
    _unit_null,
    fold_targets,
    grid_mse,
    simulate_folds,
)


@dataclass(frozen=True)
class JointFit:
    """The refits of one study: ``before`` the baseline alone, and per effect name the
    joint fit's baseline genes and curves (``after``), its effect genes ``values [F, g]``
    and the training MSE of each arm (``mse``, ``[F]``; key ``None`` for the baseline)."""

    before: Baseline
    after: dict[str, Baseline]
    values: dict[str, torch.Tensor]
    mse: dict[str | None, torch.Tensor]
    best: dict[str | None, list[list[float]]]  # per arm and fold, best MSE per generation


def _start(base: Baseline, search: ga.Search, spread: float, seed: int) -> torch.Tensor:
    """The first population ``u [F, P, G]``: each fold's fitted genes, then a Gaussian
    cloud of sd ``spread`` (unit coordinates) around them, clipped to the bounds."""
    problem = base.problem
    centre = ga.encode(base.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    gens = [torch.Generator().manual_seed(seed * 7919 + k) for k in search.keys]
    cloud = torch.stack([torch.randn(search.u.shape[1:], generator=g) for g in gens])
    u = (centre[:, None, :] + spread * cloud.to(centre)).clamp(0.0, 1.0)
    u[:, 0] = centre
    return u


def joint_refit(
    base: Baseline,
    effects: list[Effect],
    outer: ga.GAConfig,
    inner: ga.GAConfig,
    seed: int,
    spread: float = 0.03,
    checkpoint: Path | None = None,
    log=print,
) -> JointFit:
    """Refit the baseline alone and jointly with each of ``effects`` on every fold of
    ``base`` (module docstring); ``outer`` and ``inner`` configure the two GAs."""
    problem = base.problem
    folds = problem.folds
    n_folds = len(folds)
    arms: list[Effect | None] = [None, *effects]
    names = [a.name if a else None for a in arms]
    keys = [f.key for f in folds]
    settings = {
        "effects": names[1:],
        "outer": outer,
        "inner": inner,
        "seed": seed,
        "spread": spread,
        "params": base.params.tolist(),
    }
    searches = [ga.Search(n_folds, base.params.shape[1], outer, seed, keys) for _ in arms]
    start = _start(base, searches[0], spread, seed)
    for s in searches:
        s.u = start.clone()
    # Inner-fit unit genes of every evaluated individual, by arm, fold and its unit genes.
    found: list[dict] = [{} for _ in arms]
    generation = 0
    if checkpoint is not None and checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        if state["settings"] != settings:
            raise ValueError(
                f"{checkpoint}: a checkpoint of a different joint refit (other effects, GA "
                "settings, seed or baseline genes); remove it or use another --out"
            )
        searches = [ga.Search.from_state_dict(st, outer, seed) for st in state["searches"]]
        found, generation = state["found"], state["generation"]
        log(f"joint refit: resumed at generation {generation}")
    targets = fold_targets(folds)
    # The search needs the curves up to the training grids' end, and a touch-point shift
    # (the offset's d0) beyond it.
    shift = max([max(-g.lower, g.upper) for e in effects for g in e.genes if g.name == "d0"] + [0])
    t_fit = max((f.grid[-1] + shift) / f.speed for f in folds)
    t = base.t_s[base.t_s <= t_fit + problem.dt]

    while not all(s.done for s in searches):
        pending = [s.pending() for s in searches]
        rows = [s.u[fo, me] for s, (fo, me) in zip(searches, pending, strict=True)]
        fold_all = torch.cat([fo for fo, _ in pending])
        # Every search still running has unevaluated children, so the batch is not empty.
        force = simulate_folds(problem, problem.params(torch.cat(rows)), fold_all, t)
        start_row = 0
        for a, (arm, (fo, _), u) in enumerate(zip(arms, pending, rows, strict=True)):
            f_arm = force[start_row : start_row + len(u)]
            start_row += len(u)
            if searches[a].done:
                continue
            curves = [
                Curve(folds[k].speed, t, f_arm[i], torch.as_tensor(folds[k].grid))
                for i, k in enumerate(fo.tolist())
            ]
            incumbent = _incumbents(searches[a], found[a], arm)
            f = _evaluate(
                arm, curves, targets[fo], u, fo, found[a], incumbent, inner, seed, generation
            )
            searches[a].generation(lambda u, fold, f=f: f)
        generation += 1
        if checkpoint is not None:
            tmp = checkpoint.with_suffix(".tmp")
            torch.save(
                {
                    "settings": settings,
                    "searches": [s.state_dict() for s in searches],
                    "found": found,
                    "generation": generation,
                },
                tmp,
            )
            tmp.replace(checkpoint)
        best = [sum(s.best[k][-1] for k in range(n_folds)) / n_folds for s in searches]
        log(
            f"joint refit: generation {generation}/{outer.max_generations}; mean best training MSE "
            + ", ".join(f"{n or 'baseline'} {b:.3g}" for n, b in zip(names, best, strict=True))
        )

    winners = [s.winners() for s in searches]
    params = torch.cat([problem.params(u) for u, _ in winners])  # every arm's, one batch
    force = simulate_folds(problem, params, torch.arange(n_folds).repeat(len(arms)), base.t_s)
    per_arm = [
        Baseline(
            problem,
            params[a * n_folds : (a + 1) * n_folds],
            base.t_s,
            force[a * n_folds :][:n_folds],
        )
        for a in range(len(arms))
    ]
    values = {}
    for a, arm in enumerate(arms[1:], start=1):
        u_best = winners[a][0]
        unit = torch.stack([found[a][(k, _key(u_best[k]))] for k in range(n_folds)])
        values[arm.name] = arm.decode(unit)
    return JointFit(
        before=per_arm[0],
        after={arm.name: per_arm[a] for a, arm in enumerate(arms) if arm is not None},
        values=values,
        mse={n: w[1] for n, w in zip(names, winners, strict=True)},
        best={n: s.best for n, s in zip(names, searches, strict=True)},
    )


def _key(u: torch.Tensor) -> bytes:
    return u.numpy().tobytes()


def _incumbents(search: ga.Search, found: dict, arm) -> torch.Tensor | None:
    """Per fold, the effect's unit genes of the best individual evaluated so far ``[F, g]``
    (the null before the first evaluation); ``None`` for the baseline arm."""
    if arm is None:
        return None
    null = _unit_null(arm)
    out = []
    for k in range(search.n_folds):
        f = torch.where(torch.isnan(search.fitness[k]), math.inf, search.fitness[k])
        best = search.u[k, int(f.argmin())]
        out.append(found.get((k, _key(best)), null))
    return torch.stack(out)


def _evaluate(
    arm, curves, targets, u, fold, found, incumbent, inner, seed, generation
) -> torch.Tensor:
    """Training MSE ``[n]`` of simulated ``curves`` (one per pending individual): as they
    are for the baseline arm, after an inner fit of the effect genes otherwise, started
    from the fold's ``incumbent`` (its unit genes kept in ``found`` under the
    individual's fold and unit genes)."""
    n = len(curves)
    # As it is (the baseline, or an effect at its null): NaN where the simulation failed
    # before the end of the training grid.
    mse = grid_mse(curves, targets)
    ok = torch.isfinite(mse)
    mse = torch.where(ok, mse, math.inf)
    if arm is None:
        return mse
    idx = ok.nonzero()[:, 0]
    unit = _unit_null(arm).expand(n, -1).clone()
    if len(idx):
        keys = [generation * 1_000_000 + i for i in idx.tolist()]
        u_eff, after, _ = _profile_fit(
            [curves[i] for i in idx.tolist()],
            targets[idx],
            torch.arange(len(idx)),
            arm,
            inner,
            seed,
            keys,
            start=incumbent[fold[idx]],
        )
        mse[idx] = after
        unit[idx] = u_eff
    for i in range(n):
        found[(int(fold[i]), _key(u[i]))] = unit[i]
    return mse
