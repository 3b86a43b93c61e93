"""Mesh-resolution study (thesis figure 3-5 and its "optimum number of particles" future work).

For each mesh, with and without centre connections:
  (a) the force curve of one fixed parameter set (100 µm/s, to 450 µm), and its RMS
      difference from the finest mesh's curve, relative to that curve's peak;
  (b) the leave-one-out test RMSE after refitting the model on that mesh (the GA of
      experiments/fit_loocv.py; a reduced profile by default, see the flags);
  (c) the cost of one full 100 µm/s curve (batch 100, measured side by side here).
Then the cheapest mesh whose held-out error is not worse than the best mesh's (paired over
folds: mean difference below two standard errors) is the one the data justify.

    python experiments/mesh_study.py --out logs/mesh_study
    python experiments/mesh_study.py --out logs/mesh_study --resume   # skips finished meshes

Writes OUT/mesh_study.csv, mesh_study.json, force_curves.png, error_vs_cost.png, and
one LOOCV run per configuration under OUT/runs/ (each resumable on its own).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchcell.cli import check_minimums  # noqa: E402
from torchcell.ga import GAConfig  # noqa: E402
from torchcell.mesh import build_mesh, parse_mesh_spec  # noqa: E402
from torchcell.params import log_uniform, make_params  # noqa: E402
from torchcell.runner import RunSettings, file_sha256, run  # noqa: E402
from torchcell.simulate import simulate  # noqa: E402

MESHES = ("6x12", "12x24", "12x36", "18x36", "24x48")
# A set in the region the 12 x 24 LOOCV fits reach (orders of magnitude of their medians).
FIXED = dict(m=1e-7, m_c=1e-7, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="logs/mesh_study")
    p.add_argument("--meshes", default=",".join(MESHES), help="comma-separated RINGSxPER_RING")
    p.add_argument("--data", default="data/zebrafish_indentation.csv")
    p.add_argument("--speed", default="100", choices=["100", "120", "both"])
    p.add_argument("--population", type=int, default=20)
    p.add_argument("--max-generations", type=int, default=25)
    p.add_argument("--tolerance", type=float, default=1e-5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--cost-batch", type=int, default=100, help="batch for the cost timing")
    p.add_argument("--resume", action="store_true", help="reuse finished configurations")
    p.add_argument("--force", action="store_true", help="replace an existing study")
    p.add_argument("--quick", action="store_true", help="6x12,12x24; 2 generations of 6")
    args = p.parse_args(argv)
    if args.quick:
        args.meshes, args.population, args.max_generations, args.cost_batch = "6x12,12x24", 6, 2, 20
    try:
        args.mesh_list = [m.strip() for m in args.meshes.split(",") if m.strip()]
        for m in args.mesh_list:
            parse_mesh_spec(m)
    except ValueError as e:
        p.error(f"--meshes: {e}")
    check_minimums(
        p,
        [
            ("--population", args.population, 2),
            ("--max-generations", args.max_generations, 1),
            ("--cost-batch", args.cost_batch, 1),
        ],
    )
    if args.resume and args.force:
        p.error("--resume and --force exclude each other")
    return args


def _mesh(spec: str, centre: bool, device, dtype=torch.float32):
    return build_mesh(*parse_mesh_spec(spec), centre=centre, dtype=dtype, device=device)


def fixed_curves(configs, device):
    """(a): force [config, S] (mN) of the fixed set on each mesh, float64."""
    d = torch.linspace(0.0, 450.0, 91, dtype=torch.float64)
    p = make_params(**FIXED)[None]
    curves = [
        simulate(p, 100.0, d, _mesh(m, c, device, torch.float64)).force[0].cpu().numpy() / 1000
        for m, c in configs
    ]
    return d.numpy(), np.stack(curves)


def cost_per_curve(configs, batch: int, device) -> list[float]:
    """(c): seconds per full 100 µm/s curve (450 µm) at ``batch``, configurations timed in
    turn in this process on the same random in-bound sets."""
    p = log_uniform(batch, torch.Generator().manual_seed(0))
    d = torch.linspace(0.0, 450.0, 10)
    costs = []
    for m, c in configs:
        mesh = _mesh(m, c, device)
        simulate(p[:2], 100.0, d[:2] / 10, mesh)  # warm-up
        t0 = time.perf_counter()
        simulate(p, 100.0, d, mesh)
        costs.append((time.perf_counter() - t0) / batch)
    return costs


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    table = out / "mesh_study.json"
    if table.exists() and not (args.resume or args.force):
        print(f"error: {out} already holds a study; pass --resume or --force", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    configs = [(m, c) for m in args.mesh_list for c in (True, False)]
    speeds = (100.0, 120.0) if args.speed == "both" else (float(args.speed),)
    log = functools.partial(print, flush=True)

    log("(a) force curves of the fixed set ...")
    d, curves = fixed_curves(configs, args.device)
    log("(c) cost per curve ...")
    costs = cost_per_curve(configs, args.cost_batch, args.device)

    rows = []
    for (mesh, centre), curve, cost in zip(configs, curves, costs, strict=True):
        name = f"{mesh}_{'centre' if centre else 'nocentre'}"
        run_dir = out / "runs" / name
        settings = RunSettings(
            data=args.data,
            data_sha256=file_sha256(args.data),
            speeds=speeds,
            mesh=mesh,
            centre=centre,
            ga=GAConfig(
                population=args.population,
                max_generations=args.max_generations,
                tolerance=args.tolerance,
            ),
            seed=args.seed,
        )
        done = run_dir / "results.json"
        if args.resume and done.exists():
            results = json.loads(done.read_text())
            log(f"(b) {name}: finished earlier, reusing {done}")
        else:
            log(f"(b) {name}: leave-one-out refit ...")
            resume = args.resume and (run_dir / "checkpoint.pt").exists()
            results = run(
                settings,
                run_dir,
                device=args.device,
                resume=resume,
                force=not resume,
                log=lambda s, name=name: log(f"  {name} {s}"),
            )
        folds = results["folds"]
        rows.append(
            {
                "mesh": mesh,
                "centre": centre,
                "particles": int(np.prod(parse_mesh_spec(mesh))) + 2 + int(centre),
                "fixed_peak_mN": float(np.nanmax(curve)),
                "cost_s_per_curve": cost,
                "test_rmse_mN": float(np.nanmean([f["test_rmse_mN"] for f in folds])),
                "test_rmse_sd_mN": float(np.nanstd([f["test_rmse_mN"] for f in folds], ddof=1)),
                "fold_test_rmse_mN": [f["test_rmse_mN"] for f in folds],
            }
        )
    finest = max(range(len(rows)), key=lambda k: rows[k]["particles"])  # centre breaks ties
    ref = curves[finest]
    for row, curve in zip(rows, curves, strict=True):
        row["fixed_rms_vs_finest_pct"] = float(
            100 * np.sqrt(np.nanmean((curve - ref) ** 2)) / np.nanmax(ref)
        )
    verdict = justify(rows)
    summary = {
        "rows": rows,
        "finest": f"{configs[finest][0]} centre={configs[finest][1]}",
        "verdict": verdict,
        "fixed_params": FIXED,
    }
    table.write_text(json.dumps(summary, indent=2))
    _write_csv(out / "mesh_study.csv", rows)
    _plots(out, d, curves, configs, rows)
    for r in rows:
        log(
            f"{r['mesh']:>6} centre={str(r['centre']):5}  fixed-set diff {r['fixed_rms_vs_finest_pct']:6.2f} %  "
            f"test RMSE {r['test_rmse_mN']:.4f} ± {r['test_rmse_sd_mN']:.4f} mN  "
            f"cost {1e3 * r['cost_s_per_curve']:.1f} ms/curve"
        )
    log(verdict["text"])
    return 0


def justify(rows) -> dict:
    """The cheapest configuration whose fold-paired test RMSE is within two standard
    errors of the best configuration's."""
    best = min(range(len(rows)), key=lambda k: rows[k]["test_rmse_mN"])
    ref = np.asarray(rows[best]["fold_test_rmse_mN"], dtype=float)
    within = []
    for k, r in enumerate(rows):
        diff = np.asarray(r["fold_test_rmse_mN"], dtype=float) - ref
        diff = diff[np.isfinite(diff)]
        se = diff.std(ddof=1) / math.sqrt(len(diff)) if len(diff) > 1 else math.inf
        r["paired_diff_vs_best_mN"] = float(diff.mean()) if len(diff) else math.nan
        r["paired_se_mN"] = float(se)
        if k == best or (len(diff) and diff.mean() < 2 * se):
            within.append(k)
    pick = min(within, key=lambda k: rows[k]["cost_s_per_curve"])
    r = rows[pick]
    text = (
        f"The data justify {r['mesh']} {'with' if r['centre'] else 'without'} centre connections: "
        f"the cheapest configuration ({1e3 * r['cost_s_per_curve']:.1f} ms/curve) whose held-out "
        f"RMSE ({r['test_rmse_mN']:.4f} mN) is within two paired standard errors of the best "
        f"({rows[best]['mesh']}, centre={rows[best]['centre']}: {rows[best]['test_rmse_mN']:.4f} mN)."
    )
    return {
        "mesh": r["mesh"],
        "centre": r["centre"],
        "best": rows[best]["mesh"],
        "best_centre": rows[best]["centre"],
        "text": text,
    }


