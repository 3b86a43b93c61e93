"""Candidate effects: exact null, the right shape, and a planted effect found by the refit."""

import dataclasses
import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torchcell import ga
from torchcell.data import IndentationSeries
from torchcell.diagnose import effects, gap, report
from torchcell.loocv import Fold

T = torch.arange(0, 401, dtype=torch.float64) * 0.01  # 4 s at 10 ms
SPEED = 100.0


def _curve(query_d, force=None):
    f = 0.002 * SPEED * T if force is None else force  # a ramp, mN
    return effects.Curve(SPEED, T, f, torch.as_tensor(query_d, dtype=torch.float64))


@pytest.mark.parametrize(
    "name", [n for n in effects.implemented() if effects.REGISTRY[n].kind == "output"]
)
def test_every_output_effect_is_exactly_the_baseline_at_its_null(name):
    effect = effects.get(name)
    d = torch.linspace(0.0, 350.0, 50, dtype=torch.float64)
    force = 0.001 * SPEED * T + 0.05 * torch.sin(3 * T)
    base = torch.tensor(np.interp(d, SPEED * T, force), dtype=torch.float64)
    out = effect.apply(_curve(d, force), effect.null(2))
    assert torch.allclose(out, base.expand(2, -1), atol=1e-12, rtol=0)


def test_offset_shifts_the_curve_and_there_is_no_force_before_contact():
    out = effects.get("offset").apply(
        _curve([5.0, 100.0]), torch.tensor([[10.0, 0.03]], dtype=torch.float64)
    )
    assert out[0, 0].item() == pytest.approx(0.03)  # d − d0 < 0: not touching yet
    assert out[0, 1].item() == pytest.approx(0.002 * 90 + 0.03)


def test_a_first_order_filter_lags_a_ramp_by_its_time_constant():
    tau = 0.2
    out = effects.get("sensor_filter").apply(
        _curve([300.0]), torch.tensor([[tau]], dtype=torch.float64)
    )
    slope = 0.002 * SPEED  # mN/s
    assert out[0, 0].item() == pytest.approx(0.002 * 300 - slope * tau, rel=1e-3)


def test_a_periodic_disturbance_adds_its_sine_at_the_sample_times():
    d = torch.tensor([0.0, 25.0, 50.0], dtype=torch.float64)  # t = 0, 0.25, 0.5 s
    out = effects.get("periodic_disturbance").apply(
        _curve(d), torch.tensor([[0.01, 1.0, 0.0]], dtype=torch.float64)
    )
    expected = 0.002 * d + 0.01 * torch.sin(2 * math.pi * d / SPEED)
    assert torch.allclose(out[0], expected, atol=1e-12)


def test_unknown_and_unimplemented_effects_are_refused_clearly():
    with pytest.raises(ValueError, match="unknown effect 'wobble'"):
        effects.get("wobble")
    unfinished = dataclasses.replace(effects.REGISTRY["tip_contact"], columns=(None,))
    with pytest.MonkeyPatch.context() as patch:  # a registered effect without its code
        patch.setitem(effects.REGISTRY, "tip_contact", unfinished)
        with pytest.raises(NotImplementedError, match="tip_contact.*not implemented"):
            effects.get("tip_contact")
    mechanical = {"stiffening", "prestress", "holder_compliance", "relaxation", "tip_contact"}
    assert mechanical | {"offset", "sensor_filter", "periodic_disturbance"} == set(
        effects.implemented()
    )
    assert set(effects.REGISTRY) >= {
        "stiffening",
        "prestress",
        "relaxation",
        "holder_compliance",
        "offset",
        "tip_contact",
        "sensor_filter",
        "periodic_disturbance",
    }


def _quadratic(d):
    return 0.002 * d + 2e-6 * d**2  # curved, so a shift is not a force offset


def _fold(k, d0, f0):
    grid = np.linspace(0.0, 300.0, 40)
    d = np.linspace(0.0, 320.0, 60)

    def truth(x):
        shifted = np.clip(x - d0, 0.0, None)
        return np.where(x - d0 < 0, 0.0, _quadratic(shifted)) + f0

    test = IndentationSeries(SPEED, k, d / SPEED * 1000, d, truth(d))
    return Fold(SPEED, k, (), grid, truth(grid), np.zeros_like(grid), test)


def test_the_shape_error_sets_the_embryos_own_stiffness_aside():
    fold = _fold(1, d0=0.0, f0=0.0)
    d, measured = fold.test.deformation_um, fold.test.force_mN
    inside = (d >= fold.grid[0]) & (d <= fold.grid[-1])
    stiffer = 1.3 * measured  # the right shape, the embryo 30 % stiffer than predicted
    assert gap._heldout_rmse(fold, stiffer) > 0.2 * np.sqrt(np.mean(measured[inside] ** 2))
    assert gap._heldout_rmse(fold, stiffer, scaled=True) == pytest.approx(0.0, abs=1e-12)
    # A wrong shape stays wrong at any scale: the least-squares residual, never above the plain.
    wrong = measured + 0.05 * np.sin(d / 30.0)
    shape = gap._heldout_rmse(fold, wrong, scaled=True)
    x, y = wrong[inside, None], measured[inside]
    lstsq = y - x @ np.linalg.lstsq(x, y, rcond=None)[0]
    assert shape == pytest.approx(np.sqrt(np.mean(lstsq**2)), rel=1e-10)
    assert 0.0 < shape < gap._heldout_rmse(fold, wrong)
    for c in (0.5, 2.0):
        assert gap._heldout_rmse(fold, c * wrong, scaled=True) == pytest.approx(shape, rel=1e-10)
    assert np.isnan(gap._heldout_rmse(fold, np.full_like(d, np.nan), scaled=True))


def test_a_planted_touch_point_offset_is_recovered_accepted_and_a_wrong_effect_rejected():
    folds = [_fold(k, d0=12.0, f0=0.02) for k in range(1, 7)]  # 6: the paired test's p ≥ 2⁻ⁿ
    base = gap.Baseline(SimpleNamespace(folds=folds), None, T, _quadratic(SPEED * T).expand(6, -1))
    cfg = ga.GAConfig(population=30, max_generations=40, tolerance=0.0)
    fits = [gap.fit_effect(base, effects.get(n), cfg, seed=1) for n in ("offset", "sensor_filter")]
    offset = fits[0]
    assert np.allclose(offset.params[:, 0], 12.0, atol=1.0)
    assert np.allclose(offset.params[:, 1], 0.02, atol=3e-3)
    assert (offset.train_mse_after <= offset.train_mse_before).all()
    assert offset.test_rmse_after.max() < 0.2 * offset.test_rmse_before.min()
    ranking = gap.judge(fits, folds, effects.REGISTRY)
    verdicts = {r["effect"]: r for r in ranking}
    assert ranking[0]["effect"] == "offset" and verdicts["offset"]["verdict"] == "accepted"
    assert verdicts["sensor_filter"]["verdict"] == "rejected"
    assert verdicts["offset"]["params"]["d0"] == pytest.approx(12.0, abs=1.0)
    # Beside (a), not judged: the error of the shape, never above the plain error.
    (at,) = verdicts["offset"]["per_speed"].values()
    assert at["shape_rmse_before_mN"] <= at["heldout_rmse_before_mN"] + 1e-12
    assert at["shape_rmse_after_mN"] <= at["heldout_rmse_after_mN"] + 1e-12
    assert at["shape_reduction_pct"] > 50.0 and at["shape_p_value"] <= 2.0**-6 + 1e-12


