"""Mechanical candidate effects in the diagnosis: simulated anew from a curve's baseline genes,
exactly the baseline at the null, batched, tabulated for the bootstrap, found by a joint refit."""

import dataclasses

import numpy as np
import pytest
import torch
from standin import PowerLaw, best_on_grid, folds_of

from torchcell import ga
from torchcell.diagnose import effects, gap, joint, report
from torchcell.diagnose.synthetic import make_dataset
from torchcell.forces import ModelConfig
from torchcell.mesh import build_mesh
from torchcell.params import make_params
from torchcell.simulate import simulate

SPEED = 100.0
TRUE_A, TRUE_P, TRUE_BETA = 0.3, 1.5, 60.0


def _truth(d):
    return TRUE_A * (d / 100.0) ** TRUE_P * (1 + TRUE_BETA / 100 * (d / 300.0) ** 2)


def _folds(n=4):
    return folds_of(_truth, n)


def _absorbed_baseline(folds):
    """The best unstiffened power law: it absorbs what it can of the stiffening into p."""
    return best_on_grid(
        PowerLaw(folds), folds, np.linspace(0.1, 0.8, 141), np.linspace(1.0, 3.0, 201)
    )


def test_a_mechanical_effect_is_simulated_from_the_curves_genes_and_is_the_baseline_at_null():
    base = _absorbed_baseline(_folds(2))
    stiff = effects.get("stiffening")
    curve = base.curve(0, torch.linspace(0, 300, 7).double())
    assert torch.allclose(stiff.apply(curve, stiff.null(2)), gap.grid_curve(curve).expand(2, -1))
    values = torch.tensor([[TRUE_BETA]], dtype=torch.float64)
    d = curve.query_d
    expected = base.params[0, 0] * (d / 100) ** base.params[0, 1] * (1 + 0.6 * (d / 300) ** 2)
    assert torch.allclose(stiff.apply(curve, values)[0], expected, rtol=1e-3)
    bare = effects.Curve(SPEED, base.t_s, base.force_mN[0], d)  # no genes: refused clearly
    with pytest.raises(ValueError, match="stiffening.*mechanical.*baseline genes"):
        stiff.apply(bare, values)


def test_evaluating_many_curves_at_once_equals_each_alone_and_a_table_is_exact_at_its_nodes():
    base = _absorbed_baseline(_folds(3))
    stiff = effects.get("stiffening")
    curves = [base.curve(k, torch.linspace(0, 300, 9).double()) for k in range(3)]
    values = torch.tensor([[0.0], [25.0], [100.0]], dtype=torch.float64)
    together = effects.evaluate(stiff, curves, values)
    alone = torch.cat([stiff.apply(c, values[i : i + 1]) for i, c in enumerate(curves)])
    assert torch.equal(together, alone)
    table = effects.tabulate(stiff, curves, nodes=5)  # β = 0, 25, 50, 75, 100
    assert torch.allclose(effects.evaluate(stiff, table, values), together, atol=1e-12)
    between = torch.tensor([[12.5]] * 3, dtype=torch.float64)  # linear in β: exact too
    assert torch.allclose(
        effects.evaluate(stiff, table, between), effects.evaluate(stiff, curves, between)
    )


def test_a_composed_effects_table_holds_its_mechanical_part_and_the_output_acts_after():
    # Round 2 after an accepted output effect: the bootstrap tabulates the composed effect.
    base = _absorbed_baseline(_folds(2))
    both = effects.compose(effects.get("periodic_disturbance"), effects.get("stiffening"))
    curves = [base.curve(k, torch.linspace(0, 300, 9).double()) for k in range(2)]
    table = effects.tabulate(both, curves, nodes=5)  # β = 0, 25, 50, 75, 100
    values = torch.tensor([[0.02, 1.5, 0.5, 50.0], [0.01, 1.0, 0.0, 12.5]], dtype=torch.float64)
    exact = effects.evaluate(both, curves, values)
    assert torch.allclose(effects.evaluate(both, table, values), exact, atol=1e-12)
    ripple = effects.evaluate(both, curves, values * torch.tensor([1.0, 1.0, 1.0, 0.0]))
    assert not torch.allclose(ripple, exact)  # the table's β is used, not its null
    # Rows that share a curve (a bootstrap's replicates) are read and transformed at once,
    # as each would be alone.
    rows = [table[0], table[1], table[0]]
    three = torch.cat([values, values[:1] * torch.tensor([0.5, 2.0, 1.0, 1.5])])
    alone = torch.cat([effects.evaluate(both, [c], three[i : i + 1]) for i, c in enumerate(rows)])
    assert torch.allclose(effects.evaluate(both, rows, three), alone, atol=1e-12)
    with pytest.raises(ValueError, match="no mechanical genes"):
        effects.tabulate(effects.get("offset"), curves)


