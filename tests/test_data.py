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
    IndentationSeries,
    PreprocessWarning,
    assign_row,
    common_grid,
    detect_penetration,
    detect_touch_point,
    format_indentation_csv,
    load_indentation_csv,
    load_indentation_series,
    mean_curve,
    moving_average,
    moving_average_gain,
    moving_median,
    parse_thesis_appendix,
    preprocess,
    resample,
    summarize,
    trim_to_touch,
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


# --- the loader ----------------------------------------------------------------------------


def _write(tmp_path, text: str, name: str = "user.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _good_rows(n: int = 6, embryo: int = 1, speed: str = "100") -> list[str]:
    return [f"{speed},{embryo},{10 * i},{1.0 * i:.4f},{0.01 * i:.5f}" for i in range(n)]


HEADER = ",".join(COLUMNS)


def test_loader_round_trips_the_bundled_csv(frame):
    assert format_indentation_csv(frame) == CSV.read_text(encoding="utf-8")
    assert frame.attrs["source"] == str(CSV)


def test_loader_accepts_any_column_order_blank_lines_and_interleaved_series(tmp_path):
    rows = []
    for a, b in zip(_good_rows(6, 1), _good_rows(6, 2), strict=True):
        rows += [a, b]
    reordered = [",".join(np.array(r.split(","))[[4, 0, 1, 2, 3]]) for r in rows]
    text = "force_mN,speed_um_s,embryo,time_ms,deformation_um\n" + "\n".join(reordered[:5])
    path = _write(tmp_path, text + "\n\n" + "\n".join(reordered[5:]) + "\n")
    series = load_indentation_series(path)
    assert [(s.speed_um_s, s.embryo, s.n_samples) for s in series] == [(100, 1, 6), (100, 2, 6)]
    assert series[1].force_mN == pytest.approx(0.01 * np.arange(6))
    # units at the boundary: ms -> s, mN -> µN
    assert series[0].time_s == pytest.approx(0.01 * np.arange(6))
    assert series[0].force_uN == pytest.approx(10.0 * np.arange(6))


@pytest.mark.parametrize(
    ("lines", "pattern"),
    [
        (["speed_um_s,embryo,time_ms,deformation_um"], r"line 1 \(header\): missing .*force_mN"),
        ([HEADER + ",note"], r"line 1 \(header\): unexpected column\(s\) \['note'\]"),
        ([HEADER.replace("embryo", "time_ms")], r"line 1 \(header\): missing .*embryo.*dupl"),
        ([HEADER, "100,1,0,0.0,0.0,7"], r"line 2 \(data row 1\): expected 5 fields, found 6"),
        (
            [HEADER, *_good_rows(2), "100,1,20,2.0,abc"],
            r"line 4 \(data row 3\): column force_mN: expected a number, found 'abc'",
        ),
        (
            [HEADER, *_good_rows(2), "100,1,20,nan,0.1"],
            r"line 4 \(data row 3\): column deformation_um: expected a finite number, found 'nan'",
        ),
        (
            [HEADER, "100,1,inf,0.0,0.1"],
            r"line 2 \(data row 1\): column time_ms: expected a finite number, found 'inf'",
        ),
        (
            [HEADER, "100,1,0,0.0,"],
            r"line 2 \(data row 1\): column force_mN: expected a number, found ''",
        ),
        (
            [HEADER, "-100,1,0,0.0,0.0"],
            r"line 2 \(data row 1\): column speed_um_s: expected a positive speed, found '-100'",
        ),
        (
            [HEADER, "100,1.5,0,0.0,0.0"],
            r"line 2 \(data row 1\): column embryo: expected an integer id, found '1.5'",
        ),
        (
            [HEADER, *_good_rows(3), "100,1,10,5.0,0.5"],
            r"line 5 \(data row 4\): .*duplicate sample 10 ms of embryo 1 .*first seen on line 3",
        ),
        (
            [HEADER, *_good_rows(3), "100,1,30,1.5,0.5"],
            r"line 5 \(data row 4\): column deformation_um: expected values increasing within "
            r"embryo 1 at 100 µm/s; found 1.5 µm after 2 µm \(line 4\)",
        ),
        (
            [HEADER, *_good_rows(3), "100,1,15,5.0,0.5"],
            r"line 5 \(data row 4\): column time_ms: expected values increasing",
        ),
        (
            [HEADER, *_good_rows(6, 1), *_good_rows(4, 2)],
            r"line 8 \(data row 7\): embryo 2 at 100 µm/s has 4 samples \(lines 8–11\); "
            r"expected at least min_samples=5",
        ),
        ([HEADER], r"no data rows"),
        ([], r"empty file"),
    ],
)
def test_loader_errors_name_file_line_and_column(tmp_path, lines, pattern):
    path = _write(tmp_path, "\n".join(lines) + ("\n" if lines else ""), name="bad-input.csv")
    with pytest.raises(ValueError, match=pattern) as info:
        load_indentation_csv(path)
    assert str(path) in str(info.value)


def test_loader_min_samples_is_a_parameter(tmp_path):
    path = _write(tmp_path, "\n".join([HEADER, *_good_rows(3)]) + "\n")
    with pytest.raises(ValueError, match="min_samples=5"):
        load_indentation_csv(path)
    assert len(load_indentation_csv(path, min_samples=3)) == 3


# --- pre-processing ------------------------------------------------------------------------


@pytest.mark.parametrize("freq", [0.5, 1.5, 4.0])
def test_moving_average_gain_is_what_the_average_does_to_a_sine(freq):
    dt, window = 0.075, 5
    t = np.arange(200) * dt
    smoothed = moving_average(np.sin(2 * np.pi * freq * t + 0.3), window)
    expected = moving_average_gain(freq, dt, window) * np.sin(2 * np.pi * freq * t + 0.3)
    assert smoothed[window:-window] == pytest.approx(expected[window:-window], abs=1e-12)


def test_moving_average_gain_limits_and_errors():
    assert moving_average_gain(0.0, 0.075, 5) == 1.0
    assert moving_average_gain(1.5, 0.075, 1) == pytest.approx(1.0)
    assert moving_average_gain(1.5, 0.075, 5) == pytest.approx(0.567, abs=1e-3)
    assert moving_average_gain(1 / 0.375, 0.075, 5) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="interval_s > 0"):
        moving_average_gain(1.0, 0.0, 5)
    with pytest.raises(ValueError, match="odd integer"):
        moving_average_gain(1.0, 0.075, 4)


