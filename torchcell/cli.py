"""Flag checks shared by the experiment scripts: a bad flag is named with what was expected."""

from __future__ import annotations

import argparse
from collections.abc import Iterable

from torchcell.mesh import parse_mesh_spec


def check_mesh(parser: argparse.ArgumentParser, flag: str, value: str) -> None:
    try:
        parse_mesh_spec(value)
    except ValueError as e:
        parser.error(f"{flag}: {e}")


def check_minimums(parser: argparse.ArgumentParser, checks: Iterable[tuple[str, float, float]]):
    """``parser.error`` for the first ``(flag, value, lowest allowed)`` below its minimum."""
    for flag, value, low in checks:
        if not value >= low:
            parser.error(f"{flag} must be >= {low}; got {value}")
