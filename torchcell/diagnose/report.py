"""One call for the whole gap diagnosis of a CSV: baseline fit, residuals, effect refits, report."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch

from torchcell import figures, ga
from torchcell.diagnose import absorption, effects, gap, joint, ripple
from torchcell.diagnose.residuals import (
    LITTLE_ROOM_PCT,
    analyze_residuals,
    gap_budget,
    has_room,
    held_out_residuals,
    with_before_model,
)
from torchcell.diagnose.synthetic import generating_genes
from torchcell.provenance import code_version
from torchcell.runner import RunSettings, file_sha256, load_run, run


def _baseline_fit(
    data, out: Path, loocv, mesh, ga_config, restarts, polish, smooth_window, seed, device, log
) -> Path:
    if loocv:
        path = Path(loocv)
        if not (path / "results.json").exists():
            raise ValueError(f"--loocv: {path / 'results.json'} not found")
        _check_smoothing(path, smooth_window)
        return path
    logdir = out / "loocv"
    if (logdir / "results.json").exists():
        _check_smoothing(logdir, smooth_window)
        log(f"reusing the finished baseline fit in {logdir}")
        return logdir
    settings = RunSettings(
        data=str(data),
        data_sha256=file_sha256(data),
        mesh=mesh,
        ga=ga_config,
        seed=seed,
        restarts=restarts,
        polish=polish,
        smooth_window=smooth_window,
    )
    resume = (logdir / "checkpoint.pt").exists()
    run(settings, logdir, device=device, resume=resume, log=log)
    return logdir


def _check_smoothing(logdir: Path, smooth_window: int) -> None:
    """A reused baseline fit must have smoothed its curves as asked (runs before the
    setting existed smoothed with 5 samples)."""
    theirs = json.loads((logdir / "results.json").read_text())["settings"].get("smooth_window", 5)
    if theirs != smooth_window:
        raise ValueError(
            f"{logdir}: its baseline fit smoothed the force with a {theirs}-sample moving "
            f"average, not {smooth_window} as asked (--smooth-window {theirs} to reuse it)"
        )


def diagnose(
    data,
    out,
    effect_names=None,
    *,
    loocv=None,
    mesh: str = "12x24",
    population: int = 12,
    baseline_generations: int = 12,
    restarts: int = 4,
    polish: int = 10,
    smooth_window: int = 5,
    generations: int = 30,
    refit: str = "joint",
    joint_population: int = 8,
    joint_generations: int = 4,
    seed: int = 0,
    device: str = "cpu",
    detect: bool = True,
    shape_gain_pct: float | None = None,
    continuation: int = joint.CONTINUATION_VALUES,
    log=print,
) -> dict:
    """Diagnose the gap of ``data`` (a CSV in the data schema) into folder ``out``; return
    the payload written to ``out/report.json`` (``out/report.md`` says it in words).

    ``refit`` is how each effect is fitted: ``"joint"`` (default; the baseline genes
    refitted with it, :mod:`torchcell.diagnose.joint`, an outer GA of
    ``joint_population × joint_generations`` per arm) or ``"profile"`` (the baseline genes
    held at the fold's fit: cheaper, blind to effects the baseline fit absorbed).
    ``generations`` is the effect GA's (profile fits, inner fits' budget and bootstrap).

    The baseline fit (unless ``loocv`` names a finished one) is ``restarts`` GAs of
    ``population × baseline_generations`` per fold, each winner polished by ``polish``
    Levenberg–Marquardt iterations (:mod:`torchcell.runner`); a joint refit polishes every
    arm by as many. A diagnosis is only as good as the baseline fit's convergence: an
    unconverged fit leaves a misfit that any effect can patch.

    ``detect``: also say which candidates these data could show at all
    (:func:`torchcell.diagnose.absorption.detectability`: the baseline refitted, as it was
    fitted, to clean curves of each effect at a strong probe strength).

    ``shape_gain_pct``: criterion (a) read on the curve's shape as well, a speed showing an
    effect where its shape's held-out gain reaches that (%) with the left-out embryos
    bearing it out (:func:`torchcell.diagnose.gap.with_shape_gain`); ``None`` (default):
    the shape is reported, not judged.

    ``continuation``: the values of each mechanical arm's size that the joint refit holds
    in a continuation before its polish (:func:`torchcell.diagnose.joint.size_continuation`;
    0: none)."""
    thresholds = gap.with_shape_gain(shape_gain_pct)
    if refit not in REFITS:
        raise ValueError(f"diagnose: refit must be one of {REFITS}; got {refit!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(effect_names) if effect_names is not None else effects.implemented()
    chosen = [effects.get(n) for n in names]
    clock = _Clock()
    code = code_version()  # at the start: the code that runs it, whatever happens meanwhile
    baseline_ga = ga.GAConfig(population=population, max_generations=baseline_generations)
    loocv_dir = _baseline_fit(
        data, out, loocv, mesh, baseline_ga, restarts, polish, smooth_window, seed, device, log
    )
    clock.lap("baseline_fit")
    results, problem = load_run(loocv_dir, device)
    folds = problem.folds

    log("where the gap lies: held-out residuals ...")
    report = analyze_residuals(held_out_residuals(problem, results["folds"]))
    figures.residual_figures(report, out / "residuals")
    raw_ripple = ripple.scan_file(data, folds[0].smooth_window, sorted({f.speed for f in folds}))
    figures.ripple_figure(raw_ripple, out / "residuals" / "raw_ripple.png")
    clock.lap("residuals")

    log(f"which effect: {refit} refits of each candidate ...")
    base = gap.baseline(problem, results["folds"])
    cfg = ga.GAConfig(population=20, max_generations=generations, tolerance=0.0)
    refit_summary = {"mode": refit}
    later_rounds = []
    if refit == "profile":
        fits = [gap.fit_effect(base, e, cfg, seed) for e in chosen]
        ranking = gap.judge(fits, folds, effects.REGISTRY, thresholds)
        clock.lap("profile_refits_and_verdicts")
    else:
        outer = ga.GAConfig(
            population=joint_population, max_generations=joint_generations, tolerance=0.0
        )
        inner = ga.GAConfig(population=16, max_generations=max(1, generations // 2), tolerance=0.0)
        rounds = _joint_rounds(
            base, chosen, outer, inner, cfg, polish, seed, out, log, clock, thresholds,
            continuation=continuation,
        )  # fmt: skip
        ranking, jf = rounds[0]["ranking"], rounds[0]["fit"]
        later_rounds = [{"given": r["given"], "ranking": r["ranking"]} for r in rounds[1:]]
        refit_summary.update(
            {
                "outer_population": joint_population,
                "outer_generations": joint_generations,
                "polish_iterations": polish,
                "continuation": list(joint.continuation_fractions(continuation)),
                "continuation_starts": joint.continuation_starts(continuation),
                # the starts of criterion (a)'s carried refit of a mechanical effect
                "carried_refit_starts": joint.carried_refit_starts(continuation),
                "inner_population": inner.population,
                "inner_generations": inner.max_generations,
                "train_mse_loocv_fit_mN2": float(gap.training_mse(base).mean()),
                "train_mse_mN2": {n or "baseline": float(m.mean()) for n, m in jf.mse.items()},
                # per arm, on how many folds its polish ended best from each start
                "polished_from": {
                    n or "baseline": {x: starts.count(x) for x in dict.fromkeys(starts)}
                    for n, starts in jf.polished_from.items()
                },
            }
        )
    visibility = None
    if detect and ranking:
        log("what these data can show: the baseline refitted to each effect's probe ...")
        heldout = {
            float(k): v["heldout_rmse_before_mN"] for k, v in ranking[0]["per_speed"].items()
        }
        visibility = absorption.detectability(
            names,
            generating_genes(loocv_dir),
            folds,
            heldout,
            problem.mesh,
            baseline_ga,
            restarts,
            polish,
            seed,
            problem.dt,
            log=lambda *_: None,
        )
        clock.lap("detectability")
    accepted = [r for r in ranking if r["verdict"] == "accepted"]
    added = [  # the candidate a later round accepted: the last part of its composed name
        r for rnd in later_rounds for r in rnd["ranking"] if r["verdict"] == "accepted"
    ]
    not_tested = [
        {"effect": e.name, "kind": e.kind, "why": "not implemented in the simulator"}
        for e in effects.REGISTRY.values()
        if not e.implemented
    ]
    payload = {
        "data": str(data),
        "baseline_fit": str(loocv_dir),
        "smooth_window": folds[0].smooth_window,
        "top_effect": accepted[0]["effect"] if accepted else None,
        # the speeds it is accepted at, where not every speed (gap.judge's speed-specific rule)
        "top_effect_at_speeds": accepted[0].get("accepted_at_speeds") if accepted else None,
        # where it acts as far as the data say: every speed, some speeds, or undetermined
        "top_effect_scope": accepted[0]["scope"] if accepted else None,
        "ranking": ranking,
        "accepted_in_turn": [r["effect"].split("+")[-1] for r in accepted[:1] + added],
        # per entry, the speeds it is accepted at where not every speed
        "accepted_in_turn_at_speeds": [r.get("accepted_at_speeds") for r in accepted[:1] + added],
        "accepted_in_turn_scope": [r["scope"] for r in accepted[:1] + added],
        "later_rounds": later_rounds,
        "not_tested": not_tested,
        "detectability": visibility,
        "refit": refit_summary,
        "thresholds": thresholds,
        "gap_budget": with_before_model(
            gap_budget(results["folds"]), before_model_heldout(ranking)
        ),
        "residuals": report.as_dict(),
        "raw_ripple": [s.as_dict() for s in raw_ripple],
        "validation_on_withheld_effect_data": "see experiments/validate_diagnosis.py",
        "elapsed_s": clock.total(),
        "stage_s": clock.stages,
        "code": code,  # which code judged it
    }
    (out / "report.json").write_text(json.dumps(payload, indent=2))
    (out / "report.md").write_text(_markdown(payload, report, raw_ripple))
    return payload


REFITS = ("joint", "profile")


class _Clock:
    """Wall-clock seconds of a diagnosis's stages, in the order they ran (``stages``; a
    resumed stage counts only its resumed part)."""

    def __init__(self):
        self.start = self.last = time.perf_counter()
        self.stages: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.stages[stage] = now - self.last
        self.last = now

    def total(self) -> float:
        return time.perf_counter() - self.start


def _joint_rounds(
    base,
    chosen,
    outer,
    inner,
    cfg,
    polish,
    seed,
    out: Path,
    log,
    clock=None,
    thresholds=gap.THRESHOLDS,
    continuation: int = 0,
) -> list[dict]:
    """Joint refits and verdicts of the candidates, then, while one is accepted, of the rest
    on top of it (each round's before is the model with the effects accepted so far,
    composed in the order accepted; one accepted at some speeds only acts at those speeds
    only, :func:`~torchcell.diagnose.effects.at_speeds`, its genes at the other speeds'
    folds set to their null, idle, a mechanical one's extension columns there too).
    Returns per round the given effect's name, the
    :class:`~torchcell.diagnose.joint.JointFit` and the ranking; ``clock`` (a
    :class:`_Clock`) times each round's refit and verdicts; ``thresholds`` decide both the
    carried refits and the verdicts."""
    clock = clock or _Clock()
    rounds, given, given_values, remaining = [], None, None, list(chosen)
    while remaining:
        r = len(rounds) + 1
        name = "joint_checkpoint.pt" if r == 1 else f"joint_checkpoint_round{r}.pt"
        if given is not None:
            log(f"round {r}: the remaining candidates on top of {given.name} ...")
        jf = joint.joint_refit(
            base,
            remaining,
            outer,
            inner,
            seed,
            checkpoint=out / name,
            log=log,
            polish=polish,
            given=given,
            given_values=given_values,
            continuation=continuation,
        )
        clock.lap(f"round{r}_refit")
        # For the bootstrap's baseline refits: the derivative of the before model's curve.
        jacobian = gap.baseline_jacobian(jf.before, effect=given, values=jf.values.get(None))
        arms = jf.effects
        fits = []
        for n, arm in arms.items():
            values_before = None if given is None else effects.with_null_rest(arm, jf.values[None])
            fits.append(
                gap.assess(
                    jf.before,
                    jf.after[n],
                    arm,
                    jf.values[n],
                    jf.mse[None],
                    jf.mse[n],
                    cfg,
                    seed,
                    jacobian=jacobian,
                    given=given,
                    values_before=values_before,
                )  # fmt: skip
            )
        traced = joint.continuation_fractions(continuation)
        fits = [_carried(jf, fit, given, polish, log, thresholds, traced) for fit in fits]
        ranking = gap.judge(fits, base.problem.folds, {**effects.REGISTRY, **arms}, thresholds)
        clock.lap(f"round{r}_verdicts")
        rounds.append({"given": given.name if given else None, "fit": jf, "ranking": ranking})
        top = next((x for x in ranking if x["verdict"] == "accepted"), None)
        if top is None:
            break
        part = dict(zip(arms, remaining, strict=True))[top["effect"]]  # the candidate itself
        speeds = top.get("accepted_at_speeds")
        given_values = jf.values[top["effect"]].clone()
        base = jf.after[top["effect"]]
        if speeds:
            part = effects.at_speeds(part, speeds)
            idle = ~effects.acts_at([f.speed for f in base.problem.folds], speeds)
            n_prev = given_values.shape[1] - len(part.genes)
            given_values[idle, n_prev:] = part.null(int(idle.sum())).to(given_values)
            if n_prev:  # the effects accepted before it: as the before arm has them there
                given_values[idle, :n_prev] = jf.values[None][idle].to(given_values)
            # the other speeds' folds start from the model without it: the before arm
            keep = idle[:, None]
            base = gap.Baseline(
                base.problem,
                torch.where(keep, jf.before.params, base.params),
                base.t_s,
                torch.where(keep, jf.before.force_mN, base.force_mN),
            )
            log(f"{top['effect']} accepted at {effects.speeds_text(speeds)} µm/s only: "
                "the later rounds build on it there, the baseline at the other speeds")  # fmt: skip
        given = part if given is None else effects.compose(given, part)
        remaining = [e for n, e in zip(arms, remaining, strict=True) if n != top["effect"]]
    return rounds


def _carried(jf, fit, given, iterations: int, log, thresholds=gap.THRESHOLDS, traced=()):
    """``fit`` with its carried refit (:func:`torchcell.diagnose.gap.with_carried`) where
    some speed shows the effect and there is another to carry it to: every fold's baseline genes refitted under the effect
    genes of the other speeds that show it, for criterion (a)'s transfer (every speed
    shows it) or consistency refit (some do); as it is otherwise. The refit runs
    ``iterations`` of Levenberg–Marquardt (the polish's; with 0 it only picks the better of
    its starts; ``traced``: the continuation's fractions, for a mechanical effect's third
    start, :func:`torchcell.diagnose.joint.carried_refit`). In a later round the given effect's genes are refitted with the
    baseline genes (the model the candidate is added to), the candidate's held. A later
    round starts from each fold's own joint-refit genes, not from this refit's (its GA and
    polish refit them anyway). The speeds that show it are those of
    :func:`~torchcell.diagnose.gap.shown_at` under ``thresholds``, as the verdicts'."""
    folds = jf.before.problem.folds
    speeds = [f.speed for f in folds]
    shown = gap.shown_at(fit, folds, thresholds)
    receiving = gap.receiving_speeds(speeds, shown)
    if not receiving:  # no speed shows it, or one speed only and nothing to carry it to
        return fit
    arm = jf.effects[fit.effect]
    to = effects.speeds_text(receiving)
    log(f"{fit.effect}: shown at {effects.speeds_text(shown)} µm/s; refitting the "
        f"baseline genes at {to} µm/s under its genes from the other speeds ...")  # fmt: skip
    held = gap.carried_genes(arm, jf.values[fit.effect], speeds, shown, given)
    free = 0 if given is None else len(given.genes)  # the model it is added to: refitted
    refit, held = joint.carried_refit(jf, fit.effect, held, iterations, log, free, traced)
    return gap.with_carried(fit, arm, refit, held)


