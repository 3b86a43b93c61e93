"""Flag checks shared by the experiment scripts: a bad flag is named with what was expected;
and their progress lines."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterable

from torchcell.mesh import parse_mesh_spec


def check_mesh(parser: argparse.ArgumentParser, flag: str, value: str) -> None:
    try:
        parse_mesh_spec(value)
    except ValueError as e:
        parser.error(f"{flag}: {e}")


def add_smooth_window(parser: argparse.ArgumentParser) -> None:
    """The ``--smooth-window`` flag: the pre-processing's moving average of the force."""
    parser.add_argument(
        "--smooth-window",
        type=int,
        default=5,
        help="the pre-processing's moving average of the force, in samples (odd; the thesis's "
        "5; 1: fit the raw force, which keeps a ripple that the average removes)",
    )


def check_smooth_window(parser: argparse.ArgumentParser, value: int) -> None:
    if value < 1 or value % 2 == 0:
        parser.error(f"--smooth-window: expected an odd integer >= 1, got {value}")


def add_shape_gain(parser: argparse.ArgumentParser) -> None:
    """The ``--shape-gain`` flag: criterion (a) read on the curve's shape as well
    (:func:`torchcell.diagnose.gap.with_shape_gain`); off by default."""
    parser.add_argument(
        "--shape-gain",
        type=float,
        default=None,
        metavar="PCT",
        help="criterion (a) on the shape as well: a speed also shows an effect where its "
        "shape's held-out gain (each prediction scaled to its left-out embryo) is at least "
        "PCT %% with the embryos bearing it out (default: off, the shape reported only; at 5 "
        "it changed no verdict on the eight cohorts of session 31, see the README)",
    )


def check_shape_gain(parser: argparse.ArgumentParser, value: float | None) -> None:
    from torchcell.diagnose.gap import with_shape_gain  # the rule's own check

    try:
        with_shape_gain(value)
    except ValueError as e:
        parser.error(f"--shape-gain: {e}")


def add_continuation(parser: argparse.ArgumentParser) -> None:
    """The ``--continuation`` flag: the values of each mechanical arm's size that the joint
    refit's continuation holds before its polish (:func:`torchcell.diagnose.joint.size_continuation`)."""
    from torchcell.diagnose.joint import CONTINUATION_VALUES

    parser.add_argument(
        "--continuation",
        type=int,
        default=CONTINUATION_VALUES,
        metavar="N",
        help="the joint refit's continuation in each mechanical arm's size (β, p0, k_r, c_h, "
        "r_tip): N values half a decade apart, rising to the upper bound, each held while the "
        "baseline genes are refitted, from the GA winner and from each other speed's fits, "
        "each chain's best a further start of the polish (default "
        f"{CONTINUATION_VALUES}: 0.316 and 1 of the range; 0: none, as before session 34)",
    )


def check_minimums(parser: argparse.ArgumentParser, checks: Iterable[tuple[str, float, float]]):
    """``parser.error`` for the first ``(flag, value, lowest allowed)`` below its minimum."""
    for flag, value, low in checks:
        if not value >= low:
            parser.error(f"{flag} must be >= {low}; got {value}")


def progress(quiet: bool = False) -> Callable[..., None]:
    """A ``log(*parts)`` that prints each progress line stamped with the minutes since it
    was made, or nothing if ``quiet``."""
    start = time.perf_counter()

    def log(*parts) -> None:
        if not quiet:
            print(f"[{(time.perf_counter() - start) / 60:5.1f} min]", *parts, flush=True)

    return log
