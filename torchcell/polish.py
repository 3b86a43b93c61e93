"""A batched local polish of GA winners: Levenberg–Marquardt in unit coordinates.

The GA finds the basin; it is slow to reach the bottom of it (a 12 × 15 GA left blind fits
of synthetic cohorts 4–10× above the training MSE of the genes that made them). A
least-squares method that uses the residual's shape converges there in a few iterations.

Every fold is its own problem, all stepped together. Per iteration and fold:

1. the Jacobian of the residual ``r [S]`` by forward differences in the unit coordinates
   ``u [G]`` (a step ``h``, taken backwards at the upper bound): ``G`` evaluations;
2. Marquardt steps ``(JᵀJ + λ (D + εI)) δ = −Jᵀ r`` with ``D = diag(JᵀJ)``, for several
   damping values ``λ`` at once (``λ`` times :data:`DAMPING_TRIALS`), each clipped to the
   unit box: ``len(DAMPING_TRIALS)`` evaluations;
3. the best trial is taken if it lowers the cost (then ``λ`` becomes the damping that won,
   divided by 3), otherwise the fold stays and ``λ`` grows 100×.

The Jacobian probes of all folds form one batch (:func:`forward_jacobian`), and so do
all folds' trials. A fold stops when an accepted
step improves its cost by less than ``tolerance`` (relative), when ``λ`` exceeds
``max_damping`` (no descent direction left), or after ``iterations``. The cost never rises:
the start is kept unless a trial beats it. A failed evaluation (NaN residual) is a rejected
trial; a Jacobian column that cannot be formed is zero (that gene is held this iteration).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

DAMPING_TRIALS = (0.1, 1.0, 10.0)


@dataclass(frozen=True)
class PolishResult:
    """The polished unit genes ``u [F, G]``, their cost (mean squared residual) ``[F]``,
    the cost before ``[F]``, each fold's cost per iteration and why it stopped, and its
    damping ``λ`` at the end ``[F]`` (to go on where it stopped: ``damping`` and ``stopped``
    of :func:`levenberg_marquardt`)."""

    u: torch.Tensor
    cost: torch.Tensor
    cost_before: torch.Tensor
    history: list[list[float]]
    reason: list[str]
    damping: torch.Tensor


def levenberg_marquardt(
    residual: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    u0: torch.Tensor,
    iterations: int = 10,
    h: float = 1e-3,
    damping: float = 1e-2,
    tolerance: float = 1e-4,
    max_damping: float = 1e6,
    log=None,
    stopped: list[str | None] | None = None,
) -> PolishResult:
    """Polish ``u0 [F, G]`` (unit coordinates in ``[0, 1]``) to lower each fold's mean
    squared residual. ``residual(u [n, G], fold [n]) -> [n, S]`` evaluates a batch of
    candidates of the given folds (NaN where one failed). See the module docstring.

    To go on with an earlier polish: ``damping`` may be each fold's ``[F]`` (its
    :attr:`PolishResult.damping`), and ``stopped`` its reasons (a fold with one does not
    move; ``"iterations"`` or ``None``: it goes on). The Jacobian is formed anew at the
    start, at the same point, so on a residual whose rows are independent the two parts
    take the steps of one polish run through."""
    if u0.ndim != 2:
        raise ValueError(f"levenberg_marquardt: u0 must be [folds, genes]; got {tuple(u0.shape)}")
    if iterations < 0 or h <= 0 or not bool((torch.as_tensor(damping) > 0).all()):
        raise ValueError(
            f"levenberg_marquardt: need iterations >= 0, h > 0, damping > 0; got "
            f"{iterations}, {h}, {damping}"
        )
    n_folds, n_genes = u0.shape
    u = u0.to(torch.float64).clamp(0.0, 1.0).clone()
    r = residual(u, torch.arange(n_folds)).to(torch.float64)
    cost = _cost(r)
    cost_before = cost.clone()
    lam = torch.as_tensor(damping, dtype=torch.float64).expand(n_folds).clone()
    history = [[float(c)] for c in cost]
    reason = [None if math.isfinite(float(c)) else "start failed" for c in cost]
    if stopped is not None:
        reason = [
            r or (x if x != "iterations" else None) for r, x in zip(reason, stopped, strict=True)
        ]
    jac: dict[int, torch.Tensor] = {}
    trials = torch.tensor(DAMPING_TRIALS, dtype=torch.float64)
    for it in range(iterations):
        active = [k for k in range(n_folds) if reason[k] is None]
        if not active:
            break
        # Two batches: the Jacobians of the folds that moved, then every active fold's trials.
        need = [k for k in active if k not in jac]
        a = torch.tensor(active)
        jtj = torch.zeros(len(active), n_genes, n_genes, dtype=torch.float64)
        jtr = torch.zeros(len(active), n_genes, dtype=torch.float64)
        n_probe = len(need) * n_genes
        if need:
            rows = torch.tensor(need)
            for k, j in zip(
                need, forward_jacobian(residual, u[rows], rows, r[rows], h), strict=True
            ):
                jac[k] = j  # [S, G]
        for i, k in enumerate(active):
            jtj[i] = jac[k].T @ jac[k]
            jtr[i] = jac[k].T @ r[k]
        scale = torch.diagonal(jtj, dim1=1, dim2=2)  # [n, G]
        eps = (1e-9 * scale.amax(1, keepdim=True)).clamp_min(1e-30)
        lams = lam[a][:, None] * trials  # [n, K]
        system = jtj[:, None] + lams[..., None, None] * torch.diag_embed(scale + eps)[:, None]
        delta = torch.linalg.solve(system, -jtr[:, None, :, None])[..., 0]
        cand = (u[a][:, None, :] + delta).clamp(0.0, 1.0)  # [n, K, G]
        r_cand = residual(cand.reshape(-1, n_genes), a.repeat_interleave(len(trials))).to(
            torch.float64
        )
        c_cand = _cost(r_cand).reshape(len(active), len(trials))
        best = c_cand.argmin(1)
        for i, k in enumerate(active):
            c_new = float(c_cand[i, best[i]])
            if c_new < float(cost[k]):
                gain = (float(cost[k]) - c_new) / float(cost[k])
                u[k] = cand[i, best[i]]
                r[k] = r_cand.reshape(len(active), len(trials), -1)[i, best[i]]
                cost[k] = c_new
                lam[k] = lams[i, best[i]] / 3.0
                jac.pop(k)
                if gain < tolerance:
                    reason[k] = "tolerance"
            else:
                lam[k] = lam[k] * 100.0
                if lam[k] > max_damping:
                    reason[k] = "no descent"
            history[k].append(float(cost[k]))
        if log is not None:
            finite = cost[torch.isfinite(cost)]
            med = float(finite.median()) if finite.numel() else math.inf
            log(
                f"polish: iteration {it + 1}/{iterations}, {n_probe + cand.shape[0] * len(trials)} "
                f"evaluations, median cost {med:.4g}, running {sum(x is None for x in reason)}"
            )
    reason = [x if x is not None else "iterations" for x in reason]
    return PolishResult(
        u=u, cost=cost, cost_before=cost_before, history=history, reason=reason, damping=lam
    )


def forward_jacobian(residual, u: torch.Tensor, rows: torch.Tensor, r: torch.Tensor, h: float):
    """``[n, S, G]`` forward-difference Jacobian of ``residual`` at ``u [n, G]`` (unit
    coordinates; the residual's rows ``rows [n]``, where it is ``r [n, S]``): a step ``h``
    in each coordinate, backwards at the upper bound, all ``n · G`` probes one batch. An
    entry that cannot be formed (a failed probe) is 0: that gene is held."""
    n, genes = u.shape
    steps = torch.where(u + h > 1.0, -h, h)  # [n, G]
    probes = u[:, None, :] + torch.diag_embed(steps)  # [n, G, G]
    r_probe = residual(probes.reshape(-1, genes), rows.repeat_interleave(genes))
    r_probe = r_probe.to(torch.float64).reshape(n, genes, -1)
    jac = (r_probe - r[:, None, :]) / steps[..., None]  # [n, G, S]
    return torch.nan_to_num(jac, nan=0.0, posinf=0.0, neginf=0.0).transpose(1, 2)


def _cost(r: torch.Tensor) -> torch.Tensor:
    """Mean squared residual per row; ``inf`` where a row is not finite."""
    c = (r * r).mean(-1)
    return torch.where(torch.isfinite(c), c, math.inf)
