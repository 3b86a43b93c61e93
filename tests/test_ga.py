"""The GA: operators, the stopping rule, known optima, fold independence, checkpoints."""

import math

import pytest
import torch

from torchcell import ga
from torchcell.params import bounds

CONFIG = ga.GAConfig(population=40, max_generations=150, tolerance=0.0, window=10)


def _gens(n, seed=0):
    return ga.fold_generators(seed, range(n))


def _sphere(centres):
    """Shifted sphere per fold: ``f(u) = |u − c_fold|²``, minimum 0 at ``c_fold``."""

    def objective(u, fold):
        return ((u - centres[fold]) ** 2).sum(-1)

    return objective


def _rosenbrock(u, fold):
    x = 4.0 * u - 2.0  # [-2, 2]^7, minimum 0 at x = 1 (u = 0.75)
    return (100 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1 - x[:, :-1]) ** 2).sum(-1)


def test_decode_is_log_uniform_within_the_bounds_and_encode_inverts_it():
    lo, hi = bounds()
    u = torch.rand(100, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = ga.decode(u, lo, hi)
    assert bool(((x >= lo) & (x <= hi)).all())
    assert torch.allclose(
        ga.decode(torch.full((7,), 0.5, dtype=torch.float64), lo, hi), (lo * hi).sqrt()
    )
    assert torch.allclose(ga.encode(x, lo, hi), u, atol=1e-12)


def test_tournament_of_the_whole_population_always_picks_the_best():
    fitness = torch.tensor([[3.0, 1.0, 2.0], [0.5, 4.0, 9.0]], dtype=torch.float64)
    winners = ga.tournament(fitness, 5, 3, _gens(2))
    assert winners.tolist() == [[1] * 5, [0] * 5]


def test_tournament_of_one_is_uniform_selection():
    fitness = torch.arange(4.0, dtype=torch.float64)[None]
    winners = ga.tournament(fitness, 4000, 1, _gens(1))
    counts = torch.bincount(winners[0], minlength=4).double()
    assert (counts / 4000 - 0.25).abs().max() < 0.03


def test_sbx_children_keep_the_parents_mean_and_stay_in_the_unit_cube():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(3, 50, 7, generator=g, dtype=torch.float64) * 0.5 + 0.25
    b = torch.rand(3, 50, 7, generator=g, dtype=torch.float64) * 0.5 + 0.25
    c1, c2 = ga.sbx(a, b, eta=15.0, rate=1.0, generators=_gens(3))
    inside = (c1 > 0) & (c1 < 1) & (c2 > 0) & (c2 < 1)  # unclipped genes
    assert torch.allclose((c1 + c2)[inside], (a + b)[inside], atol=1e-12)
    assert bool(((c1 >= 0) & (c1 <= 1) & (c2 >= 0) & (c2 <= 1)).all())
    assert not torch.equal(c1, a)  # it did cross
    same1, same2 = ga.sbx(a, b, eta=15.0, rate=0.0, generators=_gens(3))
    assert torch.equal(same1, a) and torch.equal(same2, b)


def test_polynomial_mutation_respects_its_rate_and_the_bounds():
    u = torch.full((2, 500, 7), 0.5, dtype=torch.float64)
    assert torch.equal(ga.polynomial_mutation(u, 20.0, 0.0, _gens(2)), u)
    m = ga.polynomial_mutation(u, 20.0, 0.2, _gens(2))
    changed = (m != u).double().mean()
    assert 0.17 < changed < 0.23
    edge = ga.polynomial_mutation(torch.ones(1, 500, 7, dtype=torch.float64), 1.0, 1.0, _gens(1))
    assert bool(((edge >= 0) & (edge <= 1)).all())


def test_next_generation_keeps_the_elites_and_their_fitness():
    cfg = ga.GAConfig(population=6, elite=2)
    g = torch.Generator().manual_seed(2)
    u = torch.rand(2, 6, 7, generator=g, dtype=torch.float64)
    fit = torch.rand(2, 6, generator=g, dtype=torch.float64)
    new_u, new_f = ga.next_generation(u, fit, cfg, _gens(2))
    order = fit.argsort(1)
    for k in range(2):
        assert torch.equal(new_u[k, :2], u[k, order[k, :2]])
        assert torch.equal(new_f[k, :2], fit[k, order[k, :2]])
    assert bool(torch.isnan(new_f[:, 2:]).all())


def test_stall_rule_stops_on_the_average_relative_change_over_the_window():
    stall = ga.Stall(tolerance=1e-5, window=3, max_generations=100)
    assert stall.reason([1.0, 1.0, 1.0]) is None  # not yet a full window
    assert stall.reason([1.0, 1.0, 1.0, 1.0]) == "tolerance"
    assert stall.average_change([1.0, 0.9, 0.9, 0.9]) == pytest.approx(0.1 / 3)
    assert stall.reason([1.0, 0.9, 0.9, 0.9]) is None
    assert stall.reason([math.inf, 1.0, 1.0, 1.0]) is None  # leaving "all failed" is progress
    assert ga.Stall(0.0, 3, 5).reason([5, 4, 3, 2, 1]) == "max_generations"


def test_ga_finds_the_minimum_of_a_shifted_sphere_in_every_fold():
    centres = torch.tensor(
        [[0.2] * 7, [0.7] * 7, [0.35, 0.8, 0.5, 0.1, 0.9, 0.6, 0.3]], dtype=torch.float64
    )
    search = ga.Search(3, 7, CONFIG, seed=0).run(_sphere(centres))
    u, f = search.winners()
    assert f.max() < 1e-4
    assert (u - centres).abs().max() < 0.02
    assert all(len(b) == CONFIG.max_generations for b in search.best)


def test_ga_descends_rosenbrock_in_seven_dimensions():
    # Rosenbrock's curved valley is hard for a GA: it reaches the valley fast and then
    # crawls along it (measured: ~2.8 and ~1.6 after 300 generations, ~2.4 and ~1.0
    # after 1,000). The test holds it to reaching the valley, not the minimum.
    cfg = ga.GAConfig(population=60, max_generations=300, tolerance=0.0)
    search = ga.Search(2, 7, cfg, seed=3).run(_rosenbrock)
    _, f = search.winners()
    first = torch.tensor([b[0] for b in search.best])
    assert bool((first > 100).all())  # a random population starts high
    assert bool((f < 5.0).all()), f
    assert bool((f < 2e-2 * first).all())
    for b in search.best:  # elitism: the best never gets worse
        assert all(x >= y for x, y in zip(b[:-1], b[1:], strict=True))


def test_a_folds_run_is_the_same_alone_or_in_a_batch():
    centres = torch.rand(4, 7, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    cfg = ga.GAConfig(population=10, max_generations=30, tolerance=1e-2, window=3)
    together = ga.Search(4, 7, cfg, seed=9, keys=[10, 11, 12, 13]).run(_sphere(centres))
    alone = ga.Search(1, 7, cfg, seed=9, keys=[12]).run(_sphere(centres[2:3]))
    assert alone.best[0] == together.best[2]
    assert alone.reason[0] == together.reason[2]
    assert torch.equal(alone.u[0], together.u[2])
    # The folds stopped at different generations (so a stopped fold left the batch).
    assert len({len(b) for b in together.best}) > 1


def test_the_same_seed_gives_the_same_search_and_another_seed_does_not():
    centres = torch.full((2, 7), 0.3, dtype=torch.float64)
    cfg = ga.GAConfig(population=10, max_generations=15)
    a = ga.Search(2, 7, cfg, seed=1).run(_sphere(centres))
    b = ga.Search(2, 7, cfg, seed=1).run(_sphere(centres))
    c = ga.Search(2, 7, cfg, seed=2).run(_sphere(centres))
    assert a.best == b.best and torch.equal(a.u, b.u)
    assert a.best != c.best


def test_a_search_resumed_from_its_state_dict_ends_exactly_as_an_uninterrupted_one():
    centres = torch.full((3, 7), 0.6, dtype=torch.float64)
    cfg = ga.GAConfig(population=8, max_generations=20, tolerance=1e-4, window=4)
    full = ga.Search(3, 7, cfg, seed=4).run(_sphere(centres))
    part = ga.Search(3, 7, cfg, seed=4)
    for _ in range(7):
        part.generation(_sphere(centres))
    resumed = ga.Search.from_state_dict(part.state_dict(), cfg, seed=4).run(_sphere(centres))
    assert resumed.best == full.best and resumed.reason == full.reason
    assert torch.equal(resumed.u, full.u) and torch.equal(resumed.fitness, full.fitness)


def test_failed_individuals_get_the_worst_fitness_and_do_not_poison_the_mean():
    def objective(u, fold):
        f = (u**2).sum(-1)
        f[::3] = math.nan  # a third of each generation "diverges"
        return f

    search = ga.Search(1, 7, ga.GAConfig(population=9, max_generations=5), seed=0)
    search.generation(objective)
    assert math.isfinite(search.best[0][0]) and math.isfinite(search.mean[0][0])
    assert int(torch.isinf(search.fitness[0, :2]).sum()) == 0  # elites are finite


@pytest.mark.parametrize(
    "bad", [dict(population=1), dict(elite=20), dict(tournament_size=0), dict(window=0)]
)
def test_bad_settings_are_refused_with_the_setting_named(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        ga.GAConfig(**bad)
