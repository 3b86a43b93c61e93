"""Sim-to-real gap diagnosis on any indentation CSV: where the gap lies, which effect explains it.

    python experiments/diagnose.py --data data/zebrafish_indentation.csv --out logs/diagnose
    python experiments/diagnose.py --out logs/diagnose --loocv logs/loocv   # reuse a fit
    python experiments/diagnose.py --out logs/diagnose_quick --quick

Steps: the baseline leave-one-out fit (experiments/fit_loocv.py's with --restarts GAs per
fold and --polish Levenberg–Marquardt iterations, into OUT/loocv, unless --loocv names a
finished one); its held-out residuals located (OUT/residuals/); each candidate effect
refitted on every fold, jointly with the baseline genes and polished (--refit joint,
torchcell/diagnose/joint.py; checkpointed in OUT/joint_checkpoint.pt, resumed on a rerun)
or on top of the fold's fit (--refit profile), and judged on the left-out embryos
(torchcell/diagnose/gap.py); after an effect accepted at every speed, the rest again on top of it
(OUT/joint_checkpoint_round2.pt, ...); then, unless --no-detect, which candidates data
like these could show at all (torchcell/diagnose/absorption.py: the baseline refitted to
clean curves of each at a strong probe strength). Writes OUT/report.md and OUT/report.json.

Implemented: the output effects offset, sensor_filter, periodic_disturbance and the
mechanical effects stiffening, prestress, holder_compliance, relaxation, tip_contact
(simulated anew with their genes).
"""

from __future__ import annotations

import argparse
import sys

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
from torchcell.diagnose import effects
from torchcell.diagnose.report import REFITS, diagnose, in_turn, where_accepted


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
    p.add_argument(
        "--refit",
        choices=REFITS,
        default="joint",
        help="joint: refit the baseline genes with each effect; profile: hold them",
    )
    p.add_argument("--joint-population", type=int, default=8, help="joint refit's outer GA")
    p.add_argument("--joint-generations", type=int, default=4, help="joint refit's outer GA")
    p.add_argument("--mesh", default="12x24", help="baseline fit's mesh (RINGSxPER_RING)")
    p.add_argument("--population", type=int, default=12, help="baseline fit's GA population")
    p.add_argument(
        "--baseline-generations", type=int, default=12, help="baseline fit's GA maximum generations"
    )
    p.add_argument("--restarts", type=int, default=4, help="baseline fit's GA runs per fold")
    p.add_argument(
        "--polish",
        type=int,
        default=10,
        help="Levenberg–Marquardt iterations after the baseline fit and after each joint refit",
    )
    add_smooth_window(p)
    add_shape_gain(p)
    add_continuation(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--quick", action="store_true", help="6x12 baseline, small GAs: a smoke run")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--no-detect",
        action="store_true",
        help="skip the check of which candidates these data could show at all",
    )
    args = p.parse_args(argv)
    names = [n.strip() for n in args.effects.split(",") if n.strip()]
    for n in names:
        try:
            effects.get(n)
        except (ValueError, NotImplementedError) as e:
            p.error(f"--effects: {e}")
    args.effect_names = names
    check_mesh(p, "--mesh", args.mesh)
    check_minimums(
        p,
        [
            ("--generations", args.generations, 1),
            ("--baseline-generations", args.baseline_generations, 1),
            ("--population", args.population, 2),
            ("--joint-population", args.joint_population, 3),
            ("--joint-generations", args.joint_generations, 1),
            ("--restarts", args.restarts, 1),
            ("--polish", args.polish, 0),
            ("--continuation", args.continuation, 0),
        ],
    )
    check_smooth_window(p, args.smooth_window)
    check_shape_gain(p, args.shape_gain)
    if args.quick:
        args.generations, args.mesh, args.population, args.baseline_generations = 5, "6x12", 8, 3
        args.joint_population, args.joint_generations = 4, 2
        args.restarts, args.polish = 1, 2
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    log = progress(args.quiet)  # stamped with the minutes since the start

    try:
        payload = diagnose(
            args.data,
            args.out,
            args.effect_names,
            loocv=args.loocv,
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
            detect=not args.no_detect,
            shape_gain_pct=args.shape_gain,
            continuation=args.continuation,
            log=log,
        )
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    where = where_accepted(payload["top_effect_at_speeds"])
    log(f"top effect: {payload['top_effect']}{where}; report in {args.out}/report.md")
    if len(payload["accepted_in_turn"]) > 1:
        log("accepted in turn: " + ", then ".join(in_turn(payload)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
