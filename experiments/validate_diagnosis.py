"""Validate the gap diagnosis blind on synthetic data whose hidden effect is known.

    python experiments/validate_diagnosis.py --loocv logs/loocv --out logs/validate

Builds datasets in the data schema (torchcell/diagnose/synthetic.py) from the baseline
fitted to the real data (per speed, the fold fit with the lowest training error), with
per-embryo scatter and AR(1) noise like the real residuals, and one hidden effect: each
implemented catalogue effect at a weak and a strong strength, and a clear one where
experiments/absorption.py finds a strength inside the effect's bounds that the baseline
cannot mimic; null datasets (no effect); and an effect outside the catalogue (softening
before penetration); with --beside EFFECT:STRENGTH, a second output effect at every speed
beside each hidden one (scored apart: both must be accepted in turn, each at its own
speeds). Each CSV then goes through experiments/diagnose.py as a user's file
would (baseline LOOCV fit, residuals, effect refits — joint by default, --refit profile
for the cheaper ones — and verdicts), reading nothing but the CSV. Writes
OUT/validation.json and OUT/validation.md: the confusion matrix (injected × diagnosed,
with `none` and `ambiguous` columns), top-1 accuracy per strength, the false-positive rate
on nulls, the rate of forced attributions on the out-of-catalogue effect, recovered vs
true effect genes, and how converged each blind fit is (its training MSE against that of
the generating genes).
Resumable: a dataset whose report exists is not diagnosed again (it must have been judged
with the same --shape-gain), and a finished blind baseline fit (DIR/diag/NAME/loocv) is
reused. Every rate comes with its count and an exact (Clopper–Pearson) 95 % interval.

    python experiments/validate_diagnosis.py --pool logs/validate_a logs/validate_b --out logs/pooled

scores finished validations together (their cases as they are, each marked with its
directory; they must have been judged by the same rule and continuation) and makes no
cohort.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from torchcell.cli import (
    add_continuation,
    add_shape_gain,
    add_smooth_window,
    check_mesh,
    check_minimums,
    check_shape_gain,
    check_smooth_window,
    progress,
)
from torchcell.diagnose import effects, gap, joint
from torchcell.diagnose.report import REFITS, before_model_heldout, diagnose
from torchcell.diagnose.residuals import LITTLE_ROOM_PCT, has_room, with_before_model
from torchcell.diagnose.synthetic import (
    COHORTS_ADDED_LATER,
    OUT_OF_CATALOGUE,
    SAMPLINGS,
    STRENGTHS,
    generating_genes,
    make_dataset,
)
from torchcell.mesh import build_mesh, parse_mesh_spec
from torchcell.provenance import code_version
from torchcell.runner import load_run

STRENGTH_NAMES = ("weak", "strong", "clear", "masked")


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--loocv", default="logs/loocv", help="the real data's finished LOOCV fit")
    p.add_argument("--out", default="logs/validate")
    p.add_argument("--nulls", type=int, default=2, help="null datasets")
    p.add_argument(
        "--strengths",
        default="weak,strong",
        help="comma-separated: weak, strong, clear, masked (a ripple near the moving "
        "average's zero; periodic_disturbance only)",
    )
    p.add_argument(
        "--inject",
        default=",".join(list(STRENGTHS)),
        help="comma-separated hidden effects to make cohorts of (nulls come from --nulls)",
    )
    p.add_argument("--mesh", default="6x12", help="mesh of the truth and of the blind fits")
    p.add_argument("--population", type=int, default=12)
    p.add_argument("--baseline-generations", type=int, default=12)
    p.add_argument("--restarts", type=int, default=4, help="baseline fit's GA runs per fold")
    p.add_argument("--polish", type=int, default=10, help="Levenberg–Marquardt iterations")
    p.add_argument("--generations", type=int, default=20, help="GA generations per effect fit")
    p.add_argument("--refit", choices=REFITS, default="joint")
    p.add_argument("--joint-population", type=int, default=8)
    p.add_argument("--joint-generations", type=int, default=4)
    p.add_argument("--noise-mN", type=float, default=0.02)
    p.add_argument("--scatter", type=float, default=0.15)
    p.add_argument(
        "--inject-speeds",
        default="",
        help="comma-separated speeds whose embryos carry the hidden effect (default: every "
        "speed); such cohorts are named NAME_atSPEEDS and scored apart",
    )
    p.add_argument(
        "--sampling",
        choices=SAMPLINGS,
        default="uniform",
        help="the cohorts' sample clock: uniform (every 75 ms ± 8) or recorded (the real "
        "records': four 80 ms intervals and one 70 ms in each cycle of five); recorded cohorts "
        "are named NAME_recorded",
    )
    p.add_argument(
        "--beside",
        default="",
        help="EFFECT:STRENGTH, an output effect (offset, sensor_filter, periodic_disturbance) "
        "that every speed's embryos carry beside the hidden catalogue effect, e.g. "
        "offset:clear (no softening cohort is made with it); such "
        "cohorts are named NAME_beside_EFFECT_STRENGTH and scored apart, by the effects "
        "accepted in turn",
    )
    add_smooth_window(p)
    add_shape_gain(p)
    add_continuation(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--pool",
        nargs="+",
        metavar="DIR",
        help="score these finished validations (each a --out holding validation.json) "
        "together, into --out, instead of making cohorts",
    )
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress lines (each cohort's verdict and validation.md are still printed)",
    )
    args = p.parse_args(argv)
    args.strength_list = [s.strip() for s in args.strengths.split(",") if s.strip()]
    if not set(args.strength_list) <= set(STRENGTH_NAMES):
        p.error(f"--strengths: use some of {', '.join(STRENGTH_NAMES)}; got {args.strengths!r}")
    args.inject_list = [s.strip() for s in args.inject.split(",") if s.strip()]
    unknown = [n for n in args.inject_list if n not in STRENGTHS]
    if unknown:
        p.error(f"--inject: unknown {unknown}; choose from {', '.join(STRENGTHS)}")
    try:
        args.inject_speeds_list = [float(s) for s in args.inject_speeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--inject-speeds: expected comma-separated speeds, got {args.inject_speeds!r}")
    args.beside_effect, _, args.beside_strength = args.beside.partition(":")
    if args.beside:
        outputs = [n for n in effects.implemented() if effects.get(n).kind == "output"]
        if args.beside_effect not in outputs:
            p.error(f"--beside: expected EFFECT:STRENGTH, EFFECT one of {', '.join(outputs)}; "
                    f"got {args.beside!r}")  # fmt: skip
        # a cohort carries it once: no cohort of it beside itself; and beside catalogue
        # effects only (an out-of-catalogue one is scored by its forced attributions)
        args.inject_list = [
            n for n in args.inject_list if n != args.beside_effect and n not in OUT_OF_CATALOGUE
        ]
        if args.beside_strength not in STRENGTHS[args.beside_effect]:
            p.error(
                f"--beside {args.beside}: expected EFFECT:STRENGTH, STRENGTH one of "
                f"{', '.join(STRENGTHS[args.beside_effect])}"
            )
    check_mesh(p, "--mesh", args.mesh)
    check_smooth_window(p, args.smooth_window)
    check_shape_gain(p, args.shape_gain)
    check_minimums(
        p,
        [
            ("--nulls", args.nulls, 0),
            ("--population", args.population, 2),
            ("--baseline-generations", args.baseline_generations, 1),
            ("--generations", args.generations, 1),
            ("--joint-population", args.joint_population, 3),
            ("--joint-generations", args.joint_generations, 1),
            ("--restarts", args.restarts, 1),
            ("--polish", args.polish, 0),
            ("--continuation", args.continuation, 0),
        ],
    )
    return args


def _datasets(args):
    """``(k, name, effect, strength, values)`` of each cohort. ``k`` (it seeds the cohort)
    is the cohort's place in the list of every effect of STRENGTHS (the cohorts added later
    last), so a cohort is the same whichever subset --inject picks."""
    out = [(f"null{k}", None, None, None) for k in range(args.nulls)]
    pairs = [(n, s) for n in STRENGTHS for s in args.strength_list]
    later = [p for p in COHORTS_ADDED_LATER if p in pairs]
    for name, strength in [p for p in pairs if p not in later] + later:
        values = STRENGTHS[name].get(strength)
        if values is not None:
            beside = "_beside_" + args.beside.replace(":", "_") if args.beside else ""
            out.append((f"{name}_{strength}{_at(args)}{beside}", name, strength, values))
    clock = "_recorded" if getattr(args, "sampling", "uniform") == "recorded" else ""
    return [
        (k, name + clock, *rest)
        for k, (name, *rest) in enumerate(out)
        if rest[0] is None or rest[0] in args.inject_list
    ]


def _at(args) -> str:
    """A cohort name's suffix where only some speeds carry the effect (--inject-speeds)."""
    speeds = getattr(args, "inject_speeds_list", [])
    return "_at" + "+".join(f"{s:g}" for s in speeds) if speeds else ""


