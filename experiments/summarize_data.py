"""Print the indentation data summary: samples kept and penetration per embryo and speed.

python experiments/summarize_data.py [--data CSV]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from torchcell.data import load_indentation_csv, summarize

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "data" / "zebrafish_indentation.csv"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=DEFAULT_DATA, help="indentation CSV (default: bundled)"
    )
    args = parser.parse_args(argv)
    if not args.data.is_file():
        parser.error(f"no such file: {args.data}")
    shown = Path(os.path.relpath(args.data))  # name it as the reader would type it
    try:
        frame = load_indentation_csv(shown if not str(shown).startswith("..") else args.data)
    except ValueError as err:
        parser.error(str(err))
    print(summarize(frame))
    return 0


if __name__ == "__main__":
    sys.exit(main())