def test_ar1_replicates_have_the_residuals_autocorrelation_and_mean_square():
    gen = np.random.default_rng(0)
    x = np.zeros(400)
    for i in range(1, 400):
        x[i] = 0.8 * x[i - 1] + gen.normal(0.0, 0.01)
    reps = gap._ar1_replicates(x, 2000, np.random.default_rng(1))
    phi = np.mean([gap._lag1(r) for r in reps])
    assert phi == pytest.approx(gap._lag1(x), abs=0.02)
    assert np.mean(reps**2) == pytest.approx(np.mean(x**2), rel=0.05)


def test_the_bootstrap_finds_no_offset_in_correlated_noise_but_a_planted_one():
    gen = np.random.default_rng(3)
    noisy = []
    for k in range(1, 7):
        fold = _fold(k, d0=0.0, f0=0.0)
        noise = np.zeros_like(fold.target)
        for i in range(1, len(noise)):  # AR(1), phi 0.7: residuals like the real ones
            noise[i] = 0.7 * noise[i - 1] + gen.normal(0.0, 0.004)
        noisy.append(Fold(SPEED, k, (), fold.grid, fold.target + noise, fold.target_sd, fold.test))
    cfg = ga.GAConfig(population=20, max_generations=25, tolerance=0.0)

    def fit(folds):
        base = gap.Baseline(
            SimpleNamespace(folds=folds), None, T, _quadratic(SPEED * T).expand(len(folds), -1)
        )
        return gap.fit_effect(base, effects.get("offset"), cfg, seed=2)

    null = fit(noisy)
    assert (null.lr > 0).all()  # the offset does fit some of the noise ...
    assert (null.p_value <= gap.THRESHOLDS["alpha"]).sum() <= 1  # ... but no more than chance
    planted = fit([_fold(k, d0=8.0, f0=0.01) for k in range(1, 7)])
    assert (planted.p_value <= gap.THRESHOLDS["alpha"]).all()


def _effect_fit(effect, n, residual_before, residual_after, **changes):
    """A fit of ``effect`` on ``n`` folds that halves every held-out RMSE, keeps that with
    the other speed's genes, cuts the training MSE 100× and passes the bootstrap, with
    ``changes`` made to it."""
    fit = gap.EffectFit(
        effect=effect,
        params=np.zeros((n, len(effects.REGISTRY[effect].genes))),
        train_mse_before=np.full(n, 1e-3),
        train_mse_after=np.full(n, 1e-5),
        test_rmse_before=np.full(n, 0.1),
        test_rmse_after=np.full(n, 0.05),
        test_transfer=np.full(n, 0.05),
        lr=np.full(n, 50.0),
        p_value=np.full(n, 0.025),
        residual_before=residual_before,
        residual_after=residual_after,
    )
    return dataclasses.replace(fit, **changes)


def test_two_effects_with_close_gains_are_ambiguous_and_name_each_other():
    folds = [_fold(k, d0=0.0, f0=0.0) for k in range(1, 7)]
    d = np.linspace(0.0, 300.0, 30)
    bumpy = [(d, 0.05 * np.sin(d / 30.0))] * 6
    flat = [(d, 0.001 * np.sin(d / 30.0))] * 6

    def fit(name, after):
        held_out = np.full(6, after)
        return _effect_fit(name, 6, bumpy, flat, test_rmse_after=held_out, test_transfer=held_out)

    ranking = gap.judge([fit("offset", 0.05), fit("sensor_filter", 0.055)], folds, effects.REGISTRY)
    by = {r["effect"]: r for r in ranking}
    assert by["offset"]["verdict"] == by["sensor_filter"]["verdict"] == "ambiguous"
    assert by["offset"]["confused_with"] == "sensor_filter"
    assert by["sensor_filter"]["confused_with"] == "offset"
    assert "speed" in by["offset"]["separating_experiment"]


def test_the_filter_is_causal_a_failed_simulation_spoils_only_what_follows():
    force = 0.002 * SPEED * T + 0.05 * torch.sin(3 * T)
    broken = force.clone()
    broken[300:] = math.nan  # the simulation failed at 3 s
    d = torch.tensor([100.0, 250.0, 350.0], dtype=torch.float64)
    tau = torch.tensor([[0.05]], dtype=torch.float64)
    f = effects.get("sensor_filter")
    clean, spoiled = f.apply(_curve(d, force), tau), f.apply(_curve(d, broken), tau)
    assert torch.allclose(spoiled[0, :2], clean[0, :2], atol=1e-12, rtol=0)
    assert math.isnan(spoiled[0, 2])


def _two_speed_offset_fit(**changes):
    """Six folds at 100 µm/s and six at 120 µm/s, and an offset's fit on them that halves
    every held-out RMSE, carries over, passes the bootstrap and flattens the residuals,
    with ``changes`` made to it."""
    folds = [_fold(k, 0.0, 0.0) for k in range(1, 7)]
    folds += [
        Fold(120.0, k, (), f.grid, f.target, f.target_sd, f.test) for k, f in enumerate(folds)
    ]
    d = np.linspace(0.0, 300.0, 30)
    bumpy, flat = (d, 0.05 * np.sin(d / 30.0)), (d, 0.001 * np.sin(d / 30.0))
    changes = {"test_transfer": np.full(12, 0.06), **changes}
    return folds, _effect_fit("offset", 12, [bumpy] * 12, [flat] * 12, **changes)


def test_an_effect_whose_genes_do_not_carry_over_to_the_other_speed_is_rejected():
    folds, carries = _two_speed_offset_fit()
    assert gap.judge([carries], folds, effects.REGISTRY)[0]["verdict"] == "accepted"
    _, patch = _two_speed_offset_fit(test_transfer=np.array([0.06] * 6 + [0.12] * 6))
    patch = gap.judge([patch], folds, effects.REGISTRY)[0]
    assert patch["verdict"] == "rejected" and "gain falls below 0 %" in patch["failed"]
    assert patch["per_speed"]["120"]["transfer_reduction_pct"] == pytest.approx(-20.0)
    # A carried prediction whose simulation failed is rejected for that, not as a loss.
    _, folded = _two_speed_offset_fit(test_transfer=np.array([0.06] * 11 + [np.nan]))
    folded = gap.judge([folded], folds, effects.REGISTRY)[0]
    assert folded["verdict"] == "rejected"
    assert "a simulation failed at 120 µm/s on embryo 5 of 6: it collapsed" in folded["failed"]
    assert folded["rests_on_failed_simulation"]  # the other five carry its genes over


