"""Joint refits: an effect the baseline genes absorbed is found again; checkpoints resume."""

import dataclasses

import numpy as np
import pytest
import torch
from standin import PowerLaw, best_on_grid, folds_of

from torchcell import ga
from torchcell.data import IndentationSeries
from torchcell.diagnose import effects, gap, joint
from torchcell.loocv import Fold

SPEED = 100.0
TRUE_A, TRUE_P = 0.3, 2.0  # force = a (d / 100 µm)^p mN
D0, F0 = 20.0, 0.03  # the planted touch-point offset


def _truth(d):
    shifted = np.clip(d - D0, 0.0, None)
    return TRUE_A * (shifted / 100.0) ** TRUE_P + F0  # the effect's F0: a zero error


def _quiet(*_):
    pass


def _folds(n=4):
    return folds_of(_truth, n)


def _absorbed_baseline(folds):
    """The best power law without an offset: it has absorbed what it can of the offset."""
    return best_on_grid(
        PowerLaw(folds), folds, np.linspace(0.2, 0.6, 201), np.linspace(1.0, 2.5, 151)
    )


def test_a_joint_refit_finds_an_offset_the_baseline_absorbed_where_a_profile_fit_cannot():
    folds = _folds()
    base = _absorbed_baseline(folds)
    offset = effects.get("offset")
    inner = ga.GAConfig(population=16, max_generations=12, tolerance=0.0)
    profile_values, profile_after, start = gap.profile_fit(base, offset, inner, seed=0)
    outer = ga.GAConfig(population=12, max_generations=12, tolerance=0.0)
    fit = joint.joint_refit(base, [offset], outer, inner, seed=0, spread=0.1, log=lambda *_: None)
    # The baseline arm starts from the absorbed fit, so it can only improve on it ...
    assert (fit.mse[None] <= start + 1e-15).all()
    # ... but the joint fit explains far more, and recovers the planted offset (in most
    # folds: a short outer search can stay in the absorbed fit's basin).
    assert (fit.mse["offset"] < 0.5 * profile_after).sum() >= 3
    assert (fit.mse["offset"] < 0.5 * fit.mse[None]).sum() >= 3
    assert ((fit.values["offset"][:, 0] - D0).abs() < 6.0).sum() >= 3
    assert ((fit.after["offset"].params[:, 1] - TRUE_P).abs() < 0.1).sum() >= 3
    # The profile fit, held at the absorbed genes, finds a shift far from the true one.
    assert (profile_values[:, 0] < 0.5 * D0).all()
    # Judged like a profile fit: held out, the joint model beats the refitted baseline.
    cfg = ga.GAConfig(population=16, max_generations=8, tolerance=0.0)
    mse_before, mse_after = fit.mse[None], fit.mse["offset"]
    judged = gap.assess(
        fit.before, fit.after["offset"], offset, fit.values["offset"], mse_before, mse_after,
        cfg, seed=0, n_rep=9,
    )  # fmt: skip
    assert (judged.test_rmse_after < 0.5 * judged.test_rmse_before).sum() >= 3
    assert (judged.lr > 0).all()


def _two_folds_offset(generations: int):
    """Two absorbed folds, the offset, and an outer and inner GA of ``generations``."""
    base = _absorbed_baseline(_folds(2))
    outer = ga.GAConfig(population=6, max_generations=generations, tolerance=0.0)
    inner = ga.GAConfig(population=8, max_generations=generations, tolerance=0.0)
    return base, effects.get("offset"), outer, inner


def test_an_interrupted_joint_refit_resumes_to_the_same_result(tmp_path):
    base, offset, outer, inner = _two_folds_offset(4)
    whole = joint.joint_refit(base, [offset], outer, inner, seed=3, log=lambda *_: None)

    def stop_after_two(line):
        if "generation 2/" in line:
            raise KeyboardInterrupt

    path = tmp_path / "joint.pt"
    with pytest.raises(KeyboardInterrupt):
        joint.joint_refit(base, [offset], outer, inner, seed=3, checkpoint=path, log=stop_after_two)
    lines = []
    resumed = joint.joint_refit(
        base, [offset], outer, inner, seed=3, checkpoint=path, log=lines.append
    )
    assert "resumed at generation 2" in lines[0]
    assert torch.equal(resumed.mse["offset"], whole.mse["offset"])
    assert torch.equal(resumed.values["offset"], whole.values["offset"])
    assert torch.equal(resumed.before.params, whole.before.params)
    with pytest.raises(ValueError, match="different joint refit"):
        joint.joint_refit(base, [offset], outer, inner, seed=4, checkpoint=path)