def _beside(args):
    """``(name, values)`` of the --beside effect, or None."""
    if not args.beside:
        return None
    return args.beside_effect, STRENGTHS[args.beside_effect][args.beside_strength]


def _convergence(loocv: Path, base: dict[float, torch.Tensor], device: str):
    """Mean training MSE (mN²) over the folds of the blind baseline fit in ``loocv``, and of
    the genes that generated the cohort (per speed, no scatter, no effect): how far the
    blind fit is from converged."""
    results, problem = load_run(loocv, device)
    truth = torch.stack([base[f.speed] for f in problem.folds])
    blind = gap.training_mse(gap.baseline(problem, results["folds"]))
    return float(blind.mean()), float(gap.training_mse(gap.predict(problem, truth)).mean())


def _diagnosed(report: dict) -> str:
    if report["top_effect"]:
        return report["top_effect"]
    if any(r["verdict"] == "ambiguous" for r in report["ranking"]):
        return "ambiguous"
    return "none"


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.pool:
        return pool([Path(d) for d in args.pool], Path(args.out))
    say = progress(args.quiet)  # each diagnosis's progress, stamped with the minutes
    code = code_version()  # at the start: the code that runs it
    out = Path(args.out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    base = generating_genes(Path(args.loocv))
    mesh = build_mesh(*parse_mesh_spec(args.mesh), device=args.device)
    cases = []
    for k, name, effect, strength, values in _datasets(args):
        csv = out / "data" / f"{name}.csv"
        if not csv.exists():
            frame = make_dataset(
                base,
                mesh,
                effect,
                values,
                seed=args.seed * 1000 + k,
                scatter=args.scatter,
                noise_mN=args.noise_mN,
                effect_speeds=(args.inject_speeds_list or None) if effect else None,
                sampling=args.sampling,
                beside=_beside(args) if effect else None,
            )
            frame.to_csv(csv, index=False)
        diag = out / "diag" / name
        if not (diag / "report.json").exists():
            say(f"[{k + 1}] diagnosing {csv} blind ...")
            diagnose(  # blind: it gets the CSV path and the fitting profile, nothing else
                csv,
                diag,
                mesh=args.mesh,
                population=args.population,
                baseline_generations=args.baseline_generations,
                restarts=args.restarts,
                polish=args.polish,
                smooth_window=args.smooth_window,
                generations=args.generations,
                refit=args.refit,
                joint_population=args.joint_population,
                joint_generations=args.joint_generations,
                seed=args.seed,
                device=args.device,
                detect=False,  # what the data can show: experiments/absorption.py
                shape_gain_pct=args.shape_gain,
                continuation=args.continuation,
                log=lambda *parts, k=k: say(f"[{k + 1}]", *parts),
            )
        report = json.loads((diag / "report.json").read_text())
        _check_kept(diag / "report.json", report, args.shape_gain, args.continuation)
        fit_mse, truth_mse = _convergence(diag / "loocv", base, args.device)
        found = _diagnosed(report)
        row = next((r for r in report["ranking"] if r["effect"] == effect), None)
        recovered = None if row is None else dict(row["params"])
        if row is not None and row.get("amplitude_before_smoothing_mN") is not None:
            recovered["A_before_smoothing"] = row["amplitude_before_smoothing_mN"]
        cases.append(
            {
                "dataset": name,
                "injected": effect or "none",
                "strength": strength,
                "true": values,
                "injected_speeds": (args.inject_speeds_list or None) if effect else None,
                # the effect every speed carries beside it (--beside), and its genes
                "beside": (args.beside_effect or None) if effect else None,
                "beside_true": _beside(args)[1] if effect and args.beside else None,
                "diagnosed": found,
                "accepted_in_turn": report.get("accepted_in_turn", []),
                "accepted_in_turn_at_speeds": report.get("accepted_in_turn_at_speeds", []),
                # the speeds it was accepted at, where not every speed (a speed-specific rule)
                "diagnosed_at_speeds": report.get("top_effect_at_speeds"),
                # every speed, some speeds, or undetermined (older reports: not given)
                "diagnosed_scope": report.get("top_effect_scope"),
                "speed_specific": bool(row and row.get("speed_specific")),
                # the candidates whose rejection rests on a failed simulation: rejected by (a)
                # alone, which they pass over the embryos whose simulations held
                "rests_on_failed_simulation": [
                    r["effect"]
                    for r in report["ranking"]
                    if gap.rests_on_failed_simulation(
                        r, {**gap.THRESHOLDS, **report.get("thresholds", {})}
                    )
                ],
                "smooth_window": report.get("smooth_window", 5),  # older reports: the default
                "sampling": args.sampling,
                "recovered": recovered,
                "train_mse_blind_fit_mN2": fit_mse,
                "train_mse_generating_genes_mN2": truth_mse,
                # The joint refits' arms: does the baseline alone fit as well as with the
                # injected effect (then the effect is absorbed, not detectable by fit)?
                "train_mse_refit_mN2": report["refit"].get("train_mse_mN2", {}),
                # what a perfect model of each fold's training mean would remove held out
                # (the rest is the embryos' scatter): how much any effect could gain at all
                "gap_budget_max_reduction_pct": {
                    s: b["max_reduction_pct"] for s, b in report["gap_budget"].items()
                },
                # what the before model (the refitted baseline every candidate is compared
                # with) leaves of it: about the most a candidate could gain held out
                "gap_budget_before_model_pct": _before_model_room(report),
                # the code that diagnosed it (a resumed validation keeps earlier reports)
                "code": report.get("code"),
            }
        )
        print(f"[{k + 1}] {name}: injected {effect or 'none'} -> diagnosed {found}", flush=True)
    summary = _score(cases)
    payload = {
        "cases": cases,
        **summary,
        "shape_gain_pct": args.shape_gain,
        "continuation": list(joint.continuation_fractions(args.continuation)),
        "code": code,
    }
    (out / "validation.json").write_text(json.dumps(payload, indent=2))
    words = _markdown(cases, summary, args.shape_gain, payload["continuation"])
    (out / "validation.md").write_text(words)
    print((out / "validation.md").read_text())
    return 0


# What a pooled validation must share: the rule that judged its cases and the refit's
# continuation (the rates of different rules do not add up to one rate).
POOLED_ALIKE = {"shape_gain_pct": "--shape-gain", "continuation": "--continuation"}


def pool(dirs: list[Path], out: Path) -> int:
    """Score the finished validations in ``dirs`` together into ``out`` (module docstring)."""
    runs = [(d, _read_validation(d)) for d in dirs]
    for key, flag in POOLED_ALIKE.items():
        seen = {}
        for d, payload in runs:
            seen.setdefault(json.dumps(payload.get(key)), []).append(str(d))
        if len(seen) > 1:
            raise SystemExit(
                f"error: --pool: the validations were judged with different {flag} ("
                + "; ".join(f"{v} in {', '.join(ds)}" for v, ds in seen.items())
                + "): pool those judged alike"
            )
    target = out / "validation.json"
    if out.resolve() in {d.resolve() for d in dirs}:
        raise SystemExit(f"error: --out {out} is one of the pooled validations: pool elsewhere")
    if target.exists() and not _is_pool(target):
        raise SystemExit(f"error: {target} holds a validation's own results: pool elsewhere")
    cases = [{**c, "run": str(d)} for d, payload in runs for c in payload["cases"]]
    summary = _score(cases)
    first = runs[0][1]
    payload = {
        "pooled_from": [
            {"dir": str(d), "cases": len(p["cases"]), "code": p.get("code")} for d, p in runs
        ],
        "cases": cases,
        **summary,
        **{key: first.get(key) for key in POOLED_ALIKE},
        "code": code_version(),
    }
    out.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(payload, indent=2))
    words = _markdown(cases, summary, first.get("shape_gain_pct"), first.get("continuation"))
    runs_md = []
    for r in payload["pooled_from"]:
        code = r["code"] or {}
        runs_md.append(
            f"- {r['dir']}: {r['cases']} case{'s' * (r['cases'] != 1)}, code "
            + code.get("commit", "?")[:7]
            + (" (dirty)" if code.get("dirty") else "")
        )
    title, rest = words.split("\n", 1)
    words = "\n".join([title, "", f"Pooled from {len(runs)} validations:", *runs_md, rest])
    (out / "validation.md").write_text(words)
    print(words)
    return 0


