"""The profile of an effect gene on a finished diagnosis: is a small fitted effect the
search's or the data's?

    python experiments/profile_effect.py --diag logs/diagnose --effect stiffening --gene beta
    python experiments/profile_effect.py --diag logs/diagnose --effect stiffening \\
        --values 0,1,3,10,30,100 --out logs/profile_beta

For each value on a grid, held on every fold, each fold's baseline genes are refitted to it
(Levenberg–Marquardt from the joint refit's before arm, its effect arm and the previous
value, the better end kept); per value and fold the training MSE and the left-out embryo's
held-out RMSE (torchcell/diagnose/profile.py). Where some value fits the training curve
clearly better than the effect arm's own fit, the joint refit's search stopped short;
where none does, the data do not ask for more. Reads DIAG's baseline fit and
joint_checkpoint.pt (a finished first round; neither is written); writes OUT/profile.md,
OUT/profile.json, OUT/profile.png and OUT/profile_checkpoint.pt (after each value;
resumed on a rerun).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchcell.cli import progress
from torchcell.diagnose import effects
from torchcell.diagnose.profile import profile_diagnosis


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--diag", required=True, help="a finished experiments/diagnose.py --out")
    p.add_argument("--effect", default="stiffening", help="the arm whose gene is profiled")
    p.add_argument("--gene", default=None, help="the gene (default: the effect's first)")
    p.add_argument(
        "--values",
        default=None,
        help="comma-separated increasing values inside the gene's bounds (default: the "
        "null and five log-spaced values to the upper bound, or six over the bounds)",
    )
    p.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="Levenberg–Marquardt iterations per value (default: the joint refit's polish)",
    )
    p.add_argument("--out", default=None, help="default: DIAG/profile_EFFECT_GENE")
    p.add_argument("--device", default="cpu")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    args = p.parse_args(argv)
    try:
        effect = effects.get(args.effect)
    except ValueError as e:
        p.error(f"--effect: {e}")
    args.gene = args.gene or effect.genes[0].name
    if args.gene not in [g.name for g in effect.genes]:
        p.error(f"--gene: {args.effect} has no gene {args.gene!r}; its genes: "
                f"{[g.name for g in effect.genes]}")  # fmt: skip
    if args.values is not None:
        try:
            args.values = [float(v) for v in args.values.split(",")]
        except ValueError:
            p.error(f"--values: expected comma-separated numbers, got {args.values!r}")
    if args.iterations is not None and args.iterations < 1:
        p.error(f"--iterations: expected at least 1, got {args.iterations}")
    args.out = args.out or str(Path(args.diag) / f"profile_{args.effect}_{args.gene}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    log = progress(args.quiet)  # stamped with the minutes since the start

    try:
        profile_diagnosis(
            args.diag, args.out, args.effect, args.gene, args.values, args.iterations,
            args.device, log,
        )  # fmt: skip
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    log(f"profile in {args.out}/profile.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