def test_the_polish_takes_every_arm_to_its_own_optimum():
    folds = _folds(3)
    base = _absorbed_baseline(folds)
    offset = effects.get("offset")
    outer = ga.GAConfig(population=6, max_generations=3, tolerance=0.0)
    inner = ga.GAConfig(population=8, max_generations=4, tolerance=0.0)
    quiet = dict(seed=1, spread=0.1, log=lambda *_: None)
    rough = joint.joint_refit(base, [offset], outer, inner, **quiet)
    fine = joint.joint_refit(base, [offset], outer, inner, polish=15, **quiet)
    for arm in (None, "offset"):
        assert (fine.mse[arm] <= rough.mse[arm]).all()
    # Noise-free data from a shifted power law: the joint polish recovers it exactly ...
    assert (fine.mse["offset"] < 1e-8).all()
    assert torch.allclose(fine.values["offset"], torch.tensor([[D0, F0]] * 3).double(), atol=0.05)
    assert torch.allclose(
        fine.after["offset"].params[:, 1], torch.tensor(TRUE_P).double(), atol=1e-3
    )
    # ... while the baseline alone stays at the best unshifted power law's error.
    assert (fine.mse[None] > 1e3 * fine.mse["offset"]).all()


def test_a_finished_polish_is_kept_in_the_checkpoint(tmp_path, monkeypatch):
    folds = _folds(2)
    base = _absorbed_baseline(folds)
    offset = effects.get("offset")
    outer = ga.GAConfig(population=4, max_generations=2, tolerance=0.0)
    inner = ga.GAConfig(population=6, max_generations=2, tolerance=0.0)
    kw = dict(seed=2, checkpoint=tmp_path / "joint.pt", log=lambda *_: None, polish=3)
    first = joint.joint_refit(base, [offset], outer, inner, **kw)

    def refuse(residual, u0, iterations, **kw):  # (0 iterations: the nesting's evaluation)
        if iterations > 0:
            raise AssertionError("polished again")
        return real(residual, u0, iterations, **kw)

    real = joint.levenberg_marquardt

    monkeypatch.setattr(joint, "levenberg_marquardt", refuse)
    again = joint.joint_refit(base, [offset], outer, inner, **kw)
    assert torch.equal(again.values["offset"], first.values["offset"])
    assert torch.equal(again.mse[None], first.mse[None])
    # A first round's checkpoint from before the nesting after the polish: its polish
    # started from the same winners, so it is kept.
    state = torch.load(kw["checkpoint"], weights_only=False)
    del state["settings"]["nesting"]
    torch.save(state, kw["checkpoint"])
    kept = joint.joint_refit(base, [offset], outer, inner, **kw)
    assert torch.equal(kept.mse["offset"], first.mse["offset"])
    # A checkpoint of the older polish (from the GA winners alone) keeps its GA and is
    # polished again.
    monkeypatch.undo()
    state = torch.load(kw["checkpoint"], weights_only=False)
    del state["settings"]["polish_starts"]
    torch.save(state, kw["checkpoint"])
    lines = []
    redone = joint.joint_refit(base, [offset], outer, inner, **{**kw, "log": lines.append})
    assert any("resumed at generation 2" in x for x in lines)
    assert any("polishing again" in x for x in lines)
    assert torch.equal(redone.values["offset"], first.values["offset"])


def test_the_baseline_jacobian_matches_the_power_laws_derivatives():
    folds = _folds(2)
    base = _absorbed_baseline(folds)
    jac = gap.baseline_jacobian(base, h=1e-6)  # [F, S, 2]
    problem = base.problem
    a, p = base.params[0]
    d = torch.as_tensor(folds[0].grid) / 100.0
    span = (problem.upper / problem.lower).log()  # d gene / d unit = gene · ln(hi / lo)
    expected = torch.stack(
        [d**p * a * span[0], a * d**p * d.clamp_min(1e-300).log() * p * span[1]], 1
    )
    # (to 1 %: the curve is read from the simulated time grid by linear interpolation)
    assert torch.allclose(jac[0, 1:], expected[1:], rtol=1e-2, atol=1e-6)
    project = gap._complement(jac)
    assert torch.allclose(project @ jac, torch.zeros_like(jac), atol=1e-9)
    assert torch.allclose(project @ project, project, atol=1e-9)