def test_the_signature_is_not_asked_at_a_speed_the_effect_improves_only_weakly():
    # Shown at both speeds and carried: 10 % at 100 µm/s, its residual flattened there, and
    # a gain at 120 µm/s whose residual keeps its shape (the signature does not fall).
    folds, fit = _two_speed_offset_fit()

    def judged(after_120):
        after = np.array([0.09] * 6 + [after_120] * 6)
        kept = fit.residual_after[:6] + fit.residual_before[6:]
        weak = dataclasses.replace(
            fit,
            test_rmse_after=after,
            test_transfer=after,
            test_carried=after,
            residual_after=kept,
        )
        return gap.judge([weak], folds, effects.REGISTRY)[0]

    weak = judged(0.0985)  # 1.5 %, under a quarter of the 10 %: (c) judged at 100 alone
    assert weak["shown_at_speeds"] == [100.0, 120.0]
    assert weak["per_speed"]["120"]["signature_drop_pct"] == pytest.approx(0.0)
    assert [v["signature_asked"] for v in weak["per_speed"].values()] == [True, False]
    assert weak["verdict"] == "accepted" and weak["scope"] == "every speed"
    (line,) = report._ranking_table([weak])[2:]
    assert "120: 1.5 %" in line and "0 % (not asked: the gain here is weak)" in line
    strong = judged(0.097)  # 3 %, over a quarter: asked there, and it fails there
    assert all(v["signature_asked"] for v in strong["per_speed"].values())
    assert strong["verdict"] == "rejected"
    assert strong["failed"] == "(c) residual signature fell by less than 20 % at 120 µm/s"
    # A signature that does not fall where the gain is largest fails, whatever the others do.
    flat_120 = fit.residual_before[:6] + fit.residual_after[6:]
    inverted = dataclasses.replace(
        fit,
        test_rmse_after=np.array([0.09] * 6 + [0.0985] * 6),
        test_transfer=np.full(12, 0.09),
        test_carried=np.full(12, 0.09),
        residual_after=flat_120,
    )
    inverted = gap.judge([inverted], folds, effects.REGISTRY)[0]
    assert inverted["failed"] == "(c) residual signature fell by less than 20 % at 100 µm/s"


def test_each_speed_is_given_the_median_genes_of_the_other_speeds_that_show_the_effect():
    ripple = effects.get("periodic_disturbance")
    speeds = [100.0] * 3 + [120.0] * 3
    values = torch.tensor(
        [[0.01, 1.0, 0.1], [0.02, 2.0, 0.2], [0.03, 3.0, 0.3]]
        + [[0.04, 4.0, 0.4], [0.05, 5.0, 0.5], [0.06, 6.0, 0.6]],
        dtype=torch.float64,
    )
    both = gap.carried_genes(ripple, values, speeds, [100.0, 120.0])
    assert torch.allclose(both[:3], values[4].expand(3, -1))  # the 120 µm/s median
    assert torch.allclose(both[3:], values[1].expand(3, -1))
    assert gap.receiving_speeds(speeds, [100.0, 120.0]) == [100.0, 120.0]
    # Shown at 100 µm/s only: 120 takes its genes, 100 keeps its own (nothing to carry).
    one = gap.carried_genes(ripple, values, speeds, [100.0])
    assert torch.equal(one[:3], values[:3]) and torch.allclose(one[3:], values[1].expand(3, -1))
    assert gap.receiving_speeds(speeds, [100.0]) == [120.0]
    # After an accepted effect, its genes (the first ones) stay each fold's own.
    given = gap.carried_genes(ripple, values, speeds, [100.0, 120.0], given=effects.get("offset"))
    assert torch.equal(given[:, :2], values[:, :2]) and torch.equal(given[:, 2], both[:, 2])


def test_where_every_speed_shows_it_a_joint_refit_carries_its_genes_on_refitted_baselines():
    # Both speeds halve their held-out RMSE; with the other speed's genes on the fold's own
    # baseline genes (the raw transfer) they lose 20 %.
    folds, raw_fails = _two_speed_offset_fit(test_transfer=np.full(12, 0.12))
    profile = gap.judge([raw_fails], folds, effects.REGISTRY)[0]  # no refit: the raw one decides
    assert profile["verdict"] == "rejected" and "gain falls below 0 %" in profile["failed"]
    assert "carried_reduction_pct" not in profile["per_speed"]["100"]
    # A joint refit's baseline genes refitted under the carried genes: 30 % at both speeds.
    carries = dataclasses.replace(raw_fails, test_carried=np.full(12, 0.07))
    row = gap.judge([carries], folds, effects.REGISTRY)[0]
    assert row["verdict"] == "accepted" and row["shown_at_speeds"] == [100.0, 120.0]
    for speed in ("100", "120"):
        assert row["per_speed"][speed]["carried_reduction_pct"] == pytest.approx(30.0)
        assert row["per_speed"][speed]["transfer_reduction_pct"] == pytest.approx(-20.0)
    assert row["lr_folds"] == 12  # (b) over every fold: no speed is left out
    (line,) = report._ranking_table([row])[2:]
    assert "30.0 % with the genes of the other speeds that show it" in line
    assert "raw -20.0 % with the other speed's genes" in line and "only)" not in line
    # A 5 % loss at 120 µm/s even with its baseline genes refitted: rejected for that.
    lost = dataclasses.replace(raw_fails, test_carried=np.array([0.07] * 6 + [0.105] * 6))
    lost = gap.judge([lost], folds, effects.REGISTRY)[0]
    assert lost["verdict"] == "rejected"
    assert "refitted under them, the held-out gain falls below 0 %" in lost["failed"]
    # The floor is 0 % where every speed shows it (−1 % is the consistency refit's): a
    # 0.5 % loss at one speed is rejected.
    slight = dataclasses.replace(raw_fails, test_carried=np.array([0.07] * 6 + [0.1005] * 6))
    assert gap.judge([slight], folds, effects.REGISTRY)[0]["verdict"] == "rejected"
    folded = dataclasses.replace(raw_fails, test_carried=np.array([0.07] * 11 + [np.nan]))
    folded = gap.judge([folded], folds, effects.REGISTRY)[0]
    assert folded["verdict"] == "rejected"
    assert "a simulation failed at 120 µm/s on embryo 5 of 6: it collapsed" in folded["failed"]
    assert np.isnan(folded["per_speed"]["120"]["carried_rmse_after_per_embryo_mN"][5])