def _is_pool(path: Path) -> bool:
    """Whether ``path`` is a pooled validation's results (which a new pool may replace)."""
    try:
        return "pooled_from" in json.loads(path.read_text())
    except (json.JSONDecodeError, TypeError):
        return False


def _read_validation(d: Path) -> dict:
    """A finished validation's ``validation.json`` in ``d``, or an error naming the file."""
    path = d / "validation.json"
    if not path.is_file():
        raise SystemExit(f"error: --pool {d}: no {path} (pool the --out of a finished validation)")
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"error: {path}: not JSON ({e})") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("cases"), list):
        raise SystemExit(f"error: {path}: expected a validation's results, with a list of cases")
    return payload


def binomial_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper–Pearson) interval of a rate seen ``k`` times in ``n``: the rates
    under which seeing ``k`` or more, or ``k`` or fewer, has probability (1 − level) / 2."""
    if not (n >= 1 and 0 <= k <= n):
        raise ValueError(f"binomial_interval: expected 0 <= k <= n and n >= 1; got {k} of {n}")
    tail = (1 - level) / 2

    def at_most(j: int, p: float) -> float:  # P(X <= j) at rate p, 0 < p < 1, in logs
        log = lambda i: (  # noqa: E731
            math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)
            + i * math.log(p) + (n - i) * math.log1p(-p)
        )  # fmt: skip
        return min(1.0, sum(math.exp(log(i)) for i in range(j + 1)))

    def solve(falls) -> float:  # the p in [0, 1] where a falling function crosses zero
        lo, hi = 1e-300, 1 - 1e-16  # (the ends themselves are settled by the caller)
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if falls(mid) > 0 else (lo, mid)
        return (lo + hi) / 2

    lower = 0.0 if k == 0 else solve(lambda p: at_most(k - 1, p) - (1 - tail))
    upper = 1.0 if k == n else solve(lambda p: at_most(k, p) - tail)
    return lower, upper


def _check_kept(path: Path, report: dict, shape_gain: float | None, continuation: int) -> None:
    """A report kept from an earlier run must have been judged by the rule asked for
    (``--shape-gain``) and refitted with the continuation asked for (``--continuation``;
    reports from before it had none), started where it starts now."""
    kept = {
        "--shape-gain": report.get("thresholds", {}).get("min_shape_reduction_pct"),
        "--continuation": len(report.get("refit", {}).get("continuation", [])),
    }
    for flag, asked in (("--shape-gain", shape_gain), ("--continuation", continuation)):
        if kept[flag] != asked:
            raise SystemExit(
                f"error: {path} was made with {flag} {kept[flag]} (--shape-gain None: off), "
                f"not {asked} as asked: use another --out, or the same {flag} to resume"
            )
    starts = joint.continuation_starts_of(report.get("refit", {}))
    if continuation and starts != joint.CONTINUATION_STARTS:
        raise SystemExit(
            f"error: {path} was continued from {starts} alone, by older code (now from "
            f"{joint.CONTINUATION_STARTS}): use another --out, or remove that report and "
            "its joint_checkpoint_round*.pt files to polish its refit again"
        )
    carried = report.get("refit", {}).get("carried_refit_starts")
    if (
        continuation
        and report.get("refit", {}).get("mode", "joint") == "joint"
        and (carried != joint.carried_refit_starts(continuation))
    ):
        raise SystemExit(
            f"error: {path}'s carried refits started from {carried or 'two starts'}, by older "
            f"code (now from {joint.carried_refit_starts(continuation)}): use another --out, "
            "or remove that report (report.json, report.md) to judge its refit again"
        )


def _score(cases) -> dict:
    labels = effects.implemented()
    columns = labels + ["ambiguous", "none"]
    rows = ["none"] + labels + ["softening"]
    matrix = {r: {c: 0 for c in columns} for r in rows}
    beside = [c for c in cases if c.get("beside")]
    cases = [c for c in cases if not c.get("beside")]  # scored apart, below
    for c in cases:
        matrix[c["injected"]][c["diagnosed"] if c["diagnosed"] in columns else "none"] += 1
    acc, at_some, counts = {}, {}, {}
    for strength in STRENGTH_NAMES:
        sel = _every_speed(cases, strength, labels)
        if sel:
            counts[strength] = _tally(c["diagnosed"] == c["injected"] for c in sel)
            acc[strength] = counts[strength]["found"] / len(sel)
            # of those hits, how many only at some speeds (the effect is at every speed)
            at_some[strength] = sum(
                c["diagnosed"] == c["injected"] and bool(c.get("diagnosed_at_speeds")) for c in sel
            )
    partial = [c for c in cases if c.get("injected_speeds")]
    nulls = [c for c in cases if c["injected"] == "none"]
    ooc = [c for c in cases if c["injected"] == "softening"]
    return {
        "confusion": matrix,
        "top1_accuracy": acc,
        # the same as counts, with their exact 95 % intervals; then the nulls' and the
        # out-of-catalogue cohorts' (None: no such cohort)
        "top1_counts": counts,
        "false_positives_nulls": _tally(c["diagnosed"] != "none" for c in nulls),
        # the nulls diagnosed none whose none rests on a failed simulation (pooled cases
        # from before the field: left out)
        "nulls_none_resting_on_failed_simulation": _tally(
            _none_resting_on_failure(c) for c in nulls if "rests_on_failed_simulation" in c
        ),
        "forced_attributions_out_of_catalogue": _tally(c["diagnosed"] in labels for c in ooc),
        "top1_hits_at_some_speeds_only": at_some,
        # the same cohorts split by whether their data left an effect room to gain held out
        "top1_by_room": _by_room(cases, labels),
        "top1_by_room_after_refit": _by_room(
            cases, labels, "gap_budget_before_model_pct", _room_after_refit
        ),
        # cohorts whose effect only some speeds carry: found, at exactly those speeds
        "found_at_their_speeds": (
            sum(
                c["diagnosed"] == c["injected"]
                and sorted(c.get("diagnosed_at_speeds") or []) == sorted(c["injected_speeds"])
                for c in partial
            )
            / len(partial)
        )
        if partial
        else None,
        # of those, found but with where it acts left undetermined by the data (a count)
        "found_scope_undetermined": sum(
            c["diagnosed"] == c["injected"] and c.get("diagnosed_scope") == "undetermined"
            for c in partial
        )
        if partial
        else None,
        # cohorts with a second effect at every speed (--beside): both accepted in turn,
        # each at its own speeds
        "found_with_beside": (sum(_found_both(c) for c in beside) / len(beside))
        if beside
        else None,
        "false_positive_rate_nulls": (sum(c["diagnosed"] != "none" for c in nulls) / len(nulls))
        if nulls
        else None,
        "forced_attribution_rate_out_of_catalogue": (
            sum(c["diagnosed"] in labels for c in ooc) / len(ooc)
        )
        if ooc
        else None,
    }


def _tally(hits) -> dict | None:
    """``{"found": k, "of": n, "interval_95": [lo, hi]}`` of booleans ``hits`` (None if none)."""
    hits = list(hits)
    if not hits:
        return None
    k = sum(map(bool, hits))
    return {"found": k, "of": len(hits), "interval_95": list(binomial_interval(k, len(hits)))}


def _rate_text(tally: dict | None) -> str:
    """``18 of 27 (67 %; 95 % interval 46–83 %)``, or ``none made``."""
    if tally is None:
        return "none made"
    k, n, (lo, hi) = tally["found"], tally["of"], tally["interval_95"]
    return f"{k} of {n} ({100 * k / n:.0f} %; 95 % interval {100 * lo:.0f}–{100 * hi:.0f} %)"


def _every_speed(cases, strength, labels) -> list:
    """The cohorts of ``strength`` with a catalogue effect that every speed carries: those
    the top-1 scores."""
    return [
        c
        for c in cases
        if c["strength"] == strength and c["injected"] in labels and not c.get("injected_speeds")
    ]


def _before_model_room(report: dict) -> dict[str, float]:
    """Per speed the share of the held-out RMSE the report's before model leaves for a
    candidate (:func:`torchcell.diagnose.residuals.with_before_model`), derived from its
    ranking where the report predates the field; ``{}`` without a ranking."""
    budget = report["gap_budget"]
    if not all("before_model_max_reduction_pct" in b for b in budget.values()):
        budget = with_before_model(budget, before_model_heldout(report.get("ranking")))
    return {
        s: b["before_model_max_reduction_pct"]
        for s, b in budget.items()
        if "before_model_max_reduction_pct" in b
    }


def _room_after_refit(pct: float) -> bool:
    """Whether the before model leaves criterion (a)'s floor of room at a speed."""
    return pct >= gap.THRESHOLDS["min_reduction_pct"]


