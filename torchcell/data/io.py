"""Read and write indentation CSVs: ``speed_um_s, embryo, time_ms, deformation_um, force_mN``.

One row per sample; a series is the rows of one (speed, embryo), in file order. The loader
validates everything at the boundary and names the file, the line and the column of any
bad value; it never drops a row.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable

import numpy as np
import pandas as pd

from torchcell.data.series import IndentationSeries

COLUMNS = ("speed_um_s", "embryo", "time_ms", "deformation_um", "force_mN")
"""The CSV schema: speed (µm/s), embryo id (integer), time (ms), deformation (µm), force (mN)."""


def _fail(path, line: int | None, message: str) -> ValueError:
    where = f"{path}" if line is None else f"{path}, line {line} (data row {line - 1})"
    return ValueError(f"{where}: {message}")


def _series_rows(frame: pd.DataFrame) -> list[tuple[tuple[float, int], np.ndarray]]:
    """``((speed, embryo), row positions)`` per series, in order of first appearance."""
    groups = frame.groupby(["speed_um_s", "embryo"], sort=False).indices
    return [(key, np.sort(rows)) for key, rows in groups.items()]


def load_indentation_csv(path: str | os.PathLike, *, min_samples: int = 5) -> pd.DataFrame:
    """Load and validate an indentation CSV (the bundled one or your own).

    Rows are reported by file line (the header is line 1, so data row ``k`` is line
    ``k + 1``). Blank lines are allowed and skipped; everything else must be valid.

    Args:
        path: the CSV file; its header must hold exactly the columns :data:`COLUMNS`
            (any order).
        min_samples: the fewest samples a (speed, embryo) series may have.

    Returns:
        A DataFrame with the columns of :data:`COLUMNS` in that order (``embryo`` int, the
        rest float), the rows in file order; ``frame.attrs["source"]`` is the path.

    Raises:
        ValueError: missing, extra or duplicated columns; a row with the wrong number of
            fields; a non-numeric or non-finite value; a non-integer embryo id; a speed
            that is not positive; a duplicate sample (same speed, embryo and time); time or
            deformation not increasing within a series; a series shorter than
            ``min_samples``; no data rows. The message names the file, the line and the
            column, and what was expected and found.
    """
    if min_samples < 1:
        raise ValueError(f"load_indentation_csv: min_samples must be >= 1, got {min_samples}")
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        try:
            header = next(reader)
        except StopIteration:
            raise _fail(path, None, f"empty file; expected a header {','.join(COLUMNS)}") from None
        names = [h.strip() for h in header]
        missing = [c for c in COLUMNS if c not in names]
        extra = [c for c in names if c not in COLUMNS]
        duplicated = sorted({c for c in names if names.count(c) > 1})
        if missing or extra or duplicated:
            parts = []
            if missing:
                parts.append(f"missing column(s) {missing}")
            if extra:
                parts.append(f"unexpected column(s) {extra}")
            if duplicated:
                parts.append(f"duplicated column(s) {duplicated}")
            raise ValueError(
                f"{path}, line 1 (header): {'; '.join(parts)}; expected exactly "
                f"{list(COLUMNS)}, found {names}"
            )
        index = {c: names.index(c) for c in COLUMNS}
        values: dict[str, list[float]] = {c: [] for c in COLUMNS}
        lines: list[int] = []
        for fields in reader:
            line = reader.line_num
            if not fields or all(not f.strip() for f in fields):
                continue
            if len(fields) != len(names):
                raise _fail(path, line, f"expected {len(names)} fields, found {len(fields)}")
            for column in COLUMNS:
                text = fields[index[column]].strip()
                try:
                    value = float(text)
                except ValueError:
                    raise _fail(
                        path, line, f"column {column}: expected a number, found {text!r}"
                    ) from None
                if not math.isfinite(value):
                    raise _fail(
                        path, line, f"column {column}: expected a finite number, found {text!r}"
                    )
                if column == "embryo" and value != int(value):
                    raise _fail(
                        path, line, f"column embryo: expected an integer id, found {text!r}"
                    )
                if column == "speed_um_s" and value <= 0:
                    raise _fail(
                        path, line, f"column speed_um_s: expected a positive speed, found {text!r}"
                    )
                values[column].append(value)
            lines.append(line)
    if not lines:
        raise _fail(path, None, "no data rows after the header")

    frame = pd.DataFrame(values)[list(COLUMNS)]
    frame["embryo"] = frame["embryo"].astype(np.int64)
    line_of = np.asarray(lines)
    first_line: dict[tuple, int] = {}
    for row, key in enumerate(
        zip(frame["speed_um_s"], frame["embryo"], frame["time_ms"], strict=True)
    ):
        if key in first_line:
            raise _fail(
                path,
                lines[row],
                f"columns speed_um_s, embryo, time_ms: duplicate sample {key[2]:g} ms of embryo "
                f"{key[1]} at {key[0]:g} µm/s; first seen on line {first_line[key]}",
            )
        first_line[key] = lines[row]
    for (speed, embryo), rows in _series_rows(frame):
        label = f"embryo {embryo} at {speed:g} µm/s"
        for column, unit in (("time_ms", "ms"), ("deformation_um", "µm")):
            x = frame[column].to_numpy()[rows]
            bad = np.flatnonzero(np.diff(x) <= 0)
            if bad.size:
                i = bad[0]
                raise _fail(
                    path,
                    int(line_of[rows[i + 1]]),
                    f"column {column}: expected values increasing within {label}; found "
                    f"{x[i + 1]:g} {unit} after {x[i]:g} {unit} (line {line_of[rows[i]]})",
                )
        if len(rows) < min_samples:
            raise _fail(
                path,
                int(line_of[rows[0]]),
                f"{label} has {len(rows)} samples (lines {line_of[rows[0]]}–{line_of[rows[-1]]}); "
                f"expected at least min_samples={min_samples}",
            )
    frame.attrs["source"] = str(path)
    return frame


def to_series(frame: pd.DataFrame) -> list[IndentationSeries]:
    """Split a frame in the CSV schema into one :class:`IndentationSeries` per (speed, embryo).

    Series come in order of first appearance; samples keep their row order.
    """
    out = []
    for (speed, embryo), rows in _series_rows(frame):
        out.append(
            IndentationSeries(
                speed_um_s=float(speed),
                embryo=int(embryo),
                time_ms=frame["time_ms"].to_numpy(dtype=float)[rows],
                deformation_um=frame["deformation_um"].to_numpy(dtype=float)[rows],
                force_mN=frame["force_mN"].to_numpy(dtype=float)[rows],
            )
        )
    return out


def load_indentation_series(path: str | os.PathLike, **kwargs) -> list[IndentationSeries]:
    """:func:`load_indentation_csv` then :func:`to_series`."""
    return to_series(load_indentation_csv(path, **kwargs))


def _number(value: float) -> str:
    return f"{int(value):d}" if float(value).is_integer() else repr(float(value))


def format_indentation_csv(
    frame: pd.DataFrame, *, force_decimals: int = 5, deformation_decimals: int = 4
) -> str:
    """The CSV text of ``frame`` (columns :data:`COLUMNS`), ``\\n`` line ends.

    Force and deformation are written with fixed decimals (the thesis prints 5 and 4);
    speed, embryo and time as integers where they are whole, else in full precision.
    """
    lines: Iterable[str] = (
        f"{_number(s)},{int(e):d},{_number(t)},{d:.{deformation_decimals}f},{f:.{force_decimals}f}"
        for s, e, t, d, f in frame[list(COLUMNS)].itertuples(index=False, name=None)
    )
    return ",".join(COLUMNS) + "\n" + "".join(line + "\n" for line in lines)