def test_with_three_speeds_the_showing_ones_must_take_each_others_genes():
    # 100 and 120 µm/s halve their held-out RMSE, 140 gains nothing; 140 takes their genes
    # at no loss, but 100 and 120 lose 50 % under each other's (baseline genes refitted).
    folds, fit = _two_speed_offset_fit(test_transfer=np.full(12, 0.2))
    folds = folds + [
        Fold(140.0, k, (), f.grid, f.target, f.target_sd, f.test) for k, f in enumerate(folds[:6])
    ]
    residuals = fit.residual_after + fit.residual_before[:6]
    fit = _effect_fit(
        "offset", 18, fit.residual_before + fit.residual_before[:6], residuals,
        test_rmse_after=np.array([0.05] * 12 + [0.1] * 6), test_transfer=np.full(18, 0.2),
        p_value=np.array([0.025] * 12 + [0.5] * 6),
    )  # fmt: skip
    assert gap.receiving_speeds([f.speed for f in folds], [100.0, 120.0]) == [100.0, 120.0, 140.0]
    takes = dataclasses.replace(fit, test_carried=np.array([0.05] * 12 + [0.1] * 6))
    assert gap.judge([takes], folds, effects.REGISTRY)[0]["verdict"] == "accepted"
    patch = dataclasses.replace(fit, test_carried=np.array([0.15] * 12 + [0.1] * 6))
    patch = gap.judge([patch], folds, effects.REGISTRY)[0]
    assert patch["verdict"] == "rejected" and "another showing speed" in patch["failed"]


def test_a_phase_gene_has_a_circular_median_and_interval():
    phi = effects.get("periodic_disturbance").genes[2]
    assert phi.circular
    values = torch.tensor([6.2, 0.1, 0.2, 6.1, 0.05, 0.15])
    mid, lo, hi = phi.summary(values)
    # A linear median of phases either side of 0 = 2π would be ~3.1 rad, opposite to all.
    assert min(mid, 2 * math.pi - mid) < 0.2
    assert lo == pytest.approx(6.1 - 2 * math.pi, abs=0.05) and hi == pytest.approx(0.2, abs=0.05)
    # A linear gene keeps the ordinary median and 5–95 % percentiles.
    amp = effects.get("periodic_disturbance").genes[0]
    assert amp.summary(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]))[0] == 3.0


def test_a_composed_effect_is_its_first_part_at_the_second_ones_null():
    offset, ripple = effects.get("offset"), effects.get("periodic_disturbance")
    both = effects.compose(offset, ripple)
    assert both.name == "offset+periodic_disturbance" and len(both.genes) == 5
    t = torch.linspace(0, 4, 401, dtype=torch.float64)
    curve = effects.Curve(
        100.0, t, 0.002 * (100 * t) ** 1.5 / 100, torch.linspace(0, 350, 30).double()
    )
    first = torch.tensor([[12.0, 0.01]], dtype=torch.float64)
    at_null = torch.cat([first, ripple.null()], 1)
    assert torch.allclose(both.apply(curve, at_null), offset.apply(curve, first), atol=1e-12)
    # With the second part on, it is the first's curve plus the ripple.
    values = torch.cat([first, torch.tensor([[0.02, 1.5, 0.3]], dtype=torch.float64)], 1)
    ripple_only = 0.02 * torch.sin(2 * math.pi * 1.5 * curve.query_t + 0.3)
    expected = offset.apply(curve, first) + ripple_only
    assert torch.allclose(both.apply(curve, values), expected, atol=1e-4)


def test_the_rows_of_a_composed_effect_are_transformed_at_once_as_each_alone():
    both = effects.compose(effects.get("offset"), effects.get("sensor_filter"))
    t = torch.linspace(0, 4, 401, dtype=torch.float64)
    curve = effects.Curve(
        100.0, t, 0.002 * (100 * t) ** 1.5 / 100, torch.linspace(0, 350, 30).double()
    )
    values = torch.tensor([[12.0, 0.01, 0.1], [0.0, 0.0, 0.0], [-5.0, 0.02, 0.3]]).double()
    together = both.apply(curve, values)
    alone = torch.cat([both.apply(curve, values[i : i + 1]) for i in range(3)])
    assert torch.allclose(together, alone, atol=1e-12)
    assert torch.allclose(together[1], gap.grid_curve(curve), atol=1e-12)  # both nulls
    # The filter lags the shifted curve: below it everywhere on the rising part.
    shifted = effects.get("offset").apply(curve, values[:1, :2])[0]
    assert (together[0, 5:] < shifted[5:]).all()


def test_an_effect_at_some_speeds_only_is_the_baseline_at_the_others():
    ripple = effects.get("periodic_disturbance")
    at_120 = effects.at_speeds(ripple, [120.0])
    assert at_120.name == "periodic_disturbance@120" and at_120.origin == "setup"
    assert all(g.speeds == (120.0,) for g in at_120.genes)
    t = torch.linspace(0, 4, 401, dtype=torch.float64)
    force = 0.002 * (100 * t) ** 1.5 / 100
    query = torch.linspace(0, 350, 30).double()
    values = torch.tensor([[0.02, 1.5, 0.3], [0.05, 3.0, 1.0]], dtype=torch.float64)
    at, other = (effects.Curve(s, t, force, query) for s in (120.0, 100.0))
    assert torch.equal(at_120.apply(at, values), ripple.apply(at, values))
    baseline = gap.grid_curve(other).expand(2, -1)
    assert torch.allclose(at_120.apply(other, values), baseline, atol=1e-12)
    # Composed with an effect at every speed, only its own part is idle where it does not act.
    offset = effects.get("offset")
    both = effects.compose(at_120, offset)
    shift = torch.tensor([[12.0, 0.01]] * 2, dtype=torch.float64)
    assert torch.allclose(
        both.apply(other, torch.cat([values, shift], 1)), offset.apply(other, shift), atol=1e-12
    )
    assert both.genes[-1].speeds is None
    with pytest.raises(ValueError, match="no speeds given"):
        effects.at_speeds(ripple, [])


def test_a_gene_acting_at_some_speeds_only_is_summarised_over_their_folds():
    at_120 = effects.at_speeds(effects.get("offset"), [120.0])
    folds = [SimpleNamespace(speed=s) for s in (100.0, 100.0, 120.0, 120.0)]
    assert gap._acting(at_120.genes[0], folds, [0, 1, 2, 3]) == [2, 3]
    # Beside a candidate shown at 100 µm/s only: its own speeds' folds, not none.
    assert gap._acting(at_120.genes[0], folds, [0, 1]) == [2, 3]
    assert gap._acting(effects.get("offset").genes[0], folds, [0, 2]) == [0, 2]


def test_the_spectral_signature_measures_a_ripple_that_bin_means_smear_out():
    speed, freq, amp = 100.0, 1.5, 0.05
    d = np.linspace(0.0, 300.0, 600)
    gen = np.random.default_rng(0)
    rippled = [(d, amp * np.sin(2 * np.pi * freq * d / speed + p)) for p in (0.3, 0.3, 0.3)]
    noise = [(d, 0.005 * gen.standard_normal(len(d))) for _ in range(3)]
    assert gap.spectral_signature(rippled, freq, speed) == pytest.approx(amp, rel=0.02)
    assert gap.spectral_signature(noise, freq, speed) < 0.1 * amp
    # 50 µm bins span 0.75 periods: their means keep only a fraction of the amplitude.
    assert gap.signature(rippled) < 0.5 * amp
    # A periodic disturbance is judged by the spectral signature, the others by bins.
    assert effects.get("periodic_disturbance").signature == "spectral"
    assert effects.get("offset").signature == "binned"


