"""The joint refit's continuation in a mechanical arm's size: where the arm's search stopped
short of a large effect it reaches it; where there is none it changes nothing."""

import numpy as np
import pytest
import torch
from standin import PowerLaw, best_on_grid, folds_of

from torchcell import ga
from torchcell.diagnose import effects, gap, joint

TRUE_A, TRUE_P = 0.3, 1.5


def _truth(beta):
    return lambda d: TRUE_A * (d / 100.0) ** TRUE_P * (1 + beta / 100 * (d / 300.0) ** 2)


def _quiet(*_):
    pass


def _blind(beta, n):
    """The best power law on a grid: a blind fit that has absorbed what it can of β."""
    folds = folds_of(_truth(beta), n)
    return best_on_grid(
        PowerLaw(folds), folds, np.linspace(0.1, 0.8, 141), np.linspace(1.0, 3.0, 201)
    )


def _refit(beta, continuation, n=3, log=_quiet, **kw):
    """A stiffening arm refitted from a blind power-law fit (it has absorbed what it can of
    the stiffening), by a GA too small to search β (one generation of four) and a short
    polish."""
    base = _blind(beta, n)
    small = ga.GAConfig(population=4, max_generations=1, tolerance=0.0)
    stiff = effects.get("stiffening")
    return joint.joint_refit(
        base, [stiff], small, small, seed=0, spread=0.1, polish=3, log=log,
        continuation=continuation, **kw,
    )  # fmt: skip


def test_the_continuation_takes_an_arm_that_stopped_short_to_the_true_size():
    lines = []
    short = _refit(60.0, 0)
    cont = _refit(60.0, 2, log=lines.append)
    # Without it three iterations leave β short and a misfit; from the continuation's end
    # (β held at 31.6, then 100, the power law refitted to each) they reach the truth.
    assert (cont.mse["stiffening"] < 0.01 * short.mse["stiffening"]).all()
    error = lambda jf: (jf.values["stiffening"][:, 0] - 60.0).abs()  # noqa: E731
    assert (error(cont) < 0.1).all() and (error(cont) < error(short)).all()
    assert torch.allclose(cont.after["stiffening"].params[:, 1], torch.tensor(TRUE_P).double(),
                          rtol=1e-3)  # fmt: skip
    assert any("stiffening's beta continued to 31.6, 100" in x for x in lines)
    assert any("polished best from its size's continuation on folds [0, 1, 2]" in x for x in lines)
    assert cont.polished_from["stiffening"] == ["its size's continuation"] * 3
    assert "its size's continuation" not in short.polished_from["stiffening"]
    # The before arm is the baseline alone: the continuation does not touch it.
    assert torch.equal(cont.mse[None], short.mse[None])
    assert cont.polished_from[None] == short.polished_from[None]


def test_with_two_speeds_the_polish_names_each_of_its_three_starts():
    folds = folds_of(_truth(60.0), 2) + folds_of(_truth(60.0), 2, speed=120.0)
    grid = np.linspace(0.1, 0.8, 141), np.linspace(1.0, 3.0, 201)
    base = best_on_grid(PowerLaw(folds), folds, *grid)
    small = ga.GAConfig(population=4, max_generations=1, tolerance=0.0)
    jf = joint.joint_refit(base, [effects.get("stiffening")], small, small, seed=0, spread=0.1,
                           polish=3, log=_quiet, continuation=2)  # fmt: skip
    assert len(jf.polished_from["stiffening"]) == 4
    assert set(jf.polished_from["stiffening"]) <= set(joint.START_NAMES)
    assert "its size's continuation" in jf.polished_from["stiffening"]
    assert set(jf.polished_from[None]) <= set(joint.START_NAMES[:2])  # not continued
    assert joint._start_names(1, 2) == list(joint.START_NAMES)
    assert joint._start_names(1, 0) == list(joint.START_NAMES[:2])
    assert joint._start_names(0, 2) == [joint.START_NAMES[0], joint.START_NAMES[2]]
    assert joint._start_names(2, 2) == [joint.START_NAMES[j] for j in (0, 1, 1, 2, 3, 3)]