def test_a_tables_error_vanishes_at_its_nodes_and_falls_as_the_square_of_its_spacing():
    # Multilinear interpolation is second order: the RMS error between nodes falls as h²
    # (h the node spacing in unit coordinates). The stand-in's relaxation arm is linear in
    # k_r and smooth but not linear in ln τ_r, so the error is τ_r's.
    base = _absorbed_baseline(_folds(2))
    relax = effects.get("relaxation")
    curves = [base.curve(k, torch.linspace(0, 300, 9).double()) for k in range(2)]
    nodes = torch.tensor([[0.25, 0.5], [1.0, 0.75]], dtype=torch.float64)
    error, change = effects.table_error(relax, curves, nodes, nodes=5)
    assert error.shape == change.shape == (2, 2)
    assert error.max() < 1e-12 and change.min() > 1e-3  # exact where the effect acts
    u = torch.rand(64, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    h = np.array([1 / 8, 1 / 16, 1 / 32])
    rms = [
        float(
            effects.table_error(relax, curves, u, nodes=round(1 / x) + 1)[0].square().mean().sqrt()
        )
        for x in h
    ]
    order = np.polyfit(np.log(h), np.log(rms), 1)[0]
    assert 1.8 < order < 2.2, (rms, order)
    with pytest.raises(ValueError, match=r"u must be \[m, 2\] unit coordinates"):
        effects.table_error(relax, curves, u[:, :1])
    with pytest.raises(ValueError, match=r"in \[0, 1\]; got shape \(64, 2\), values in \[1"):
        effects.table_error(relax, curves, u + 1)


def test_a_two_gene_table_is_exact_at_its_nodes_and_multilinear_between():
    base = _absorbed_baseline(_folds(2))
    relax = effects.get("relaxation")
    curves = [base.curve(k, torch.linspace(0, 300, 9).double()) for k in range(2)]
    table = effects.tabulate(relax, curves, nodes=5)
    assert table[0].table[2].shape[0] == 25  # 5 k_r × 5 tau_r nodes
    assert effects.tabulate(relax, curves[:1])[0].table[2].shape[0] == 289  # 17 × 17 by default
    u = torch.tensor([[0.25, 0.5], [1.0, 0.75], [0.0, 0.0]], dtype=torch.float64)  # nodes
    at_nodes = relax.decode(u)
    exact = effects.evaluate(relax, curves[:1] * 3, at_nodes)
    assert torch.allclose(effects.evaluate(relax, table[:1] * 3, at_nodes), exact, atol=1e-12)
    linear = relax.decode(torch.tensor([[0.6, 0.5]], dtype=torch.float64))  # in k_r only
    assert torch.allclose(
        effects.evaluate(relax, table[1:], linear), effects.evaluate(relax, curves[1:], linear)
    )
    # Anywhere else: the bilinear mix of the four surrounding nodes' curves.
    off = relax.decode(torch.tensor([[0.6, 0.4]], dtype=torch.float64))  # w = 0.4 and 0.6
    corners = torch.tensor([[0.5, 0.25], [0.5, 0.5], [0.75, 0.25], [0.75, 0.5]]).double()
    weights = torch.tensor([0.6 * 0.4, 0.6 * 0.6, 0.4 * 0.4, 0.4 * 0.6]).double()
    node_curves = effects.evaluate(relax, curves[1:] * 4, relax.decode(corners))
    bilinear = (weights[:, None] * node_curves).sum(0)
    assert torch.allclose(effects.evaluate(relax, table[1:], off)[0], bilinear, atol=1e-12)
    assert not torch.allclose(bilinear, effects.evaluate(relax, curves[1:], off)[0])


def test_a_joint_refit_recovers_a_stiffening_the_baseline_absorbed():
    folds = _folds()
    base = _absorbed_baseline(folds)
    stiff = effects.get("stiffening")
    outer = ga.GAConfig(population=12, max_generations=10, tolerance=0.0)
    inner = ga.GAConfig(population=8, max_generations=4, tolerance=0.0)
    fit = joint.joint_refit(
        base, [stiff], outer, inner, seed=0, spread=0.1, polish=10, log=lambda *_: None
    )
    assert (fit.mse["stiffening"] < 1e-3 * fit.mse[None]).all()
    assert torch.allclose(
        fit.values["stiffening"][:, 0], torch.tensor(TRUE_BETA).double(), rtol=0.05
    )
    assert torch.allclose(
        fit.after["stiffening"].params[:, 1], torch.tensor(TRUE_P).double(), rtol=0.02
    )
    # Judged like any effect: the held-out curve is the stiffened simulation.
    jacobian = gap.baseline_jacobian(fit.before)
    cfg = ga.GAConfig(population=12, max_generations=6, tolerance=0.0)
    judged = gap.assess(
        fit.before, fit.after["stiffening"], stiff, fit.values["stiffening"],
        fit.mse[None], fit.mse["stiffening"], cfg, seed=0, n_rep=9, jacobian=jacobian,
    )  # fmt: skip
    assert (judged.test_rmse_after < 0.05 * judged.test_rmse_before).all()
    assert (judged.p_value <= 0.1).all()  # the smallest p of 9 replicates


def test_composing_a_mechanical_and_an_output_effect_simulates_then_transforms():
    base = _absorbed_baseline(_folds(1))
    stiff, offset = effects.get("stiffening"), effects.get("offset")
    both = effects.compose(stiff, offset)
    assert both.kind == "mechanical" and both.name == "stiffening+offset"
    curve = base.curve(0, torch.linspace(0, 300, 7).double())
    beta = torch.tensor([[40.0]], dtype=torch.float64)
    shift = torch.tensor([[0.0, 0.02]], dtype=torch.float64)
    out = both.apply(curve, torch.cat([beta, shift], 1))
    assert torch.allclose(out, stiff.apply(curve, beta) + 0.02, atol=1e-9)


def test_a_mechanical_effect_at_some_speeds_only_sets_its_null_at_the_others():
    folds = _folds(1) + folds_of(_truth, 1, speed=120.0)
    base = _absorbed_baseline(folds)
    stiff = effects.get("stiffening")
    at_120 = effects.at_speeds(stiff, [120.0])
    assert at_120.name == "stiffening@120" and at_120.kind == "mechanical" and at_120.post is None
    at, other = (base.curve(k, torch.linspace(0, 300, 9).double()) for k in (1, 0))
    beta = torch.tensor([[TRUE_BETA]], dtype=torch.float64)
    assert torch.equal(at_120.apply(at, beta), stiff.apply(at, beta))
    assert torch.equal(at_120.apply(other, beta), stiff.apply(other, stiff.null()))
    assert not torch.allclose(stiff.apply(other, beta), stiff.apply(other, stiff.null()))
    # In one batch, and read from a table as the bootstrap reads it: the same.
    curves, values = [other, at], beta.expand(2, -1)
    together = effects.evaluate(at_120, curves, values)
    assert torch.equal(together, torch.cat([at_120.apply(c, beta) for c in curves]))
    table = effects.tabulate(at_120, curves, nodes=5)
    assert torch.allclose(effects.evaluate(at_120, table, values), together, atol=1e-12)
    # Composed with an output effect at every speed, the offset acts at both.
    both = effects.compose(at_120, effects.get("offset"))
    shift = torch.tensor([[0.0, 0.02]], dtype=torch.float64)
    out = both.apply(other, torch.cat([beta, shift], 1))
    assert torch.allclose(out, stiff.apply(other, stiff.null()) + 0.02, atol=1e-9)
    # Its extension columns need each row's speed.
    with pytest.raises(ValueError, match="'beta' acts at 120 µm/s only"):
        at_120.mechanics(beta)


@pytest.mark.parametrize(
    "name, values",
    [
        ("stiffening", {"beta": 50.0}),
        ("prestress", {"p0": 1e-3}),
        ("holder_compliance", {"c_h": 0.05}),
    ],
)
def test_a_synthetic_cohort_with_a_hidden_mechanical_effect_is_its_simulation(name, values):
    base = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)
    mesh = build_mesh(4, 8, dtype=torch.float64)
    clean = dict(scatter=0.0, noise_mN=0.0, seed=3, n_embryos=1, dt=1e-2)
    null = make_dataset({100.0: base}, mesh, None, None, **clean)
    hidden = make_dataset({100.0: base}, mesh, name, values, **clean)
    inside = null.index[1:-6]  # before the penetration's collapse
    effect = effects.get(name)
    ext = effect.mechanics(torch.tensor([[values[g.name] for g in effect.genes]]))
    row = torch.cat([base[None], ext], 1)
    d = torch.tensor(hidden["deformation_um"].to_numpy()[inside])
    expected = simulate(row, 100.0, d, mesh, ModelConfig(), dt=1e-2).force[0] / 1000
    assert np.allclose(hidden["force_mN"].to_numpy()[inside], expected.numpy(), rtol=1e-9)
    assert not np.allclose(
        hidden["force_mN"].to_numpy()[inside], null["force_mN"].to_numpy()[inside], rtol=1e-3
    )