def test_a_disturbance_is_reported_with_its_amplitude_before_the_moving_average():
    # Test samples 75 ms apart, as in the data: the pre-processing's 5-sample average keeps
    # 0.567 of a 1.5 Hz ripple, so a fitted (smoothed) A of 0.0283 mN was 0.05 mN recorded.
    d = SPEED * 0.075 * np.arange(50)
    folds = []
    for k in range(1, 5):
        test = IndentationSeries(SPEED, k, d / SPEED * 1000, d, _quadratic(d))
        grid = np.linspace(0.0, 300.0, 40)
        folds.append(Fold(SPEED, k, (), grid, _quadratic(grid), np.zeros_like(grid), test))
    t = d / SPEED
    ripple = [(d, 0.03 * np.sin(2 * np.pi * 1.5 * t))] * 4
    after = [(x, 0.01 * r) for x, r in ripple]
    params = np.tile([0.0283, 1.5, 0.5], (4, 1))
    fit = _effect_fit("periodic_disturbance", 4, ripple, after, params=params)
    row = gap.judge([fit], folds, effects.REGISTRY)[0]
    assert row["params"]["A"] == pytest.approx(0.0283)
    assert row["amplitude_before_smoothing_mN"] == pytest.approx(0.0283 / 0.5667, rel=1e-3)
    # At 1 / (5 × 75 ms) = 2.67 Hz the average removes the ripple: no amplitude to report.
    gone = dataclasses.replace(fit, params=np.tile([0.01, 1 / 0.375, 0.5], (4, 1)))
    assert gap.judge([gone], folds, effects.REGISTRY)[0]["amplitude_before_smoothing_mN"] is None
    # The amplitude is the median over the folds the row's genes come from (the speeds
    # that show the effect), not over every fold.
    mixed = dataclasses.replace(
        fit, params=np.array([[0.0283, 1.5, 0.5]] * 2 + [[0.1, 1.5, 0.5]] * 2)
    )
    genes = effects.REGISTRY["periodic_disturbance"].genes
    assert gap._unsmoothed_amplitude(mixed, genes, folds, [0, 1]) == pytest.approx(
        0.0283 / 0.5667, rel=1e-3
    )
    # Folds of the raw force (no moving average): the fitted A is the recorded one.
    raw = [dataclasses.replace(f, smooth_window=1) for f in folds]
    for case in (fit, gone):
        row = gap.judge([case], raw, effects.REGISTRY)[0]
        assert row["amplitude_before_smoothing_mN"] == pytest.approx(row["params"]["A"])
    # Inside the bounds nothing is flagged; f at its 0.5 Hz bound is (its null is 1 Hz), and
    # the report says so; A at 0 is its null, so it is not.
    assert row["params_at_bound"] == {}
    held = dataclasses.replace(fit, params=np.tile([0.0, 0.5, 0.5], (4, 1)))
    held = gap.judge([held], folds, effects.REGISTRY)[0]
    assert held["params_at_bound"] == {"f": "lower"}
    assert "f 0.5 [0.5, 0.5] (at its lower bound)" in report._ranking_table([held])[2]


def test_a_disturbance_at_a_frequency_bound_is_rejected_by_e_one_at_its_amplitude_cap_is_not():
    # Six folds whose left-out embryos all gain and whose ripple at the fitted frequency is
    # gone: (a)-(c) hold. At 0.5 Hz the sine makes under two periods over these 3.7 s
    # curves, a slow trend: (e) rejects it, as at 6 Hz (near the Nyquist frequency). A at
    # its 0.1 mN bound only caps the size: flagged, not judged.
    d = SPEED * 0.075 * np.arange(50)
    t = d / SPEED
    folds = []
    for k in range(1, 7):
        test = IndentationSeries(SPEED, k, t * 1000, d, _quadratic(d))
        grid = np.linspace(0.0, 300.0, 40)
        folds.append(Fold(SPEED, k, (), grid, _quadratic(grid), np.zeros_like(grid), test))

    def judged(amplitude, frequency, kept=0.01):
        ripple = [(d, amplitude * np.sin(2 * np.pi * frequency * t))] * 6
        after = [(x, kept * r) for x, r in ripple]
        params = np.tile([amplitude, frequency, 0.5], (6, 1))
        fit = _effect_fit("periodic_disturbance", 6, ripple, after, params=params)
        return gap.judge([fit], folds, effects.REGISTRY)[0]

    inside = judged(0.03, 1.5)
    assert inside["verdict"] == "accepted" and inside["params_at_bound"] == {}
    slow = judged(0.03, 0.5)
    assert slow["verdict"] == "rejected" and slow["params_at_bound"] == {"f": "lower"}
    assert slow["failed"].startswith("(e) f ended at its lower bound, 0.5 Hz: slower, a sine")
    assert slow["failed_criteria"] == ["e"] and inside["failed_criteria"] == []
    (words,) = [x for x in report._edge_lines([slow, inside]) if x]
    assert words.startswith("**periodic_disturbance gains 50.0 % and passes (a)–(c), but is")
    assert "f ended at its lower bound, 0.5 Hz: slower" in words
    # At the bound with its ripple kept: (c) fails too, so the report has no (e) words.
    kept = judged(0.03, 0.5, kept=1.0)
    assert kept["failed_criteria"] == ["c", "e"], kept["failed_criteria"]
    assert report._edge_lines([kept]) == []
    fast = judged(0.03, 6.0)
    assert fast["verdict"] == "rejected"
    assert fast["failed"].startswith("(e) f ended at its upper bound, 6 Hz: faster")
    capped = judged(0.1, 1.5)
    assert capped["verdict"] == "accepted" and capped["params_at_bound"] == {"A": "upper"}
    # Just inside the 1 % (of the log range) of 0.5 Hz it is at the bound; 2 % is not.
    span = math.log(6.0 / 0.5)
    assert judged(0.03, 0.5 * math.exp(0.009 * span))["failed"].startswith("(e)")
    assert judged(0.03, 0.5 * math.exp(0.02 * span))["verdict"] == "accepted"


def test_an_edge_names_a_bound_that_is_not_the_null():
    # A bound the null sits on is never flagged (a gene at its null is the baseline), so
    # an edge there could never reject anything; the two genes with edges have both.
    with_edges = {}
    for effect in effects.REGISTRY.values():
        for g in effect.genes:
            for side, beyond in g.edges:
                assert side in ("lower", "upper") and beyond
                assert g.null != (g.lower if side == "lower" else g.upper), g.name
                with_edges.setdefault(g.name, []).append(side)
    assert with_edges == {"f": ["lower", "upper"], "tau_r": ["lower", "upper"]}


def _offset_shown_at_100_only(**changes):
    """:func:`_two_speed_offset_fit` with a gain at 100 µm/s only: the 120 µm/s folds
    neither gain (their residuals stay) nor carry its genes raw, and their bootstrap finds
    nothing; with ``changes`` made to the fit."""
    folds, fit = _two_speed_offset_fit(
        test_rmse_after=np.array([0.05] * 6 + [0.1] * 6),
        test_transfer=np.full(12, 0.2),
        p_value=np.array([0.025] * 6 + [0.5] * 6),
    )
    residuals = fit.residual_after[:6] + fit.residual_before[6:]
    return folds, dataclasses.replace(fit, residual_after=residuals, **changes)


