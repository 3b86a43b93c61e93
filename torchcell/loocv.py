"""Leave-one-embryo-out fits of the particle model, every fold of every speed in one batch.

A fold leaves one embryo out of its speed's ten: its training target is the mean curve of
the other nine on their common deformation grid (:func:`torchcell.data.mean_curve`), its
test data the left-out embryo's own smoothed curve. The simulation depends only on the
genes and the speed, so one :func:`torchcell.simulate` call per generation evaluates the
pending individuals of all folds of both speeds; only the targets differ (:class:`Problem`).

Fitness is the mean squared error (mN²) between the simulated and the target force on the
fold's grid. The thesis's fitness (its eq. 5.2) also has a deformation term, simulated
minus measured deformation of the indentation point; the model *prescribes* that
deformation (the top pole moves at the pipette's speed), so the term is identically zero
and is not computed.

Test errors, per fold (all in mN):

- ``test_rmse_mN``: RMSE of the prediction on the left-out embryo's samples inside the
  training grid's deformation range (where the training target exists);
- ``baseline_rmse_mN``: the same for the data-only baseline, the mean curve of the nine
  training embryos — the reference a model must beat;
- ``test_rmse_full_mN``: the prediction's RMSE over the left-out embryo's whole curve, up to
  its own penetration (beyond the training range the model extrapolates; the baseline
  does not exist there). NaN where the simulated cell fails before the curve's end
  (:mod:`torchcell.integrate`'s statuses: it collapsed, e.g. the pipette drove the top
  pole through the centre particle), since no prediction exists there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from torchcell import ga
from torchcell.data import IndentationSeries, common_grid, mean_curve, resample
from torchcell.forces import ModelConfig
from torchcell.mesh import Mesh
from torchcell.params import GENES, bounds
from torchcell.simulate import DEFAULT_DT, simulate


@dataclass(frozen=True, eq=False)
class Fold:
    """One leave-one-out fold: ``grid [S]`` (µm), ``target`` and ``target_sd [S]`` (mN)
    of the training embryos, and the left-out embryo's ``test`` series; ``smooth_window``:
    the pre-processing's moving-average window (samples) its curves were smoothed with
    (1: the raw force)."""

    speed: float
    left_out: int
    train: tuple[int, ...]
    grid: np.ndarray
    target: np.ndarray
    target_sd: np.ndarray
    test: IndentationSeries
    smooth_window: int = 5

    @property
    def key(self) -> int:
        """An integer naming the fold (seeds its GA generator): ``speed · 1000 + embryo``."""
        return int(round(self.speed)) * 1000 + int(self.left_out)

    @property
    def name(self) -> str:
        return f"speed{self.speed:g}/fold{self.left_out:02d}"


def make_folds(
    series: Sequence[IndentationSeries],
    speeds: Sequence[float],
    n_points: int = 40,
    smooth_window: int = 5,
) -> list[Fold]:
    """The leave-one-out folds of ``series`` (pre-processed curves) for each of ``speeds``,
    in order of speed then left-out embryo; ``n_points`` grid points per training target;
    ``smooth_window``: the moving-average window ``series`` were smoothed with (recorded
    on each fold)."""
    folds = []
    for speed in speeds:
        group = sorted((s for s in series if s.speed_um_s == speed), key=lambda s: s.embryo)
        if len(group) < 3:
            found = sorted({s.speed_um_s for s in series})
            raise ValueError(
                f"leave-one-out at {speed:g} µm/s needs at least 3 embryos; found {len(group)} "
                f"(speeds in the data: {found})"
            )
        for out in group:
            train = [s for s in group if s is not out]
            grid = common_grid(train, n_points=n_points)
            target, sd = mean_curve(train, grid)
            folds.append(
                Fold(
                    speed=float(speed),
                    left_out=out.embryo,
                    train=tuple(s.embryo for s in train),
                    grid=grid,
                    target=target,
                    target_sd=sd,
                    test=out,
                    smooth_window=smooth_window,
                )
            )
    return folds


class Problem:
    """The fitness of genes for a list of folds, evaluated as one simulation batch.

    ``mesh`` sets the device and dtype of the simulation; ``config`` the model variant.
    """

    def __init__(
        self,
        folds: Sequence[Fold],
        mesh: Mesh,
        config: ModelConfig = ModelConfig(),
        dt: float = DEFAULT_DT,
    ):
        self.folds, self.mesh, self.config, self.dt = list(folds), mesh, config, dt
        like = dict(dtype=mesh.x0.dtype, device=mesh.x0.device)
        self.grid = torch.tensor(np.stack([f.grid for f in folds]), **like)  # [F, S] µm
        self.target = torch.tensor(np.stack([f.target for f in folds]), **like)  # [F, S] mN
        self.speed = torch.tensor([f.speed for f in folds], **like)
        self.lower, self.upper = bounds(dtype=torch.float64)

    def params(self, u: torch.Tensor) -> torch.Tensor:
        """Genes ``[n, 7]`` (float64, CPU) of unit coordinates ``u [n, 7]``."""
        return ga.decode(u.to(torch.float64).cpu(), self.lower, self.upper)

    def force_mN(self, params: torch.Tensor, fold: torch.Tensor, deformation) -> torch.Tensor:
        """Simulated force ``[n, S]`` (mN; NaN where the simulation failed) of genes
        ``params [n, 7]`` at the speeds of ``fold [n]``, at ``deformation [n, S]`` (µm)."""
        fold = fold.to(self.speed.device)
        result = simulate(params, self.speed[fold], deformation, self.mesh, self.config, dt=self.dt)
        return result.force / 1000.0

    def residual(self, u: torch.Tensor, fold: torch.Tensor) -> torch.Tensor:
        """Simulated minus target force (mN) ``[n, S]`` of unit genes ``u [n, 7]`` on the
        grids of ``fold [n]`` (float64, CPU; NaN where the simulation failed)."""
        fold = fold.to(self.grid.device)
        force = self.force_mN(self.params(u), fold, self.grid[fold])
        return (force - self.target[fold]).to(torch.float64).cpu()

    def __call__(self, u: torch.Tensor, fold: torch.Tensor) -> torch.Tensor:
        """MSE (mN²) ``[n]`` of unit genes ``u [n, 7]`` on the targets of ``fold [n]``."""
        return (self.residual(u, fold) ** 2).mean(1)


@dataclass(frozen=True)
class FoldTest:
    """The held-out evaluation of one fold (see the module docstring); ``prediction`` at
    every sample of the left-out embryo, ``inside`` marks the training grid's range."""

    test_rmse_mN: float
    baseline_rmse_mN: float
    test_rmse_full_mN: float
    prediction_mN: np.ndarray
    inside: np.ndarray