def test_the_joint_bootstrap_gives_no_credit_for_what_the_baseline_genes_fit():
    # An "effect" that scales the curve by (1 + c) is a change of the gene a: refitting
    # the baseline genes absorbs it, so its bootstrap likelihood ratios vanish.
    scale = effects.Effect(
        "scale",
        "output",
        "the curve times (1 + c)",
        (effects.Gene("c", -0.5, 0.5, 0.0, False, "–"),),
        lambda curve, values: (1 + values[:, :1]) * gap.grid_curve(curve)[None, :],
    )
    folds = _folds(2)
    base = _absorbed_baseline(folds)
    cfg = ga.GAConfig(population=12, max_generations=10, tolerance=0.0)
    plain = gap._bootstrap_lr(base, scale, cfg, seed=0, n_rep=9)
    joint_lr = gap._bootstrap_lr(
        base, scale, cfg, seed=0, n_rep=9, jacobian=gap.baseline_jacobian(base)
    )
    assert (plain > 0.05).mean() > 0.5
    assert np.abs(joint_lr).max() < 1e-6


RIPPLE = (0.02, 1.0, 0.5)  # A (mN), f (Hz), phase at contact (rad)


def _rippled_folds(n=4):
    """Folds whose truth is the shifted power law plus a disturbance at a fixed frequency."""
    amp, freq, phase = RIPPLE

    def truth(d):
        return _truth(d) + amp * np.sin(2 * np.pi * freq * d / SPEED + phase)

    grid, d = np.linspace(0.0, 300.0, 40), np.linspace(0.0, 320.0, 60)
    return [
        Fold(SPEED, k, (), grid, truth(grid), np.zeros_like(grid),
             IndentationSeries(SPEED, k, d / SPEED * 1000, d, truth(d)))
        for k in range(1, n + 1)
    ]  # fmt: skip


def test_after_an_accepted_effect_the_next_round_finds_the_second_one(tmp_path):
    from torchcell.diagnose import report

    folds = _rippled_folds(6)  # six left-out embryos: the paired test can reach p = 1/64
    base = _absorbed_baseline(folds)
    chosen = [effects.get("offset"), effects.get("periodic_disturbance")]
    outer = ga.GAConfig(population=8, max_generations=4, tolerance=0.0)
    inner = ga.GAConfig(population=16, max_generations=10, tolerance=0.0)
    cfg = ga.GAConfig(population=16, max_generations=8, tolerance=0.0)
    rounds = report._joint_rounds(
        base, chosen, outer, inner, cfg, 10, 0, tmp_path, log=lambda *_: None
    )
    # The ripple is what the absorbed baseline explains least, so it is accepted first;
    # the offset, tried again on top of it, is accepted in the second round.
    first = {r["effect"]: r["verdict"] for r in rounds[0]["ranking"]}
    assert first["periodic_disturbance"] == "accepted" and first["offset"] != "accepted"
    assert rounds[1]["given"] == "periodic_disturbance"
    (second,) = rounds[1]["ranking"]
    assert second["effect"] == "periodic_disturbance+offset"
    assert second["verdict"] == "accepted"
    assert second["params"]["f"] == pytest.approx(RIPPLE[1], rel=0.03)
    assert second["params"]["A"] == pytest.approx(RIPPLE[0], rel=0.15)
    assert second["params"]["d0"] > 0 and second["params"]["F0"] > 0
    # The second round's before starts from the first round's accepted model (and refits it).
    before, accepted = rounds[1]["fit"].mse[None], rounds[0]["fit"].mse["periodic_disturbance"]
    assert (before <= accepted * (1 + 1e-9)).all()
    assert (tmp_path / "joint_checkpoint_round2.pt").exists()


def _rippled_at_100_folds(n=6):
    """``n`` folds at 100 µm/s carrying the ripple and ``n`` at 120 µm/s without it (both
    with the shifted power law): a disturbance of one recording session."""
    amp, freq, phase = RIPPLE
    grid, d = np.linspace(0.0, 300.0, 40), np.linspace(0.0, 320.0, 60)
    out = []
    for speed, a in ((SPEED, amp), (120.0, 0.0)):

        def truth(x, a=a, speed=speed):
            return _truth(x) + a * np.sin(2 * np.pi * freq * x / speed + phase)

        out += [
            Fold(speed, k, (), grid, truth(grid), np.zeros_like(grid),
                 IndentationSeries(speed, k, d / speed * 1000, d, truth(d)))
            for k in range(1, n + 1)
        ]  # fmt: skip
    return out