def _two_speed_fit(folds, beta: float):
    """A joint fit of the stand-in on ``folds`` whose baseline and stiffening arms both sit
    at the best unstiffened power law, the stiffening arm's β at ``beta``."""
    base = _absorbed_baseline(folds)
    stiff = effects.get("stiffening")
    values = torch.full((len(folds), 1), beta, dtype=torch.float64)
    mse = torch.ones(len(folds), dtype=torch.float64)
    return joint.JointFit(
        base, {"stiffening": base}, {"stiffening": values}, {None: mse, "stiffening": mse},
        {}, {"stiffening": stiff},
    )  # fmt: skip


def test_the_carried_refit_moves_the_baseline_genes_under_the_held_effect():
    folds = folds_of(_truth, 5) + folds_of(_truth, 5, 120.0)  # p ≥ 2⁻⁵
    stiff = effects.get("stiffening")
    jf = _two_speed_fit(folds, beta=0.0)
    speeds = [f.speed for f in folds]
    # Held at the 100 µm/s folds' β: (60, …, 60, 0, …, 0) -> 60 everywhere.
    values = torch.tensor([[TRUE_BETA]] * 5 + [[0.0]] * 5, dtype=torch.float64)
    held = gap.carried_genes(stiff, values, speeds, [100.0])
    assert torch.equal(held, torch.full((10, 1), TRUE_BETA, dtype=torch.float64))
    quiet = lambda *_: None  # noqa: E731
    refit, _ = joint.carried_refit(jf, "stiffening", held, iterations=15, log=quiet)
    # Under the true β the power law's genes go back to the truth's in every fold ...
    assert torch.allclose(refit.params[:, 0], torch.tensor(TRUE_A).double(), rtol=0.02)
    assert torch.allclose(refit.params[:, 1], torch.tensor(TRUE_P).double(), rtol=0.02)
    # ... and with β held at 0 they stay an unstiffened power law: the held gene did not move.
    plain, _ = joint.carried_refit(jf, "stiffening", 0 * held, iterations=15, log=quiet)
    assert (plain.params[:, 1] - TRUE_P).abs().min() > 0.1
    # The held-out RMSE of the refit, for the judge to read at the speeds the genes go to.
    fit = gap.EffectFit(
        "stiffening", values.numpy(), *[np.ones(10)] * 2, np.full(10, 0.1), np.array([0.05] * 5 + [0.1] * 5),
        np.zeros(10), np.zeros(10), np.zeros(10), [], [],
    )  # fmt: skip
    judged = gap.with_carried(fit, stiff, refit, held)
    assert (judged.test_carried < 0.01).all()  # it fits the 120 µm/s embryos too
    # The report makes that refit wherever some speed shows the effect, not where none does.
    jf.values["stiffening"] = values
    made = report._carried(jf, fit, None, 15, quiet).test_carried
    np.testing.assert_array_equal(made, judged.test_carried)
    nowhere = dataclasses.replace(fit, test_rmse_after=np.full(10, 0.1))
    assert report._carried(jf, nowhere, None, 15, quiet) is nowhere
    # Shown at 100 µm/s by its shape's gain alone: carried as above where the verdicts read
    # the shape (the same thresholds), not where they do not.
    shaped = dataclasses.replace(
        nowhere,
        test_shape_before=np.full(10, 0.02),
        test_shape_after=np.array([0.01] * 5 + [0.02] * 5),
    )
    assert report._carried(jf, shaped, None, 15, quiet) is shaped
    by_shape = report._carried(jf, shaped, None, 15, quiet, gap.with_shape_gain(5.0))
    np.testing.assert_array_equal(by_shape.test_carried, judged.test_carried)
    # Shown at both speeds, each takes the other's genes: β 0 from 120 µm/s cannot fit the
    # stiffened embryos at 100 µm/s, β 60 from 100 µm/s fits those at 120 µm/s.
    everywhere = dataclasses.replace(fit, test_rmse_after=np.full(10, 0.05))
    both = report._carried(jf, everywhere, None, 15, quiet).test_carried
    assert (both[5:] < 0.01).all() and (both[:5] > 0.01).all()