def _by_room(cases, labels, key="gap_budget_max_reduction_pct", room_at=has_room) -> dict:
    """Per strength, the top-1's hits and cohorts among those whose gap budget (``key``, per
    speed) leaves an effect room at some speed (``room``; ``room_at``) and those where it
    leaves little at every speed (``little_room``): by default the leave-one-out fit's budget
    (:func:`torchcell.diagnose.residuals.has_room`). Cohorts from older validations, without
    that budget, are left out."""
    out = {}
    for strength in STRENGTH_NAMES:
        for c in _every_speed(cases, strength, labels):
            budget = c.get(key)
            if not budget:
                continue
            room = any(room_at(v) for v in budget.values())
            tally = out.setdefault(strength, {}).setdefault(
                "room" if room else "little_room", {"found": 0, "of": 0}
            )
            tally["found"] += c["diagnosed"] == c["injected"]
            tally["of"] += 1
    return out


def _found_both(case) -> bool:
    """Whether a --beside cohort's report accepted, in some order, the beside effect at
    every speed and the hidden one at exactly the speeds that carry it."""
    turn = dict(zip(case["accepted_in_turn"], case["accepted_in_turn_at_speeds"], strict=True))
    want = sorted(case["injected_speeds"]) if case.get("injected_speeds") else None
    if case["beside"] not in turn or turn[case["beside"]] is not None:
        return False
    if case["injected"] not in turn:
        return False
    got = turn[case["injected"]]
    return (sorted(got) if got else None) == want


