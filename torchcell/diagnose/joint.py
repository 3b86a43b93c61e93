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

A mechanical effect changes the simulation itself, so it does not separate: its arm's
outer GA searches the baseline genes and the effect's together (7 + g genes; each
individual one simulation with its mechanical extensions, one batch per arm and
generation), starting from the null effect.

For a fair comparison the baseline alone is refitted the same way: one more *arm* with
the effect switched off. Every arm starts from the fold's fitted genes (the first member)
and a cloud around them, and the arms share their random numbers (the same GA keys and
the same start), so the gain an effect shows is not a luckier search. All arms' pending
individuals of a generation are simulated in one batch.

With ``polish > 0`` every arm's GA winner is then polished by Levenberg–Marquardt over
all its genes, the baseline's and the effect's together (:func:`polish_arms`), the same
number of iterations for every arm: the GA alone leaves the arms unequally converged (an
effect arm gets an inner fit for every outer individual, the baseline arm none). Every
arm is also polished from the median fit of each other speed's folds, its effect genes
where its GA left them (:func:`other_speed_starts`), and keeps the better end: the GA is
a local search, and another speed's fits may lie in another basin. The two starts race:
after a few iterations only the one ahead goes on (:func:`polish_from_starts`).

A mechanical arm's GA starts its size (its first gene whose null is its lower bound: the
stiffening's β, the relaxation's k_r, ...) uniform over its bounds beside baseline genes
that may have absorbed the effect, so a large size starts badly and the GA and the polish
stay near the absorbed fit (measured: the README's session-33 profiles, where the training
curve asked for β 30–100 and the arm stopped at 1–18). With ``continuation`` values, every
such arm is also polished from the ends of a *continuation* in its size
(:func:`size_continuation`): the size held at each value in turn, rising to its upper
bound, the baseline genes refitted to each from where the last one ended, starting once
from the arm's GA winner and once from each other speed's fits; each chain's best point a
further start of the race. (From the GA winner alone, as before session 36, it missed
the other speed's basin: on a withheld-stiffening cohort, seed 50, the fits at β 30 that
beat the arm's β 13 on every 100 µm/s fold came from there.)

The arms nest both ways, before the polish and again after it: the before arm takes any
effect arm's baseline genes (that arm's effect at the null) on a fold where they fit
better (:func:`_best_before`), and every effect arm takes the before arm's winner with its
effect at the null where that fits better (:func:`_nested`).

A refit writes a checkpoint after every generation and after the polish, and resumes
from it.

Limits (measured, see the README): the outer GA is a local search from the fold's fit,
and the other speed's fits are the only other start. On a cohort whose converged blind fit
had absorbed an injected 20 µm offset, it stayed at the absorbed fit (d0 ≈ 0): where an
effect and the baseline genes are nearly exchangeable at the data's noise level, more
starts or a global search would be needed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchcell import ga
from torchcell.diagnose.effects import (
    Curve,
    Effect,
    compose,
    evaluate_together,
    with_null_rest,
)
from torchcell.diagnose.effects import get as get_effect
from torchcell.diagnose.gap import (
    Baseline,
    _profile_fit,
    _unit_null,
    fit_ends,
    fit_times,
    fold_targets,
    grid_curve,
    grid_mse,
    simulate_folds,
)
from torchcell.polish import levenberg_marquardt


@dataclass(frozen=True)
class JointFit:
    """The refits of one study: ``before`` the baseline alone (or with the ``given``
    effect), and per effect name the joint fit's baseline genes and curves (``after``), its
    effect genes ``values [F, g]`` and the training MSE of each arm (``mse``, ``[F]``). Key
    ``None`` is the before arm (its ``values`` are the given effect's, if any)."""

    before: Baseline
    after: dict[str, Baseline]
    values: dict[str, torch.Tensor]
    mse: dict[str | None, torch.Tensor]
    best: dict[str | None, list[list[float]]]  # per arm and fold, best MSE per generation
    effects: dict[str, Effect]  # the effect of each arm after the before arm, by name
    # per arm and fold, the start its polish ended best from (:data:`START_NAMES`); empty
    # without a polish
    polished_from: dict[str | None, list[str]] = field(default_factory=dict)


# What the polish starts from (kept in the checkpoint): every arm's GA winner and each
# other speed's fits (:func:`other_speed_starts`).
POLISH_STARTS = "winners and other speeds, raced"
# The polish's starts by name, in their order (:func:`joint_refit`): an arm's GA winner,
# each other speed's fits, and a mechanical arm's continuation in its size from its GA
# winner, then from each other speed's fits.
START_NAMES = (
    "its GA winner",
    "another speed's fits",
    "its size's continuation",
    "its size's continuation from another speed's fits",
)
# Where a continuation starts (kept in the checkpoint; before session 36 from the GA
# winner alone: on seed 50 the better fits at a large β lay in the other speed's basin).
CONTINUATION_STARTS = "its GA winner and each other speed's fits"
# How the arms nest (:func:`_nest_both_ways`), kept in the checkpoint: a later round's polish
# starts from nested winners.
NESTING = "both ways, before and after the polish, every round"