def _refit_lines(refit: dict) -> list[str]:
    if refit["mode"] != "joint":
        return ["The baseline genes are held at each fold's fit (a profile fit).", ""]
    mse = ", ".join(f"{k} {v:.3g}" for k, v in refit["train_mse_mN2"].items())
    return [
        f"Joint refits: an outer GA of {refit['outer_population']} × "
        f"{refit['outer_generations']} generations over the baseline genes per effect (a "
        "mechanical effect's genes with them), and for the baseline alone (the 'before'), "
        "each from the fold's fit; for an output effect inner GAs of "
        f"{refit['inner_population']} × {refit['inner_generations']} over its genes; "
        f"then {refit.get('polish_iterations', 0)} Levenberg–Marquardt iterations over all "
        "genes of every arm" + _continuation_words(refit.get("continuation", [])) + ". "
        f"Mean training MSE (mN²): LOOCV fit {refit['train_mse_loocv_fit_mN2']:.3g}; "
        f"after refit {mse}." + _continued_words(refit),
        "",
    ]


def _continued_words(refit: dict) -> str:
    """Which arms' polish ended best from their size's continuation, on how many folds
    (nothing where there was no continuation)."""
    polished_from = refit.get("polished_from", {})
    if not refit.get("continuation") or not polished_from:
        return ""
    own, other = joint.START_NAMES[2:4]
    won = {
        arm: (c.get(own, 0), c.get(other, 0))
        for arm, c in polished_from.items()
        if c.get(own) or c.get(other)
    }
    if not won:
        return " No arm's polish ended best from its size's continuation."
    n = sum(next(iter(polished_from.values())).values())
    ends = ", ".join(
        f"{arm} on {k + j} of {n} folds"
        + (f" ({j} of them from another speed's fits)" if j else "")
        for arm, (k, j) in won.items()
    )
    return f" Polished best from its size's continuation: {ends}."