def test_a_later_round_builds_on_an_effect_accepted_at_some_speeds_only_there(
    tmp_path, monkeypatch
):
    from torchcell.diagnose import report

    judge = gap.judge

    def at_100(*args, **kwargs):  # the first round: the ripple accepted at 100 µm/s only
        ranking = judge(*args, **kwargs)
        for r in ranking:
            if "+" not in r["effect"]:
                ripple = r["effect"] == "periodic_disturbance"
                r["verdict"] = "accepted" if ripple else "rejected"
                r["accepted_at_speeds"] = [SPEED] if ripple else None
        ranking.sort(key=lambda r: r["verdict"] != "accepted")
        return ranking

    monkeypatch.setattr(report.gap, "judge", at_100)
    folds = _rippled_at_100_folds()
    chosen = [effects.get("offset"), effects.get("periodic_disturbance")]
    outer = ga.GAConfig(population=8, max_generations=4, tolerance=0.0)
    inner = ga.GAConfig(population=16, max_generations=10, tolerance=0.0)
    cfg = ga.GAConfig(population=16, max_generations=8, tolerance=0.0)
    said = []
    rounds = report._joint_rounds(
        _absorbed_baseline(folds), chosen, outer, inner, cfg, 10, 0, tmp_path, log=said.append
    )
    first = {r["effect"]: r["verdict"] for r in rounds[0]["ranking"]}
    assert first["periodic_disturbance"] == "accepted"
    assert any("the later rounds build on it there" in line for line in said)
    assert rounds[1]["given"] == "periodic_disturbance@100"
    (second,) = rounds[1]["ranking"]
    assert second["effect"] == "periodic_disturbance@100+offset"
    # The offset, at both speeds, is found on top of the ripple at 100 µm/s only.
    assert second["verdict"] == "accepted" and second["accepted_at_speeds"] is None
    assert second["params"]["d0"] > 0 and second["params"]["F0"] > 0
    # The ripple's genes are summarised over the 100 µm/s folds, where it acts.
    assert second["params"]["f"] == pytest.approx(RIPPLE[1], rel=0.03)
    assert second["params"]["A"] == pytest.approx(RIPPLE[0], rel=0.15)
    # At 120 µm/s the second round's before model is the baseline, started from the first
    # round's baseline arm there: it fits no worse than that arm (the ripple arm's genes
    # there had fitted the ripple, which is off at 120 µm/s now).
    at_120 = [k for k, f in enumerate(folds) if f.speed == 120.0]
    before_1, before_2 = rounds[0]["fit"].mse[None], rounds[1]["fit"].mse[None]
    assert (before_2[at_120] <= before_1[at_120] * (1 + 1e-9)).all()
    assert (tmp_path / "joint_checkpoint_round2.pt").exists()


def test_a_later_round_builds_on_a_mechanical_effect_accepted_at_some_speeds_only(
    tmp_path, monkeypatch
):
    from torchcell.diagnose import report

    def accept_first(fits, folds, arms, *args, **kwargs):  # the first row, as if at 100 µm/s
        ranking = [{"effect": f.effect, "verdict": "rejected"} for f in fits]
        ranking[0].update(verdict="accepted", accepted_at_speeds=[SPEED])
        return ranking

    monkeypatch.setattr(report.gap, "judge", accept_first)
    monkeypatch.setattr(report, "_carried", lambda jf, fit, *a: fit)
    folds = _rippled_at_100_folds(3)
    chosen = [effects.get("holder_compliance"), effects.get("offset")]
    outer = ga.GAConfig(population=4, max_generations=1, tolerance=0.0)
    inner = ga.GAConfig(population=4, max_generations=1, tolerance=0.0)
    said = []
    rounds = report._joint_rounds(
        _absorbed_baseline(folds), chosen, outer, inner, outer, 0, 0, tmp_path, log=said.append
    )
    assert rounds[0]["ranking"][0]["effect"] == "holder_compliance"
    assert any("the later rounds build on it there" in line for line in said)
    assert [r["given"] for r in rounds[1:]] == ["holder_compliance@100"]
    assert list(rounds[1]["fit"].values) == [None, "holder_compliance@100+offset"]
    assert (tmp_path / "joint_checkpoint_round2.pt").exists()