def _none_resting_on_failure(case) -> bool:
    """Whether a null was diagnosed none only because some candidate's simulation failed
    (its ``rests_on_failed_simulation`` names one)."""
    return (
        case["injected"] == "none"
        and case["diagnosed"] == "none"
        and bool(case.get("rests_on_failed_simulation"))
    )


def _failed_simulation_names(cases) -> str:
    """`` (null1: prestress)`` for the nulls of :func:`_none_resting_on_failure`, else
    ``""``."""
    named = [
        f"{_name(c)}: {', '.join(c['rests_on_failed_simulation'])}"
        for c in cases
        if _none_resting_on_failure(c)
    ]
    return f" ({'; '.join(named)})" if named else ""


def _name(case) -> str:
    """The case's dataset, with the validation it came from where pooled."""
    return case["dataset"] + (f" ({case['run']})" if case.get("run") else "")


def _budget(case) -> str:
    """The gap budget's share per speed, with what the before model leaves of it (older
    validations: not kept)."""
    budget = case.get("gap_budget_max_reduction_pct")
    if budget is None:
        return "–"
    left = case.get("gap_budget_before_model_pct") or {}
    return ", ".join(
        f"{s}: {v:.1f} %" + (f" ({left[s]:.1f} % after the refit)" if s in left else "")
        for s, v in budget.items()
    )


