"""Sim-to-real gap diagnosis on any indentation CSV: where the gap lies, which effect explains it.

    python experiments/diagnose.py --data data/zebrafish_indentation.csv --out logs/diagnose
    python experiments/diagnose.py --out logs/diagnose --loocv logs/loocv   # reuse a fit
    python experiments/diagnose.py --out logs/diagnose_quick --quick

Steps: the baseline leave-one-out fit (experiments/fit_loocv.py's, into OUT/loocv, unless
--loocv names a finished one); its held-out residuals located (OUT/residuals/); each
candidate effect fitted on top of every fold's baseline and judged on the left-out embryos
(torchcell/diagnose/gap.py). Writes OUT/report.md and OUT/report.json.

Only the output effects (offset, sensor_filter, periodic_disturbance) are implemented; the
mechanical ones are listed in the report as not tested.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import torch

from torchcell import figures, ga
from torchcell.diagnose import analyze_residuals, effects, gap, held_out_residuals
from torchcell.loocv import Problem
from torchcell.mesh import build_mesh, parse_mesh_spec
from torchcell.runner import RunSettings, file_sha256, load_folds, run


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default="data/zebrafish_indentation.csv")
    p.add_argument("--out", default="logs/diagnose")
    p.add_argument(
        "--effects", default=",".join(effects.implemented()), help="comma-separated effect names"
    )
    p.add_argument("--loocv", default=None, help="a finished fit_loocv.py logdir to reuse")
    p.add_argument("--generations", type=int, default=30, help="GA generations per effect fit")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--quick", action="store_true", help="6x12 baseline, small GAs: a smoke run")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.effects.split(",") if n.strip()]
    for n in names:
        try:
            effects.get(n)
        except (ValueError, NotImplementedError) as e:
            p.error(f"--effects: {e}")
    args.effect_names = names
    if args.generations < 1:
        p.error("--generations must be >= 1")
    if args.quick:
        args.generations = 5
    return args


def _baseline_fit(args, log) -> Path:
    if args.loocv:
        path = Path(args.loocv)
        if not (path / "results.json").exists():
            raise ValueError(f"--loocv: {path / 'results.json'} not found")
        return path
    logdir = Path(args.out) / "loocv"
    if (logdir / "results.json").exists():
        log(f"reusing the finished baseline fit in {logdir}")
        return logdir
    gcfg = ga.GAConfig(population=8, max_generations=3) if args.quick else ga.GAConfig()
    settings = RunSettings(
        data=args.data,
        data_sha256=file_sha256(args.data),
        mesh="6x12" if args.quick else "12x24",
        ga=gcfg,
        seed=args.seed,
        n_points=15 if args.quick else 40,
    )
    resume = (logdir / "checkpoint.pt").exists()
    run(settings, logdir, device=args.device, resume=resume, log=log)
    return logdir


def main(argv=None) -> int:
    args = parse_args(argv)
    log = functools.partial(print, flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        loocv_dir = _baseline_fit(args, log)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    results = json.loads((loocv_dir / "results.json").read_text())
    s = results["settings"]
    settings = RunSettings(**{**s, "speeds": tuple(s["speeds"]), "ga": None})
    folds = load_folds(settings)
    mesh = build_mesh(
        *parse_mesh_spec(s["mesh"]),
        centre=s["centre"],
        dtype=getattr(torch, s["dtype"]),
        device=args.device,
    )
    problem = Problem(folds, mesh, dt=s["dt"])

    log("where the gap lies: held-out residuals ...")
    report = analyze_residuals(held_out_residuals(problem, results["folds"]))
    (out / "residuals").mkdir(exist_ok=True)
    figures.residual_figures(report, out / "residuals")

    log("which effect: profile refits of each candidate ...")
    base = gap.baseline(problem, results["folds"])
    cfg = ga.GAConfig(population=20, max_generations=args.generations, tolerance=0.0)
    fits = [gap.fit_effect(base, effects.get(n), cfg, args.seed) for n in args.effect_names]
    ranking = gap.judge(fits, folds, effects.REGISTRY)
    accepted = [r for r in ranking if r["verdict"] == "accepted"]
    not_tested = [
        {"effect": e.name, "kind": e.kind, "why": "mechanical effect: not implemented yet"}
        for e in effects.REGISTRY.values()
        if not e.implemented
    ]
    payload = {
        "data": args.data,
        "baseline_fit": str(loocv_dir),
        "top_effect": accepted[0]["effect"] if accepted else None,
        "ranking": ranking,
        "not_tested": not_tested,
        "thresholds": gap.THRESHOLDS,
        "residuals": report.as_dict(),
        "validation_on_withheld_effect_data": "not run: experiments/validate_diagnosis.py does not exist yet",
        "elapsed_s": time.perf_counter() - t0,
    }
    (out / "report.json").write_text(json.dumps(payload, indent=2))
    (out / "report.md").write_text(_markdown(payload, report))
    log((out / "report.md").read_text())
    return 0


def _markdown(payload, report) -> str:
    lines = [
        "# Sim-to-real gap diagnosis",
        "",
        f"Data: `{payload['data']}`; baseline fit: `{payload['baseline_fit']}`.",
        "",
        "## Where the gap lies",
        "",
        *[f"- {line}" for line in report.summary],
        "",
        "Figures: `residuals/residual_bins.png`, `residual_heatmap.png`, `residual_correlation.png`.",
        "",
        "## Which effect (profile refits; see torchcell/diagnose/gap.py for the criteria)",
        "",
        "| effect | verdict | held-out RMSE before → after (mN) | reduction | per speed (reduction, signature drop) | ΔBIC < −2 in | fitted (median over folds) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in payload["ranking"]:
        per = "; ".join(
            f"{s}: {v['reduction_pct']:.1f} %, {v['signature_drop_pct']:.0f} %"
            for s, v in r["per_speed"].items()
        )
        params = ", ".join(
            f"{k} {v:.3g} [{r['params_interval'][k][0]:.3g}, {r['params_interval'][k][1]:.3g}]"
            for k, v in r["params"].items()
        )
        verdict = r["verdict"] + (f" — {r['failed']}" if r.get("failed") else "")
        if r["verdict"] == "ambiguous":
            verdict += f" — cannot be told from {r['confused_with']}; {r['separating_experiment']}"
        lines.append(
            f"| {r['effect']} | {verdict} | {r['heldout_rmse_before_mN']:.4f} → {r['heldout_rmse_after_mN']:.4f} | "
            f"{r['reduction_pct']:.1f} % | {per} | {r['bic_wins']} folds | {params} |"
        )
    top = payload["top_effect"]
    lines += [
        "",
        f"**Top effect: {top}.**"
        if top
        else "**No candidate is accepted**: none explains the held-out gap.",
        "",
        "Not tested: "
        + ", ".join(f"`{e['effect']}`" for e in payload["not_tested"])
        + " (mechanical effects, not implemented yet).",
        "",
        f"Validation on withheld-effect data: {payload['validation_on_withheld_effect_data']}.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