def test_the_report_says_which_arms_the_continuation_moved():
    from torchcell.diagnose.report import _continued_words

    cont = {"continuation": [0.316, 1.0]}
    won = {"baseline": {"its GA winner": 3}, "stiffening": {"its size's continuation": 2,
                                                               "its GA winner": 1}}  # fmt: skip
    words = _continued_words({**cont, "polished_from": won})
    assert words == " Polished best from its size's continuation: stiffening on 2 of 3 folds."
    other = "its size's continuation from another speed's fits"
    won["prestress"] = {"its GA winner": 1, other: 2}
    won["stiffening"][other] = 1
    won["stiffening"]["its GA winner"] = 0
    assert _continued_words({**cont, "polished_from": won}) == (
        " Polished best from its size's continuation: stiffening on 3 of 3 folds (1 of them "
        "from another speed's fits), prestress on 2 of 3 folds (2 of them from another speed's "
        "fits)."
    )
    none = {"baseline": {"its GA winner": 3}, "stiffening": {"its GA winner": 3}}
    assert "No arm's polish" in _continued_words({**cont, "polished_from": none})
    assert _continued_words({"continuation": [], "polished_from": none}) == ""


def test_where_there_is_no_effect_the_continuation_changes_no_fit():
    short, cont = _refit(0.0, 0), _refit(0.0, 2)
    for arm in (None, "stiffening"):
        assert torch.equal(cont.mse[arm], short.mse[arm])
    assert torch.equal(cont.values["stiffening"], short.values["stiffening"])
    assert (cont.values["stiffening"] == 0.0).all()


def test_the_continuation_holds_the_size_of_each_mechanical_candidate_only():
    assert joint.continuation_fractions(0) == ()
    assert joint.continuation_fractions(2) == pytest.approx((10**-0.5, 1.0))
    assert joint.continuation_fractions(3) == pytest.approx((0.1, 10**-0.5, 1.0))
    with pytest.raises(ValueError, match="0 or more; got -1"):
        joint.continuation_fractions(-1)
    sizes = {n: joint.size_gene(effects.get(n)) for n in effects.implemented()}
    assert sizes == {
        "offset": None,
        "sensor_filter": None,
        "periodic_disturbance": None,
        "stiffening": 0,
        "prestress": 0,
        "relaxation": 0,  # k_r; its time tau_r is not a size
        "holder_compliance": 0,
        "tip_contact": 0,
    }
    # In a later round an arm adds a candidate to the given effect: the candidate's size.
    given = effects.get("stiffening")
    both = effects.compose(given, effects.get("relaxation"))
    assert joint._size_in(both, given) == 1
    assert joint._size_in(effects.compose(effects.get("offset"), given), effects.get("offset")) == 2
    assert joint._size_in(effects.compose(given, effects.get("offset")), given) is None


def test_a_checkpoint_made_without_the_continuation_is_named_not_reused(tmp_path):
    path = tmp_path / "joint.pt"
    first = _refit(60.0, 0, n=2, checkpoint=path)
    with pytest.raises(
        ValueError, match=r"made with 0 values .* not 2 as asked \(--continuation 0"
    ):
        _refit(60.0, 2, n=2, checkpoint=path)
    again = _refit(60.0, 0, n=2, checkpoint=path)
    assert torch.equal(again.values["stiffening"], first.values["stiffening"])


def test_a_finished_refit_with_the_continuation_is_read_back_as_it_was(tmp_path):
    path = tmp_path / "joint.pt"
    made = _refit(60.0, 2, n=2, checkpoint=path)
    read, settings = joint.finished_refit(_blind(60.0, 2), path, log=_quiet)
    assert settings["continuation"] == pytest.approx([10**-0.5, 1.0])
    assert torch.equal(read.values["stiffening"], made.values["stiffening"])
    assert torch.equal(read.mse["stiffening"], made.mse["stiffening"])