def _write_csv(path: Path, rows) -> None:
    keys = [k for k in rows[0] if k != "fold_test_rmse_mN"]
    lines = [",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def _plots(out: Path, d, curves, configs, rows) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for (m, c), curve in zip(configs, curves, strict=True):
        ax.plot(d, curve, ls="-" if c else "--", label=f"{m} {'centre' if c else 'no centre'}")
    ax.set(xlabel="deformation (µm)", ylabel="force (mN)", title="Fixed parameter set, 100 µm/s")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "force_curves.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        ax.errorbar(
            1e3 * r["cost_s_per_curve"],
            r["test_rmse_mN"],
            yerr=r["test_rmse_sd_mN"] / math.sqrt(len(r["fold_test_rmse_mN"])),
            fmt="o" if r["centre"] else "s",
            capsize=3,
        )
        ax.annotate(
            f"{r['mesh']}{'' if r['centre'] else ' nc'}",
            (1e3 * r["cost_s_per_curve"], r["test_rmse_mN"]),
            fontsize=7,
        )
    ax.set(
        xlabel="cost (ms per curve, batched)",
        ylabel="LOOCV test RMSE (mN, ± s.e.)",
        title="Held-out error against cost",
    )
    fig.tight_layout()
    fig.savefig(out / "error_vs_cost.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
