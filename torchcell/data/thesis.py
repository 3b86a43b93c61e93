"""Parse the indentation tables of Asgari (2016), appendix A, from the thesis's text copy.

Each of Table 1A (100 µm/s) and Table 2A (120 µm/s) lists, row by row, one sample of each
embryo as a triple ``Force(mN) d(µm) Time(ms)``; the left-most triple is embryo 1. Page
footers (`` Appendix A- Table 1A P a g e | 101``), blank lines and the column headers are
interleaved with the rows. Where an embryo's series has ended its triple is simply missing
and the later triples shift left, so triples are assigned to embryos by continuity of the
deformation, never by position (:func:`assign_row`).
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence

import numpy as np
import pandas as pd

from torchcell.data.io import COLUMNS

# The printed number formats: force 5 decimals, deformation 4 decimals, time an integer.
_FORCE = re.compile(r"-?\d+\.\d{5}")
_DEFORMATION = re.compile(r"-?\d+\.\d{4}")
_TIME = re.compile(r"\d+")
_NUMBER = re.compile(r"-?\d+(\.\d+)?")
_TABLE = re.compile(r"^Table\s+(\d+)A\.")
_SPEED = re.compile(r"(\d+(?:\.\d+)?)\s*[µμ]m/s")
_EMBRYO = re.compile(r"\bEmbryo\s+(\d+)\b")


def _is_data_line(line: str) -> bool:
    tokens = line.split()
    return bool(tokens) and all(_NUMBER.fullmatch(t) for t in tokens)


def assign_row(
    d_row: Sequence[float],
    t_row: Sequence[float],
    last_d: Sequence[float],
    last_t: Sequence[float],
    rate: Sequence[float],
    step: Sequence[float],
    *,
    min_margin_um: float = 1e-3,
) -> tuple[int, ...]:
    """Assign the triples of one table row to the embryos still active, by continuity.

    Only order-preserving assignments are considered (triples never cross columns): each is
    a subset of the active embryos, of the row's size, and must keep every embryo's
    deformation and time increasing. The mismatch of a triple ``(d, t)`` with an embryo is
    measured two ways:

    1. against ``last_d + rate * (t - last_t)``: the embryo's typical deformation rate over
       the time printed in the triple itself. This is sharp where the embryos' deformations
       carry distinct offsets ``d - v t`` (Table 1A);
    2. against ``last_d + step``: the embryo's typical step. This breaks ties of (1), which
       happen where ``d = v t`` exactly for every embryo (Table 2A).

    The assignment with the least total mismatch (1) wins if it beats the runner-up by
    ``min_margin_um``; otherwise the least total mismatch (2) among those tied, again by
    that margin.

    Args:
        d_row: ``[triple]`` deformations (µm) of the row's triples, left to right.
        t_row: ``[triple]`` their times (ms).
        last_d: ``[active]`` each active embryo's last deformation (µm), in column order.
        last_t: ``[active]`` each active embryo's last time (ms).
        rate: ``[active]`` each active embryo's typical deformation rate (µm/ms).
        step: ``[active]`` each active embryo's typical deformation step (µm).
        min_margin_um: how much better (µm, total) the winner must fit than the runner-up.

    Returns:
        For each triple, the position (into ``last_d``) of the embryo it belongs to.

    Raises:
        ValueError: more triples than active embryos, no assignment keeps every series
            increasing, or two assignments fit equally well by both measures.
    """
    k, m = len(d_row), len(last_d)
    if k > m:
        raise ValueError(f"{k} triples but only {m} embryos still active")
    candidates = []
    for subset in itertools.combinations(range(m), k):
        pairs = list(enumerate(subset))
        if any(d_row[i] <= last_d[e] or t_row[i] <= last_t[e] for i, e in pairs):
            continue
        by_time = sum(
            abs(d_row[i] - last_d[e] - rate[e] * (t_row[i] - last_t[e])) for i, e in pairs
        )
        by_step = sum(abs(d_row[i] - last_d[e] - step[e]) for i, e in pairs)
        candidates.append((by_time, by_step, subset))
    if not candidates:
        raise ValueError(
            f"no order-preserving assignment of deformations {list(d_row)} to embryos whose "
            f"last deformations are {list(last_d)} keeps every series increasing"
        )
    best_time = min(c[0] for c in candidates)
    tied = sorted((c[1], c[2]) for c in candidates if c[0] < best_time + min_margin_um)
    if len(tied) > 1 and tied[1][0] - tied[0][0] < min_margin_um:
        raise ValueError(
            f"ambiguous row: assignments {tied[0][1]} and {tied[1][1]} fit equally well "
            f"(within min_margin_um={min_margin_um} µm) by time stamp and by step"
        )
    return tied[0][1]


def _parse_table(lines: list[tuple[int, str]], speed: float, table: str) -> list[dict]:
    """Rows of one table: ``lines`` are ``(1-based line number, text)`` of its section."""
    n_embryos = 0
    for _, text in lines:
        for match in _EMBRYO.finditer(text):
            n_embryos = max(n_embryos, int(match.group(1)))
    data = [(no, text) for no, text in lines if _is_data_line(text)]
    if n_embryos == 0 or not data:
        raise ValueError(f"Table {table}: no 'Embryo N' header or no data rows found")

    active: list[int] = []  # embryo numbers still running, in column order
    series: dict[int, list[tuple[str, str, str]]] = {}
    for no, text in data:
        tokens = text.split()
        if len(tokens) % 3:
            raise ValueError(
                f"Table {table}, thesis line {no}: {len(tokens)} numbers is not a whole number "
                f"of (Force, d, Time) triples: {text.strip()!r}"
            )
        triples = [tuple(tokens[i : i + 3]) for i in range(0, len(tokens), 3)]
        for f, d, t in triples:
            if not (_FORCE.fullmatch(f) and _DEFORMATION.fullmatch(d) and _TIME.fullmatch(t)):
                raise ValueError(
                    f"Table {table}, thesis line {no}: triple {(f, d, t)} is not "
                    "Force (5 decimals), d (4 decimals), Time (integer ms)"
                )
        if not series:  # the first row opens every embryo, embryo 1 left-most
            if len(triples) != n_embryos:
                raise ValueError(
                    f"Table {table}, thesis line {no}: first row has {len(triples)} triples, "
                    f"the header names {n_embryos} embryos"
                )
            active = list(range(1, n_embryos + 1))
            for e, triple in zip(active, triples, strict=True):
                series[e] = [triple]
            continue
        last_d = [float(series[e][-1][1]) for e in active]
        last_t = [float(series[e][-1][2]) for e in active]
        rate, step = [], []  # typical deformation rate (µm/ms) and step (µm): medians
        for e in active:
            d = np.array([float(s[1]) for s in series[e]])
            t = np.array([float(s[2]) for s in series[e]])
            rate.append(float(np.median(np.diff(d) / np.diff(t))) if len(d) > 1 else 0.0)
            step.append(float(np.median(np.diff(d))) if len(d) > 1 else 0.0)
        d_row = [float(x[1]) for x in triples]
        t_row = [float(x[2]) for x in triples]
        try:
            chosen = assign_row(d_row, t_row, last_d, last_t, rate, step)
        except ValueError as err:
            raise ValueError(f"Table {table}, thesis line {no}: {err}") from None
        for i, pos in enumerate(chosen):
            series[active[pos]].append(triples[i])
        active = [active[pos] for pos in chosen]  # an embryo absent from a row has ended

    rows = []
    for e in sorted(series):
        prev_t = -1
        for f, d, t in series[e]:
            if int(t) <= prev_t:
                raise ValueError(f"Table {table}, embryo {e}: time {t} ms does not increase")
            prev_t = int(t)
            rows.append(
                {
                    "speed_um_s": speed,
                    "embryo": e,
                    "time_ms": int(t),
                    "deformation_um": float(d),
                    "force_mN": float(f),
                    "_printed": (f, d, t),
                }
            )
    return rows


def parse_thesis_appendix(text: str) -> pd.DataFrame:
    """The indentation data of appendix A (Tables 1A and 2A) of the thesis's text copy.

    Args:
        text: the whole thesis text (or any text holding the appendix tables).

    Returns:
        A DataFrame with columns ``speed_um_s, embryo, time_ms, deformation_um, force_mN``
        (int, int, int, float, float), one row per (speed, embryo, sample), in the thesis's
        order: tables in order of appearance, embryos 1..N, samples in order. Every value
        re-formats to the printed string (force ``%.5f``, d ``%.4f``, time ``%d``); this is
        checked.

    Raises:
        ValueError: no table found, or a row that cannot be assigned to embryos (the message
            names the thesis line).
    """
    lines = text.splitlines()
    starts = [(i, m.group(1)) for i, line in enumerate(lines) if (m := _TABLE.match(line.strip()))]
    if not starts:
        raise ValueError("no 'Table NA.' heading found: is this the thesis text?")
    rows: list[dict] = []
    for j, (start, number) in enumerate(starts):
        end = starts[j + 1][0] if j + 1 < len(starts) else len(lines)
        heading = " ".join(lines[start : start + 6])
        speed_match = _SPEED.search(heading)
        if speed_match is None:
            raise ValueError(f"Table {number}A (thesis line {start + 1}): no speed in heading")
        speed = float(speed_match.group(1))
        section = [(i + 1, lines[i]) for i in range(start, end)]
        rows.extend(_parse_table(section, speed, f"{number}A"))
    frame = pd.DataFrame(rows)
    for f, d, t, (pf, pd_, pt) in zip(
        frame["force_mN"],
        frame["deformation_um"],
        frame["time_ms"],
        frame["_printed"],
        strict=True,
    ):
        if (f"{f:.5f}", f"{d:.4f}", f"{t:d}") != (pf, pd_, pt):  # pragma: no cover
            raise AssertionError(f"re-formatting {(f, d, t)} does not give {(pf, pd_, pt)}")
    frame = frame.drop(columns="_printed")
    if frame["speed_um_s"].eq(frame["speed_um_s"].round()).all():
        frame["speed_um_s"] = frame["speed_um_s"].astype(int)
    return frame[list(COLUMNS)]