def _start(base: Baseline, search: ga.Search, spread: float, seed: int, arm=None) -> torch.Tensor:
    """The first population ``u [F, P, G]``: each fold's fitted genes, then a Gaussian
    cloud of sd ``spread`` (unit coordinates) around them, clipped to the bounds. For a
    mechanical ``arm`` its effect genes follow: the null in the first member, uniform over
    their bounds in the others (the effect's size is unknown; the baseline genes' cloud is
    the other arms')."""
    problem = base.problem
    centre = ga.encode(base.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    gens = [torch.Generator().manual_seed(seed * 7919 + k) for k in search.keys]
    shape = (search.u.shape[1], centre.shape[1])
    cloud = torch.stack([torch.randn(shape, generator=g) for g in gens])
    u = (centre[:, None, :] + spread * cloud.to(centre)).clamp(0.0, 1.0)
    u[:, 0] = centre
    if _searches_effect(arm):
        null = _unit_null(arm).to(u)
        eff = torch.stack([torch.rand((shape[0], len(null)), generator=g) for g in gens]).to(u)
        eff[:, 0] = null
        u = torch.cat([u, eff], 2)
    return u


def _searches_effect(arm) -> bool:
    """Whether the outer GA searches ``arm``'s genes itself (a mechanical effect)."""
    return arm is not None and arm.kind == "mechanical"


def joint_refit(
    base: Baseline,
    effects: list[Effect],
    outer: ga.GAConfig,
    inner: ga.GAConfig,
    seed: int,
    spread: float = 0.03,
    checkpoint: Path | None = None,
    log=print,
    polish: int = 0,
    given: Effect | None = None,
    given_values: torch.Tensor | None = None,
    continuation: int = 0,
) -> JointFit:
    """Refit the baseline alone and jointly with each of ``effects`` on every fold of
    ``base`` (module docstring); ``outer`` and ``inner`` configure the two GAs, ``polish``
    is the number of Levenberg–Marquardt iterations after them; with ``polish > 0``,
    ``continuation`` is the number of values of each mechanical arm's size that a
    continuation holds before the polish (:func:`continuation_fractions`; 0: none).

    With an effect already accepted, ``given`` (its fitted genes ``given_values [F, g]``
    start every arm's inner fits) is in every arm: the before arm is the baseline with it,
    and each other arm adds one of ``effects`` on top (:func:`compose`)."""
    problem = base.problem
    folds = problem.folds
    n_folds = len(folds)
    if given is None:
        arms: list[Effect | None] = [None, *effects]
    else:
        arms = [given, *[compose(given, e) for e in effects]]
    names = [None, *[a.name for a in arms[1:]]]
    keys = [f.key for f in folds]
    settings = {
        "effects": names[1:],
        "outer": outer,
        "inner": inner,
        "seed": seed,
        "spread": spread,
        "params": base.params.tolist(),
        "polish": polish,
        "polish_starts": POLISH_STARTS,
        "nesting": NESTING,
        "continuation": list(continuation_fractions(continuation)),
        "continuation_iterations": CONTINUATION_ITERATIONS if continuation else 0,
        "continuation_starts": continuation_starts(continuation),
    }
    if given is not None:
        settings["given"] = [given.name, given_values.tolist()]
    n_base = base.params.shape[1]
    searches = [
        ga.Search(n_folds, n_base + (len(a.genes) if _searches_effect(a) else 0), outer, seed, keys)
        for a in arms
    ]
    for s, arm in zip(searches, arms, strict=True):
        s.u = _start(base, s, spread, seed, arm)
    # Inner-fit unit genes of every evaluated individual, by arm, fold and its unit genes.
    found: list[dict] = [{} for _ in arms]
    if given is not None:  # every arm's first member starts with the given effect's genes
        for a, arm in enumerate(arms):
            unit = arm.encode(with_null_rest(arm, given_values)).clamp(0.0, 1.0)
            if _searches_effect(arm):
                searches[a].u[:, 0, n_base:] = unit
                continue
            for k in range(n_folds):
                found[a][(k, _key(searches[a].u[k, 0]))] = unit[k]
    generation = 0
    polished = None
    if checkpoint is not None and checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        # Older checkpoints: no polish, polished from the GA winners alone, nested
        # before the polish in the first round only, or continued from the GA winner alone.
        old = {
            "polish": 0,
            "polish_starts": "winners",  # (and "winners and other speeds": not raced)
            "nesting": "first round",
            "continuation": [],
            "continuation_iterations": 0,
            **state["settings"],
        }
        old["continuation_starts"] = continuation_starts_of(old)
        now = {
            **old,
            "polish_starts": POLISH_STARTS,
            "nesting": NESTING,
            "continuation_starts": settings["continuation_starts"],
        }
        differ = {k for k in settings if now.get(k) != settings[k]}
        if differ and differ <= {"continuation", "continuation_iterations"}:
            raise ValueError(
                f"{checkpoint}: a joint refit made with {len(now['continuation'])} values of "
                f"the size continuation, not {continuation} as asked (--continuation "
                f"{len(now['continuation'])} to reuse it)"
            )
        if now != settings:
            raise ValueError(
                f"{checkpoint}: a checkpoint of a different joint refit (other effects, GA "
                "settings, seed or baseline genes); remove it or use another --out"
            )
        searches = [ga.Search.from_state_dict(st, outer, seed) for st in state["searches"]]
        found, generation = state["found"], state["generation"]
        # A later round's polish started from winners the old nesting had not nested.
        stale = (
            old["polish_starts"] != POLISH_STARTS
            or (given is not None and old["nesting"] != NESTING)
            or old["continuation_starts"] != settings["continuation_starts"]
        )
        polished = None if stale else state.get("polished")
        if stale and state.get("polished") is not None:
            log("joint refit: its polish started from other winners; polishing again")
        log(f"joint refit: resumed at generation {generation}")
    targets = fold_targets(folds)
    t = fit_times(base, arms)

    while not all(s.done for s in searches):
        pending = [s.pending() for s in searches]
        rows = [s.u[fo, me] for s, (fo, me) in zip(searches, pending, strict=True)]
        # The output arms' individuals in one batch (a mechanical arm simulates its own).
        plain = [a for a, arm in enumerate(arms) if not _searches_effect(arm)]
        force = None  # (none after a mechanical effect is given: every arm is mechanical)
        if plain and sum(len(rows[a]) for a in plain):
            fold_all = torch.cat([pending[a][0] for a in plain])
            u_all = torch.cat([rows[a] for a in plain])
            until = fit_ends(problem, [arms[a] for a in plain])
            force = simulate_folds(problem, problem.params(u_all), fold_all, t, until)
        # The mechanical arms' individuals in one batch too.
        mech = [a for a, arm in enumerate(arms) if _searches_effect(arm) and not searches[a].done]
        mse = _evaluate_mechanical(
            base, [arms[a] for a in mech], [rows[a] for a in mech], [pending[a][0] for a in mech],
            targets, t, [found[a] for a in mech],
        )  # fmt: skip
        for a, f in zip(mech, mse, strict=True):
            searches[a].generation(lambda u, fold, f=f: f)
        start_row = 0
        for a, (arm, (fo, _), u) in enumerate(zip(arms, pending, rows, strict=True)):
            if _searches_effect(arm):
                continue
            f_arm = None if force is None else force[start_row : start_row + len(u)]
            start_row += len(u)
            if searches[a].done:
                continue
            curves = _simulated_curves(folds, f_arm, fo, t)
            incumbent = _incumbents(searches[a], found[a], arm)
            f = _evaluate(
                arm, curves, targets[fo], u, fo, found[a], incumbent, inner, seed, generation
            )
            searches[a].generation(lambda u, fold, f=f: f)
        generation += 1
        _save(checkpoint, settings, searches, found, generation, None)
        best = [sum(s.best[k][-1] for k in range(n_folds)) / n_folds for s in searches]
        log(
            f"joint refit: generation {generation}/{outer.max_generations}; mean best training MSE "
            + ", ".join(f"{n or 'baseline'} {b:.3g}" for n, b in zip(names, best, strict=True))
        )

    winners = [s.winners() for s in searches]
    u_eff = [
        None
        if arm is None
        else winners[a][0][:, n_base:]
        if _searches_effect(arm)
        else torch.stack([found[a][(k, _key(winners[a][0][k]))] for k in range(n_folds)])
        for a, arm in enumerate(arms)
    ]
    winners = [(u[:, :n_base], m) for u, m in winners]
    winners, u_eff = _nest_both_ways(problem, arms, winners, u_eff, t, targets, log)
    others = other_speed_starts(base)
    labels = _start_names(len(others), continuation)  # the polish's starts, in order
    if polish > 0 and polished is None:
        starts = [[u for u, _ in winners], *others]
        start_eff = [None] * len(starts)
        if continuation:
            sizes = [None, *[_size_in(arm, given) for arm in arms[1:]]]
            for cont_u, cont_eff in size_continuation(
                problem, arms, sizes, winners, u_eff, t, targets,
                continuation_fractions(continuation), log=log, others=others,
            ):  # fmt: skip
                starts.append(cont_u)
                start_eff.append(cont_eff)
        polished = polish_from_starts(
            problem, arms, starts, u_eff, t, targets, polish, log,
            later=labels[1:], start_eff=start_eff,
        )  # fmt: skip
        _save(checkpoint, settings, searches, found, generation, polished)
    polished_from = {}
    if polished is not None:
        polished_from = {
            n: [labels[int(j)] for j in start]
            for n, start in zip(names, polished["start"], strict=True)
        }
        winners = [(u, m) for u, m in zip(polished["u"], polished["mse"], strict=True)]
        winners, u_eff = _nest_both_ways(
            problem, arms, winners, list(polished["u_eff"]), t, targets, log, "after the polish"
        )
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
    values = {names[a]: arm.decode(u_eff[a]) for a, arm in enumerate(arms) if arm is not None}
    return JointFit(
        before=per_arm[0],
        after={names[a]: per_arm[a] for a in range(1, len(arms))},
        values=values,
        mse={n: w[1] for n, w in zip(names, winners, strict=True)},
        best={n: s.best for n, s in zip(names, searches, strict=True)},
        effects={names[a]: arms[a] for a in range(1, len(arms))},
        polished_from=polished_from,
    )


def _start_names(n_other: int, continuation: int) -> list[str]:
    """The names of a polish's starts (:data:`START_NAMES`): the GA winner, ``n_other``
    other speeds' fits, and where there is a continuation its end from the GA winner and
    from each of the ``n_other``."""
    names = [START_NAMES[0], *[START_NAMES[1]] * n_other]
    return names + ([START_NAMES[2], *[START_NAMES[3]] * n_other] if continuation else [])


def continuation_starts(continuation: int) -> str:
    """Where a refit with ``continuation`` values of its size continuation starts it
    (:data:`CONTINUATION_STARTS`; ``"none"`` without one)."""
    return CONTINUATION_STARTS if continuation else "none"


def continuation_starts_of(settings: dict) -> str:
    """Where the continuation of a checkpoint's ``settings`` (or a report's ``refit``)
    started (:data:`CONTINUATION_STARTS`; older ones say nothing: from the GA winner alone,
    or none without a continuation)."""
    default = "its GA winner" if settings.get("continuation") else "none"
    return settings.get("continuation_starts", default)


def finished_refit(base: Baseline, checkpoint: Path, log=print) -> tuple[JointFit, dict]:
    """The first round's joint refit that ``checkpoint`` holds, finished, of the baseline
    fit ``base`` it was made from, read back with the settings it was made with (none of
    it is run again, and the checkpoint is not written), and those settings (``"polish"``:
    its polish iterations, ...). A clear error for a missing file, a later round's
    checkpoint, or one whose refit had not finished."""
    checkpoint = Path(checkpoint)
    if not checkpoint.exists():
        raise ValueError(f"{checkpoint} not found (a finished experiments/diagnose.py --out)")
    state = torch.load(checkpoint, weights_only=False)
    s = state["settings"]
    if "given" in s:
        raise ValueError(f"{checkpoint}: a later round's refit (on top of {s['given'][0]})")
    searches = [ga.Search.from_state_dict(st, s["outer"], s["seed"]) for st in state["searches"]]
    if not all(x.done for x in searches) or (s.get("polish", 0) and state.get("polished") is None):
        raise ValueError(f"{checkpoint}: its joint refit has not finished; rerun its diagnosis")
    if s.get("polish", 0) and (
        s.get("polish_starts") != POLISH_STARTS
        or continuation_starts_of(s) not in ("none", CONTINUATION_STARTS)
    ):
        raise ValueError(f"{checkpoint}: polished by older code; rerun its diagnosis first")
    chosen = [get_effect(n) for n in s["effects"]]
    jf = joint_refit(
        base, chosen, s["outer"], s["inner"], s["seed"], s["spread"], checkpoint, log,
        s.get("polish", 0), continuation=len(s.get("continuation", [])),
    )  # fmt: skip
    return jf, s


def _nested(arms, winners, u_eff):
    """Every effect arm contains the before arm's model (its own effect at the null): on a
    fold where the before arm's winner (of the GA or the polish) fits better than the
    effect arm's (they searched differently), the effect arm takes that winner with its effect at the null,
    so that no arm ends worse than the model it extends. ``winners`` per arm ``(u [F, 7],
    mse [F])``, ``u_eff`` per arm its unit effect genes ``[F, g]``."""
    (u0, m0), before = winners[0], arms[0]
    out_w, out_e = [winners[0]], [u_eff[0]]
    for arm, (u, m), e in zip(arms[1:], winners[1:], u_eff[1:], strict=True):
        if before is None:
            null = _unit_null(arm).to(e).expand_as(e)
        else:  # the given effect's genes, the candidate's at its null
            null = arm.encode(with_null_rest(arm, before.decode(u_eff[0]))).clamp(0.0, 1.0)
        worse = m > m0
        out_w.append((torch.where(worse[:, None], u0, u), torch.where(worse, m0, m)))
        out_e.append(torch.where(worse[:, None], null.to(e), e))
    return out_w, out_e


def _nest_both_ways(problem, arms, winners, u_eff, t, targets, log=print, when="before the polish"):
    """The arms nested both ways (:func:`_best_before`, then :func:`_nested`): the before
    arm is no worse than any arm's baseline genes under the before arm's model, and no
    effect arm is worse than the before arm's."""
    winners, u_eff = list(winners), list(u_eff)
    winners[0], u_eff[0] = _best_before(problem, arms, winners, u_eff, t, targets, log, when)
    return _nested(arms, winners, u_eff)


def _best_before(problem, arms, winners, u_eff, t, targets, log=print, when="before the polish"):
    """The before arm's winner ``(u [F, 7], mse [F])`` and its effect genes ``[F, g]``
    (``None`` for the plain baseline), or, on a fold where another arm's baseline genes fit
    better under the before arm's model, those: with the candidate effect at its null, and
    a given effect's genes as that arm has them (a composed arm's leading genes).

    Every effect arm's search and polish move the baseline genes too, and may find a better
    baseline optimum than the before arm's own did; without this the effect would be
    credited with that better baseline. (Found on the validation's nulls: the prestress
    arm's training MSE was 1.6 and 4.7 times the baseline arm's lower, at p0 ≈ 0; and
    after the polish on a relaxation cohort, every effect arm ended at 0.36–0.59 times the
    baseline arm's training MSE, the relaxation arm at k_r ≈ 0.) One evaluation per fold
    and arm (:func:`polish_arms` with no iterations: one batch, or one per arm where the
    before arm is mechanical)."""
    (u0, m0), e0 = winners[0], u_eff[0]
    if len(arms) < 2:
        return (u0, m0), e0
    before = arms[0]
    n_given = 0 if before is None else len(before.genes)
    bases = [u for u, _ in winners[1:]]
    given = [None if before is None else e[:, :n_given] for e in u_eff[1:]]
    quiet = lambda *_: None  # noqa: E731
    at = polish_arms(problem, [before] * len(bases), bases, given, t, targets, 0, quiet)
    best, arm = torch.stack(at["mse"]).min(0)
    better = best < m0
    if bool(better.any()):
        log(f"joint refit: {when}, the before arm takes another arm's baseline genes on folds "
            f"{better.nonzero()[:, 0].tolist()}")  # fmt: skip
    folds = range(len(u0))
    u = torch.stack([bases[int(a)][k] for k, a in zip(folds, arm, strict=True)])
    u = torch.where(better[:, None], u, u0)
    if before is not None:
        e = torch.stack([given[int(a)][k] for k, a in zip(folds, arm, strict=True)])
        e0 = torch.where(better[:, None], e, e0)
    return (u, torch.where(better, best, m0)), e0


def _save(checkpoint, settings, searches, found, generation, polished) -> None:
    if checkpoint is None:
        return
    tmp = checkpoint.with_suffix(".tmp")
    state = {
        "settings": settings,
        "searches": [s.state_dict() for s in searches],
        "found": found,
        "generation": generation,
        "polished": polished,
    }
    torch.save(state, tmp)
    tmp.replace(checkpoint)


def other_speed_starts(base: Baseline) -> list[torch.Tensor]:
    """Further starts of the polish, ``[F, 7]`` unit baseline genes each: for every fold,
    the median of the fits of the folds at another speed (one start per other speed; none
    for data at one speed).

    The fits of one speed share most of their training embryos and land in one basin; the
    other speed's may lie in another. (Found on a validation cohort with a hidden
    stiffening: the blind fit at 100 µm/s had mimicked it with k1 ≈ 11 and b1 at its
    bound, a thousand times the generating k1; polished from there the stiffening arm
    stayed at β ≈ 0, polished from the 120 µm/s fits' median it found β ≈ 100 and a
    training MSE at 100 µm/s 11 to 56 times lower in 20 iterations.)"""
    problem = base.problem
    u = ga.encode(base.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    speeds = torch.tensor([f.speed for f in problem.folds], dtype=torch.float64)
    distinct = speeds.unique()
    medians = {float(s): u[speeds == s].median(0).values for s in distinct}
    out = []
    for j in range(len(distinct) - 1):  # the j-th of each fold's other speeds
        others = [[m for s, m in medians.items() if s != float(own)][j] for own in speeds]
        out.append(torch.stack(others))
    return out


# Every start of the polish is stepped this many iterations; then only the best of each arm
# and fold goes on (:func:`polish_from_starts`).
RACE_ITERATIONS = 3


def polish_from_starts(
    problem,
    arms,
    starts,
    u_eff,
    t,
    targets,
    iterations: int,
    log=print,
    hold_from: int | None = None,
    later="another speed's fits",
    race: int = RACE_ITERATIONS,
    start_eff=None,
):
    """:func:`polish_arms` of every arm from each of ``starts`` (per start, per arm its
    baseline unit genes ``[F, 7]``, or ``None`` where the arm is not started there; or one
    ``[F, 7]`` for every arm; the effect genes start at ``u_eff``, or at a start's own
    ``start_eff`` (per start ``None``, or per arm ``[F, g]`` or ``None``), and those from
    ``hold_from`` on stay there), all in one batched polish; per arm and fold the start that
    ends with the lower training MSE is kept (``"start"``: its index, 0 the first; the log
    names the arms and folds where a later start won, ``later`` naming the later starts:
    one name for all, or one per later start).

    The starts race: all are polished for the first ``race`` iterations, and only the one
    ahead of each arm and fold then for the rest, its polish going on where it stopped (its
    damping and stopping reason carried), so that the leader ends where one polish of all
    ``iterations`` would have taken it. That halves the cost of the later iterations; a
    start behind after ``race`` iterations that would have ended ahead is lost (measured
    on the real data: the README)."""
    n_arms = len(arms)
    per_start = [s if isinstance(s, list) else [s] * n_arms for s in starts]
    own_eff = [[None] * n_arms if e is None else e for e in (start_eff or [None] * len(starts))]
    rows = [(j, a) for j, s in enumerate(per_start) for a in range(n_arms) if s[a] is not None]
    first = iterations if len(starts) == 1 else min(race, iterations)
    flat = polish_arms(
        problem,
        [arms[a] for _, a in rows],
        [per_start[j][a] for j, a in rows],
        [u_eff[a] if own_eff[j][a] is None else own_eff[j][a] for j, a in rows],
        t,
        targets,
        first,
        log,
        hold_from,
    )
    row_of = {r: i for i, r in enumerate(rows)}

    def of_arm(key: str, a: int):  # arm a's result from each start it has, [S_a, F, ...]
        got = [flat[key][row_of[(j, a)]] for j in range(len(starts)) if (j, a) in row_of]
        return None if got[0] is None else torch.stack(got)  # None: the baseline's effect

    out = {"u": [], "u_eff": [], "mse": [], "start": [], "damping": [], "reason": []}
    for a in range(n_arms):
        index = torch.tensor([j for j in range(len(starts)) if (j, a) in row_of])
        mse = of_arm("mse", a)
        mse = torch.where(torch.isfinite(mse), mse, math.inf)
        pick = mse.argmin(0)  # the first start on ties
        folds = torch.arange(len(pick))
        for key in ("u", "u_eff", "damping"):
            every = of_arm(key, a)
            out[key].append(None if every is None else every[pick, folds])
        out["mse"].append(mse[pick, folds])
        out["start"].append(index[pick])
        reasons = [flat["reason"][row_of[(int(j), a)]] for j in index]
        out["reason"].append([reasons[int(j)][k] for k, j in enumerate(pick)])
    if first < iterations:  # the leaders go on alone, each where its polish stopped
        rest = polish_arms(
            problem, arms, out["u"], out["u_eff"], t, targets, iterations - first, log,
            hold_from, resume=out,
        )  # fmt: skip
        out.update({key: rest[key] for key in ("u", "u_eff", "mse", "damping", "reason")})
    names = [later] * (len(starts) - 1) if isinstance(later, str) else list(later)
    for a, p in enumerate(out["start"]):
        name = arms[a].name if arms[a] is not None else "the baseline"
        for j in p.unique().tolist():
            if j:
                folds = (p == j).nonzero()[:, 0].tolist()
                log(f"joint refit: {name} arm polished best from {names[j - 1]} on folds {folds}")
    return out


# A mechanical arm's continuation in its size (:func:`size_continuation`): this many
# Levenberg–Marquardt iterations of the baseline genes at each held value, and the number
# of values a diagnosis takes by default (:func:`continuation_fractions`: 0.316 and 1 of
# the size's range; the session-33 profiles' lowest training error lay at β 30 or 100
# wherever the search had stopped short).
CONTINUATION_ITERATIONS = 4
CONTINUATION_VALUES = 2


def continuation_fractions(n: int) -> tuple[float, ...]:
    """The ``n`` values of a size continuation as fractions of the size's range: half a
    decade apart, rising to the upper bound (``(0.316, 1)`` for 2, ``(0.1, 0.316, 1)`` for
    3; none for 0)."""
    if n < 0:
        raise ValueError(f"continuation: the number of values must be 0 or more; got {n}")
    return tuple(10 ** (-(n - 1 - j) / 2) for j in range(n))


def size_gene(effect: Effect) -> int | None:
    """The index of a mechanical ``effect``'s size: its first gene whose null is its lower
    bound (β, p0, k_r, c_h, r_tip); ``None`` for an output effect (its genes are fitted on
    every simulated curve by the inner GA) or one without such a gene."""
    if effect.kind != "mechanical":
        return None
    sizes = [i for i, g in enumerate(effect.genes) if g.null == g.lower and not g.log]
    return sizes[0] if sizes else None


def _size_in(arm: Effect, given: Effect | None) -> int | None:
    """The index, among ``arm``'s genes, of the size of the candidate it adds to ``given``
    (a composed arm's genes are the given effect's, then the candidate's)."""
    if given is None:
        return size_gene(arm)
    candidate = get_effect(arm.name.split("+")[-1])
    i = size_gene(candidate)
    return None if i is None else len(given.genes) + i


def size_continuation(
    problem, arms, sizes, winners, u_eff, t, targets, fractions,
    iterations: int = CONTINUATION_ITERATIONS, log=print, others=(),
):  # fmt: skip
    """Per arm, the ends of a continuation in its size ``sizes[a]`` (a gene index, or
    ``None``: not continued): the size held at each of ``fractions`` of its range in turn
    (the arm's other effect genes where its winner has them), every fold's baseline genes
    refitted to it by ``iterations`` of Levenberg–Marquardt from where the previous value's
    refit ended. The first value's refit starts from the arm's winner (``winners[a] = (u
    [F, 7], mse [F])``) and, in a chain of its own, from each of ``others`` (unit baseline
    genes ``[F, 7]``, the same for every arm: :func:`other_speed_starts`); all chains and
    arms in one batched polish per value.

    Returns per chain (the winner's first, then one per ``others``) and per arm the
    baseline unit genes ``[F, 7]`` and effect unit genes ``[F, g]`` of the value that
    fitted each fold best (``None`` for an arm not continued): further starts of the
    polish, which frees every gene."""
    quiet = lambda *_: None  # noqa: E731
    cont = [a for a, i in enumerate(sizes) if i is not None]
    chains = [[winners[a][0] for a in cont], *[[o] * len(cont) for o in others]]
    ends = [([None] * len(arms), [None] * len(arms)) for _ in chains]
    if not cont:
        return ends
    n_folds = len(problem.folds)
    rows = [(c, j) for c in range(len(chains)) for j in range(len(cont))]  # chain-major
    u = [chains[c][j] for c, j in rows]
    best = [torch.full((n_folds,), math.inf, dtype=torch.float64) for _ in rows]
    for frac in fractions:
        held = []
        for a in cont:
            arm, i = arms[a], sizes[a]
            values = arm.decode(u_eff[a]).clone()
            values[:, i] = arm.genes[i].lower + frac * (arm.genes[i].upper - arm.genes[i].lower)
            held.append(arm.encode(values).clamp(0.0, 1.0))
        held = [held[j] for _, j in rows]
        at = polish_arms(problem, [arms[cont[j]] for _, j in rows], u, held, t, targets,
                         iterations, quiet, hold_from=0)  # fmt: skip
        u = at["u"]
        for r, (c, j) in enumerate(rows):
            best_u, best_eff = ends[c]
            a = cont[j]
            mse = torch.where(torch.isfinite(at["mse"][r]), at["mse"][r], math.inf)
            better = mse < best[r]
            best[r] = torch.where(better, mse, best[r])
            if best_u[a] is None:
                best_u[a], best_eff[a] = u[r].clone(), held[r].clone()
            best_u[a] = torch.where(better[:, None], u[r], best_u[a])
            best_eff[a] = torch.where(better[:, None], held[r], best_eff[a])
    for j, a in enumerate(cont):
        gene = arms[a].genes[sizes[a]]
        ratios = [(best[c * len(cont) + j] / winners[a][1]).median() for c in range(len(chains))]
        froms = ["from it", *["from another speed's fits"] * len(others)]
        log(f"joint refit: {arms[a].name}'s {gene.name} continued to "
            + ", ".join(f"{gene.lower + f * (gene.upper - gene.lower):.3g}" for f in fractions)
            + "; training MSE there, as a multiple of its GA winner's (median over folds): "
            + ", ".join(f"{x:.3g} {w}" for x, w in zip(ratios, froms, strict=True)))  # fmt: skip
    return ends


def polish_arms(
    problem,
    arms,
    u_base,
    u_eff,
    t,
    targets,
    iterations: int,
    log=print,
    hold_from: int | None = None,
    resume: dict | None = None,
) -> dict:
    """Levenberg–Marquardt over each arm's baseline and effect genes together (with
    ``hold_from``, the effect genes from that index on held where they start: 0 for the
    baseline genes alone), every arm and fold
    one problem of one batched polish (:func:`torchcell.polish.levenberg_marquardt`).

    ``u_base``: per arm the baseline unit genes ``[F, 7]``; ``u_eff``: per arm the effect's
    unit genes ``[F, g]`` (``None`` for the baseline arm); the curves are simulated at
    times ``t`` and compared with ``targets [F, S]``. Candidates that share baseline genes
    (the effect genes' Jacobian columns, arms at the same point) share one simulation.
    ``resume``: per arm the ``"damping"`` ``[F]`` and ``"reason"`` of an earlier polish of
    the same arms that ended at these genes, to go on with it (one polish in two parts).
    Returns per arm the polished ``u`` and ``u_eff``, the training ``mse [F]``, and the
    polish's ``damping`` and ``reason`` at the end.
    """
    folds = problem.folds
    n_folds, n_arms = len(folds), len(arms)
    n_base = u_base[0].shape[1]
    width = max(len(a.genes) if a is not None else 0 for a in arms)
    x0 = torch.zeros(n_arms * n_folds, n_base + width, dtype=torch.float64)
    for a, arm in enumerate(arms):
        rows = slice(a * n_folds, (a + 1) * n_folds)
        x0[rows, :n_base] = u_base[a]
        if arm is not None:
            x0[rows, n_base : n_base + len(arm.genes)] = u_eff[a]
    arm_of = torch.arange(n_arms).repeat_interleave(n_folds)
    fold_of = torch.arange(n_folds).repeat(n_arms)
    grids = [torch.as_tensor(f.grid, dtype=torch.float64) for f in folds]
    mechanical = torch.tensor([_searches_effect(a) for a in arms])
    until_plain = fit_ends(problem, [a for a in arms if not _searches_effect(a)])
    simulators = _simulators(problem, arms)

    def residual(x, row):
        fold = fold_of[row]
        out = torch.empty(len(x), targets.shape[1], dtype=torch.float64)
        mech = mechanical[arm_of[row]]
        jobs, placed = [], []
        for a in arm_of[row][mech].unique().tolist():
            rows = (arm_of[row] == a).nonzero()[:, 0]
            arm = arms[a]
            # Each distinct point once: a probe of a column the arm has no gene for (the
            # polish is as wide as the widest arm) moves nothing.
            used = torch.cat([x[rows, : n_base + len(arm.genes)], fold[rows, None].to(x)], 1)
            unique, inverse = torch.unique(used, dim=0, return_inverse=True)
            values = arm.decode(unique[:, n_base:-1])
            curves = _curves(problem, unique[:, :n_base], unique[:, -1].long(), t, simulators[a])
            jobs.append((arm, curves, values))
            placed.append((rows, inverse))
        # Every mechanical arm (each start of it too) in one simulation.
        for (rows, inverse), made in zip(placed, evaluate_together(jobs), strict=True):
            out[rows] = made[inverse] - targets[fold[rows]]
        plain = (~mech).nonzero()[:, 0]
        if len(plain) == 0:
            return out
        key = torch.cat([x[plain, :n_base], fold[plain, None].to(x)], 1)
        unique, inverse = torch.unique(key, dim=0, return_inverse=True)
        params, at = problem.params(unique[:, :n_base]), unique[:, -1].long()
        force = simulate_folds(problem, params, at, t, until_plain)
        for j, i in enumerate(plain.tolist()):
            k, a = int(fold[i]), int(arm_of[row][i])
            curve = Curve(folds[k].speed, t, force[inverse[j]], grids[k])
            arm = arms[a]
            genes = x[i : i + 1, n_base : n_base + (len(arm.genes) if arm else 0)]
            values = arm.decode(genes) if arm is not None else None
            out[i] = (arm.apply(curve, values)[0] if arm else grid_curve(curve)) - targets[k]
        return out

    going_on = {}
    if resume is not None:  # arm-major, as the rows
        going_on = {
            "damping": torch.cat(list(resume["damping"])),
            "stopped": [x for reasons in resume["reason"] for x in reasons],
        }
    if hold_from is not None:
        free = n_base + hold_from

        def held(x, row):  # the baseline genes and the free effect genes x [n, free]
            return residual(torch.cat([x, x0[row, free:]], 1), row)

        result = levenberg_marquardt(held, x0[:, :free], iterations=iterations, log=log, **going_on)
        u = torch.cat([result.u, x0[:, free:]], 1).reshape(n_arms, n_folds, -1)
    else:
        result = levenberg_marquardt(residual, x0, iterations=iterations, log=log, **going_on)
        u = result.u.reshape(n_arms, n_folds, -1)
    return {
        "u": [u[a, :, :n_base] for a in range(n_arms)],
        "u_eff": [
            u[a, :, n_base : n_base + len(arm.genes)] if arm is not None else None
            for a, arm in enumerate(arms)
        ],
        "mse": list(result.cost.reshape(n_arms, n_folds)),
        "damping": list(result.damping.reshape(n_arms, n_folds)),
        "reason": [result.reason[a * n_folds : (a + 1) * n_folds] for a in range(n_arms)],
    }


def carried_refit(
    jf: JointFit, name: str, held: torch.Tensor, iterations: int, log=print, free: int = 0,
    continuation: tuple[float, ...] = (),
) -> tuple[Baseline, torch.Tensor]:  # fmt: skip
    """Every fold's baseline genes refitted with effect ``name``'s genes held at ``held
    [F, g]`` (:func:`torchcell.diagnose.gap.carried_genes`: those of the other speeds that
    show the effect), its first ``free`` genes refitted with them (a given effect's, in a
    later round: part of the model the candidate is added to): :func:`held_refit`.
    Returns the refitted baseline and the effect's genes ``[F, g]`` it ended with. Asks
    whether a speed can take the effect at the strength the others found
    (:func:`gap.with_carried`).

    With ``continuation`` (fractions, :func:`continuation_fractions`) a mechanical arm's
    refit (a composed arm with a mechanical part too) has a third start, the end of a trace
    to ``held`` (:func:`_traced_to`): a fold whose own fit absorbed the effect at a small
    size does not reach a fit at the carried size in one jump (seed 54, session 38: the
    120 µm/s folds lost 35 % held out under the 100 µm/s β of 100, which their embryos
    carry too), as the arm's own search did not without its size continuation."""
    starts, later = (), "its arm's baseline genes"
    if continuation and jf.effects[name].kind == "mechanical":
        starts = (_traced_to(jf, name, held, continuation, free),)
        later = [later, CARRIED_TRACE]
    refit, values, _ = held_refit(jf, name, held, iterations, log, free, starts, later)
    return refit, values


# The carried refit's third start (:func:`carried_refit`), by name.
CARRIED_TRACE = "its continuation to the carried genes"


def carried_refit_starts(continuation: int) -> str:
    """Where a refit with ``continuation`` values starts a mechanical effect's carried
    refit (kept in the report; before session 38 from the first two alone)."""
    two = "its before arm and its effect arm"
    return f"{two}, and {CARRIED_TRACE}" if continuation else two


def _traced_to(jf: JointFit, name: str, held: torch.Tensor, fractions, free: int) -> torch.Tensor:
    """Per fold the unit baseline genes ``[F, 7]`` at the end of a trace from effect arm
    ``name``'s fit to its effect genes ``held [F, g]``: the effect genes (from the
    ``free``-th on) moved each of ``fractions`` of the way in turn (in the genes' unit
    coordinates), the baseline genes (and the first ``free`` effect genes) refitted by
    :data:`CONTINUATION_ITERATIONS` of Levenberg–Marquardt at each from where the last
    ended; one batched polish per step, as :func:`size_continuation`'s."""
    arm, problem = jf.effects[name], jf.before.problem
    _, u, t, targets = _refit_inputs(jf, name)
    origin = arm.encode(jf.values[name]).clamp(0.0, 1.0)
    to = arm.encode(held).clamp(0.0, 1.0)
    quiet = lambda *_: None  # noqa: E731
    step = origin.clone()
    for frac in fractions:
        step[:, free:] = origin[:, free:] + frac * (to[:, free:] - origin[:, free:])
        at = polish_arms(problem, [arm], [u], [step], t, targets, CONTINUATION_ITERATIONS,
                         quiet, hold_from=free)  # fmt: skip
        u, step = at["u"][0], torch.cat([at["u_eff"][0][:, :free], step[:, free:]], 1)
    return u


def held_refit(
    jf: JointFit, name: str, held: torch.Tensor, iterations: int, log=print, free: int = 0,
    starts=(), later: str | list[str] = "its arm's baseline genes",
) -> tuple[Baseline, torch.Tensor, torch.Tensor]:  # fmt: skip
    """Every fold's baseline genes (and effect ``name``'s first ``free`` genes) refitted
    with its other genes held at ``held [F, g]``: Levenberg–Marquardt, ``iterations`` of
    it, from the fold's before arm, from its ``name`` arm and from each of ``starts``
    (further unit baseline genes ``[F, 7]``), the better end kept (the log names the folds
    where a ``later`` start won: one name for all, or one per later start). Returns the
    refitted baseline, the effect's genes ``[F, g]`` it ended with and its training MSE
    ``[F]``."""
    before, arm = jf.before, jf.effects[name]
    problem = before.problem
    u_before, u_arm, t, targets = _refit_inputs(jf, name)
    polished = polish_from_starts(
        problem, [arm], [[u] for u in [u_before, u_arm, *starts]],
        [arm.encode(held).clamp(0.0, 1.0)], t, targets, iterations, log, hold_from=free,
        later=later,
    )  # fmt: skip
    params = problem.params(polished["u"][0])
    force = simulate_folds(problem, params, torch.arange(len(problem.folds)), before.t_s)
    values = torch.cat([arm.decode(polished["u_eff"][0])[:, :free], held[:, free:]], 1)
    return Baseline(problem, params, before.t_s, force), values, polished["mse"][0]


def _refit_inputs(jf: JointFit, name: str):
    """What a refit of effect arm ``name``'s folds with its genes held starts from and fits
    to (:func:`held_refit`, :func:`_traced_to`): the unit baseline genes ``[F, 7]`` of the
    fold's before arm and of its ``name`` arm, the times its curves are simulated at, and
    the folds' training targets ``[F, S]``."""
    problem = jf.before.problem
    u_before, u_arm = (
        ga.encode(b.params, problem.lower, problem.upper).clamp(0.0, 1.0)
        for b in (jf.before, jf.after[name])
    )
    return u_before, u_arm, fit_times(jf.before, [jf.effects[name]]), fold_targets(problem.folds)


def _key(u: torch.Tensor) -> bytes:
    return u.numpy().tobytes()


def _simulated_curves(folds, force: torch.Tensor, fold: torch.Tensor, t) -> list[Curve]:
    """Curves of simulated forces ``force [n, T]`` at times ``t`` on the folds ``fold [n]``,
    read at their training grids."""
    return [
        Curve(folds[k].speed, t, force[i], torch.as_tensor(folds[k].grid))
        for i, k in enumerate(fold.tolist())
    ]


def _simulators(problem, arms) -> list:
    """Per arm of ``arms`` the simulator of its curves where it is a mechanical effect
    (``None`` for the others): :func:`simulate_folds`, each fold as far as the arm reads it
    (:func:`fit_ends`). Arms that read as far share one, so that :func:`evaluate_together`
    simulates them in one batch."""
    shared: dict[tuple, functools.partial] = {}
    out = []
    for arm in arms:
        if not _searches_effect(arm):
            out.append(None)
            continue
        until = fit_ends(problem, [arm])
        key = tuple(until.tolist())
        out.append(shared.setdefault(key, functools.partial(simulate_folds, problem, until=until)))
    return out


def _curves(problem, u: torch.Tensor, fold: torch.Tensor, t, simulator) -> list[Curve]:
    """Curves of baseline unit genes ``u [n, 7]`` on the folds ``fold [n]``, at times ``t``,
    read at their training grids, not yet simulated: for a mechanical effect's
    :func:`~torchcell.diagnose.effects.evaluate`, which simulates them with its genes by
    ``simulator`` (:func:`_simulators`)."""
    params = problem.params(u)
    return [
        Curve(
            problem.folds[k].speed,
            t,
            torch.full_like(t, math.nan),
            torch.as_tensor(problem.folds[k].grid, dtype=torch.float64),
            genes=params[i],
            fold=k,
            simulate=simulator,
        )
        for i, k in enumerate(fold.tolist())
    ]


def _evaluate_mechanical(base, arms, u, fold, targets, t, found) -> list[torch.Tensor]:
    """Per mechanical arm of ``arms``, the training MSE ``[n]`` of its individuals ``u[a]
    [n, 7 + g]`` (baseline and effect genes together) on the folds ``fold[a] [n]``, inf
    where the simulation failed; every arm in one batch. Records each individual's effect
    genes in the arm's ``found[a]``."""
    n_base = base.params.shape[1]
    simulators = _simulators(base.problem, arms)
    jobs = [
        (arm, _curves(base.problem, x[:, :n_base], fo, t, sim), arm.decode(x[:, n_base:]))
        for arm, x, fo, sim in zip(arms, u, fold, simulators, strict=True)
    ]
    out = []
    for force, x, fo, seen in zip(evaluate_together(jobs), u, fold, found, strict=True):
        mse = ((force - targets[fo]) ** 2).mean(1)
        for i in range(len(x)):
            seen[(int(fo[i]), _key(x[i]))] = x[i, n_base:]
        out.append(torch.where(torch.isfinite(mse), mse, math.inf))
    return out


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