def _on_top_of_stiffening(folds, candidate, outer, inner, **refit):
    """Round 2 of a diagnosis that accepted stiffening (β at the truth's) on ``folds``:
    the absorbed baseline and the joint refit of ``candidate`` on top of it."""
    base = _absorbed_baseline(folds)
    given = torch.full((len(folds), 1), TRUE_BETA, dtype=torch.float64)
    jf = joint.joint_refit(
        base, [effects.get(candidate)], outer, inner, seed=0, given=effects.get("stiffening"),
        given_values=given, log=lambda *_: None, **refit,
    )  # fmt: skip
    return base, jf


def _assess_on_top_of_stiffening(jf, name, cfg, n_rep):
    """The round-2 evidence for arm ``name`` of ``jf`` (:func:`_on_top_of_stiffening`)."""
    stiff = effects.get("stiffening")
    jacobian = gap.baseline_jacobian(jf.before, effect=stiff, values=jf.values[None])
    arm = jf.effects[name]
    return gap.assess(
        jf.before, jf.after[name], arm, jf.values[name], jf.mse[None], jf.mse[name], cfg,
        seed=0, n_rep=n_rep, jacobian=jacobian, given=stiff,
        values_before=effects.with_null_rest(arm, jf.values[None]),
    )  # fmt: skip