def test_moving_average_known_values_and_edges():
    assert moving_average([0, 0, 3, 0, 0], 3) == pytest.approx([0, 1, 1, 1, 0])
    # the window shrinks symmetrically: ends unchanged, second sample a 3-point mean
    assert moving_average([6, 0, 0, 0, 0, 0, 6], 5) == pytest.approx([6, 2, 1.2, 0, 1.2, 2, 6])
    x = 2.0 + 0.5 * np.arange(11)
    assert moving_average(x, 7) == pytest.approx(x)  # linear data reproduced, edges included
    noisy = np.random.default_rng(0).normal(size=50)
    assert np.array_equal(moving_average(noisy, 1), noisy)  # the identity, to the bit
    assert moving_average([1.0, 5.0], 9) == pytest.approx([1.0, 5.0])


def test_moving_average_reduces_white_noise_variance_by_the_window():
    noise = np.random.default_rng(0).normal(size=20_000)
    smoothed = moving_average(noise, 5)[10:-10]
    assert np.var(smoothed) == pytest.approx(1 / 5, rel=0.05)


@pytest.mark.parametrize("window", [0, 2, 4, -1, 2.5])
def test_moving_average_rejects_bad_windows(window):
    with pytest.raises(ValueError, match="odd integer >= 1"):
        moving_average(np.arange(5.0), window)


def test_moving_median_removes_a_single_spike_and_keeps_a_kink():
    x = np.array([0, 0, 0, 0, 1, 2, 3, 4, 5.0])
    assert moving_median(x, 5) == pytest.approx(x)
    spiky = np.array([1, 2, 9, 4, 5, -7, 7.0])
    assert moving_median(spiky, 3) == pytest.approx([1, 2, 4, 5, 4, 5, 7])