def test_an_effect_shown_at_one_speed_only_must_fit_the_other_with_its_genes():
    folds, shown_at_100 = _offset_shown_at_100_only()

    def judged(carried):
        held = None if carried is None else np.array([np.nan] * 6 + carried)
        fit = dataclasses.replace(shown_at_100, test_carried=held)
        return gap.judge([fit], folds, effects.REGISTRY)[0]

    unrefitted = judged(None)  # as before: a gain at every speed is asked for
    assert unrefitted["verdict"] == "rejected" and "no held-out gain" in unrefitted["failed"]
    assert unrefitted["lr_folds"] == 12  # ... and (b) is counted over every fold
    takes_it = judged([0.1005] * 6)  # the 120 µm/s folds take its genes at a 0.5 % loss
    assert takes_it["verdict"] == "accepted"
    assert takes_it["shown_at_speeds"] == [100.0]
    assert (takes_it["lr_wins"], takes_it["lr_folds"]) == (6, 6)
    assert takes_it["per_speed"]["120"]["carried_reduction_pct"] == pytest.approx(-0.5)
    assert "carried_reduction_pct" not in takes_it["per_speed"]["100"]
    (line,) = report._ranking_table([takes_it])[2:]
    assert "accepted (shown at 100 µm/s only)" in line and "not asked" in line
    # An offset (of the setup) shown at 100 µm/s, neither shown nor refuted at 120: where it
    # acts the data leave open, and the report says so; the verdict stands.
    assert takes_it["scope"] == "undetermined"
    (words,) = [x for x in report._undetermined_lines([takes_it]) if x]
    assert "**Where offset acts is undetermined**: it is shown at 100 µm/s only" in words
    assert "at 120 µm/s its genes neither gain nor lose" in words
    refutes = judged([0.103] * 6)  # a 3 % loss on every embryo: the data speak against it
    assert "rises by more than 1 %" in refutes["shared_failed"]
    assert refutes["per_speed"]["120"]["carried_loss_p_value"] == pytest.approx(1 / 64)
    # ... and is named speed-specific: (b) and (c) pass where it is shown. Taken at 100 µm/s
    # alone, the mean held-out RMSE goes from 0.1 to (0.05 + 0.1) / 2: 25 %.
    assert refutes["speed_specific"] and refutes["refuted_at_speeds"] == [120.0]
    assert refutes["speed_specific_reduction_pct"] == pytest.approx(25.0)
    # An offset is of the setup, which the sessions recording each speed need not share: it
    # is accepted at 100 µm/s only, with the gain of the effect there and not at 120 µm/s.
    assert refutes["verdict"] == "accepted" and refutes["failed"] is None
    assert refutes["accepted_at_speeds"] == [100.0] and refutes["scope"] == "some speeds"
    assert report._undetermined_lines([refutes]) == []
    assert refutes["heldout_rmse_after_mN"] == pytest.approx(0.075)
    assert refutes["reduction_pct"] == pytest.approx(25.0)
    # The shared model's own 120 µm/s prediction (0.5 % better there, too little to show)
    # is kept apart; the speed-specific gain takes the before model there.
    slight = dataclasses.replace(
        shown_at_100,
        test_rmse_after=np.array([0.05] * 6 + [0.0995] * 6),
        test_carried=np.array([np.nan] * 6 + [0.103] * 6),
    )
    slight = gap.judge([slight], folds, effects.REGISTRY)[0]
    assert slight["accepted_at_speeds"] == [100.0]
    assert slight["reduction_pct"] == pytest.approx(25.0)
    assert slight["shared_reduction_pct"] == pytest.approx(25.25)
    assert slight["shared_heldout_rmse_after_mN"] == pytest.approx(0.07475)
    (words,) = [x for x in report._speed_specific_lines([refutes], gap.THRESHOLDS) if x]
    assert "**Speed-specific: offset** is shown at 100 µm/s" in words
    assert "refuted at 120 µm/s" in words and "**accepted at 100 µm/s only**" in words
    assert "removes 25.0 % of the whole held-out gap" in words
    (line,) = report._ranking_table([refutes])[2:]
    assert "accepted (its gain here with the effect at 100 µm/s only: speed-specific" in line

    # The same numbers for an effect of the embryo: its mechanics do not change with the
    # session, so the speeds' disagreement rejects it.
    def stiffening(carried):  # the same fit, as an effect of the embryo
        fit = dataclasses.replace(
            shown_at_100,
            effect="stiffening",
            params=np.zeros((12, 1)),
            test_carried=np.array([np.nan] * 6 + carried),
        )
        return gap.judge([fit], folds, effects.REGISTRY)[0]

    stiff = stiffening([0.103] * 6)
    assert stiff["verdict"] == "rejected" and "rises by more than 1 %" in stiff["failed"]
    assert stiff["speed_specific"] and stiff["accepted_at_speeds"] is None
    assert stiff["reduction_pct"] == pytest.approx(stiff["shared_reduction_pct"])
    (words,) = [x for x in report._speed_specific_lines([stiff], gap.THRESHOLDS) if x]
    assert "remove 25.0 % of the held-out gap" in words and "effect of the embryo" in words
    assert not takes_it["speed_specific"] and takes_it["refuted_at_speeds"] == []
    assert report._speed_specific_lines([takes_it], gap.THRESHOLDS) == []
    # A 2.7 % loss of the mean, all of it one embryo's, the other five a little better: the
    # embryos do not bear the loss out (p = 1/2), so it does not refute the effect.
    one_embryo = judged([0.118] + [0.0996] * 5)
    assert one_embryo["per_speed"]["120"]["carried_reduction_pct"] == pytest.approx(
        -2.667, abs=1e-3
    )
    assert one_embryo["per_speed"]["120"]["carried_loss_p_value"] == pytest.approx(0.5)
    assert one_embryo["verdict"] == "accepted"
    # The same acceptance for an effect of the embryo acts at every speed: its mechanics do
    # not change with the session.
    embryo = stiffening([0.1005] * 6)
    assert embryo["verdict"] == "accepted" and embryo["scope"] == "every speed"
    # With four embryos at 120 µm/s the test can never reach p 0.05 (1/16 at best): there a
    # loss over 1 % refutes as it did before the test, even a uniform 3 % one (p 1/16).
    fit = dataclasses.replace(shown_at_100, test_carried=np.array([np.nan] * 6 + [0.103] * 6))
    few = {
        f.name: v[:10] if isinstance(v, (np.ndarray, list)) else v
        for f in dataclasses.fields(fit)
        for v in [getattr(fit, f.name)]
    }
    few = gap.judge([gap.EffectFit(**few)], folds[:10], effects.REGISTRY)[0]
    assert few["per_speed"]["120"]["carried_loss_p_value"] == pytest.approx(1 / 16)
    assert few["accepted_at_speeds"] == [100.0] and "rises by more than 1 %" in few["shared_failed"]
    assert few["speed_specific"] and few["refuted_at_speeds"] == [120.0]
    # A refit whose simulation failed under those genes (a prestress that folds the mesh)
    # is rejected for that, not reported as a loss.
    folded = judged([0.1] * 5 + [np.nan])
    assert folded["verdict"] == "rejected"
    assert "a simulation failed at 120 µm/s on embryo 5 of 6: it collapsed" in folded["failed"]
    assert (
        "failed at 120 µm/s on embryos 3, 4, 5 of 6:" in judged([0.1] * 3 + [np.nan] * 3)["failed"]
    )
    # A held-out prediction that failed at 120 µm/s does not make it a speed that "does not
    # show" the effect: it is rejected.
    after = shown_at_100.test_rmse_after.copy()
    after[7] = np.nan
    failed = dataclasses.replace(shown_at_100, test_rmse_after=after, test_carried=np.full(12, 0.1))
    failed = gap.judge([failed], folds, effects.REGISTRY)[0]
    assert failed["verdict"] == "rejected" and "prediction failed" in failed["failed"]