def test_after_a_mechanical_effect_is_accepted_an_output_effect_is_refitted_on_top():
    # Round 2 of a diagnosis that accepted stiffening: every arm is then mechanical (the
    # composed stiffening+offset simulates, then shifts), and the bootstrap refits the
    # given stiffening too.
    outer = ga.GAConfig(population=4, max_generations=2, tolerance=0.0)
    inner = ga.GAConfig(population=6, max_generations=2, tolerance=0.0)
    _, jf = _on_top_of_stiffening(_folds(2), "offset", outer, inner, polish=3)
    both = jf.effects["stiffening+offset"]
    assert both.kind == "mechanical"
    # The given stiffening is kept (the before arm fits at least as well as the power law
    # alone), and the composed arm contains it.
    assert (jf.mse["stiffening+offset"] <= jf.mse[None]).all()
    cfg = ga.GAConfig(population=6, max_generations=2, tolerance=0.0)
    judged = _assess_on_top_of_stiffening(jf, "stiffening+offset", cfg, n_rep=3)
    assert np.isfinite(judged.test_rmse_after).all() and np.isfinite(judged.p_value).all()
    # Noise-free stiffened data: the before arm (the given stiffening) already fits it.
    assert (judged.test_rmse_before < 0.01).all()


TRUE_K_R, TRUE_TAU_R = 0.2, 1.0  # µN/µm (the stand-in's mN), s


def _stiffened_and_relaxing(d):
    return _truth(d) + TRUE_K_R * TRUE_TAU_R * (1 - np.exp(-d / SPEED / TRUE_TAU_R))