def _ramp_after_flat(t0: float, noise: float = 0.0, seed: int = 0):
    t = np.arange(0.0, 3000.0, 10.0)  # ms
    f = np.where(t > t0, 0.002 * (t - t0), 0.0)  # mN
    f = f + np.random.default_rng(seed).normal(scale=noise, size=t.size)
    return t, f


def test_touch_point_of_a_flat_then_ramp_series_noise_free():
    t, f = _ramp_after_flat(800.0)
    assert detect_touch_point(t, f) == 800.0
    assert detect_touch_point(t + 1e9, f) == pytest.approx(1e9 + 800.0)  # a clock offset
    # off the sample grid: the line through the ramp's start finds it between samples
    t, f = _ramp_after_flat(804.0)
    assert detect_touch_point(t, f) == pytest.approx(804.0, abs=0.1)


@pytest.mark.parametrize("seed", range(5))
def test_touch_point_of_a_noisy_flat_then_ramp_series(seed):
    # noise 0.01 mN on a ramp of 0.02 mN per 10 ms sample
    t, f = _ramp_after_flat(1205.0, noise=0.01, seed=seed)
    assert detect_touch_point(t, f) == pytest.approx(1205.0, abs=5.0)  # half a sample


def test_touch_point_at_a_nonzero_contact_level():
    t, f = _ramp_after_flat(500.0)
    assert detect_touch_point(t, f + 0.05, level=0.05) == 500.0


def test_touch_point_rejects_a_force_that_never_rises():
    with pytest.raises(ValueError, match="never rises"):
        detect_touch_point(np.arange(10.0), -np.ones(10))


def test_trim_to_touch_starts_time_and_deformation_at_the_touch():
    t, f = _ramp_after_flat(800.0)
    s = IndentationSeries(100.0, 1, t, 0.1 * t + 3.0, f)
    out = trim_to_touch(s, detect_touch_point(t, f))
    assert out.n_samples == s.n_samples - 80
    assert out.time_ms[0] == 0.0 and out.deformation_um[0] == 0.0
    assert out.deformation_um == pytest.approx(0.1 * out.time_ms)
    assert out.force_mN == pytest.approx(0.002 * out.time_ms)


def test_touch_point_changes_nothing_on_the_appendix_tables(series):
    for s in series:
        touch = detect_touch_point(s.time_ms, s.force_mN)
        assert touch == s.time_ms[0] == 0.0, s
        out = trim_to_touch(s, touch)
        assert np.array_equal(out.time_ms, s.time_ms)
        assert np.array_equal(out.deformation_um, s.deformation_um)
        assert np.array_equal(out.force_mN, s.force_mN)


def _ramp_then_collapse(n_ramp: int = 50, n_after: int = 12):
    d = 8.0 * np.arange(n_ramp + n_after)  # µm
    f = np.where(np.arange(d.size) < n_ramp, 0.0025 * d, 0.1)  # mN; peak 0.0025 * 392 = 0.98
    return d, f


def test_penetration_of_a_ramp_then_collapse():
    d, f = _ramp_then_collapse()
    p = detect_penetration(d, f)
    assert (p.index, p.collapse_index, p.peak_index) == (49, 50, 49)
    assert p.depth_um == 392.0
    assert p.force_mN == pytest.approx(0.98)


@pytest.mark.parametrize(
    ("where", "value"),
    [
        (30, 2.5),  # a single high spike in the rising curve
        (30, 0.0),  # a single low sample in the rising curve
        (48, 1.6),  # a single high spike just before the collapse
        (48, -0.2),  # a single low sample just before the collapse
    ],
)
def test_penetration_ignores_a_single_spike_before_the_collapse(where, value):
    d, f = _ramp_then_collapse()
    f[where] = value
    p = detect_penetration(d, f)
    assert (p.index, p.collapse_index) == (49, 50)
    assert p.depth_um == 392.0
    assert p.force_mN == pytest.approx(0.98)


def test_penetration_needs_a_sustained_drop_from_a_real_peak():
    d, f = _ramp_then_collapse()
    f[35:37] = 0.0  # a two-sample dip: shorter than hold=3
    assert detect_penetration(d, f).collapse_index == 50
    assert detect_penetration(d, f, hold=2).collapse_index == 35  # hold is the knob
    # a dip early on, in the toe, is below min_peak_fraction of the peak: not a collapse
    d, f = _ramp_then_collapse()
    f[3:8] = 0.0
    assert detect_penetration(d, f).collapse_index == 50
    # no collapse at all
    d = 8.0 * np.arange(40)
    assert detect_penetration(d, 0.0025 * d) is None


