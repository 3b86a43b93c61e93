"""Tests for torchcell.data: the thesis tables, the CSV loader, pre-processing, summaries."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from torchcell.data import (
    COLUMNS,
    assign_row,
    format_indentation_csv,
    load_indentation_csv,
    load_indentation_series,
    parse_thesis_appendix,
)

ROOT = Path(__file__).resolve().parents[1]
CSV = ROOT / "data" / "zebrafish_indentation.csv"


def _thesis_path() -> Path | None:
    candidates = [os.environ.get("TORCHCELL_THESIS")]
    candidates += [
        ROOT.parent / "shared" / "seeds" / "asgari-2016-thesis.txt",
        ROOT / "shared" / "seeds" / "asgari-2016-thesis.txt",
    ]
    for c in candidates:
        if c and Path(c).is_file():
            return Path(c)
    return None


THESIS = _thesis_path()
needs_thesis = pytest.mark.skipif(
    THESIS is None,
    reason="thesis text not found (set TORCHCELL_THESIS or place it at ../shared/seeds/)",
)


@pytest.fixture(scope="module")
def frame() -> pd.DataFrame:
    return load_indentation_csv(CSV)


@pytest.fixture(scope="module")
def series():
    return load_indentation_series(CSV)


def _embryo(frame, speed, embryo) -> pd.DataFrame:
    return frame[(frame.speed_um_s == speed) & (frame.embryo == embryo)]


# --- the bundled dataset -------------------------------------------------------------------


@needs_thesis
def test_committed_csv_is_what_the_thesis_gives():
    derived = format_indentation_csv(parse_thesis_appendix(THESIS.read_text(encoding="utf-8")))
    assert CSV.read_text(encoding="utf-8") == derived


@needs_thesis
def test_every_printed_triple_is_in_the_csv_exactly_once():
    # Independent of the parser: the multiset of printed "F d t" triples of appendix A equals
    # the CSV's rows, string for string (nothing cut, nothing reformatted).
    text = THESIS.read_text(encoding="utf-8")
    appendix = text[text.index("\nTable 1A.") :]
    printed = []
    for line in appendix.splitlines():
        tokens = line.split()
        if tokens and all(re.fullmatch(r"-?\d+(\.\d+)?", t) for t in tokens):
            printed += [tuple(tokens[i : i + 3]) for i in range(0, len(tokens), 3)]
    rows = CSV.read_text(encoding="utf-8").splitlines()[1:]
    written = [tuple(r.split(",")[i] for i in (4, 3, 2)) for r in rows]
    assert sorted(printed) == sorted(written)
    assert len(written) == 1232


def test_header_and_counts(frame):
    assert CSV.read_text(encoding="utf-8").splitlines()[0] == ",".join(COLUMNS)
    counts = frame.groupby(["speed_um_s", "embryo"]).size()
    assert frame.groupby("speed_um_s").size().to_dict() == {100.0: 712, 120.0: 520}
    assert counts[(100.0, 6)] == 64
    assert all(counts[(100.0, e)] == 72 for e in range(1, 11) if e != 6)
    assert all(counts[(120.0, e)] == 52 for e in range(1, 11))


def test_rows_are_in_thesis_order(frame):
    keys = list(dict.fromkeys(zip(frame.speed_um_s, frame.embryo, strict=True)))
    assert keys == [(s, e) for s in (100.0, 120.0) for e in range(1, 11)]


def test_deformation_follows_speed_times_time_per_embryo(frame):
    # d = v t + c_e: the thesis derives d from time; at 100 µm/s each embryo carries its own
    # sub-µm offset c_e. An embryo whose samples were mixed up with a neighbour's (the
    # shifted rows) would show two offsets. Checked from the second sample on (t = 0 gives 0).
    offsets = {}
    for (speed, embryo), g in frame.groupby(["speed_um_s", "embryo"]):
        c = (g.deformation_um - speed * g.time_ms / 1000).to_numpy()[1:]
        assert np.ptp(c) < 1.5e-3, (speed, embryo, np.ptp(c))
        offsets[(speed, embryo)] = np.median(c)
    at_100 = sorted(offsets[(100.0, e)] for e in range(1, 11))
    assert np.min(np.diff(at_100)) > 5e-4  # ten distinct offsets
    assert all(abs(offsets[(120.0, e)]) < 1e-9 for e in range(1, 11))


@pytest.mark.parametrize(
    ("speed", "embryo", "i", "expected"),
    [
        # (time ms, d µm, force mN) read off the thesis text
        (100, 1, 0, (0, 0.0, 0.0)),
        (100, 1, 1, (70, 6.9783, 0.18014)),
        (100, 1, -1, (5530, 552.9783, 0.25491)),
        (100, 6, -1, (4888, 488.8372, -0.09517)),  # the row before the shift
        (100, 7, 64, (4988, 498.7846, 0.91088)),  # 6th triple of the first 9-triple row
        (100, 7, -1, (5527, 552.6846, 0.20733)),
        (100, 10, 64, (4941, 494.1304, 1.22696)),  # 9th triple of that row
        (100, 10, -1, (5481, 548.1304, 0.08497)),
        (100, 2, -1, (5440, 544.0446, 0.01360)),
        (120, 1, -1, (3963, 475.56, 0.11216)),
        (120, 5, 4, (306, 36.72, -0.00340)),
        (120, 10, -1, (3932, 471.84, -0.05778)),
    ],
)
def test_spot_values(frame, speed, embryo, i, expected):
    g = _embryo(frame, speed, embryo)
    row = g.iloc[i]
    assert (row.time_ms, row.deformation_um, row.force_mN) == pytest.approx(expected, abs=1e-12)


def test_embryo_2_keeps_its_one_micron_step(frame):
    g = _embryo(frame, 100, 2)
    d = g.deformation_um.to_numpy()
    i = int(np.flatnonzero(np.isclose(d, 512.1446))[0])
    assert d[i : i + 3] == pytest.approx([512.1446, 513.1446, 521.0446])
    assert g.time_ms.to_numpy()[i : i + 3] == pytest.approx([5121, 5131, 5210])


def test_negative_forces_after_penetration_are_kept(frame):
    assert (frame.force_mN < 0).sum() > 50
    assert frame.force_mN.min() == pytest.approx(-0.37047)


# --- the appendix parser on constructed text -----------------------------------------------

_HEADER = (
    "Table 9A. Experimental data for\n\nmicropipette speed of 50μm/s\n\n"
    "Embryo 3\nEmbryo 2\nEmbryo 1\n"
)


def _table(*rows: str) -> str:
    return _HEADER + "\n".join(rows) + "\n"


def test_parser_assigns_a_shifted_row_by_continuity():
    # d = 0.05 t for every embryo (as in Table 2A, so time stamps cannot tell them apart);
    # embryo 2 samples every 120 ms and ends after its third sample. The fourth row has two
    # triples, and the second one (d = 21) belongs to embryo 3 (step 7), not embryo 2 (step 6).
    text = _table(
        "0.00000 0.0000 0 0.00000 0.0000 0 0.00000 0.0000 0",
        "0.10000 5.0000 100 0.20000 6.0000 120 0.30000 7.0000 140",
        " Appendix A- Table 9A P a g e | 7",
        "",
        "0.11000 10.0000 200 0.21000 12.0000 240 0.31000 14.0000 280",
        "0.12000 15.0000 300 0.32000 21.0000 420",
        "0.13000 20.0000 400 0.33000 28.0000 560",
    )
    frame = parse_thesis_appendix(text)
    assert frame.groupby("embryo").size().to_dict() == {1: 5, 2: 3, 3: 5}
    assert _embryo(frame, 50, 3).force_mN.tolist() == [0.0, 0.3, 0.31, 0.32, 0.33]
    assert _embryo(frame, 50, 3).deformation_um.tolist() == [0.0, 7.0, 14.0, 21.0, 28.0]
    assert frame.speed_um_s.unique().tolist() == [50]


def test_parser_rejects_a_row_that_is_not_whole_triples():
    text = _table("0.00000 0.0000 0 0.00000 0.0000 0 0.00000 0.0000 0", "0.10000 5.0000 100 0.2")
    with pytest.raises(ValueError, match=r"thesis line \d+: 4 numbers is not a whole number"):
        parse_thesis_appendix(text)


def test_parser_rejects_more_triples_than_active_embryos():
    text = _table(
        "0.00000 0.0000 0 0.00000 0.0000 0 0.00000 0.0000 0",
        "0.10000 5.0000 100 0.20000 5.1000 102 0.30000 5.3000 106",
        "0.10000 10.0000 200 0.30000 10.3000 206",
        "0.10000 15.0000 300 0.20000 15.1000 302 0.30000 15.3000 306",
    )
    with pytest.raises(ValueError, match="3 triples but only 2 embryos still active"):
        parse_thesis_appendix(text)


def test_parser_rejects_a_row_that_breaks_continuity():
    text = _table(
        "0.00000 0.0000 0 0.00000 0.0000 0 0.00000 0.0000 0",
        "0.10000 5.0000 100 0.20000 5.1000 102 0.30000 5.3000 106",
        "0.10000 10.0000 200 0.20000 4.0000 202 0.30000 10.3000 206",
    )
    with pytest.raises(ValueError, match="keeps every series increasing"):
        parse_thesis_appendix(text)


def test_assign_row_uses_time_stamps_then_steps_and_flags_ambiguity():
    rate, step = [0.1, 0.1], [5.0, 5.0]
    # Different last times: the triple's own time stamp decides (embryo 0 predicts 10.0 at
    # t = 100, embryo 1 predicts 11.0), whatever the steps say.
    assert assign_row([10.0], [100.0], [5.0, 5.0], [50.0, 40.0], rate, step) == (0,)
    assert assign_row([11.0], [100.0], [5.0, 5.0], [50.0, 40.0], rate, step) == (1,)
    # Same prediction by time stamp: the typical step breaks the tie.
    assert assign_row([10.0], [100.0], [5.0, 5.0], [50.0, 50.0], rate, [5.0, 4.0]) == (0,)
    assert assign_row([9.0], [100.0], [5.0, 5.0], [50.0, 50.0], rate, [5.0, 4.0]) == (1,)
    # Two embryos alike in every respect: ambiguous.
    with pytest.raises(ValueError, match="ambiguous"):
        assign_row([10.0], [100.0], [5.0, 5.0], [50.0, 50.0], rate, step)
