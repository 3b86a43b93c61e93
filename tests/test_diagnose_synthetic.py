"""Synthetic withheld-effect datasets: in the data schema, cut like real data, effect applied."""

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

from torchcell.data import load_indentation_csv, preprocess, to_series
from torchcell.diagnose.synthetic import make_dataset
from torchcell.mesh import build_mesh
from torchcell.params import make_params

BASE = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)


def _make(effect, values, **kw):
    mesh = build_mesh(4, 8)
    return make_dataset(
        {100.0: BASE, 120.0: BASE}, mesh, effect, values, seed=3, n_embryos=3, dt=1e-2, **kw
    )


def test_a_synthetic_cohort_loads_and_is_cut_at_its_penetration_like_real_data(tmp_path):
    frame = _make("offset", {"d0": 10.0, "F0": 0.02})
    path = tmp_path / "syn.csv"
    frame.to_csv(path, index=False)
    loaded = load_indentation_csv(path)
    assert sorted(loaded.groupby(["speed_um_s", "embryo"]).groups) == [
        (s, e) for s in (100, 120) for e in (1, 2, 3)
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        items = preprocess(to_series(loaded))
    for p in items:
        assert p.penetration is not None
        assert p.raw.n_samples - p.n_kept == 6  # the 6 post-penetration samples are cut


def test_an_embryo_whose_cell_fails_before_its_depth_penetrates_where_it_failed(tmp_path):
    # Genes whose top pole reaches the centre particle at 505 µm (flagged collapsed; see
    # tests/test_axisym.py), drawn to 560 µm: each curve rises to the failure, then falls
    # as at a penetration, with no sample of the failed simulation in it.
    # The other embryos' draws are those of a cohort where none failed.
    deep = make_params(m=1e-5, m_c=3.07e-09, k1=0.152, k2=3.79, b1=1.56e-03, b2=1e-5, kappa=1e-4)

    def cohort(at_100):
        return make_dataset(
            {100.0: at_100, 120.0: BASE}, build_mesh(6, 12), None, None, seed=1, n_embryos=2,
            scatter=0.0, noise_mN=0.01, depth_um={100.0: (560.0, 1.0), 120.0: (300.0, 1.0)},
        )  # fmt: skip

    frame, healthy = cohort(deep), cohort(BASE)
    path = tmp_path / "deep.csv"
    frame.to_csv(path, index=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        items = preprocess(to_series(load_indentation_csv(path)))
    for p in items[:2]:  # 100 µm/s
        kept = p.series
        assert 480.0 < kept.deformation_um[-1] <= 505.0  # cut where the cell failed
        assert np.all(np.diff(kept.force_mN[kept.deformation_um > 50]) > 0)  # no failed sample
        assert p.raw.n_samples - p.n_kept == 6  # then the 6 samples of a penetration
    assert healthy[healthy.speed_um_s == 100].deformation_um.max() > 555.0  # BASE reaches it
    at_120 = [f[f.speed_um_s == 120].reset_index(drop=True) for f in (frame, healthy)]
    assert at_120[0].equals(at_120[1])


def test_without_noise_or_scatter_the_hidden_offset_is_exactly_the_catalogue_effect():
    clean = dict(scatter=0.0, noise_mN=0.0)
    null = _make(None, None, **clean)
    shifted = _make("offset", {"d0": 0.0, "F0": 0.05}, **clean)
    inside = (
        null.groupby(["speed_um_s", "embryo"]).cumcount()
        < null.groupby(["speed_um_s", "embryo"])["time_ms"].transform("size") - 6
    )
    diff = (shifted["force_mN"] - null["force_mN"])[inside & (null["time_ms"] > 0)]
    assert np.allclose(diff, 0.05, atol=1e-9)


def test_an_effect_carried_by_one_speed_only_leaves_the_other_as_the_null():
    clean = dict(scatter=0.0, noise_mN=0.0)
    null = _make(None, None, **clean)
    for effect, values in (("offset", {"d0": 0.0, "F0": 0.05}), ("stiffening", {"beta": 50.0})):
        every = _make(effect, values, **clean)
        at120 = _make(effect, values, effect_speeds=[120.0], **clean)
        slow, fast = (at120["speed_um_s"] == s for s in (100, 120))
        assert np.array_equal(at120["force_mN"][slow], null["force_mN"][slow])
        assert np.array_equal(at120["force_mN"][fast], every["force_mN"][fast])
        assert not np.allclose(at120["force_mN"][fast], null["force_mN"][fast])
    with pytest.raises(ValueError, match=r"effect_speeds \[150.0\] not among the speeds"):
        _make("offset", {"d0": 0.0, "F0": 0.05}, effect_speeds=[150.0])


def test_an_effect_beside_the_hidden_one_is_added_at_every_speed_before_it():
    clean = dict(scatter=0.0, noise_mN=0.0)
    offset = ("offset", {"d0": 0.0, "F0": 0.05})
    ripple = {"A": 0.03, "f": 2.0, "phi": 0.5}
    alone = _make("periodic_disturbance", ripple, effect_speeds=[120.0], **clean)
    both = _make("periodic_disturbance", ripple, effect_speeds=[120.0], beside=offset, **clean)
    inside = (
        alone.groupby(["speed_um_s", "embryo"]).cumcount()
        < alone.groupby(["speed_um_s", "embryo"])["time_ms"].transform("size") - 6
    ) & (alone["time_ms"] > 0)
    # A force offset at every speed, the ripple at 120 µm/s on top: the difference is the
    # offset alone at both speeds.
    assert np.allclose((both["force_mN"] - alone["force_mN"])[inside], 0.05, atol=1e-9)
    # Its draws are the cohort's without it: with noise too, the difference is the offset.
    noisy = _make("periodic_disturbance", ripple, effect_speeds=[120.0])
    noisy_both = _make("periodic_disturbance", ripple, effect_speeds=[120.0], beside=offset)
    assert np.allclose((noisy_both["force_mN"] - noisy["force_mN"])[inside], 0.05, atol=1e-9)
    with pytest.raises(ValueError, match="beside 'stiffening' is mechanical"):
        _make(None, None, beside=("stiffening", {"beta": 10.0}))
    with pytest.raises(ValueError, match="beside 'offset' is the hidden effect itself"):
        _make("offset", offset[1], beside=offset)


def _validate_module():
    """experiments/validate_diagnosis.py, loaded as a module."""
    spec = importlib.util.spec_from_file_location(
        "validate_diagnosis",
        Path(__file__).resolve().parents[1] / "experiments" / "validate_diagnosis.py",
    )
    v = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(v)
    return v


def test_validation_scoring_counts_hits_false_positives_and_forced_attributions():
    v = _validate_module()
    cases = [
        {"injected": "none", "strength": None, "diagnosed": "none"},
        {"injected": "none", "strength": None, "diagnosed": "offset"},
        {"injected": "offset", "strength": "strong", "diagnosed": "offset"},
        {"injected": "sensor_filter", "strength": "strong", "diagnosed": "ambiguous"},
        {"injected": "softening", "strength": "strong", "diagnosed": "periodic_disturbance"},
        # carried by one speed only: in the confusion matrix, not in the top-1
        {
            "injected": "offset",
            "strength": "strong",
            "diagnosed": "none",
            "injected_speeds": [120.0],
        },
    ]
    s = v._score(cases)
    assert s["false_positive_rate_nulls"] == pytest.approx(0.5)
    assert s["top1_accuracy"]["strong"] == pytest.approx(0.5)
    assert s["top1_hits_at_some_speeds_only"]["strong"] == 0
    assert s["found_at_their_speeds"] == 0.0
    assert s["forced_attribution_rate_out_of_catalogue"] == 1.0
    assert s["confusion"]["sensor_filter"]["ambiguous"] == 1
    assert s["confusion"]["offset"] == {**s["confusion"]["offset"], "offset": 1, "none": 1}
    # Accepted at some speeds only: a hit by name, counted apart; a one-speed cohort is
    # found only where the diagnosis names its effect at exactly its speeds.
    cases[2]["diagnosed_at_speeds"] = [120.0]
    cases[5] = {**cases[5], "diagnosed": "offset", "diagnosed_at_speeds": [120.0]}
    cases.append({**cases[5], "diagnosed_at_speeds": None})  # found, but at every speed
    s = v._score(cases)
    assert s["top1_accuracy"]["strong"] == pytest.approx(0.5)
    assert s["top1_hits_at_some_speeds_only"]["strong"] == 1
    assert s["found_at_their_speeds"] == pytest.approx(0.5)
    assert s["found_scope_undetermined"] == 0
    cases[-1]["diagnosed_scope"] = "undetermined"  # found at every speed, as the data allow
    assert v._score(cases)["found_scope_undetermined"] == 1
    assert s["nulls_none_resting_on_failed_simulation"] is None  # (older cases: not kept)
    cases[0]["rests_on_failed_simulation"] = ["prestress"]  # none, by a failed simulation only
    cases[1]["rests_on_failed_simulation"] = ["prestress"]  # a false positive already
    held = v._score(cases)["nulls_none_resting_on_failed_simulation"]
    assert (held["found"], held["of"]) == (1, 2)
    for c in cases:
        c.update(dataset=c["injected"], true=None, recovered=None, speed_specific=False)
        c.update(smooth_window=5, train_mse_blind_fit_mN2=1.0, train_mse_generating_genes_mN2=1.0)
    cases[0]["gap_budget_max_reduction_pct"] = {"100": 1.57, "120": 0.49}  # a null: not split
    cases[2]["gap_budget_max_reduction_pct"] = {"100": 6.0, "120": 1.0}  # found, with room
    cases[3]["gap_budget_max_reduction_pct"] = {"100": 1.6, "120": 0.5}  # missed, little room
    # What the refitted baseline left: the found one 2.0 %, the missed one 0.4 % at most.
    cases[2]["gap_budget_before_model_pct"] = {"100": 2.0, "120": 0.2}
    cases[3]["gap_budget_before_model_pct"] = {"100": 0.4, "120": -0.1}
    s = v._score(cases)
    room = {"room": {"found": 1, "of": 1}, "little_room": {"found": 0, "of": 1}}
    assert s["top1_by_room"] == {"strong": room}
    assert s["top1_by_room_after_refit"] == {"strong": room}
    cases[3]["gap_budget_before_model_pct"] = {"100": 1.0, "120": -0.1}  # at the floor: room
    after = v._score(cases)["top1_by_room_after_refit"]
    assert after == {"strong": {"room": {"found": 1, "of": 2}}}
    cases[3]["gap_budget_before_model_pct"] = {"100": 0.4, "120": -0.1}
    words = v._markdown(cases, s)
    assert "left room (≥ 4 % at some speed): strong: 1 of 1 with room, 0 of 1 with little" in words
    assert "floor of room (≥ 1 % at some speed): strong: 1 of 1 with room, 0 of 1" in words
    assert "| 100: 6.0 % (2.0 % after the refit), 120: 1.0 % (0.2 % after the refit) |" in words
    assert "- offset: offset at 120 µm/s only" in words  # the all-speeds cohort, at 120 only
    assert "| 100: 1.6 %, 120: 0.5 % |" in words  # how much any effect could gain at all
    assert "simulations held): 1 of 2 (50 %; 95 % interval 1–99 %) (none: prestress)" in words
    assert "| – |" in words  # (older validations: the gap budget not kept)
    assert "Criterion (a) on the shape (--shape-gain): off (reported only)" in words
    assert "on the shape (--shape-gain): at 5 %" in v._markdown(cases, s, 5.0)
    assert "size (--continuation): none" in words
    assert "size (--continuation): 0.316, 1 of its range" in v._markdown(cases, s, None, [0.316, 1])
    assert "offset at 120 µm/s only -> diagnosed offset at 120 µm/s only" in words
    # A cohort with an effect at every speed beside the hidden one: scored apart, found
    # where both are accepted in turn, each at its own speeds.
    pair = {
        **cases[5],
        "injected": "periodic_disturbance",
        "beside": "offset",
        "accepted_in_turn": ["offset", "periodic_disturbance"],
        "accepted_in_turn_at_speeds": [None, [120.0]],
    }
    wrong = {**pair, "accepted_in_turn_at_speeds": [None, None]}  # the ripple at both speeds
    alone = {**pair, "accepted_in_turn": ["offset"], "accepted_in_turn_at_speeds": [None]}
    s2 = v._score(cases + [pair, wrong, alone])
    assert s2["found_with_beside"] == pytest.approx(1 / 3)
    assert s2["confusion"] == s["confusion"] and s2["top1_accuracy"] == s["top1_accuracy"]
    words = v._markdown(cases + [pair], s2)
    assert (
        "periodic_disturbance at 120 µm/s only, offset at every speed -> accepted in turn: "
        "offset, then periodic_disturbance at 120 µm/s only" in words
    )


def _kept_by_the_moving_average(times_ms: np.ndarray, freq_hz: float) -> float:
    """The fraction of a sine's amplitude at ``freq_hz`` on the samples ``times_ms`` that
    the pre-processing's 5-sample moving average keeps (least-squares phasors, edges off)."""
    from torchcell.data.preprocess import moving_average

    w = 2 * np.pi * freq_hz * times_ms / 1e3
    basis = np.c_[np.sin(w), np.cos(w)][5:-5]
    x = np.sin(w + 0.3)
    before, after = (
        np.linalg.lstsq(basis, y[5:-5], rcond=None)[0] for y in (x, moving_average(x, 5))
    )
    return float(np.hypot(*after) / np.hypot(*before))


def test_the_room_the_refitted_baseline_leaves_is_read_from_a_report_of_any_age():
    v = _validate_module()
    old = {  # a report from before the field: derived from its ranking's before model
        "gap_budget": {"100": {"max_reduction_pct": 4.86, "baseline_rmse_mN": 0.0649}},
        "ranking": [{"per_speed": {"100": {"heldout_rmse_before_mN": 0.0655}}}],
    }
    assert v._before_model_room(old) == {"100": pytest.approx(100 * 0.0006 / 0.0655)}
    new = {
        "gap_budget": {"100": {**old["gap_budget"]["100"], "before_model_max_reduction_pct": 0.5}}
    }
    assert v._before_model_room(new) == {"100": 0.5}  # kept as the report has it
    assert v._before_model_room({"gap_budget": old["gap_budget"], "ranking": []}) == {}


def test_the_recorded_clock_is_the_real_records_and_the_uniform_one_is_unchanged():
    from torchcell.diagnose.synthetic import sample_times

    rng = np.random.default_rng(4)
    times, n_in = sample_times(3000.0, rng, "recorded")
    steps = np.diff(times)
    assert 20.0 <= steps[0] <= 85.0
    assert set(np.round(steps[1:])) <= {69.0, 70.0, 71.0, 79.0, 80.0, 81.0}
    short = np.flatnonzero(steps[1:] < 75)
    assert np.all(np.diff(short) == 5)  # one 70 ms interval in every five
    assert times[n_in - 1] <= 3000.0 < times[n_in] and len(times) == n_in + 6
    # The uniform clock draws as every earlier cohort did.
    again, old = np.random.default_rng(4), np.random.default_rng(4)
    times, n_in = sample_times(3000.0, again, "uniform")
    expected = np.arange(41 + 6) * 75.0
    expected[1:] += old.uniform(-8, 8, len(expected) - 1)
    assert n_in == 41 and np.array_equal(times, expected)
    with pytest.raises(ValueError, match="sampling"):
        sample_times(3000.0, rng, "hourly")
    # And a whole cohort's clock as the code before the recorded clock made it (commit
    # 08c3a51, same seed: the same CSV to the byte; pinned on numpy's PCG64 streams).
    times = _make("offset", {"d0": 10.0, "F0": 0.02})["time_ms"]
    assert (len(times), int(times.sum())) == (341, 724950)


def test_the_moving_average_keeps_of_a_2_4_hz_ripple_on_the_recorded_clock_what_it_keeps_on_the_real_records():
    # The real records keep 7.3 % (median over the 20; 7.2-8.5 %), the uniform clock 12 %.
    real = load_indentation_csv(
        Path(__file__).resolve().parents[1] / "data/zebrafish_indentation.csv"
    )
    kept_real = np.median(
        [
            _kept_by_the_moving_average(g.time_ms.to_numpy(float), 2.4)
            for _, g in real.groupby(["speed_um_s", "embryo"])
        ]
    )
    cohort = _make(None, None, sampling="recorded")
    kept = [
        _kept_by_the_moving_average(g.time_ms.to_numpy(float), 2.4)
        for _, g in cohort.groupby(["speed_um_s", "embryo"])
    ]
    uniform = [
        _kept_by_the_moving_average(g.time_ms.to_numpy(float), 2.4)
        for _, g in _make(None, None).groupby(["speed_um_s", "embryo"])
    ]
    assert abs(np.median(kept) - kept_real) < 0.01
    assert np.median(uniform) > kept_real + 0.03
    with pytest.raises(ValueError, match="sampling"):
        _make(None, None, sampling="hourly")