def test_penetration_found_on_all_twenty_appendix_curves(series):
    assert len(series) == 20
    for s in series:
        p = detect_penetration(s.deformation_um, s.force_mN)
        assert p is not None, s
        # the thesis: around 1 mN; the literature 0.737 mN
        assert 0.85 < p.force_mN < 1.3, (s, p)
        assert 300.0 < p.depth_um < 520.0, (s, p)
        f = s.force_mN
        assert p.index < p.collapse_index < s.n_samples
        # the collapse: every later sample holds well below the peak (thesis: penetration,
        # after which the force collapses); before it the curve was loaded
        assert np.all(f[p.collapse_index : p.collapse_index + 3] < 0.5 * p.force_mN)
        assert f[p.index] > 0.75 * p.force_mN
        assert np.median(f[p.collapse_index :]) < 0.4 * p.force_mN


def test_penetration_depths_of_hand_checked_curves(series):
    by_key = {s.key: s for s in series}
    # (speed, embryo): depth of the last loaded sample read off the thesis table
    expected = {(100, 1): 318.9783, (100, 2): 512.1446, (100, 6): 378.8372, (120, 6): 430.56}
    for key, depth in expected.items():
        s = by_key[key]
        assert detect_penetration(s.deformation_um, s.force_mN).depth_um == depth


def test_resample_is_exact_for_linear_data_and_refuses_to_extrapolate():
    d = np.array([0.0, 1.0, 3.0, 7.0])
    f = 2.0 * d + 1.0
    grid = np.linspace(0.0, 7.0, 15)
    assert resample(d, f, grid) == pytest.approx(2.0 * grid + 1.0)
    with pytest.raises(ValueError, match="outside"):
        resample(d, f, [8.0])
    with pytest.raises(ValueError, match="increase strictly"):
        resample([0.0, 1.0, 1.0], [0.0, 1.0, 2.0], [0.5])


def test_common_grid_spans_what_every_series_covers():
    a, b = np.array([0.0, 5.0, 10.0, 30.0]), np.array([2.0, 8.0, 20.0])
    assert common_grid([a, b], n_points=5) == pytest.approx([2, 6.5, 11, 15.5, 20])
    assert common_grid([a, b], step=5.0) == pytest.approx([2, 7, 12, 17])
    assert common_grid([a, b], step=3.0) == pytest.approx([2, 5, 8, 11, 14, 17, 20])
    with pytest.raises(ValueError, match="exactly one"):
        common_grid([a, b])
    with pytest.raises(ValueError, match="share no deformation range"):
        common_grid([a, np.array([40.0, 50.0])], n_points=3)


def test_mean_curve_of_two_linear_series():
    d = np.linspace(0.0, 100.0, 21)
    s1 = IndentationSeries(100.0, 1, d * 10, d, 0.002 * d)
    s2 = IndentationSeries(100.0, 2, d * 10, d, 0.004 * d)
    grid = common_grid([s1, s2], n_points=11)
    mean, sd = mean_curve([s1, s2], grid)
    assert mean == pytest.approx(0.003 * grid)
    assert sd == pytest.approx(0.002 * grid / np.sqrt(2))  # sample sd of two values
    with pytest.raises(ValueError, match="more than ddof"):
        mean_curve([s1], grid)


def test_preprocess_pipeline_on_a_series_with_a_pre_contact_segment():
    t, f = _ramp_after_flat(800.0)
    f[t > 2000.0] = 0.05  # penetration after 2000 ms (peak 2.4 mN)
    s = IndentationSeries(100.0, 3, t, 0.1 * t, f)
    with pytest.warns(PreprocessWarning, match=r"embryo 3: 80 before the touch point, 99 after"):
        (p,) = preprocess([s])
    assert p.n_before_touch == 80 and p.n_after_penetration == 99
    assert p.n_kept == s.n_samples - 80 - 99 == p.penetration.index + 1
    assert p.cut.force_mN[-1] == pytest.approx(2.4)
    assert p.penetration.depth_um == pytest.approx(120.0)  # 0.1 µm/ms * 1200 ms of contact
    assert p.series.force_mN == pytest.approx(moving_average(p.cut.force_mN, 5))