def test_a_start_may_leave_arms_out_and_carry_its_own_effect_genes():
    base = _blind(60.0, 2)
    problem, folds = base.problem, base.problem.folds
    stiff = effects.get("stiffening")
    arms = [None, stiff]
    u = ga.encode(base.params, problem.lower, problem.upper).clamp(0.0, 1.0)
    t = joint.fit_times(base, arms)
    targets = joint.fold_targets(folds)
    null = torch.zeros(2, 1, dtype=torch.float64)
    true = ga.encode(torch.tensor([[TRUE_A, TRUE_P]] * 2).double(), problem.lower, problem.upper)
    alone = joint.polish_from_starts(problem, arms, [u], [None, null], t, targets, 4, _quiet)
    lines = []
    both = joint.polish_from_starts(
        problem, arms, [u, [None, true]], [None, null], t, targets, 4, lines.append,
        later=["β at 60"], start_eff=[None, [None, torch.full_like(null, 0.6)]],
    )  # fmt: skip
    # The baseline arm had one start in both: the same polish.
    assert torch.allclose(both["u"][0], alone["u"][0]) and (both["start"][0] == 0).all()
    # The stiffening arm's second start, the truth (β 60: 0.6 of its range), wins.
    assert (both["start"][1] == 1).all()
    assert (both["mse"][1] <= alone["mse"][1]).all()
    assert any("stiffening arm polished best from β at 60 on folds [0, 1]" in x for x in lines)


def _continue(others, starts_at, iterations=1, log=_quiet):
    """:func:`joint.size_continuation` of a stiffening arm held at the true β (60: 0.6 of its
    range) on two folds of the truth, from the unit baseline genes ``starts_at`` [F, 2]."""
    base = _blind(60.0, 2)
    problem = base.problem
    arms = [None, effects.get("stiffening")]
    t = joint.fit_times(base, arms)
    targets = joint.fold_targets(problem.folds)
    winner_mse = torch.ones(2, dtype=torch.float64)
    winners = [(starts_at, winner_mse), (starts_at, winner_mse)]
    null = torch.zeros(2, 1, dtype=torch.float64)
    return joint.size_continuation(
        problem, arms, [None, 0], winners, [None, null], t, targets, (0.6,), iterations,
        log=log, others=others,
    )  # fmt: skip


def test_the_continuation_also_starts_from_each_other_speeds_fits_in_a_chain_of_its_own():
    problem = _blind(60.0, 2).problem
    unit = lambda a, p: ga.encode(  # noqa: E731
        torch.tensor([[a, p]] * 2, dtype=torch.float64), problem.lower, problem.upper
    )
    far, true = unit(0.9, 2.9), unit(TRUE_A, TRUE_P)
    lines = []
    alone = _continue([], far)
    both = _continue([true], far, log=lines.append)
    assert len(alone) == 1 and len(both) == 2
    # The winner's chain is the same with or without the other: the chains do not mix.
    assert torch.equal(both[0][0][1], alone[0][0][1])
    assert both[0][0][0] is None and both[1][0][0] is None  # the baseline arm: not continued
    # Held at the true β, the chain from the truth's genes stays there; one iteration from
    # far away does not reach it.
    on_truth = problem.params(both[1][0][1])
    assert torch.allclose(
        on_truth, torch.tensor([[TRUE_A, TRUE_P]] * 2, dtype=torch.float64), rtol=1e-4
    )
    assert not torch.allclose(problem.params(both[0][0][1]), on_truth, rtol=1e-2)
    assert torch.allclose(both[1][1][1], torch.full((2, 1), 0.6).double())  # the held β
    assert any(
        "continued to 60; training MSE there, as a multiple of its GA winner's (median over "
        "folds): "
        in x
        and " from it, " in x
        and x.endswith(" from another speed's fits")
        for x in lines
    )