def _room_text(by_room: dict) -> str:
    """``clear: 3 of 3 with room, 0 of 1 with little``, per strength (``–``: none kept)."""
    parts = [
        f"{strength}: "
        + ", ".join(
            f"{t['found']} of {t['of']} with {'room' if kind == 'room' else 'little'}"
            for kind, t in tallies.items()
        )
        for strength, tallies in by_room.items()
    ]
    return "; ".join(parts) or "–"


def _only_at(speeds) -> str:
    """`` at SPEEDS µm/s only`` for some speeds, ``""`` for None (every speed)."""
    return f" at {effects.speeds_text(speeds)} µm/s only" if speeds else ""


def _in_turn(case) -> str:
    """The effects a report accepted in turn, each with where it was accepted."""
    turns = zip(case["accepted_in_turn"], case["accepted_in_turn_at_speeds"], strict=True)
    return ", then ".join(name + _only_at(at) for name, at in turns) or "none"


def _where(case) -> str:
    """`` at SPEEDS µm/s only`` where the diagnosis accepted its effect at some speeds only."""
    return _only_at(case.get("diagnosed_at_speeds"))


def _markdown(cases, s, shape_gain=None, continuation=None) -> str:
    columns = list(next(iter(s["confusion"].values())))
    rule = "off (reported only)" if shape_gain is None else f"at {shape_gain:g} %"
    held = ", ".join(f"{f:.3g}" for f in continuation or []) or "none"
    lines = [
        "# Validation of the diagnosis on withheld-effect data",
        "",
        "Moving average of the force the fits saw (samples; 1: the raw force): "
        + ", ".join(sorted({f"{c['smooth_window']}" for c in cases})),
        "Sample clock of the cohorts: "
        + ", ".join(sorted({c.get("sampling", "uniform") for c in cases})),
        f"Criterion (a) on the shape (--shape-gain): {rule}",
        f"The joint refit's continuation in each mechanical arm's size (--continuation): {held}"
        + (" of its range" if continuation else ""),
        "",
        "| injected \\ diagnosed | " + " | ".join(columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for r, counts in s["confusion"].items():
        lines.append(f"| {r} | " + " | ".join(str(counts[c]) for c in columns) + " |")
    lines += [
        "",
        "Top-1 accuracy (cohorts whose every speed carries the effect; exact intervals): "
        + ("; ".join(f"{k}: {_rate_text(t)}" for k, t in s["top1_counts"].items()) or "none made")
        + f" (of the hits, diagnosed at some speeds only: {s['top1_hits_at_some_speeds_only']})",
        f"The same, by whether the gap budget left room (≥ {LITTLE_ROOM_PCT:g} % at some speed): "
        f"{_room_text(s['top1_by_room'])}",
        "The same, by whether the before model (the baseline refitted for the candidates) left "
        f"criterion (a)'s floor of room (≥ {gap.THRESHOLDS['min_reduction_pct']:g} % at some "
        f"speed): {_room_text(s['top1_by_room_after_refit'])}",
        "Cohorts whose effect only some speeds carry, found at exactly those speeds: "
        f"{s['found_at_their_speeds']} (found, where it acts undetermined: "
        f"{s['found_scope_undetermined']})",
        "Cohorts with a second effect at every speed, both found, each at its speeds: "
        f"{s['found_with_beside']}",
        f"False positives on nulls: {_rate_text(s['false_positives_nulls'])}",
        "Nulls diagnosed none only because a candidate's simulation failed (rejected by (a) "
        "alone, which it passes over the embryos whose simulations held): "
        + _rate_text(s["nulls_none_resting_on_failed_simulation"])
        + _failed_simulation_names(cases),
        "Forced attributions on the out-of-catalogue effect: "
        + _rate_text(s["forced_attributions_out_of_catalogue"]),
    ]
    at_some = [c for c in cases if c.get("diagnosed_at_speeds") and not c.get("injected_speeds")]
    if at_some:
        lines += [
            "",
            "Diagnosed at some speeds only (counted above by the effect's name):",
            "",
            *[f"- {_name(c)}: {c['diagnosed']}{_where(c)}" for c in at_some],
        ]
    lines += [
        "",
        "| dataset | true | recovered (median over folds) | training MSE (mN²): blind fit / generating genes | joint refits' training MSE (mN²): baseline / with the injected effect | gap budget per speed: most of the held-out RMSE a perfect model of the training mean removes (what the refitted baseline leaves of it) |",
        "|---|---|---|---|---|---|",
    ]
    for c in cases:
        arms = c.get("train_mse_refit_mN2", {})
        refit = (
            f"{arms['baseline']:.3g} / {arms[c['injected']]:.3g}"
            if "baseline" in arms and c["injected"] in arms
            else (f"{arms['baseline']:.3g} / –" if "baseline" in arms else "–")
        )
        lines.append(
            f"| {_name(c)} | {c['true']} | {c['recovered']} | "
            f"{c['train_mse_blind_fit_mN2']:.3g} / {c['train_mse_generating_genes_mN2']:.3g} | "
            f"{refit} | {_budget(c)} |"
        )
    beside = [c for c in cases if c.get("beside")]
    if beside:
        lines += ["", "Cohorts with a second effect at every speed (not in the matrix above):", ""]
        lines += [
            f"- {_name(c)}: {c['injected']}{_only_at(c.get('injected_speeds'))}, "
            f"{c['beside']} at every speed -> accepted in turn: {_in_turn(c)}"
            for c in beside
        ]
    partial = [c for c in cases if c.get("injected_speeds") and not c.get("beside")]
    if partial:
        lines += ["", "Cohorts whose effect only some speeds carry (not in the top-1 above):", ""]
        lines += [
            f"- {_name(c)}: {c['injected']}{_only_at(c['injected_speeds'])}"
            + f" -> diagnosed {c['diagnosed']}"
            + _where(c)
            + ("; named speed-specific" if c["speed_specific"] else "")
            + ("; where it acts undetermined" if c.get("diagnosed_scope") == "undetermined" else "")
            for c in partial
        ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