def evaluate_folds(problem: Problem, params: torch.Tensor) -> list[FoldTest]:
    """Held-out errors of each fold's ``params [F, 7]`` (one batch)."""
    folds = problem.folds
    lengths = [f.test.n_samples for f in folds]
    width = max(lengths)
    d = np.stack(
        [
            np.pad(f.test.deformation_um, (0, width - n), mode="edge")
            for f, n in zip(folds, lengths, strict=True)
        ]
    )
    deformation = torch.tensor(d, dtype=problem.grid.dtype, device=problem.grid.device)
    index = torch.arange(len(folds))
    force = problem.force_mN(params, index, deformation).double().cpu().numpy()
    tests = []
    for k, (fold, n) in enumerate(zip(folds, lengths, strict=True)):
        dd, measured, pred = fold.test.deformation_um, fold.test.force_mN, force[k, :n]
        inside = (dd >= fold.grid[0]) & (dd <= fold.grid[-1])
        baseline = resample(fold.grid, fold.target, dd[inside])
        tests.append(
            FoldTest(
                test_rmse_mN=_rmse(pred[inside], measured[inside]),
                baseline_rmse_mN=_rmse(baseline, measured[inside]),
                test_rmse_full_mN=_rmse(pred, measured),
                prediction_mN=pred,
                inside=inside,
            )
        )
    return tests


def fitted_params(folds: Sequence[Fold], rows: Sequence[dict]) -> torch.Tensor:
    """Each fold's fitted genes ``[F, 7]`` (float64) from a run's result rows
    (``results.json``'s ``folds``), matched by speed and left-out embryo."""
    by_key = {(float(r["speed_um_s"]), int(r["left_out"])): r for r in rows}
    params = []
    for fold in folds:
        row = by_key.get((fold.speed, fold.left_out))
        if row is None:
            raise ValueError(
                f"no fitted genes for {fold.speed:g} µm/s, embryo {fold.left_out} in the "
                "results given"
            )
        params.append([float(row[g]) for g in GENES])
    return torch.tensor(params, dtype=torch.float64)


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) == 0:
        return math.nan
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def summarize_speed(rows: Sequence[dict]) -> dict:
    """Mean ± sd across folds of the test errors and of every gene, with each gene's
    coefficient of variation (sd / mean: a first identifiability signal). Each statistic
    is of the finite values, ``n`` of them (a whole-curve error is NaN where the simulated
    cell failed before the end of the left-out curve)."""

    def stats(values):  # of the finite values, ``n`` of them
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        if len(v) == 0:
            return {"mean": math.nan, "sd": math.nan, "n": 0}
        sd = float(v.std(ddof=1)) if len(v) > 1 else 0.0
        return {"mean": float(v.mean()), "sd": sd, "n": len(v)}

    out = {
        key: stats([r[key] for r in rows])
        for key in ("test_rmse_mN", "baseline_rmse_mN", "test_rmse_full_mN", "train_mse_mN2")
    }
    out["genes"] = {}
    for g in GENES:
        s = stats([r[g] for r in rows])
        s["cv"] = s["sd"] / s["mean"] if s["mean"] else math.nan
        s["log10_sd"] = stats([math.log10(r[g]) for r in rows])["sd"]
        out["genes"][g] = s
    out["folds"] = len(rows)
    out["model_beats_baseline"] = sum(r["test_rmse_mN"] < r["baseline_rmse_mN"] for r in rows)
    return out
