"""Residual analysis: it finds a planted bias, a planted ripple and its correlation."""

import warnings

import numpy as np
import pytest
import torch

from torchcell.data import load_indentation_series, preprocess
from torchcell.diagnose import EmbryoResidual, analyze_residuals, held_out_residuals
from torchcell.loocv import Problem, evaluate_folds, make_folds
from torchcell.mesh import build_mesh
from torchcell.params import GENES, make_params


def _embryo(k, residual_fn, speed=100.0, n=60, dt=0.075, noise=0.0, seed=0):
    rng = np.random.default_rng(seed + k)
    t = np.arange(n) * dt
    d = speed * t
    r = residual_fn(d, t) + noise * rng.standard_normal(n)
    pred = 0.002 * d
    return EmbryoResidual(speed, k, d, t, pred + r, pred)


def test_a_bias_planted_in_one_deformation_band_is_found_there():
    def bump(d, t):
        return np.where((d >= 150) & (d < 200), 0.2, 0.0)

    embryos = [_embryo(k, bump, noise=0.01) for k in range(1, 11)]
    report = analyze_residuals(embryos, bin_um=50.0)
    b = report.by_deformation[100.0]
    assert b.mean[3] == pytest.approx(0.2, abs=0.01)  # 150–200 µm
    assert b.low[3] > 0.15 and b.high[3] < 0.25
    assert np.all(np.abs(b.mean[np.arange(len(b.mean)) != 3]) < 0.02)
    assert "150–200 µm" in report.summary[0].split("Worst")[0]
    assert b.per_embryo.shape == (10, len(b.edges) - 1)


def test_a_periodic_ripple_is_found_at_its_frequency_and_white_noise_is_uncorrelated():
    ripple = [
        _embryo(k, lambda d, t: 0.05 * np.sin(2 * np.pi * 2.0 * t), speed=120.0)
        for k in range(1, 6)
    ]
    white = [_embryo(k, lambda d, t: 0 * t, noise=0.05) for k in range(1, 6)]
    report = analyze_residuals(ripple + white)
    assert report.ripple[120.0]["hz"] == pytest.approx(2.0, abs=0.15)
    assert report.autocorrelation[120.0][1] > 0.5  # 2 Hz sampled at 13 Hz: smooth
    assert abs(report.autocorrelation[100.0][1]) < 0.2


def test_the_worst_embryo_is_named_with_its_share():
    embryos = [
        _embryo(k, lambda d, t, k=k: (0.3 if k == 4 else 0.02) * np.ones_like(t))
        for k in range(1, 8)
    ]
    report = analyze_residuals(embryos)
    assert "Worst embryos: 4 (0.300 mN" in report.summary[0]


def test_a_prediction_that_ends_early_is_named_and_its_missing_samples_left_out():
    # Embryo 3's simulated cell failed after 300 µm (its prediction NaN beyond): the summary
    # says where, and its residuals count only where they exist.
    embryos = [_embryo(k, lambda d, t: 0.02 * np.ones_like(t)) for k in range(1, 5)]
    cut = embryos[2]
    pred = np.where(cut.deformation_um > 300.0, np.nan, cut.predicted_mN)
    embryos[2] = EmbryoResidual(
        cut.speed, cut.embryo, cut.deformation_um, cut.time_s, cut.measured_mN, pred
    )
    report = analyze_residuals(embryos)
    last = cut.deformation_um[cut.deformation_um <= 300.0][-1]
    assert (
        f"fails before the end of the curve for embryos 3 (after {last:.0f} µm)"
        in (report.summary[0])
    )
    assert embryos[2].rmse_mN == pytest.approx(0.02)
    assert np.isfinite(report.by_deformation[100.0].mean).all()
    whole = analyze_residuals([_embryo(k, lambda d, t: 0.01 + 0 * t) for k in range(1, 3)])
    assert "fails before" not in whole.summary[0]


def test_a_depth_no_prediction_reaches_is_an_empty_bin_without_a_share():
    # Every embryo's simulated cell failed after 300 µm: the deeper bins hold no residual,
    # and the summary names the bins that carry the error, without a warning.
    embryos = []
    for k in range(1, 5):
        e = _embryo(k, lambda d, t: np.where(d < 150, 0.05, 0.01))
        pred = np.where(e.deformation_um > 300.0, np.nan, e.predicted_mN)
        embryos.append(EmbryoResidual(e.speed, k, e.deformation_um, e.time_s, e.measured_mN, pred))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report = analyze_residuals(embryos, bin_um=50.0)
    b = report.by_deformation[100.0]
    assert (b.count[7:] == 0).all() and b.count[:6].min() == 4
    regions = report.summary[0].split("Worst")[0]
    assert "0–50 µm" in regions and "50–100 µm" in regions and "nan" not in regions


def test_held_out_residuals_refit_nothing_and_name_a_missing_fold():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        curves = [
            p.series for p in preprocess(load_indentation_series("data/zebrafish_indentation.csv"))
        ]
    folds = make_folds(curves, [120.0], n_points=8)
    problem = Problem(folds, build_mesh(4, 8, dtype=torch.float64), dt=1e-2)
    genes = dict(m=1e-7, m_c=1e-7, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)
    rows = [{"speed_um_s": 120.0, "left_out": f.left_out, **genes} for f in folds]
    res = held_out_residuals(problem, rows)
    direct = evaluate_folds(problem, make_params(**genes)[None].expand(10, -1))
    for r, t, f in zip(res, direct, folds, strict=True):
        assert np.array_equal(r.predicted_mN, t.prediction_mN)
        assert np.array_equal(r.residual_mN, f.test.force_mN - t.prediction_mN)
    with pytest.raises(ValueError, match="120 µm/s, embryo 3"):
        held_out_residuals(problem, [r for r in rows if r["left_out"] != 3])
    assert set(GENES) <= set(rows[0])


def test_the_gap_budget_is_what_a_perfect_model_of_the_mean_would_gain():
    from torchcell.diagnose import gap_budget
    from torchcell.diagnose.residuals import with_before_model

    rows = [
        {
            "speed_um_s": 100.0,
            "test_rmse_mN": 0.10,
            "baseline_rmse_mN": 0.09,
            "train_mse_mN2": 4e-4,
        },
        {
            "speed_um_s": 100.0,
            "test_rmse_mN": 0.12,
            "baseline_rmse_mN": 0.09,
            "train_mse_mN2": 4e-4,
        },
    ]
    b = gap_budget(rows)["100"]
    assert b["max_reduction_pct"] == pytest.approx(100 * (0.11 - 0.09) / 0.11)
    assert b["model_to_training_mean_rmse_mN"] == pytest.approx(0.02)
    assert "before_model_max_reduction_pct" not in b
    # A refitted before model at 0.095 mN leaves (0.095 - 0.09) / 0.095 of it to a candidate;
    # a speed the before model does not name keeps the leave-one-out fit's budget alone.
    assert (
        "before_model_max_reduction_pct"
        not in with_before_model(gap_budget(rows), {"120": 0.2})["100"]
    )
    b = with_before_model(gap_budget(rows), {"100": 0.095, "120": 0.2})
    assert set(b) == {"100"} and b["100"]["before_model_heldout_rmse_mN"] == 0.095
    assert b["100"]["before_model_max_reduction_pct"] == pytest.approx(100 * 0.005 / 0.095)
    assert b["100"]["max_reduction_pct"] == pytest.approx(100 * (0.11 - 0.09) / 0.11)