def test_preprocess_warns_per_embryo_and_thesis_counts(series):
    with pytest.warns(PreprocessWarning) as record:
        items = preprocess(series)
    text = str(record[0].message)
    assert all(f"embryo {e}:" in text for e in range(1, 11))
    assert all(p.n_before_touch == 0 for p in items)
    kept = {v: sum(p.n_kept for p in items if p.raw.speed_um_s == v) for v in (100.0, 120.0)}
    # The thesis (5.5.1) keeps 583 and 418 points: its counts from touch to penetration.
    assert kept == {100.0: 583, 120.0: 418}


def test_summarize_counts_and_means(frame):
    summary = summarize(frame)
    per_speed = summary.per_speed.set_index("speed_um_s")
    assert per_speed.loc[100.0, "samples"] == 712 and per_speed.loc[120.0, "samples"] == 520
    assert per_speed.loc[100.0, "kept"] == 583 and per_speed.loc[120.0, "kept"] == 418
    forces = summary.per_embryo.groupby("speed_um_s").penetration_force_mN
    assert per_speed.force_mean_mN.to_numpy() == pytest.approx(forces.mean().to_numpy())
    assert per_speed.force_sd_mN.to_numpy() == pytest.approx(forces.std().to_numpy())
    assert (per_speed.force_mean_mN > 0.737).all()  # above the literature's blastula mean
    text = str(summary)
    assert "0.737 mN" in text and "Kim et al. 2004" in text
    rows = [line.split() for line in text.splitlines()]
    assert sum(1 for r in rows if r and r[0] in ("100", "120")) == 20 + 2  # embryos + speeds


def test_preprocess_settings_are_exposed_and_matter(frame):
    with pytest.raises(TypeError, match="unknown setting"):
        summarize(frame, plateau=0.9)
    strict = summarize(frame, plateau_fraction=0.9)
    assert strict.settings["plateau_fraction"] == 0.9
    # a stricter plateau cuts the last, noisier loaded samples of some embryos
    assert strict.per_speed.kept.tolist() == [579, 413]


# --- the experiment scripts ----------------------------------------------------------------


def _script(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@needs_thesis
def test_derive_dataset_writes_refuses_and_forces(tmp_path, capsys):
    derive = _script("derive_dataset")
    out = tmp_path / "sub" / "x.csv"
    argv = ["--thesis", str(THESIS), "--out", str(out)]
    assert derive.main(argv) == 0
    assert out.read_text(encoding="utf-8") == CSV.read_text(encoding="utf-8")
    assert derive.main(argv) == 0 and "unchanged" in capsys.readouterr().out
    out.write_text("someone else's file\n", encoding="utf-8")
    assert derive.main(argv) == 1
    assert out.read_text(encoding="utf-8") == "someone else's file\n"
    assert derive.main([*argv, "--force"]) == 0
    assert out.read_text(encoding="utf-8") == CSV.read_text(encoding="utf-8")


def test_derive_dataset_names_a_missing_thesis(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _script("derive_dataset").main(["--thesis", str(tmp_path / "nope.txt")])
    assert "thesis text not found" in capsys.readouterr().err


def test_summarize_data_prints_the_table(capsys):
    assert _script("summarize_data").main([]) == 0
    out = capsys.readouterr().out
    assert "583" in out and "418" in out and "Kim et al. 2004" in out


def test_plot_data_writes_pngs_and_keeps_foreign_files(tmp_path):
    plot = _script("plot_data")
    out = tmp_path / "plots"
    assert plot.main(["--out", str(out), "--dpi", "20"]) == 0
    names = ["indentation_100um_s.png", "indentation_120um_s.png", "mean_curves.png"]
    assert all((out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
    assert plot.main(["--out", str(out), "--dpi", "20"]) == 0  # its own files: overwritten
    other = tmp_path / "other"
    other.mkdir()
    (other / "mean_curves.png").write_text("mine")
    assert plot.main(["--out", str(other), "--dpi", "20"]) == 1
    assert (other / "mean_curves.png").read_text() == "mine"