def test_a_rejection_that_rests_on_a_failed_simulation_is_flagged_and_stands():
    def judged(carried_120, **changes):
        carried = np.array([np.nan] * 6 + carried_120)
        folds, fit = _offset_shown_at_100_only(test_carried=carried, **changes)
        return gap.judge([fit], folds, effects.REGISTRY)[0]

    # The 120 µm/s folds take its genes at a 0.5 % loss, but the last embryo's cell failed
    # there: rejected for that, and flagged, as the five that held would take it.
    folded = judged([0.1005] * 5 + [np.nan])
    assert folded["verdict"] == "rejected" and folded["failed_criteria"] == ["a"]
    assert "a simulation failed at 120 µm/s on embryo 5 of 6" in folded["failed"]
    assert folded["rests_on_failed_simulation"]
    (words,) = [x for x in report._failed_simulation_lines([folded]) if x]
    assert words.startswith("**offset's rejection rests on a failed simulation**: shown at")
    assert "read it as undecided rather than refuted" in words
    assert report._undecided([folded]) == (
        " (but the rejection of offset rests on a failed simulation, above)"
    )
    # The five that held refute it (a 3 % loss on each, p 1/32): not the failure's doing.
    refuted = judged([0.103] * 5 + [np.nan])
    assert refuted["verdict"] == "rejected" and not refuted["rests_on_failed_simulation"]
    # It also fails (b) where it is shown: the failure alone does not decide it.
    weak = judged([0.1005] * 5 + [np.nan], p_value=np.full(12, 0.5))
    assert weak["failed_criteria"] == ["a", "b"] and not weak["rests_on_failed_simulation"]
    # Nothing failed: nothing rests on a failure, accepted or not.
    assert not judged([0.1005] * 6)["rests_on_failed_simulation"]
    assert report._failed_simulation_lines([refuted, weak]) == []
    assert report._undecided([refuted, weak]) == ""
    assert report._undecided([folded, {**folded, "effect": "prestress"}]) == (
        " (but the rejections of offset and prestress rest on failed simulations, above)"
    )
    # Cut to the embryos that held, the entry agrees with itself.
    entry = gap._without_failed(folded["per_speed"]["120"])
    assert entry["embryos"] == [0, 1, 2, 3, 4]
    assert len(entry["heldout_rmse_before_per_embryo_mN"]) == 5
    assert entry["carried_reduction_pct"] == pytest.approx(-0.5)
    assert entry["carried_loss_p_value"] == pytest.approx(1 / 32)


def test_an_ambiguous_pair_shown_at_one_speed_and_taken_at_the_other_has_its_scope_open():
    # Two effects of the setup, each shown at 100 µm/s only with close gains, whose genes
    # the 120 µm/s folds take at a 0.5 % loss: ambiguous, and where they act undetermined.
    folds, base = _two_speed_offset_fit(
        test_rmse_after=np.array([0.05] * 6 + [0.1] * 6),
        test_transfer=np.full(12, 0.2),
        p_value=np.array([0.025] * 6 + [0.5] * 6),
        test_carried=np.array([np.nan] * 6 + [0.1005] * 6),
    )
    base = dataclasses.replace(
        base, residual_after=base.residual_after[:6] + base.residual_before[6:]
    )
    filt = dataclasses.replace(
        base,
        effect="sensor_filter",
        params=np.zeros((12, 1)),
        test_rmse_after=np.array([0.055] * 6 + [0.1] * 6),
    )
    ranking = gap.judge([base, filt], folds, effects.REGISTRY)
    assert [r["verdict"] for r in ranking] == ["ambiguous", "ambiguous"]
    assert [r["scope"] for r in ranking] == ["undetermined", "undetermined"]
    words = [x for x in report._undetermined_lines(ranking) if x]
    assert len(words) == 2 and "(ambiguous, as in the table)" in words[0]
    # (c) was not asked at 120 µm/s, which does not show them: not for a weak gain there.
    assert all("not asked: the gain" not in line for line in report._ranking_table(ranking))
    assert words[1].startswith("**Where sensor_filter acts is undetermined**")


def test_an_effect_accepted_at_every_speed_comes_before_one_accepted_at_some_speeds():
    # A filter shown at 100 µm/s only (25 % of the whole gap there) and refuted at 120; an
    # offset that gains 10 % at both speeds and carries: the offset is accepted, the filter
    # is left for a later round, its gain still named at 100 µm/s.
    folds, one_speed = _two_speed_offset_fit(
        test_rmse_after=np.array([0.05] * 6 + [0.1] * 6),
        test_transfer=np.full(12, 0.2),
        p_value=np.array([0.025] * 6 + [0.5] * 6),
    )
    one_speed = dataclasses.replace(
        one_speed,
        effect="sensor_filter",
        params=np.zeros((12, 1)),
        residual_after=one_speed.residual_after[:6] + one_speed.residual_before[6:],
        test_carried=np.array([np.nan] * 6 + [0.103] * 6),
    )
    _, every = _two_speed_offset_fit(
        test_rmse_after=np.full(12, 0.09), test_transfer=np.full(12, 0.09)
    )
    alone = gap.judge([one_speed], folds, effects.REGISTRY)[0]
    assert alone["verdict"] == "accepted" and alone["accepted_at_speeds"] == [100.0]
    ranking = gap.judge([one_speed, every], folds, effects.REGISTRY)
    by = {r["effect"]: r for r in ranking}
    assert by["offset"]["verdict"] == "accepted" and by["offset"]["accepted_at_speeds"] is None
    assert by["offset"]["scope"] == "every speed" and by["sensor_filter"]["scope"] is None
    assert [r["effect"] for r in ranking] == ["sensor_filter", "offset"]  # ranked by gain
    filt = by["sensor_filter"]
    assert (
        filt["verdict"] == "rejected" and "(d) offset is accepted at every speed" in filt["failed"]
    )
    assert filt["gain_at_speeds"] == [100.0] and filt["accepted_at_speeds"] is None
    assert filt["reduction_pct"] == pytest.approx(25.0)
    (words,) = [x for x in report._speed_specific_lines([filt], gap.THRESHOLDS) if x]
    assert "but it is rejected there: (d) offset is accepted at every speed" in words
    (line,) = report._ranking_table([filt])[2:]
    assert "rejected — (d)" in line and "its gain here with the effect at 100 µm/s only" in line
    # In a later round the arm is the accepted effect plus one more: its origin is the
    # one it adds, the first being already in the before model at every speed.
    assert effects.compose(effects.get("stiffening"), effects.get("offset")).origin == "setup"
    assert effects.compose(effects.get("offset"), effects.get("relaxation")).origin == "embryo"