def test_a_refit_continued_from_its_ga_winner_alone_is_polished_again(tmp_path):
    path = tmp_path / "joint.pt"
    lines = []
    made = _refit(60.0, 2, n=2, checkpoint=path)
    state = torch.load(path, weights_only=False)
    assert state["settings"]["continuation_starts"] == joint.CONTINUATION_STARTS
    del state["settings"]["continuation_starts"]  # as older code wrote it
    state["polished"]["mse"] = [m + 1.0 for m in state["polished"]["mse"]]  # not reused
    torch.save(state, path)
    with pytest.raises(ValueError, match="polished by older code; rerun its diagnosis first"):
        joint.finished_refit(_blind(60.0, 2), path, log=_quiet)
    again = _refit(60.0, 2, n=2, checkpoint=path, log=lines.append)
    assert "joint refit: its polish started from other winners; polishing again" in lines
    assert "joint refit: resumed at generation 1" in lines  # the GA is not run again
    for arm in (None, "stiffening"):
        assert torch.equal(again.mse[arm], made.mse[arm])
    read, _ = joint.finished_refit(_blind(60.0, 2), path, log=_quiet)  # rewritten as now
    assert torch.equal(read.values["stiffening"], made.values["stiffening"])


def _absorbed_joint_fit(beta, n=2):
    """A joint fit whose stiffening arm stopped where the blind fit absorbed ``beta``: its
    baseline genes the blind fit's, its β at 0."""
    base = _blind(beta, n)
    stiff = effects.get("stiffening")
    return joint.JointFit(
        before=base, after={"stiffening": base}, values={"stiffening": stiff.null(n)},
        mse={None: gap.training_mse(base), "stiffening": gap.training_mse(base)},
        best={}, effects={"stiffening": stiff},
    )  # fmt: skip


def test_the_carried_refit_reaches_a_large_carried_size_through_its_continuation():
    jf = _absorbed_joint_fit(60.0)
    held = torch.full((2, 1), 60.0, dtype=torch.float64)  # the other speed's β, the truth's
    lines = []
    jump, _ = joint.carried_refit(jf, "stiffening", held, 1, log=_quiet)
    traced, values = joint.carried_refit(
        jf, "stiffening", held, 1, log=lines.append, continuation=(0.316, 1.0)
    )
    assert torch.equal(values, held)  # the carried genes stay held
    # One iteration from the absorbed fit under β 60 stays far off; the trace to it (β
    # 19 then 60, four iterations each) ends at the truth, so that start is kept.
    truth = torch.tensor([[TRUE_A, TRUE_P]] * 2, dtype=torch.float64)
    assert torch.allclose(traced.params, truth, rtol=1e-3)
    assert not torch.allclose(jump.params, truth, rtol=1e-2)
    assert any(f"polished best from {joint.CARRIED_TRACE} on folds [0, 1]" in x for x in lines)
    # Without the continuation the refit is the two-start one, as before.
    none, _ = joint.carried_refit(jf, "stiffening", held, 1, log=_quiet, continuation=())
    assert torch.equal(none.params, jump.params)
    assert joint.carried_refit_starts(2).endswith(joint.CARRIED_TRACE)
    assert joint.CARRIED_TRACE not in joint.carried_refit_starts(0)


def test_the_carried_refits_continuation_holds_each_fraction_of_the_way_from_the_arms_fit(
    monkeypatch,
):
    jf = _absorbed_joint_fit(60.0)
    held = torch.full((2, 1), 60.0, dtype=torch.float64)
    seen, polish = [], joint.polish_arms

    def recorded(problem, arms, u_base, u_eff, *args, **kw):
        seen.append(u_eff[0].clone())
        return polish(problem, arms, u_base, u_eff, *args, **kw)

    monkeypatch.setattr(joint, "polish_arms", recorded)
    joint._traced_to(jf, "stiffening", held, (0.1, 0.316, 1.0), free=0)
    # β from the arm's 0 to the carried 60 (unit 0.6 of its range): 6, 19, then 60.
    steps = [float(u[0, 0]) for u in seen]
    assert steps == pytest.approx([0.06, 0.1896, 0.6])
