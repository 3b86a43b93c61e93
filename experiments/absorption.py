"""How much of each hidden effect the baseline absorbs, over a ladder of strengths.

    python experiments/absorption.py --loocv logs/loocv --out logs/absorption

For every effect of the validation's ladder (torchcell/diagnose/synthetic.py, LADDER) and
each speed: the cohort made like the validation's (from the real fit's genes, the same
mesh and seed) but without scatter or noise, its first fold's training target, and the
baseline alone fitted to it as the diagnosis fits it (torchcell/diagnose/absorption.py).
An effect the baseline mimics to well under the embryo-to-embryo scatter cannot pass the
held-out criterion whatever the diagnosis does; the first strength whose unabsorbed part
reaches --clear-mN at every speed is the effect's *clear* strength, the one to validate
the diagnosis on. Writes OUT/absorption.json and OUT/absorption.md.

--shared makes every speed's cohort from one gene set (the slower speed's fit) and fits
each case twice: per speed, and with one gene set for both speeds at once. It measures
what a diagnosis sharing the baseline genes across speeds could see that a per-speed one
cannot. --speeds (with --shared) makes the cohorts at other pipette speeds: which
experiment would let a shared fit see what the thesis's two speeds do not.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from torchcell import ga
from torchcell.cli import check_mesh, check_minimums
from torchcell.diagnose.absorption import absorption
from torchcell.diagnose.synthetic import LADDER, generating_genes
from torchcell.mesh import build_mesh, parse_mesh_spec


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--loocv", default="logs/loocv", help="the real data's finished LOOCV fit")
    p.add_argument("--out", default="logs/absorption")
    p.add_argument("--effects", default=",".join(LADDER), help="comma-separated, from LADDER")
    p.add_argument("--mesh", default="6x12", help="the validation's mesh (truth and fit)")
    p.add_argument("--population", type=int, default=12)
    p.add_argument("--generations", type=int, default=12)
    p.add_argument("--restarts", type=int, default=4)
    p.add_argument("--polish", type=int, default=10, help="Levenberg–Marquardt iterations")
    p.add_argument(
        "--clear-mN",
        type=float,
        default=0.009,
        help="unabsorbed RMS (mN) at every speed that makes a strength clear (default: "
        "criterion (a)'s 1 %% floor on the nulls' largest held-out RMSE, 0.142 × 0.063 mN)",
    )
    p.add_argument(
        "--shared",
        action="store_true",
        help="one gene set for every speed; also fit both speeds with shared genes",
    )
    p.add_argument(
        "--speeds",
        default=None,
        help="comma-separated pipette speeds (µm/s) of the cohorts; needs --shared "
        "(default: the fit's own speeds)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    args.effect_list = [s.strip() for s in args.effects.split(",") if s.strip()]
    unknown = [n for n in args.effect_list if n not in LADDER]
    if unknown or not args.effect_list:
        p.error(f"--effects: unknown or none {unknown}; choose from {', '.join(LADDER)}")
    if not (args.loocv and (Path(args.loocv) / "results.json").exists()):
        p.error(f"--loocv: {Path(args.loocv) / 'results.json'} not found")
    args.speed_list = None
    if args.speeds is not None:
        if not args.shared:
            p.error("--speeds needs --shared: only one gene set can be simulated at other speeds")
        try:
            args.speed_list = sorted({float(s) for s in args.speeds.split(",") if s.strip()})
        except ValueError:
            p.error(f"--speeds: expected comma-separated numbers (µm/s); got {args.speeds!r}")
        if len(args.speed_list) < 2 or min(args.speed_list) <= 0:
            p.error(f"--speeds: need two or more positive speeds; got {args.speeds!r}")
    check_mesh(p, "--mesh", args.mesh)
    check_minimums(
        p,
        [
            ("--population", args.population, 2),
            ("--generations", args.generations, 1),
            ("--restarts", args.restarts, 1),
            ("--polish", args.polish, 0),
            ("--clear-mN", args.clear_mN, 0.0),
        ],
    )
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = generating_genes(Path(args.loocv))
    if args.shared:
        base = {speed: base[min(base)] for speed in (args.speed_list or base)}
    mesh = build_mesh(*parse_mesh_spec(args.mesh), device=args.device)
    cases = [(name, values) for name in args.effect_list for values in LADDER[name]]
    config = ga.GAConfig(population=args.population, max_generations=args.generations)
    t0 = time.perf_counter()
    results = absorption(
        [(None, None), *cases],
        base,
        mesh,
        config,
        args.restarts,
        args.polish,
        args.seed,
        shared=args.shared,
        log=lambda message: print(message, flush=True),
    )
    took = time.perf_counter() - t0
    null, results = results[0], results[1:]
    rows = []
    for (name, values), per_speed in zip(cases, results, strict=True):
        for a in per_speed:
            rows.append(
                {
                    "effect": name,
                    "values": values,
                    "speed_um_s": a.speed,
                    "change_mN": a.change_mN,
                    "left_mN": a.left_mN,
                    "absorbed_pct": a.absorbed_pct,
                    "left_shared_mN": a.left_shared_mN,
                    "genes": a.genes,
                }
            )
    payload = {
        "settings": {k: v for k, v in vars(args).items() if k not in ("effect_list", "speed_list")},
        "wall_s": took,
        "null_left_mN": {str(a.speed): a.left_mN for a in null},
        "null_left_shared_mN": {str(a.speed): a.left_shared_mN for a in null},
        "clear": _first_clear(cases, results, "left_mN", args.clear_mN, args.effect_list),
        "clear_shared": _first_clear(
            cases, results, "left_shared_mN", args.clear_mN, args.effect_list
        )
        if args.shared
        else None,
        "rows": rows,
    }
    (out / "absorption.json").write_text(json.dumps(payload, indent=2))
    (out / "absorption.md").write_text(_markdown(payload, args.clear_mN))
    print((out / "absorption.md").read_text())
    return 0


def _first_clear(cases, results, left: str, clear_mN: float, names) -> dict:
    """Per effect of ``names``, its first ladder strength whose fit (``left``: the per-speed
    or the shared one) leaves at least ``clear_mN`` at every speed, or ``None``."""
    first = {}
    for (name, values), per_speed in zip(cases, results, strict=True):
        if name not in first and all(getattr(a, left) >= clear_mN for a in per_speed):
            first[name] = values
    return {name: first.get(name) for name in names}


def _markdown(payload, clear_mN: float) -> str:
    shared = payload["clear_shared"] is not None
    null = ", ".join(f"{v:.2g}" for v in payload["null_left_mN"].values())
    lines = [
        "# How much of each effect the baseline absorbs",
        "",
        f"Clean targets (no scatter, no noise), fitted by the baseline alone. Without an "
        f"effect the fit leaves {null} mN RMS (the fit's own floor). A strength is clear "
        f"where the fit leaves ≥ {clear_mN:g} mN at every speed. Wall time "
        f"{payload['wall_s']:.0f} s.",
        "",
        "| effect | values | speed (µm/s) | change (mN RMS) | left by the baseline fit (mN RMS) "
        "| absorbed |"
        + (" left by a fit sharing genes across speeds (mN RMS) |" if shared else ""),
        "|---|---|---|---|---|---|" + ("---|" if shared else ""),
    ]
    for r in payload["rows"]:
        lines.append(
            f"| {r['effect']} | {r['values']} | {r['speed_um_s']:g} | {r['change_mN']:.4f} | "
            f"{r['left_mN']:.4f} | {r['absorbed_pct']:.0f} % |"
            + (f" {r['left_shared_mN']:.4f} |" if shared else "")
        )
    for key, title in (("clear", "per-speed fit"), ("clear_shared", "shared fit")):
        if payload[key] is None:
            continue
        lines += ["", f"Clear strength per effect, {title} (the first on the ladder):", ""]
        for name, values in payload[key].items():
            lines.append(f"- {name}: {values if values else 'none on the ladder'}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