def _continuation_words(fractions) -> str:
    if not fractions:
        return ""
    at = " and ".join(f"{f:.3g}" for f in fractions)
    return (
        ", each mechanical arm's also from the ends of a continuation in its size (held at "
        f"{at} of its range in turn, the baseline genes refitted to each, from its GA winner "
        "and from each other speed's fits)"
    )


def _ranking_table(ranking) -> list[str]:
    lines = [
        "| effect | verdict | held-out RMSE before → after (mN) | reduction | per speed (reduction, its paired sign-flip p over the left-out embryos, with genes carried from the other speeds, signature drop) | bootstrap p ≤ 0.05 in | fitted (median over the folds of the speeds that show it, or all) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in ranking:
        refitted = any("carried_reduction_pct" in v for v in r["per_speed"].values())
        partial = refitted and len(r["shown_at_speeds"]) < len(r["per_speed"])
        per = "; ".join(_speed_cell(s, v, refitted) for s, v in r["per_speed"].items())
        bound = r.get("params_at_bound", {})  # (older reports: not given)
        params = ", ".join(
            f"{k} {v:.3g} [{r['params_interval'][k][0]:.3g}, {r['params_interval'][k][1]:.3g}]"
            + (f" (at its {bound[k]} bound)" if k in bound else "")
            for k, v in r["params"].items()
        )
        if r.get("amplitude_before_smoothing_mN") is not None:
            params += f"; A before the moving average {r['amplitude_before_smoothing_mN']:.3g} mN"
        verdict = r["verdict"] + (f" — {r['failed']}" if r.get("failed") else "")
        if r.get("gain_at_speeds"):
            verdict += (
                f" (its gain here with the effect at "
                f"{effects.speeds_text(r['gain_at_speeds'])} µm/s only: speed-specific; "
                f"shared by every speed it is rejected, {r['shared_failed']}, "
                f"{r['shared_reduction_pct']:.1f} %)"
            )
        elif partial:
            verdict += f" (shown at {effects.speeds_text(r['shown_at_speeds'])} µm/s only)"
        if r["verdict"] == "ambiguous":
            verdict += f" — cannot be told from {r['confused_with']}; {r['separating_experiment']}"
        lines.append(
            f"| {r['effect']} | {verdict} | {r['heldout_rmse_before_mN']:.4f} → {r['heldout_rmse_after_mN']:.4f} | "
            f"{r['reduction_pct']:.1f} % | {per} | {r['lr_wins']} of {r['lr_folds']} folds | {params} |"
        )
    return lines


def _shape_lines(ranking, thresholds) -> list[str]:
    """The held-out gain of the curves' shape (each prediction scaled to its left-out
    embryo, :func:`torchcell.diagnose.gap._heldout_rmse`): reported, and judged where
    ``min_shape_reduction_pct`` is set (older reports: not given, or never judged)."""
    rows = [r for r in ranking if any("shape_p_value" in v for v in r["per_speed"].values())]
    if not rows:
        return []
    need = thresholds.get("min_shape_reduction_pct")
    how = (
        "**reported, not judged**; no criterion reads it."
        if need is None
        else f"**judged**: criterion (a) counts a speed as showing an effect also where its "
        f"shape gains {need:g} % at least, the left-out embryos bearing it out (paired p ≤ "
        f"{thresholds['heldout_alpha']:g}); a speed shown so and not by the plain gain is "
        "marked *shown by the shape*."
    )
    lines = [
        "",
        "Held-out error of the shape (each prediction first scaled by the one factor that fits "
        f"its left-out embryo best, so that the embryo's own stiffness is set aside): {how}",
        "",
        "| effect | per speed: shape RMSE before → after (mN), reduction, paired p |",
        "|---|---|",
    ]
    for r in rows:
        cells = "; ".join(
            f"{s}: {v['shape_rmse_before_mN']:.4f} → {v['shape_rmse_after_mN']:.4f}, "
            f"{v['shape_reduction_pct']:.1f} %, p {v['shape_p_value']:.2g}"
            + (", *shown by the shape*" if v.get("shown_by_shape") else "")
            for s, v in r["per_speed"].items()
        )
        lines.append(f"| {r['effect']} | {cells} |")
    return lines


def _speed_cell(speed: str, v: dict, refitted: bool) -> str:
    """One speed's part of the ranking table's per-speed column; ``refitted``: the baseline
    genes were refitted under the carried genes at the speeds they were carried to."""
    raw = f"{v['transfer_reduction_pct']:.1f} % with the other speed's genes"
    if "carried_reduction_pct" in v:
        loss_p = v.get("carried_loss_p_value")  # (older reports: no paired test of a loss)
        borne = "" if loss_p is None or v["shows_effect"] else f", a loss's paired p {loss_p:.2g}"
        carried = (
            f"{v['carried_reduction_pct']:.1f} % with the genes of the other speeds that show "
            f"it, baseline genes refitted{borne}; raw {raw}"
        )
    else:  # from a speed that cannot fix the genes where others were refitted: not asked
        carried = raw + (", not asked" if refitted else "")
    p = v.get("heldout_p_value")  # (older reports: no paired test)
    paired = "" if p is None else f", paired p {p:.2g}"
    if v.get("shown_by_shape"):  # (--shape-gain: the plain gain does not show it here)
        paired += f"; shown by the shape, {v['shape_reduction_pct']:.1f} %"
    return (
        f"{speed}: {v['reduction_pct']:.1f} %{paired} ({carried}), "
        f"{v['signature_drop_pct']:.0f} %{_weak(v)}"
    )


def _weak(v: dict) -> str:
    """Words for a speed that shows an effect where criterion (c) was not asked, its gain
    there being weak (:func:`torchcell.diagnose.gap._signature_speeds`); older reports do
    not say."""
    weak = v["shows_effect"] and not v.get("signature_asked", True)
    return " (not asked: the gain here is weak)" if weak else ""


def _too_few_lines(ranking, thresholds) -> list[str]:
    """A warning for each speed with too few left-out embryos for criterion (a)'s paired
    test ever to reach its p (the smallest p of n embryos is 2⁻ⁿ)."""
    if not ranking:
        return []
    out = []
    for speed, v in ranking[0]["per_speed"].items():
        n = len(v.get("embryos", ()))  # (older reports: not recorded)
        if n and 2.0**-n > thresholds["heldout_alpha"]:
            out.append(
                f"**At {speed} µm/s only {n} left-out embryos**: the paired test of criterion "
                f"(a) cannot reach p ≤ {thresholds['heldout_alpha']:g} with fewer than "
                f"{math.ceil(-math.log2(thresholds['heldout_alpha']))}, so no effect can be "
                "shown there."
            )
    return ["", *out] if out else []


def _detectability_lines(rows) -> list[str]:
    lines = [
        "## What these data can show",
        "",
        "Each candidate at a strong probe strength (at or near the edge of its bounds), on clean",
        "curves made from this fit's genes with these data's penetration depths, and the",
        "baseline refitted to them alone, as it was fitted here. What the refit leaves is all",
        "that any fit can see of the effect. It is *visible* at a speed where that, removed,",
        f"would gain {gap.THRESHOLDS['min_reduction_pct']:g} % of the held-out RMSE (criterion "
        "(a)'s floor, which it asks of one speed at least, with the left-out embryos bearing",
        "it out); a candidate visible at no speed even at its probe cannot be accepted on data",
        "like these, whatever its true size: the baseline genes mimic it.",
        "",
        "| effect | probe | per speed: change → left by the refit (needed) (mN RMS) | visible |",
        "|---|---|---|---|",
    ]
    for r in rows:
        per = "; ".join(
            f"{s}: {v['change_mN']:.4f} → {v['left_mN']:.4f} ({v['needed_mN']:.4f})"
            for s, v in r["per_speed"].items()
        )
        lines.append(f"| {r['effect']} | {r['probe']} | {per} | {_visible_cell(r)} |")
    return lines + [""]


def _visible_cell(row: dict) -> str:
    """Where the detectability table's candidate is visible: "no", or the speeds."""
    if not row["visible"]:
        return "no"
    at = row.get("visible_at")  # (older reports: visible at every speed)
    return "at " + effects.speeds_text(at) + " µm/s" if at else "yes"


def before_model_heldout(ranking) -> dict[str, float]:
    """Per speed the held-out RMSE (mN) of the before model, the refitted baseline every
    candidate in ``ranking`` (a round-1 ranking) is compared with; ``{}`` for no ranking."""
    if not ranking:
        return {}
    return {s: v["heldout_rmse_before_mN"] for s, v in ranking[0]["per_speed"].items()}


def _room_lines(budget: dict, top, floor: float = gap.THRESHOLDS["min_reduction_pct"]) -> list[str]:
    """The gap budget in words: the speeds whose scatter leaves an effect little room to gain
    held out (:data:`~torchcell.diagnose.residuals.LITTLE_ROOM_PCT`); the speeds whose room
    the refitted baseline took, leaving less than criterion (a)'s ``floor`` (%) for any
    candidate (:func:`~torchcell.diagnose.residuals.with_before_model`); and, where no
    candidate is accepted, the room that none took."""

    def left(s):
        return budget[s].get("before_model_max_reduction_pct")

    def share(speeds):
        parts = []
        for s in speeds:
            v = budget[s]["max_reduction_pct"]
            part = f"{v:.1f} % at {s} µm/s" if v > 0 else f"nothing at {s} µm/s ({v:.1f} %)"
            if left(s) is not None:
                part += f" ({left(s):.1f} % after the refit)"
            parts.append(part)
        return ", ".join(parts)

    little = [s for s, b in budget.items() if not has_room(b["max_reduction_pct"])]
    taken = [s for s in budget if s not in little and left(s) is not None and left(s) < floor]
    room = [s for s in budget if s not in little and s not in taken]
    out = []
    if little:
        out.append(
            f"**Little room at {', '.join(little)} µm/s** (a gap budget under "
            f"{LITTLE_ROOM_PCT:g} %): of the held-out RMSE, a perfect model of each fold's "
            f"training mean would remove {share(little)}; the rest is the embryos' scatter, and "
            "an effect they all carry can hide in it: so small a gain needs more embryos for "
            "the paired test to show it, not another candidate."
        )
    if taken:
        out.append(
            f"**Room the refitted baseline took at {', '.join(taken)} µm/s**: of the "
            f"leave-one-out fit's held-out RMSE, a perfect model of the training mean would "
            f"remove {share(taken)}: the baseline refitted for the candidates, which each is "
            f"compared with, comes within that of the training mean by itself, under "
            f"criterion (a)'s {floor:g} % floor, so no candidate could show a gain there."
        )
    if room and not top:
        out.append(
            f"**Room that no candidate took at {', '.join(room)} µm/s**: of the held-out RMSE, "
            f"a perfect model of the training mean would remove {share(room)}, so the mean "
            "curve is missed by something none of the candidates explains: an effect outside "
            "the catalogue, or one that these criteria could not show."
        )
    return [*out, ""] if out else []


def _budget_row(speed: str, b: dict) -> str:
    """One speed's row of the gap budget's table (``–`` where the before model is not kept)."""
    before = b.get("before_model_heldout_rmse_mN")
    after = "| – | – |" if before is None else (
        f"| {before:.4f} | {b['before_model_max_reduction_pct']:.1f} % |"
    )  # fmt: skip
    return (
        f"| {speed} | {b['heldout_rmse_mN']:.4f} | {b['baseline_rmse_mN']:.4f} | "
        f"{b['model_to_training_mean_rmse_mN']:.4f} | {b['max_reduction_pct']:.1f} % {after}"
    )


def _undetermined_lines(ranking) -> list[str]:
    """Words for an accepted or ambiguous effect whose scope the data leave open
    (``scope`` "undetermined", :func:`torchcell.diagnose.gap._scope`)."""
    out = []
    for r in ranking:
        if r.get("scope") != "undetermined":
            continue
        shown = effects.speeds_text(r["shown_at_speeds"])
        others = ", ".join(s for s, v in r["per_speed"].items() if not v["shows_effect"])
        out += [
            f"**Where {r['effect']} acts is undetermined**: it is shown at {shown} µm/s only; "
            f"at {others} µm/s its genes neither gain nor lose beyond the limits, the baseline "
            f"genes there taking it up, so one model for every speed ({r['verdict']}, as in "
            f"the table) and one for {shown} µm/s alone fit these data alike. As an effect of the "
            f"setup it may be of the {shown} µm/s recordings only; recording the speeds "
            "interleaved in one session would tell.",
            "",
        ]
    return ["", *out] if out else []


def _edge_lines(ranking) -> list[str]:
    """Words for an effect rejected by criterion (e) alone (it passed (a)-(c)): a fitted gene
    at a bound that is the edge of what the effect is (``gap._criterion_e``)."""
    out = []
    for r in ranking:
        if r.get("failed_criteria") != ["e"] or r["verdict"] != "rejected":
            continue
        out += [
            f"**{r['effect']} gains {r['reduction_pct']:.1f} % and passes (a)–(c), but is "
            f"rejected by (e)**: {r['failed'][4:]}. The gain is the data's, the effect is not: "
            "what takes it up is something this candidate can only mimic at its edge, an effect "
            "outside the catalogue or a misfit of the model.",
            "",
        ]
    return ["", *out] if out else []


def _resting_on_failure(ranking) -> list[dict]:
    """The rejected rows whose rejection rests on a failed simulation
    (``gap.rests_on_failed_simulation``; older reports: not given)."""
    return [
        r for r in ranking if r.get("rests_on_failed_simulation") and r["verdict"] == "rejected"
    ]


def _failed_simulation_lines(ranking) -> list[str]:
    """Words for each row of :func:`_resting_on_failure`."""
    out = []
    for r in _resting_on_failure(ranking):
        out += [
            f"**{r['effect']}'s rejection rests on a failed simulation**: {r['failed'][4:]}. "
            "Over the left-out embryos whose simulations held it passes (a), and it passes "
            "(b), (c) and (e). The rule counts a cell that cannot be simulated as refuted by "
            "that embryo, so this verdict turns on it: read it as undecided rather than "
            "refuted.",
            "",
        ]
    return ["", *out] if out else []


def _undecided(ranking) -> str:
    """`` (but the rejection of prestress rests on a failed simulation, above)`` where
    some rejection does (:func:`_failed_simulation_lines`), else ``""``."""
    names = [r["effect"] for r in _resting_on_failure(ranking)]
    if not names:
        return ""
    if len(names) == 1:
        return f" (but the rejection of {names[0]} rests on a failed simulation, above)"
    return (
        f" (but the rejections of {', '.join(names[:-1])} and {names[-1]} rest on failed "
        "simulations, above)"
    )


def where_accepted(speeds) -> str:
    """`` (at SPEEDS µm/s only)`` for an acceptance at some speeds only, else ``""``."""
    return f" (at {effects.speeds_text(speeds)} µm/s only)" if speeds else ""


def in_turn(payload: dict) -> list[str]:
    """The effects a report accepted in turn, each with :func:`where_accepted`."""
    turns = zip(payload["accepted_in_turn"], payload["accepted_in_turn_at_speeds"], strict=True)
    return [name + where_accepted(at) for name, at in turns]


def _speed_specific_verdict(r: dict, shown: str) -> str:
    """What became of a speed-specific effect (``r``, a ranking row) at the speeds
    ``shown`` that show it, in words."""
    gain = r["speed_specific_reduction_pct"]
    if r["verdict"] == "accepted" and r.get("accepted_at_speeds"):
        later = (
            "Any later round tries the remaining candidates on top of the model with it at "
            f"{shown} µm/s only."
        )
        return (
            f"As an effect of the setup it is **accepted at {shown} µm/s only**: there it "
            f"removes {gain:.1f} % of the whole held-out gap. Something of that speed (a drive "
            "resonance) or of those recordings (their session) would do it; recording the "
            "speeds interleaved in one session, and the instrument unloaded at each speed, "
            f"would tell them apart. {later}"
        )
    if r["origin"] == "embryo":
        why = (
            "it is an effect of the embryo, whose mechanics do not change with the recording "
            "session: the speeds disagree on it, so it stays rejected"
        )
    elif not r.get("gain_at_speeds"):
        why = "some speed neither shows nor refutes it, so it is not accepted at the others alone"
    else:
        why = f"it is {r['verdict']} there: " + (
            r.get("failed") or f"it cannot be told from {r.get('confused_with')}"
        )
    return (
        f"Taken at {shown} µm/s alone it would remove {gain:.1f} % of the held-out gap, but {why}."
    )


def _speed_specific_lines(ranking, thresholds) -> list[str]:
    """Words for each effect that is shown at some speeds and refuted at the others
    (``speed_specific``): accepted there if of the setup, rejected if of the embryo."""
    lines = []
    for r in ranking:
        if not r.get("speed_specific"):
            continue
        shown = effects.speeds_text(r["shown_at_speeds"])
        refuted = effects.speeds_text(r["refuted_at_speeds"])
        gains = "; ".join(
            f"{s}: {v['reduction_pct']:.1f} %, paired p {v['heldout_p_value']:.2g}, signature "
            f"down {v['signature_drop_pct']:.0f} %{_weak(v)}"
            for s, v in r["per_speed"].items()
            if v["shows_effect"]
        )
        losses = "; ".join(
            f"{s}: {v['carried_reduction_pct']:.1f} %, a loss's paired p "
            f"{v['carried_loss_p_value']:.2g}"
            for s, v in r["per_speed"].items()
            if float(s) in r["refuted_at_speeds"]
        )
        lines += [
            "",
            f"**Speed-specific: {r['effect']}** is shown at {shown} µm/s ({gains}; bootstrap "
            f"p ≤ {thresholds['alpha']:g} in {r['lr_wins']} of {r['lr_folds']} folds) and refuted at {refuted} µm/s "
            f"(its genes carried there, the baseline genes refitted: {losses}). So the "
            f"{shown} µm/s records carry it and the {refuted} µm/s records do not: shared by "
            "every speed, it is rejected. " + _speed_specific_verdict(r, shown),
        ]
    return lines


def _markdown(payload, report, raw_ripple) -> str:
    window = payload["smooth_window"]
    smoothing = (
        "the raw force (no moving average)"
        if window == 1
        else f"the force smoothed by a {window}-sample moving average"
    )
    lines = [
        "# Sim-to-real gap diagnosis",
        "",
        f"Data: `{payload['data']}`; baseline fit: `{payload['baseline_fit']}`; fitted to "
        f"{smoothing}.",
        "",
        "## Where the gap lies",
        "",
        *[f"- {line}" for line in report.summary],
        *[f"- {ripple.summary(s)}" for s in raw_ripple],
        "",
        "Figures: `residuals/residual_bins.png`, `residual_heatmap.png`, `residual_correlation.png`, "
        "`raw_ripple.png`.",
        "",
        "**Gap budget** (inside the training range): what a perfect model of the training mean would score",
        "is the data-only baseline; the rest is embryo-to-embryo variability, which no extension with one",
        "parameter set per fold can remove.",
        "",
        "The before model's columns: the baseline as refitted for the candidates, which each is",
        "compared with; what it leaves of the budget is about the most a candidate can gain",
        "(not a bound: a candidate can predict a left-out embryo better than the training mean does).",
        "",
        "| speed | held-out RMSE (mN) | baseline (mN) | model to training mean (mN) | most any such extension can remove | the before model's held-out RMSE (mN) | most left after its refit |",
        "|---|---|---|---|---|---|---|",
        *[_budget_row(s, b) for s, b in payload["gap_budget"].items()],
        "",
        f"## Which effect ({payload['refit']['mode']} refits; see torchcell/diagnose/gap.py for the criteria)",
        "",
        *_refit_lines(payload["refit"]),
        *_ranking_table(payload["ranking"]),
        *_shape_lines(payload["ranking"], payload["thresholds"]),
    ]
    lines += _too_few_lines(payload["ranking"], payload["thresholds"])
    lines += _speed_specific_lines(payload["ranking"], payload["thresholds"])
    lines += _edge_lines(payload["ranking"])
    lines += _failed_simulation_lines(payload["ranking"])
    top = payload["top_effect"]
    lines += [
        "",
        f"**Top effect: {top}{where_accepted(payload['top_effect_at_speeds'])}.**"
        if top
        else "**No candidate is accepted**: none explains the held-out gap"
        + _undecided(payload["ranking"])
        + ".",
        "",
    ]
    lines += _room_lines(payload["gap_budget"], top, payload["thresholds"]["min_reduction_pct"])
    lines += _undetermined_lines(payload["ranking"])
    for k, rnd in enumerate(payload["later_rounds"], start=2):
        at = " (NAME@SPEEDS: that effect at those speeds only)" if "@" in rnd["given"] else ""
        lines += [
            f"### Round {k}: the remaining candidates on top of {rnd['given']}",
            "",
            f"The before model is the baseline with {rnd['given']}{at}, refitted; each arm "
            "adds one candidate on top (same criteria).",
            "",
            *_ranking_table(rnd["ranking"]),
            *_shape_lines(rnd["ranking"], payload["thresholds"]),
            *_edge_lines(rnd["ranking"]),
            *_failed_simulation_lines(rnd["ranking"]),
            *_undetermined_lines(rnd["ranking"]),
            "",
        ]
    if payload["later_rounds"]:
        lines += [f"Accepted in turn: {', '.join(in_turn(payload))}.", ""]
    if payload["not_tested"]:
        lines += [
            "Not tested: "
            + ", ".join(f"`{e['effect']}`" for e in payload["not_tested"])
            + " (effects the simulator does not implement).",
            "",
        ]
    if payload.get("detectability"):
        lines += _detectability_lines(payload["detectability"])
    lines += [
        f"Validation on withheld-effect data: {payload['validation_on_withheld_effect_data']}.",
        "",
    ]
    return "\n".join(lines)
