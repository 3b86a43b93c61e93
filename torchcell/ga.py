"""A batched real-coded genetic algorithm: many independent populations stepped at once.

Populations are tensors ``u [folds, population, genes]`` of *unit* coordinates in
``[0, 1]``; :func:`decode` maps them to genes in log space between the bounds
(``x = lo · (hi/lo)^u``), so every gene stays positive and a gene spanning five decades is
searched as evenly as one spanning one. Fitness is minimised; ``inf`` is the worst fitness
(a diverged simulation).

The operators are pure functions of tensors and random numbers. Every random number a fold
uses comes from that fold's own ``torch.Generator`` (:func:`fold_generators`), so a fold's
run is the same alone or in a batch with others, and a fold that has stopped consumes
nothing.

- :func:`tournament` — tournament selection (size ``k``, without replacement inside a
  tournament);
- :func:`sbx` — simulated binary crossover (Deb & Agrawal 1995), per gene with
  probability ½, on a pair with probability ``crossover_rate``;
- :func:`polynomial_mutation` — Deb's polynomial mutation, per gene with probability
  ``mutation_rate`` (default ``1/genes``), scaled to the bounds (the unit interval);
- :func:`next_generation` — elitist survival: the ``elite`` best of a population pass
  unchanged; the rest are children of tournament parents.

Stopping (:class:`Stall`): the thesis stops "when the average variation in the fitness value
is smaller than 1e-5". Here, as in MATLAB's ``ga`` (``FunctionTolerance`` over
``MaxStallGenerations``), that is the *relative change of the best fitness averaged over
the last* ``window`` *generations*:

    mean over g in the window of (best[g-1] − best[g]) / |best[g-1]|  <  tolerance

With elitism the best fitness never rises, so every term is ≥ 0. A fold stops when that
holds (after at least ``window`` generations) or at ``max_generations``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class GAConfig:
    """Settings of the GA. The thesis preset is ``population=20`` with ``tolerance=1e-5``."""

    population: int = 20
    elite: int = 2
    tournament_size: int = 2
    crossover_rate: float = 0.9
    sbx_eta: float = 15.0
    mutation_rate: float | None = None  # per gene; None: 1 / genes
    mutation_eta: float = 20.0
    tolerance: float = 1e-5
    window: int = 10
    max_generations: int = 60

    def __post_init__(self):
        checks = [
            (self.population >= 2, "population must be >= 2"),
            (0 <= self.elite < self.population, "elite must be in [0, population)"),
            (
                1 <= self.tournament_size <= self.population,
                "tournament_size must be in [1, population]",
            ),
            (0.0 <= self.crossover_rate <= 1.0, "crossover_rate must be in [0, 1]"),
            (self.sbx_eta >= 0 and self.mutation_eta >= 0, "eta values must be >= 0"),
            (
                self.mutation_rate is None or 0.0 <= self.mutation_rate <= 1.0,
                "mutation_rate must be in [0, 1]",
            ),
            (self.tolerance >= 0, "tolerance must be >= 0"),
            (self.window >= 1, "window must be >= 1"),
            (self.max_generations >= 1, "max_generations must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"GAConfig: {message}; got {self}")


def fold_generators(seed: int, keys: Sequence[int]) -> list[torch.Generator]:
    """One CPU generator per fold, seeded from ``seed`` and the fold's key (an integer that
    names the fold, not its position in the batch)."""
    return [torch.Generator().manual_seed(seed * 1_000_003 + int(k)) for k in keys]


def _rand(generators: Sequence[torch.Generator], shape, like: torch.Tensor) -> torch.Tensor:
    """``[folds, *shape]`` uniform numbers, fold ``i``'s drawn from ``generators[i]``."""
    draws = [torch.rand(shape, generator=g, dtype=torch.float64) for g in generators]
    return torch.stack(draws).to(dtype=like.dtype, device=like.device)


