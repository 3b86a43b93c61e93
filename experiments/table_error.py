"""How far the bootstrap's tables of mechanical curves depart from simulating them.

    python experiments/table_error.py --loocv logs/loocv --out logs/table_error

Criterion (b)'s parametric bootstrap refits each mechanical effect to thousands of
replicates, reading its curves from a table simulated on a grid of its genes and
interpolated multilinearly between the nodes (torchcell.diagnose.effects.tabulate, with
effects.nodes_per_gene nodes per gene unless --nodes sets them; three genes when two
mechanical effects are composed). Here each effect is tabulated on every fold's training
curve of the finished fit --loocv, as the bootstrap tabulates it, and read at --points
random gene values per fold (uniform in the unit coordinates the GA searches), each also
simulated. Per effect and speed: the error (RMS over the training grid, mN), what the
effect changes of the curve there, the folds' training residual, and the likelihood
ratio's shift: an interpolation error e adds about e² to a replicate fit's mean square,
so n ln(MSE0 / MSE1) moves by about n e² / MSE (n grid points). Writes
OUT/table_error.json (with each point's genes and per-fold errors) and OUT/table_error.md.

--effects names single effects or two joined by "+" (the first given, the second on top:
a later round's composed arm).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchcell.diagnose import effects, gap
from torchcell.runner import load_run

DEFAULT = (
    "stiffening,prestress,holder_compliance,relaxation,tip_contact,"
    "stiffening+prestress,stiffening+relaxation"
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--loocv", default="logs/loocv", help="a finished fit_loocv.py logdir")
    p.add_argument("--out", default="logs/table_error")
    p.add_argument("--effects", default=DEFAULT, help="comma-separated; A+B composes two")
    p.add_argument("--points", type=int, default=16, help="random gene values per fold")
    p.add_argument(
        "--nodes", type=int, default=None, help="nodes per gene (default: the bootstrap's)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    if args.points < 1:
        p.error(f"--points must be ≥ 1; got {args.points}")
    if args.nodes is not None and args.nodes < 2:
        p.error(f"--nodes must be ≥ 2 (a node at each bound); got {args.nodes}")
    args.arms = []
    for name in [n.strip() for n in args.effects.split(",") if n.strip()]:
        parts = name.split("+")
        if len(parts) > 2 or not all(n in effects.REGISTRY for n in parts):
            p.error(
                f"--effects: {name!r} is not an effect or two joined by '+'; effects: "
                f"{', '.join(effects.REGISTRY)}"
            )
        arm = (
            effects.get(parts[0])
            if len(parts) == 1
            else effects.compose(*[effects.get(n) for n in parts])
        )
        if arm.kind != "mechanical":
            p.error(f"--effects: {name!r} has no mechanical genes; nothing is tabulated")
        args.arms.append(arm)
    return args


def _row(name: str, speed: float, error, change, mse, n_grid: int, per_gene: int) -> dict:
    """One effect's figures at one speed: ``error``, ``change`` ``[folds, points]`` (mN),
    ``mse [folds]`` the folds' training mean squares (mN²)."""
    ok = np.isfinite(error) & np.isfinite(change)
    e, c = error[ok], change[ok]
    shift = (n_grid * error**2 / mse[:, None])[ok]  # the likelihood ratio's shift
    return {
        "effect": name,
        "speed": speed,
        "nodes_per_gene": per_gene,
        "points": int(ok.size),
        "failed": int((~ok).sum()),
        "error_median_mN": float(np.median(e)),
        "error_p95_mN": float(np.percentile(e, 95)),
        "error_max_mN": float(e.max()),
        "change_median_mN": float(np.median(c)),
        "error_of_change_median_pct": float(np.median(100 * e / np.maximum(c, 1e-12))),
        "error_of_change_max_pct": float(np.max(100 * e / np.maximum(c, 1e-12))),
        "residual_rms_median_mN": float(np.median(np.sqrt(mse))),
        "lr_shift_median": float(np.median(shift)),
        "lr_shift_max": float(shift.max()),
    }


def _markdown(rows, seconds: float, argv) -> str:
    lines = [
        "# Table error of the bootstrap's mechanical curves",
        "",
        f"`python experiments/table_error.py {' '.join(argv)}` ({seconds / 60:.1f} min)",
        "",
        "| effect | speed (µm/s) | nodes per gene | error median / 95 % / max (mN) | "
        "change median (mN) | error of change median / max | residual RMS (mN) | "
        "LR shift median / max |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['effect']} | {r['speed']:g} | {r['nodes_per_gene']} | "
            f"{r['error_median_mN']:.2g} / {r['error_p95_mN']:.2g} / {r['error_max_mN']:.2g} | "
            f"{r['change_median_mN']:.3g} | {r['error_of_change_median_pct']:.2g} / "
            f"{r['error_of_change_max_pct']:.2g} % | "
            f"{r['residual_rms_median_mN']:.3g} | "
            f"{r['lr_shift_median']:.2g} / {r['lr_shift_max']:.2g} |"
        )
        if r["failed"]:
            lines[-1] += f" ({r['failed']} points failed)"
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    out = Path(args.out)
    start = time.time()
    try:
        results, problem = load_run(args.loocv, args.device)
    except ValueError as e:
        print(f"error: --loocv: {e}", file=sys.stderr)
        return 2
    base = gap.baseline(problem, results["folds"])
    mse = gap.training_mse(base).numpy()
    speeds = np.array([f.speed for f in problem.folds])
    gen = torch.Generator().manual_seed(args.seed)
    rows, points = [], {}
    for arm in args.arms:
        mech = effects.mechanical_genes(arm)
        per_gene = args.nodes or effects.nodes_per_gene(len(mech))
        u = torch.rand(args.points, len(mech), generator=gen, dtype=torch.float64)
        curves = base.grid_curves([arm])
        t0 = time.time()
        error, change = (x.numpy() for x in effects.table_error(arm, curves, u, per_gene))
        points[arm.name] = {  # where the error lies: per fold [F, points], and the genes
            "genes": [arm.genes[i].name for i in mech],
            "u": u.tolist(),
            "values": effects.at_mechanical(arm, u)[:, mech].tolist(),
            "fold_speed": speeds.tolist(),
            "error_mN": np.where(np.isfinite(error), error, None).tolist(),
            "change_mN": np.where(np.isfinite(change), change, None).tolist(),
        }
        for s in sorted(set(speeds)):
            at = speeds == s
            rows.append(
                _row(
                    arm.name,
                    float(s),
                    error[at],
                    change[at],
                    mse[at],
                    len(curves[0].query_d),
                    per_gene,
                )
            )
            r = rows[-1]
            print(
                f"{arm.name} at {s:g} µm/s: error median {r['error_median_mN']:.2g} mN, max "
                f"{r['error_max_mN']:.2g}; change median {r['change_median_mN']:.3g} mN; "
                f"LR shift max {r['lr_shift_max']:.2g} ({time.time() - t0:.0f} s)",
                flush=True,
            )
    seconds = time.time() - start
    out.mkdir(parents=True, exist_ok=True)
    payload = {"argv": argv, "seconds": seconds, "seed": args.seed, "rows": rows, "points": points}
    (out / "table_error.json").write_text(json.dumps(payload, indent=2))
    (out / "table_error.md").write_text(_markdown(rows, seconds, argv))
    print(f"wrote {out / 'table_error.md'} ({seconds / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