def test_the_paired_sign_flip_test_has_its_exact_null_distribution():
    # Every embryo improves: only the identity flip reaches the mean seen, p = 2⁻ⁿ.
    assert gap.paired_gain_p(np.full(10, 0.1), np.full(10, 0.09)) == pytest.approx(2.0**-10)
    # No change at all is no evidence: every flip ties.
    assert gap.paired_gain_p(np.full(6, 0.1), np.full(6, 0.1)) == 1.0
    # Four better by 1, one worse by 1: the flips with at least four of five positive.
    assert gap.paired_gain_p([1, 1, 1, 1, 1], [0, 0, 0, 0, 2]) == pytest.approx(6 / 32)
    # A brute count over the flips of a random case, and the seeded draws beyond 16 embryos.
    gen = np.random.default_rng(5)
    fall = gen.normal(0.01, 0.02, 12)
    flips = [np.mean(np.array(s) * fall) for s in itertools.product([-1, 1], repeat=12)]
    brute = np.mean(np.array(flips) >= fall.mean() - 1e-15)
    assert gap.paired_gain_p(fall, np.zeros(12)) == pytest.approx(brute, abs=1e-12)
    many = gen.normal(0.005, 0.02, 18)
    exact = gap.paired_gain_p(many, np.zeros(18), exact_up_to=18)
    drawn = gap.paired_gain_p(many, np.zeros(18))
    assert drawn == pytest.approx(exact, abs=0.01)
    assert drawn == gap.paired_gain_p(many, np.zeros(18))  # seeded
    assert math.isnan(gap.paired_gain_p([0.1, np.nan], [0.1, 0.1]))
    with pytest.raises(ValueError, match="exact_up_to must be ≤ 24"):
        gap.paired_gain_p(many, np.zeros(18), exact_up_to=30)
    with pytest.raises(ValueError, match=r"expected \[n\] RMSEs"):
        gap.paired_gain_p(np.zeros((2, 3)), np.zeros((2, 3)))


def test_a_speed_shows_an_effect_only_where_its_left_out_embryos_bear_the_gain_out():
    def shown(after_100):
        after = np.array(list(after_100) + [0.05] * 6)  # 120 µm/s: halved on every embryo
        folds, fit = _two_speed_offset_fit(test_rmse_after=after)
        return gap.shown_at(fit, folds), gap.judge([fit], folds, effects.REGISTRY)[0]

    # 2 % on every embryo at 100 µm/s: under the old fixed 5 %, but borne out (p = 1/64).
    speeds, row = shown([0.098] * 6)
    assert speeds == [100.0, 120.0] and row["verdict"] == "accepted"
    assert row["per_speed"]["100"]["heldout_p_value"] == pytest.approx(1 / 64)
    assert row["per_speed"]["100"]["heldout_rmse_after_per_embryo_mN"] == [0.098] * 6
    # A 10 % gain of the mean, all of it one embryo's: five of six get worse.
    speeds, row = shown([0.0] + [0.108] * 5)
    assert speeds == [120.0]
    assert row["per_speed"]["100"]["heldout_p_value"] > 0.05
    assert row["verdict"] == "rejected" and "bear out" in row["failed"]
    # Borne out but negligible: 0.5 % on every embryo is below the floor.
    assert shown([0.0995] * 6)[0] == [120.0]


def test_a_speed_shows_an_effect_by_its_shape_only_where_the_rule_is_set():
    # No plain gain at 100 µm/s (the embryos' own stiffness hides it), a 10 % shape gain on
    # every embryo there; 120 µm/s: both halved.
    after = np.array([0.1] * 6 + [0.05] * 6)
    shape_after = np.array([0.018] * 6 + [0.01] * 6)
    folds, fit = _two_speed_offset_fit(
        test_rmse_after=after, test_shape_before=np.full(12, 0.02), test_shape_after=shape_after
    )
    assert gap.shown_at(fit, folds) == [120.0]  # off by default: the shape is reported only
    row = gap.judge([fit], folds, effects.REGISTRY)[0]
    assert row["verdict"] == "rejected" and "no held-out gain of 1 % that" in row["failed"]
    assert row["per_speed"]["100"]["shape_reduction_pct"] == pytest.approx(10.0)
    assert row["per_speed"]["100"]["shown_by_shape"] is False
    assert row["per_speed"]["100"]["shape_rmse_after_per_embryo_mN"] == [0.018] * 6
    five, twenty = gap.with_shape_gain(5.0), gap.with_shape_gain(20.0)
    assert gap.shown_at(fit, folds, five) == [100.0, 120.0]
    assert gap.shown_at(fit, folds, twenty) == [120.0]  # 10 % is under 20 %
    row = gap.judge([fit], folds, effects.REGISTRY, five)[0]
    assert row["verdict"] == "accepted" and row["shown_at_speeds"] == [100.0, 120.0]
    assert row["per_speed"]["100"]["shown_by_shape"] is True
    assert row["per_speed"]["120"]["shown_by_shape"] is False  # the plain gain shows it there
    failed = gap.judge([fit], folds, effects.REGISTRY, twenty)[0]["failed"]
    assert "no held-out gain of 1 % (nor of 20 % of the shape) that" in failed
    # The same 10 % of the mean, all of it one embryo's: the embryos do not bear it out.
    one = dataclasses.replace(fit, test_shape_after=np.array([0.008] + [0.02] * 5 + [0.01] * 6))
    assert row["per_speed"]["100"]["shape_p_value"] == pytest.approx(1 / 64)
    assert gap.shown_at(one, folds, five) == [120.0]
    # A fit without shape errors (older checkpoints) is shown by its plain gain alone.
    bare = dataclasses.replace(fit, test_shape_before=None, test_shape_after=None)
    assert gap.shown_at(bare, folds, five) == [120.0]
    # The report says whether the shape was judged, and which speed it alone showed.
    judged = report._shape_lines([row], five)
    assert "**judged**" in judged[1] and "5 % at least" in judged[1]
    assert "10.0 %, p 0.016, *shown by the shape*" in judged[-1]
    assert "**reported, not judged**" in report._shape_lines([row], gap.THRESHOLDS)[1]
    (line,) = report._ranking_table([row])[2:]
    assert "100: 0.0 %, paired p 1; shown by the shape, 10.0 %" in line
    for bad in (0.0, -5.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="shape gain must be a finite percentage > 0"):
            gap.with_shape_gain(bad)