def test_the_refit_simulates_as_far_as_any_arms_offset_reads():
    folds = _folds(2)  # grids end at 300 µm, 100 µm/s; the left-out curves go on to 400 µm
    d = np.linspace(0.0, 400.0, 80)
    folds = [
        dataclasses.replace(f, test=IndentationSeries(SPEED, f.left_out, d * 10, d, _truth(d)))
        for f in folds
    ]
    base = _absorbed_baseline(folds)
    offset, ripple = effects.get("offset"), effects.get("periodic_disturbance")
    plain = joint.fit_times(base, [None, ripple])
    assert plain[-1] == pytest.approx(3.0, abs=base.problem.dt)
    # d0 spans ±30 µm, so with an offset in any arm, composed ones included (a round after
    # an accepted offset), the model is read up to 30 µm past the grid: 0.3 s more.
    for arms in ([None, offset], [offset, effects.compose(offset, ripple)]):
        assert joint.fit_times(base, arms)[-1] == pytest.approx(3.3, abs=base.problem.dt)


def test_each_fold_is_simulated_only_as_far_as_its_own_grid_is_read():
    # Grids end at 300 µm: 3 s at 100 µm/s, 2.5 s at 120 µm/s (and 30 µm more with an
    # offset). Each fold's curve is simulated to the first step at or after its own end
    # and one step more (for a reader that shifts it by up to a step), and is NaN beyond,
    # so that a reading further than that shows.
    folds = folds_of(_truth, 1) + folds_of(_truth, 1, 120.0)
    problem = PowerLaw(folds)
    ends = joint.fit_ends(problem, [None, effects.get("periodic_disturbance")])
    assert torch.allclose(ends, torch.tensor([3.0, 2.5]).double())
    shifted = joint.fit_ends(problem, [effects.get("offset")])
    assert torch.allclose(shifted, torch.tensor([3.3, 330.0 / 120.0]).double())
    t = torch.arange(0, 401, dtype=torch.float64) * problem.dt  # to 4 s
    genes = torch.tensor([[0.3, 2.0], [0.3, 2.0]]).double()
    fold = torch.tensor([0, 1])
    whole = gap.simulate_folds(problem, genes, fold, t)
    cut = gap.simulate_folds(problem, genes, fold, t, shifted)
    last = [331, 276]  # a step past the first steps at or after 3.3 s and 2.75 s
    for i, n in enumerate(last):
        assert torch.equal(cut[i, : n + 1], whole[i, : n + 1])
        assert torch.isnan(cut[i, n + 1 :]).all()


def test_the_baseline_arm_takes_an_effect_arms_better_baseline_genes():
    # An effect arm's GA searches the baseline genes too; where it found a better baseline
    # (its effect at the null), the baseline arm must have it, or the effect is credited.
    folds = folds_of(lambda d: 0.3 * (d / 100.0) ** 1.5, 3)
    problem = PowerLaw(folds)
    truth = ga.encode(torch.tensor([[0.3, 1.5]]).double(), problem.lower, problem.upper)
    off = ga.encode(torch.tensor([[0.25, 1.6]]).double(), problem.lower, problem.upper)
    t = torch.linspace(0.0, 3.2, 321, dtype=torch.float64)
    targets = gap.fold_targets(folds)
    own = (torch.cat([truth, off, off]), torch.tensor([0.0, 1e-3, 1e-3], dtype=torch.float64))
    found = (torch.cat([off, truth, off]), torch.full((3,), 5.0, dtype=torch.float64))  # its
    offset = effects.get("offset")
    far = torch.full((3, 2), 0.9, dtype=torch.float64)  # its effect genes: ignored
    arms, u_eff = [None, offset], [None, far]
    (u, mse), e = joint._best_before(problem, arms, [own, found], u_eff, t, targets, _quiet)
    assert e is None
    assert torch.equal(u, torch.cat([truth, truth, off]))  # fold 1 takes the truth
    assert mse[0] == 0.0 and mse[1] < 1e-10 and mse[2] == 1e-3  # (interpolated)


def test_after_an_accepted_effect_the_before_arm_takes_a_composed_arms_better_fit():
    # The second round's before arm is the given effect; a composed arm's baseline genes
    # and its leading (given) genes, its own effect at the null, may fit a fold better.
    folds = _folds(2)
    problem = PowerLaw(folds)
    offset, ripple = effects.get("offset"), effects.get("periodic_disturbance")
    both = effects.compose(offset, ripple)
    truth = ga.encode(torch.tensor([[TRUE_A, TRUE_P]]).double(), problem.lower, problem.upper)
    off = ga.encode(torch.tensor([[0.25, 1.6]]).double(), problem.lower, problem.upper)
    planted = offset.encode(torch.tensor([[D0, F0]]).double())
    wrong = offset.encode(torch.tensor([[0.0, 0.0]]).double())
    t = torch.linspace(0.0, 3.6, 361, dtype=torch.float64)
    targets = gap.fold_targets(folds)
    own = (torch.cat([off, truth]), torch.tensor([1e-2, 0.0], dtype=torch.float64))
    found = (torch.cat([truth, off]), torch.full((2,), 5.0, dtype=torch.float64))
    ripple_genes = torch.full((2, len(ripple.genes)), 0.7, dtype=torch.float64)
    u_eff = [torch.cat([wrong, planted]), torch.cat([torch.cat([planted, wrong]), ripple_genes], 1)]
    (u, mse), e = joint._best_before(
        problem, [offset, both], [own, found], u_eff, t, targets, _quiet
    )
    assert torch.equal(u, torch.cat([truth, truth]))  # fold 0 takes the composed arm's fit
    assert torch.equal(e, torch.cat([planted, planted]))  # and its given genes, not the ripple
    assert mse[0] < 1e-10 and mse[1] == 0.0


