"""Derive data/zebrafish_indentation.csv from the thesis's appendix A (Tables 1A and 2A).

    python experiments/derive_dataset.py [--thesis PATH] [--out CSV] [--force]

The thesis text defaults to ../shared/seeds/asgari-2016-thesis.txt beside the repository.
An existing, different output file is kept unless --force is given.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from torchcell.data import format_indentation_csv, parse_thesis_appendix

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_THESIS = ROOT.parent / "shared" / "seeds" / "asgari-2016-thesis.txt"
DEFAULT_OUT = ROOT / "data" / "zebrafish_indentation.csv"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--thesis",
        type=Path,
        default=DEFAULT_THESIS,
        help=f"thesis text (default {DEFAULT_THESIS})",
    )
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"CSV (default {DEFAULT_OUT})"
    )
    parser.add_argument("--force", action="store_true", help="overwrite a different existing CSV")
    args = parser.parse_args(argv)

    if not args.thesis.is_file():
        parser.error(f"thesis text not found at {args.thesis}; pass --thesis PATH")
    frame = parse_thesis_appendix(args.thesis.read_text(encoding="utf-8"))
    text = format_indentation_csv(frame)
    if args.out.exists():
        if args.out.read_text(encoding="utf-8") == text:
            print(f"{args.out}: unchanged ({len(frame)} rows)")
            return 0
        if not args.force:
            print(
                f"{args.out} exists and differs from what the thesis gives; "
                "not overwritten (pass --force to replace it)",
                file=sys.stderr,
            )
            return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text, encoding="utf-8")
    counts = frame.groupby(["speed_um_s", "embryo"]).size()
    for speed, per_embryo in counts.groupby(level=0):
        sizes = ", ".join(f"{e}: {n}" for (_, e), n in per_embryo.items())
        print(f"{speed} µm/s: {per_embryo.sum()} samples (embryo {sizes})")
    print(f"wrote {args.out} ({len(frame)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
