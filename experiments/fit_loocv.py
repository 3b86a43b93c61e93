"""Leave-one-embryo-out GA fits of the particle model (thesis chapter 5), all folds batched.

    python experiments/fit_loocv.py                      # both speeds, thesis preset
    python experiments/fit_loocv.py --quick              # a minute-scale smoke run
    python experiments/fit_loocv.py --logdir logs/loocv --resume
    tensorboard --logdir logs/loocv/tb

Writes LOGDIR/results.csv, results.json, figures/*.png, tb/ and checkpoint.pt.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

import torch

from torchcell.cli import add_smooth_window, check_mesh, check_minimums, check_smooth_window
from torchcell.ga import GAConfig
from torchcell.runner import RunSettings, file_sha256, format_summary, run

QUICK = dict(population=8, max_generations=3, n_points=15, mesh="6x12")


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default="data/zebrafish_indentation.csv", help="indentation CSV")
    p.add_argument("--speed", default="both", choices=["100", "120", "both"])
    p.add_argument("--mesh", default="12x24", help="RINGSxPER_RING (default 12x24)")
    p.add_argument("--no-centre", action="store_true", help="no centre connections")
    p.add_argument("--population", type=int, default=20, help="per fold (thesis: 20)")
    p.add_argument("--max-generations", type=int, default=60)
    p.add_argument("--tolerance", type=float, default=1e-5, help="stall tolerance (thesis: 1e-5)")
    p.add_argument("--window", type=int, default=10, help="stall window (generations)")
    p.add_argument("--elite", type=int, default=2)
    p.add_argument(
        "--restarts", type=int, default=1, help="independent GA runs per fold (thesis: 1)"
    )
    p.add_argument(
        "--polish",
        type=int,
        default=0,
        help="Levenberg–Marquardt iterations on every restart's winner (thesis: 0)",
    )
    p.add_argument("--n-points", type=int, default=40, help="training grid points per fold")
    p.add_argument("--dt", type=float, default=2.5e-3, help="time step (s)")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    add_smooth_window(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--logdir", default="logs/loocv")
    p.add_argument("--resume", action="store_true", help="continue the run in --logdir")
    p.add_argument("--force", action="store_true", help="replace the run in --logdir")
    p.add_argument("--quick", action="store_true", help=f"smoke profile: {QUICK}")
    args = p.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
    check_mesh(p, "--mesh", args.mesh)
    check_smooth_window(p, args.smooth_window)
    check_minimums(
        p,
        [
            ("--population", args.population, 2),
            ("--max-generations", args.max_generations, 1),
            ("--window", args.window, 1),
            ("--n-points", args.n_points, 2),
            ("--tolerance", args.tolerance, 0),
            ("--restarts", args.restarts, 1),
            ("--polish", args.polish, 0),
        ],
    )
    if not args.dt > 0:
        p.error(f"--dt must be > 0 s; got {args.dt}")
    if not 0 <= args.elite < args.population:
        p.error(f"--elite must be in [0, population); got {args.elite}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error(f"--device {args.device}: CUDA is not available on this machine")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    speeds = (100.0, 120.0) if args.speed == "both" else (float(args.speed),)
    try:
        sha = file_sha256(args.data)
    except OSError as e:
        print(f"--data: cannot read {args.data}: {e}", file=sys.stderr)
        return 2
    settings = RunSettings(
        data=args.data,
        data_sha256=sha,
        speeds=speeds,
        mesh=args.mesh,
        centre=not args.no_centre,
        ga=GAConfig(
            population=args.population,
            elite=args.elite,
            tolerance=args.tolerance,
            window=args.window,
            max_generations=args.max_generations,
        ),
        seed=args.seed,
        n_points=args.n_points,
        dt=args.dt,
        dtype=args.dtype,
        restarts=args.restarts,
        polish=args.polish,
        smooth_window=args.smooth_window,
    )
    t0 = time.perf_counter()
    try:
        results = run(
            settings,
            args.logdir,
            device=args.device,
            resume=args.resume,
            force=args.force,
            log=functools.partial(print, flush=True),
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_summary(results))
    print(f"wall time {time.perf_counter() - t0:.0f} s; outputs in {args.logdir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