def test_the_arms_nest_again_after_the_polish(monkeypatch):
    # Where an effect arm's polish ends at better baseline genes than the baseline arm's
    # (at its effect's null), the baseline arm ends with them: the effect is not credited.
    folds = _folds(2)
    base = _absorbed_baseline(folds)  # the best power law without an offset
    offset = effects.get("offset")
    outer = ga.GAConfig(population=4, max_generations=2, tolerance=0.0)
    inner = ga.GAConfig(population=6, max_generations=2, tolerance=0.0)
    problem = base.problem
    best = ga.encode(base.params, problem.lower, problem.upper)
    worse = ga.encode(torch.tensor([[0.25, 1.6]] * 2).double(), problem.lower, problem.upper)
    null = joint._unit_null(offset).expand(2, -1).clone()
    t = joint.fit_times(base, [None, offset])
    targets = gap.fold_targets(folds)
    real = joint.polish_from_starts

    def polished(*args, **kw):
        out = real(*args, **kw)
        # The baseline arm's polish ends at a worse power law, the offset arm's at the best
        # one with its offset at the null.
        ends = joint.polish_arms(
            problem, [None, offset], [worse, best], [None, null], t, targets, 0, _quiet
        )
        out["u"], out["u_eff"], out["mse"] = ends["u"], ends["u_eff"], ends["mse"]
        return out

    monkeypatch.setattr(joint, "polish_from_starts", polished)
    fit = joint.joint_refit(base, [offset], outer, inner, seed=0, polish=1, log=_quiet)
    assert torch.allclose(fit.before.params, base.params)
    assert torch.allclose(fit.mse[None], gap.training_mse(base))
    assert torch.equal(fit.mse[None], fit.mse["offset"])