def decode(u: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Genes ``[..., genes]`` from unit coordinates ``u [..., genes]`` (log space)."""
    lo, hi = lower.to(u), upper.to(u)
    return lo * torch.exp(u * (hi / lo).log())


def encode(x: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`decode`."""
    lo, hi = lower.to(x), upper.to(x)
    return (x / lo).log() / (hi / lo).log()


def initial_population(generators, population: int, genes: int) -> torch.Tensor:
    """``u [folds, population, genes]`` uniform in the unit cube (log-uniform genes)."""
    return _rand(generators, (population, genes), torch.empty((), dtype=torch.float64))


def tournament(
    fitness: torch.Tensor, n: int, size: int, generators: Sequence[torch.Generator]
) -> torch.Tensor:
    """Indices ``[folds, n]`` of tournament winners; ``fitness [folds, population]``.

    Each tournament draws ``size`` distinct members (ranks of random keys) and keeps the
    fittest; ties go to the first drawn.
    """
    folds, pop = fitness.shape
    keys = _rand(generators, (n, pop), fitness)
    entrants = keys.argsort(-1)[..., :size]  # [F, n, size]
    contenders = torch.gather(fitness[:, None, :].expand(-1, n, -1), 2, entrants)
    best = contenders.argmin(-1, keepdim=True)
    return torch.gather(entrants, 2, best)[..., 0]


def sbx(
    a: torch.Tensor,
    b: torch.Tensor,
    eta: float,
    rate: float,
    generators: Sequence[torch.Generator],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Simulated binary crossover of parents ``a, b [folds, pairs, genes]`` in ``[0, 1]``.

    A pair crosses with probability ``rate``; each of its genes then with probability ½,
    with the spread factor ``β`` of the SBX distribution (index ``eta``: larger keeps the
    children closer to their parents). Children are clipped to the unit interval.
    """
    shape = a.shape[1:]
    mu = _rand(generators, shape, a)
    per_gene = _rand(generators, shape, a) < 0.5
    per_pair = _rand(generators, shape[:-1], a)[..., None] < rate
    beta = torch.where(
        mu <= 0.5,
        (2 * mu) ** (1 / (eta + 1)),
        (1 / (2 * (1 - mu)).clamp_min(1e-300)) ** (1 / (eta + 1)),
    )
    mean, half = 0.5 * (a + b), 0.5 * (b - a)
    c1, c2 = mean - beta * half, mean + beta * half
    cross = per_gene & per_pair
    return (
        torch.where(cross, c1, a).clamp(0.0, 1.0),
        torch.where(cross, c2, b).clamp(0.0, 1.0),
    )


def polynomial_mutation(
    u: torch.Tensor, eta: float, rate: float, generators: Sequence[torch.Generator]
) -> torch.Tensor:
    """Deb's polynomial mutation of ``u [folds, n, genes]`` in ``[0, 1]`` (the bounds' span
    is 1 in unit coordinates), each gene with probability ``rate``."""
    r = _rand(generators, u.shape[1:], u)
    mutate = _rand(generators, u.shape[1:], u) < rate
    power = 1.0 / (eta + 1.0)
    low = (2 * r + (1 - 2 * r) * (1 - u) ** (eta + 1)) ** power - 1
    high = 1 - (2 * (1 - r) + 2 * (r - 0.5) * u ** (eta + 1)) ** power
    delta = torch.where(r < 0.5, low, high)
    return torch.where(mutate, u + delta, u).clamp(0.0, 1.0)


def next_generation(
    u: torch.Tensor,
    fitness: torch.Tensor,
    config: GAConfig,
    generators: Sequence[torch.Generator],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The next populations ``[folds, population, genes]`` and the fitness it inherits.

    The ``elite`` best individuals of each fold come first, unchanged, with their fitness
    (they need no new evaluation); the other ``population − elite`` are children (fitness
    NaN: to be evaluated).
    """
    folds, pop, genes = u.shape
    order = fitness.argsort(dim=-1, stable=True)
    elite_idx = order[:, : config.elite]
    elites = torch.gather(u, 1, elite_idx[..., None].expand(-1, -1, genes))
    n_children = pop - config.elite
    pairs = math.ceil(n_children / 2)
    parents = tournament(fitness, 2 * pairs, config.tournament_size, generators)
    picked = torch.gather(u, 1, parents[..., None].expand(-1, -1, genes))
    c1, c2 = sbx(
        picked[:, :pairs], picked[:, pairs:], config.sbx_eta, config.crossover_rate, generators
    )
    children = torch.cat([c1, c2], 1)[:, :n_children]
    rate = config.mutation_rate if config.mutation_rate is not None else 1.0 / genes
    children = polynomial_mutation(children, config.mutation_eta, rate, generators)
    new_u = torch.cat([elites, children], 1)
    new_fitness = torch.cat(
        [torch.gather(fitness, 1, elite_idx), fitness.new_full((folds, n_children), math.nan)], 1
    )
    return new_u, new_fitness


@dataclass(frozen=True)
class Stall:
    """The stopping rule (module docstring) for one fold's best-fitness history."""

    tolerance: float
    window: int
    max_generations: int

    def average_change(self, best: Sequence[float]) -> float:
        """Mean relative decrease of the best fitness over the last ``window`` generations
        (``nan`` until the history is long enough)."""
        if len(best) <= self.window:
            return math.nan
        recent = best[-(self.window + 1) :]
        changes = []
        for prev, cur in zip(recent[:-1], recent[1:], strict=True):
            if math.isinf(prev):
                changes.append(math.inf)
            else:
                changes.append((prev - cur) / max(abs(prev), 1e-300))
        return sum(changes) / len(changes)

    def reason(self, best: Sequence[float]) -> str | None:
        """Why the fold stops after ``best`` (one entry per generation run), or ``None``."""
        change = self.average_change(best)
        if change == change and change < self.tolerance:
            return "tolerance"
        if len(best) >= self.max_generations:
            return "max_generations"
        return None


class Search:
    """``n_folds`` independent GA runs stepped together, one generation per call.

    ``keys`` name the folds (default ``0 … n_folds−1``) and seed their generators, so a
    fold gives the same run whichever folds share its batch.

    State: unit populations ``u [folds, population, genes]``, their ``fitness [folds,
    population]`` (NaN: not yet evaluated), each fold's generator, best and mean fitness per
    generation, and why each fold stopped. :meth:`generation` evaluates what is pending,
    records, decides stops and breeds the folds still running; :meth:`state_dict` and
    :meth:`from_state_dict` make it checkpointable with nothing lost (the generators' states
    included), so a resumed search continues exactly as an uninterrupted one.
    """

    def __init__(
        self,
        n_folds: int,
        genes: int,
        config: GAConfig,
        seed: int,
        keys: Sequence[int] | None = None,
    ):
        self.config, self.seed = config, seed
        self.keys = list(range(n_folds)) if keys is None else [int(k) for k in keys]
        if len(self.keys) != n_folds or len(set(self.keys)) != n_folds:
            raise ValueError(f"Search: need {n_folds} distinct fold keys; got {self.keys}")
        self.generators = fold_generators(seed, self.keys)
        self.u = initial_population(self.generators, config.population, genes)
        self.fitness = self.u.new_full((n_folds, config.population), math.nan)
        self.best: list[list[float]] = [[] for _ in range(n_folds)]
        self.mean: list[list[float]] = [[] for _ in range(n_folds)]
        self.reason: list[str | None] = [None] * n_folds
        self.stall = Stall(config.tolerance, config.window, config.max_generations)

    @property
    def n_folds(self) -> int:
        return self.u.shape[0]

    @property
    def active(self) -> list[int]:
        """Folds still running."""
        return [i for i in range(self.n_folds) if self.reason[i] is None]

    @property
    def done(self) -> bool:
        return not self.active

    def pending(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(fold [n], member [n])`` of the individuals awaiting evaluation."""
        folds = torch.tensor(self.active, dtype=torch.long)
        todo = torch.isnan(self.fitness[folds])
        rows, members = todo.nonzero(as_tuple=True)
        return folds[rows], members

    def generation(self, objective) -> list[int]:
        """Run one generation of every active fold; return the folds that ran.

        ``objective(u [n, genes], fold [n]) -> fitness [n]`` evaluates the pending
        individuals of all folds as one batch (NaN or ``inf``: a failed individual, which
        gets the worst fitness, ``inf``).
        """
        ran = self.active
        folds, members = self.pending()
        if folds.numel():
            f = objective(self.u[folds, members], folds).to(self.fitness)
            self.fitness[folds, members] = torch.where(torch.isnan(f), math.inf, f)
        for i in ran:
            f = self.fitness[i]
            finite = f[torch.isfinite(f)]
            self.best[i].append(float(f.min()))
            self.mean[i].append(float(finite.mean()) if finite.numel() else math.inf)
            self.reason[i] = self.stall.reason(self.best[i])
        still = self.active
        if still:
            idx = torch.tensor(still, dtype=torch.long)
            u, f = next_generation(
                self.u[idx], self.fitness[idx], self.config, [self.generators[i] for i in still]
            )
            self.u[idx], self.fitness[idx] = u, f
        return ran

    def run(self, objective) -> Search:
        while not self.done:
            self.generation(objective)
        return self

    def winners(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each fold's best individual ``u [folds, genes]`` and its fitness ``[folds]``."""
        f = torch.where(torch.isnan(self.fitness), math.inf, self.fitness)
        idx = f.argmin(1)
        rows = torch.arange(self.n_folds)
        return self.u[rows, idx], f[rows, idx]

    def state_dict(self) -> dict:
        return {
            "keys": list(self.keys),
            "u": self.u.clone(),
            "fitness": self.fitness.clone(),
            "generators": [g.get_state() for g in self.generators],
            "best": [list(b) for b in self.best],
            "mean": [list(m) for m in self.mean],
            "reason": list(self.reason),
        }

    @classmethod
    def from_state_dict(cls, state: dict, config: GAConfig, seed: int) -> Search:
        n_folds, _, genes = state["u"].shape
        search = cls(n_folds, genes, config, seed, state["keys"])
        search.u, search.fitness = state["u"].clone(), state["fitness"].clone()
        for g, s in zip(search.generators, state["generators"], strict=True):
            g.set_state(s)
        search.best = [list(b) for b in state["best"]]
        search.mean = [list(m) for m in state["mean"]]
        search.reason = list(state["reason"])
        return search
