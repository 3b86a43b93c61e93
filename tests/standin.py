"""Helpers for the diagnosis tests' cheap stand-ins of the simulator (power laws in the
deformation): folds of a known truth, and the stand-in's best fit on a grid of its genes."""

import numpy as np
import torch

from torchcell import ga
from torchcell.data import IndentationSeries
from torchcell.diagnose import gap
from torchcell.loocv import Fold

SPEED = 100.0


class PowerLaw:
    """A stand-in for :class:`torchcell.loocv.Problem` whose model is a power law in the
    deformation, ``a (d / 100 µm)^p`` mN with genes ``(a, p)``: cheap, and neither a shifted
    nor a stiffened power law is a power law. A row with the mechanical columns
    (:data:`torchcell.params.MECHANICS`, after the two genes) is stiffened by
    ``1 + β (d / 300 µm)² / 100``, and its relaxation arm adds what a Maxwell arm stretched
    at a constant rate carries, ``k_r τ_r (1 − exp(−t / τ_r))`` mN at ``t = d / speed``."""

    def __init__(self, folds):
        self.folds, self.dt = folds, 0.01
        self.lower = torch.tensor([0.01, 1.0], dtype=torch.float64)
        self.upper = torch.tensor([1.0, 3.0], dtype=torch.float64)

    def params(self, u):
        return ga.decode(u.to(torch.float64), self.lower, self.upper)

    def force_mN(self, params, fold, deformation):
        force = params[:, :1] * (deformation / 100.0) ** params[:, 1:2]
        if params.shape[1] > 2:
            force = force * (1 + params[:, 2:3] / 100 * (deformation / 300.0) ** 2)
            k_r, tau_r = params[:, 5:6], params[:, 6:7]
            rate = deformation / SPEED / tau_r.clamp_min(1e-300)
            force = force + k_r * tau_r * (1 - torch.exp(-rate))
        return force


def folds_of(truth, n=4, speed=SPEED):
    """``n`` folds at ``speed`` (µm/s) whose training target (0–300 µm) and left-out
    embryo (0–320 µm) are both ``truth(d)``."""
    grid = np.linspace(0.0, 300.0, 40)
    d = np.linspace(0.0, 320.0, 60)
    out = []
    for k in range(1, n + 1):
        test = IndentationSeries(speed, k, d / speed * 1000, d, truth(d))
        out.append(Fold(speed, k, (), grid, truth(grid), np.zeros_like(grid), test))
    return out


def best_on_grid(problem, folds, a_values, p_values):
    """The stand-in ``problem``'s prediction (:func:`gap.predict`) with the genes ``(a, p)``
    of the grid ``a_values × p_values`` that fit the first fold's target best, in every
    fold: what a blind baseline fit returns, having absorbed what it can of an effect."""
    a, p = np.meshgrid(a_values, p_values)
    genes = torch.tensor(np.stack([a.ravel(), p.ravel()], 1))
    grid = torch.tensor(folds[0].grid).expand(len(genes), -1)
    mse = ((problem.force_mN(genes, None, grid) - torch.tensor(folds[0].target)) ** 2).mean(1)
    best = genes[mse.argmin()].expand(len(folds), -1).clone()
    return gap.predict(problem, best)