def test_a_later_round_nests_its_before_arm_and_repolishes_an_older_checkpoint(tmp_path):
    # Round 2 with the offset given: the before arm (the offset alone) ends no worse than
    # the composed arm's baseline genes and offset genes under the offset alone; and a
    # checkpoint of a later round written before that nesting existed is polished again.
    folds = _rippled_folds(2)
    base = _absorbed_baseline(folds)
    offset, ripple = effects.get("offset"), effects.get("periodic_disturbance")
    given_values = torch.tensor([[0.5 * D0, 0.0]] * 2).double()  # a rough first round
    outer = ga.GAConfig(population=4, max_generations=2, tolerance=0.0)
    inner = ga.GAConfig(population=6, max_generations=2, tolerance=0.0)
    kw = dict(seed=4, polish=2, log=_quiet, given=offset, given_values=given_values)
    path = tmp_path / "joint.pt"
    fit = joint.joint_refit(base, [ripple], outer, inner, checkpoint=path, **kw)
    problem, name = base.problem, "offset+periodic_disturbance"
    composed = fit.after[name]
    u = ga.encode(composed.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    leading = offset.encode(fit.values[name][:, :2]).clamp(0.0, 1.0)
    t, targets = joint.fit_times(base, [offset]), gap.fold_targets(folds)
    under_given = joint.polish_arms(problem, [offset], [u], [leading], t, targets, 0, _quiet)
    assert (fit.mse[None] <= under_given["mse"][0] * (1 + 1e-9)).all()
    state = torch.load(path, weights_only=False)
    del state["settings"]["nesting"]
    torch.save(state, path)
    lines = []
    again = joint.joint_refit(
        base, [ripple], outer, inner, checkpoint=path, **{**kw, "log": lines.append}
    )
    assert any("polishing again" in x for x in lines)
    assert torch.equal(again.mse[None], fit.mse[None])


def test_each_fold_also_gets_the_other_speeds_median_fit_as_a_start():
    folds = folds_of(_truth, 3) + folds_of(_truth, 2, 120.0) + folds_of(_truth, 1, 150.0)
    problem = PowerLaw(folds)
    u = torch.tensor([[0.1, 0.1], [0.3, 0.2], [0.2, 0.9], [0.5, 0.5], [0.7, 0.3], [0.9, 0.9]])
    base = gap.Baseline(problem, ga.decode(u.double(), problem.lower, problem.upper), None, None)
    starts = joint.other_speed_starts(base)
    assert len(starts) == 2  # each fold has two other speeds
    at_100, at_120, at_150 = torch.tensor([0.2, 0.2]), torch.tensor([0.5, 0.3]), u[5]
    # (torch's median of an even count is the lower of the middle two)
    expected_first = [at_120] * 3 + [at_100] * 2 + [at_100]
    expected_second = [at_150] * 3 + [at_150] * 2 + [at_120]
    assert torch.allclose(starts[0], torch.stack(expected_first).double())
    assert torch.allclose(starts[1], torch.stack(expected_second).double())
    one_speed = gap.Baseline(PowerLaw(folds[:3]), base.params[:3], None, None)
    assert joint.other_speed_starts(one_speed) == []


def test_a_fold_stuck_far_from_the_optimum_is_polished_from_the_other_speeds_fits():
    # The same truth at two speeds; the 100 µm/s folds' fits sit far from it, where a short
    # search and polish cannot leave, the 120 µm/s folds' at it.
    folds = folds_of(_truth, 2) + folds_of(_truth, 2, 120.0)
    problem = PowerLaw(folds)
    near = torch.tensor([[0.45, 1.55]]).double()
    far = torch.tensor([[0.9, 2.9]]).double()
    outer = ga.GAConfig(population=4, max_generations=2, tolerance=0.0)
    inner = ga.GAConfig(population=6, max_generations=3, tolerance=0.0)
    offset = effects.get("offset")

    def refit(fits):
        base = gap.predict(problem, torch.cat(fits))
        lines = []
        fit = joint.joint_refit(
            base, [offset], outer, inner, seed=0, spread=0.01, polish=2, log=lines.append
        )
        return fit, lines

    stuck, _ = refit([far, far, far, far])
    helped, lines = refit([far, far, near, near])
    # Alone, the 100 µm/s folds stay far from the truth: the baseline arm's error there
    # is many times what it is from the other speed's start ...
    assert (stuck.mse[None][:2] > 20 * helped.mse[None][:2]).all()
    assert (helped.mse["offset"][:2] < 0.05 * stuck.mse["offset"][:2]).all()
    assert any(
        "offset arm polished best from another speed's fits on folds [0, 1]" in x for x in lines
    )
    # ... and with it both arms end near the truth's power law, the offset arm near the
    # planted offset.
    assert (helped.mse["offset"] < 1e-5).all()
    assert ((helped.values["offset"][:2, 0] - D0).abs() < 5.0).all()
    # Nested after the polish: no effect arm ends worse than the baseline arm.
    assert (helped.mse["offset"] <= helped.mse[None]).all()


def test_the_polish_starts_race_and_only_each_arms_leader_goes_on(monkeypatch):
    # Two starts, one near the planted offset's fit, one far: both are polished for the
    # race's iterations, then only the leader of each arm and fold, for the rest.
    folds = _folds(2)
    problem = PowerLaw(folds)
    offset = effects.get("offset")
    near = ga.encode(torch.tensor([[TRUE_A, TRUE_P]] * 2).double(), problem.lower, problem.upper)
    far = ga.encode(torch.tensor([[0.9, 2.9]] * 2).double(), problem.lower, problem.upper)
    null = joint._unit_null(offset).expand(2, -1).clone()
    t = joint.fit_times(gap.predict(problem, problem.params(near)), [None, offset])
    targets = gap.fold_targets(folds)
    calls = []
    real = joint.polish_arms

    def counted(problem, arms, u_base, u_eff, t, targets, iterations, *rest, **kw):
        calls.append((len(arms), iterations))
        return real(problem, arms, u_base, u_eff, t, targets, iterations, *rest, **kw)

    monkeypatch.setattr(joint, "polish_arms", counted)
    arms = [None, offset]
    out = joint.polish_from_starts(
        problem, arms, [far, near], [None, null], t, targets, 5, _quiet, race=2
    )
    assert calls == [(4, 2), (2, 3)]  # 2 arms x 2 starts for 2 iterations, then 2 arms for 3
    assert [p.tolist() for p in out["start"]] == [[1, 1], [1, 1]]  # the near start led
    # Its polish went on where it stopped: it ends where 5 iterations from it alone end.
    alone = real(problem, arms, [near, near], [None, null], t, targets, 5, _quiet)
    for key in ("u", "mse"):
        assert all(torch.equal(x, y) for x, y in zip(out[key], alone[key], strict=True))
    calls.clear()
    raced = joint.polish_from_starts(
        problem, arms, [far, near], [None, null], t, targets, 2, _quiet, race=2
    )
    assert calls == [(4, 2)]  # no iterations left after the race
    for a in range(2):  # the leaders' later iterations never made them worse
        assert (out["mse"][a] <= raced["mse"][a]).all()
    assert (out["mse"][1] < 1e-6).all()  # the offset arm reached the planted offset's fit


def test_a_composed_offset_at_its_bound_reads_no_further_than_the_simulation_went():
    # offset + filter: the offset shifts the whole simulated curve by d0 = −30 µm, then the
    # filter reads it at the grid, interpolating to the step after the grid's end; the
    # curve simulated as far as the refit reads it must hold that step.
    folds = folds_of(_truth, 1)
    problem = PowerLaw(folds)
    arm = effects.compose(effects.get("offset"), effects.get("sensor_filter"))
    t = torch.arange(0, 1501, dtype=torch.float64) * 0.0023  # steps that miss 3.0 and 3.3 s
    force = gap.simulate_folds(
        problem, torch.tensor([[0.3, 2.0]]).double(), torch.tensor([0]), t,
        joint.fit_ends(problem, [arm]),
    )  # fmt: skip
    curve = effects.Curve(SPEED, t, force[0], torch.as_tensor(folds[0].grid))
    values = torch.tensor([[-30.0, 0.0, 0.05]]).double()
    assert torch.isfinite(arm.apply(curve, values)).all()


def test_a_later_rounds_carried_refit_refits_the_given_effect_and_holds_the_candidate():
    folds = folds_of(_truth, 5) + folds_of(_truth, 5, 120.0)
    base = _absorbed_baseline(folds)
    arm = effects.compose(effects.get("offset"), effects.get("sensor_filter"))
    # The given offset's genes half-way to the planted ones; the candidate's filter on
    # (the truth has none), held.
    held = torch.tensor([[10.0, 0.01, 0.05]] * 10, dtype=torch.float64)
    ones = torch.ones(10, dtype=torch.float64)
    jf = joint.JointFit(
        base, {arm.name: base}, {arm.name: held}, {None: ones, arm.name: ones}, {},
        {arm.name: arm},
    )  # fmt: skip
    refit, kept = joint.carried_refit(jf, arm.name, held, 15, _quiet, free=2)
    assert torch.equal(kept[:, 2], held[:, 2])  # the candidate's gene as carried
    # The given offset moves toward the planted one (short of it: its shift takes up some
    # of the held filter's lag).
    assert (kept[:, 0] > 14.0).all() and ((kept[:, 1] - F0).abs() < 0.005).all()
    # Held with it (the first round's rule), the offset stays where it was carried.
    _, stuck = joint.carried_refit(jf, arm.name, held, 15, _quiet)
    assert torch.equal(stuck, held)


def test_a_finished_refit_is_read_back_as_it_was_and_an_unfinished_one_refused(tmp_path):
    base, offset, outer, inner = _two_folds_offset(3)
    path = tmp_path / "joint.pt"
    made = joint.joint_refit(base, [offset], outer, inner, seed=2, checkpoint=path, polish=2,
                             log=_quiet)  # fmt: skip
    written = path.read_bytes()
    back, settings = joint.finished_refit(base, path, log=_quiet)
    assert settings["polish"] == 2 and settings["effects"] == ["offset"]
    assert torch.equal(back.mse["offset"], made.mse["offset"])
    assert torch.equal(back.values["offset"], made.values["offset"])
    assert path.read_bytes() == written  # read, not written

    def stop_after_one(line):
        if "generation 1/" in line:
            raise KeyboardInterrupt

    early = tmp_path / "early.pt"
    with pytest.raises(KeyboardInterrupt):
        joint.joint_refit(base, [offset], outer, inner, seed=2, checkpoint=early, polish=2,
                          log=stop_after_one)  # fmt: skip
    with pytest.raises(ValueError, match="early.pt: its joint refit has not finished"):
        joint.finished_refit(base, early)
    with pytest.raises(ValueError, match="none.pt not found"):
        joint.finished_refit(base, tmp_path / "none.pt")