def test_after_a_mechanical_effect_is_accepted_another_is_refitted_on_top_of_it():
    # Round 2 of a diagnosis that accepted stiffening, on data that also relax: the
    # composed arm simulates both at once, finds the relaxation, and its bootstrap reads a
    # table over all three mechanical genes (5 per gene).
    outer = ga.GAConfig(population=12, max_generations=10, tolerance=0.0)
    inner = ga.GAConfig(population=4, max_generations=1, tolerance=0.0)
    folds = folds_of(_stiffened_and_relaxing, 2)
    base, jf = _on_top_of_stiffening(folds, "relaxation", outer, inner, spread=0.1, polish=15)
    both = jf.effects["stiffening+relaxation"]
    assert both.kind == "mechanical" and both.columns == ("beta", "k_r", "tau_r")
    assert (jf.mse["stiffening+relaxation"] < 1e-2 * jf.mse[None]).all()
    found = jf.values["stiffening+relaxation"]
    assert torch.allclose(found[:, 0], torch.tensor(TRUE_BETA).double(), rtol=0.1)
    assert torch.allclose(found[:, 1], torch.tensor(TRUE_K_R).double(), rtol=0.2)
    curves = [base.curve(k, torch.linspace(0, 300, 9).double()) for k in range(2)]
    assert effects.tabulate(both, curves)[0].table[2].shape[0] == 9**3
    cfg = ga.GAConfig(population=8, max_generations=3, tolerance=0.0)
    judged = _assess_on_top_of_stiffening(jf, "stiffening+relaxation", cfg, n_rep=9)
    assert (judged.test_rmse_after < 0.2 * judged.test_rmse_before).all()
    assert (judged.p_value <= 0.1).all()  # the smallest p of 9 replicates


def test_the_rounds_refit_the_mechanical_candidates_on_top_of_an_accepted_mechanical_one(
    tmp_path, monkeypatch
):
    def accept_stiffening(fits, folds, arms, *args, **kwargs):
        return [
            {"effect": f.effect, "verdict": "accepted" if f.effect == "stiffening" else "rejected"}
            for f in fits
        ]

    monkeypatch.setattr(report.gap, "judge", accept_stiffening)
    monkeypatch.setattr(report, "_carried", lambda jf, fit, *a: fit)
    folds = folds_of(_stiffened_and_relaxing, 2)
    chosen = [effects.get("stiffening"), effects.get("relaxation")]
    small = ga.GAConfig(population=4, max_generations=1, tolerance=0.0)
    rounds = report._joint_rounds(
        _absorbed_baseline(folds), chosen, small, small, small, 0, 0, tmp_path, log=lambda *_: None
    )
    assert [r["given"] for r in rounds] == [None, "stiffening"]
    assert list(rounds[1]["fit"].values) == [None, "stiffening+relaxation"]


def test_every_mechanical_effect_in_one_batch_gives_each_its_own_curves_bitwise():
    """The polish and the joint GA simulate all their mechanical arms in one batch
    (effects.evaluate_together): each arm's curves must be the ones it gets alone, and arms
    that read as far must share one simulation."""
    from torchcell.diagnose.absorption import clean_targets
    from torchcell.loocv import Problem

    mesh = build_mesh(4, 8, dtype=torch.float64)
    genes = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)
    folds = clean_targets({100.0: genes, 120.0: genes}, mesh, None, None, seed=0, dt=1e-2)
    problem = Problem(folds, mesh, dt=1e-2)
    base = gap.predict(problem, torch.stack([genes.double()] * 2))
    names = ["stiffening", "prestress", "relaxation", "holder_compliance", "tip_contact"]
    arms = [effects.get(n) for n in names]
    arms += [effects.compose(effects.get("offset"), arms[0]), effects.get("offset")]
    t = gap.fit_times(base, arms)
    simulators = joint._simulators(problem, arms)
    assert all(s is simulators[0] for s in simulators[:5])  # the five read as far
    assert simulators[5] is not simulators[0] and simulators[6] is None  # d0 reads further
    calls = []

    def counted(params, fold, times, sim=simulators[0]):
        calls.append(len(params))
        return sim(params, fold, times)

    gen = torch.Generator().manual_seed(0)
    u = ga.encode(base.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    jobs = []
    for a, arm in enumerate(arms):
        values = arm.decode(torch.rand(4, len(arm.genes), generator=gen, dtype=torch.float64))
        fold = torch.tensor([0, 1, 0, 1])
        if arm.kind == "mechanical":
            sim = counted if a < 5 else simulators[a]
            curves = joint._curves(problem, u[fold], fold, t, sim)
        else:
            curves = [base.curve(int(k), torch.as_tensor(folds[k].grid)) for k in fold]
        jobs.append((arm, curves, values))
    together = effects.evaluate_together(jobs)
    assert calls == [20]  # the five arms' 4 rows each, one simulation
    for job, made in zip(jobs, together, strict=True):
        alone = effects.evaluate(*job)
        assert torch.isfinite(alone).all()
        assert torch.equal(made, alone), job[0].name
