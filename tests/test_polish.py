import math

import pytest
import torch

from torchcell.polish import levenberg_marquardt


def _linear(a: torch.Tensor, b: torch.Tensor):
    """Residual ``A u − b`` of each fold (``a [F, S, G]``, ``b [F, S]``)."""

    def residual(u, fold):
        return torch.einsum("nsg,ng->ns", a[fold], u) - b[fold]

    return residual


def test_linear_least_squares_reaches_the_normal_equations_solution():
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(3, 12, 4, generator=gen, dtype=torch.float64)
    truth = 0.2 + 0.6 * torch.rand(3, 4, generator=gen, dtype=torch.float64)
    b = torch.einsum("fsg,fg->fs", a, truth) + 0.01 * torch.randn(3, 12, generator=gen).double()
    expected = torch.linalg.lstsq(a, b[..., None]).solution[..., 0]
    res = levenberg_marquardt(_linear(a, b), torch.full((3, 4), 0.5), iterations=20)
    assert torch.allclose(res.u, expected, atol=1e-6)
    assert (res.cost < res.cost_before).all()


def test_rosenbrock_valley_is_followed_to_its_minimum():
    # r = [10 (v − w²), 1 − w] with w = 2 u0 − 0.5, v = 2 u1 − 0.5: the minimum at u = 0.75.
    def residual(u, fold):
        w, v = 2 * u[:, 0] - 0.5, 2 * u[:, 1] - 0.5
        return torch.stack([10 * (v - w * w), 1 - w], 1)

    res = levenberg_marquardt(residual, torch.tensor([[0.1, 0.6]]), iterations=60, tolerance=0)
    assert torch.allclose(res.u, torch.tensor([[0.75, 0.75]], dtype=torch.float64), atol=1e-4)
    costs = res.history[0]
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))


def test_solution_outside_the_box_ends_on_its_bound():
    # Separable: each gene's unconstrained optimum is 1.4 and −0.3, so clipped 1 and 0.
    a = torch.eye(2, dtype=torch.float64)[None]
    b = torch.tensor([[1.4, -0.3]], dtype=torch.float64)
    res = levenberg_marquardt(_linear(a, b), torch.tensor([[0.5, 0.5]]), iterations=20)
    assert ((res.u >= 0) & (res.u <= 1)).all()
    assert torch.allclose(res.u, torch.tensor([[1.0, 0.0]], dtype=torch.float64), atol=1e-6)


def test_failed_evaluations_are_rejected_and_the_cost_never_rises():
    # The optimum (0.8) lies in a region where the "simulation" fails (NaN beyond 0.6).
    def residual(u, fold):
        r = (u - 0.8) * torch.tensor([1.0, 2.0], dtype=torch.float64)
        return torch.where(u[:, :1] > 0.6, math.nan, r)

    res = levenberg_marquardt(residual, torch.tensor([[0.2, 0.2]]), iterations=30)
    assert float(res.u[0, 0]) <= 0.6
    assert math.isfinite(float(res.cost[0])) and res.cost[0] < res.cost_before[0]
    assert all(b <= a for a, b in zip(res.history[0], res.history[0][1:], strict=False))


def test_a_failed_start_is_left_as_it_is():
    def residual(u, fold):
        return torch.where(fold[:, None] == 0, math.nan, u - 0.3)

    u0 = torch.tensor([[0.9], [0.9]], dtype=torch.float64)
    res = levenberg_marquardt(residual, u0, iterations=5)
    assert res.reason[0] == "start failed" and float(res.u[0, 0]) == 0.9
    assert abs(float(res.u[1, 0]) - 0.3) < 1e-6


def test_folds_step_independently():
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(4, 10, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(4, 10, generator=gen, dtype=torch.float64)

    def curved(u, fold):  # nonlinear, so the iterations differ per fold
        return _linear(a, b)(u, fold) + 0.5 * torch.sin(4 * u).sum(1, keepdim=True)

    u0 = torch.rand(4, 3, generator=gen, dtype=torch.float64)
    together = levenberg_marquardt(curved, u0, iterations=8)
    for k in range(4):

        def alone(u, fold, k=k):
            return curved(u, torch.full_like(fold, k))

        single = levenberg_marquardt(alone, u0[k : k + 1], iterations=8)
        assert torch.allclose(single.u[0], together.u[k], atol=1e-12)
        assert single.history[0] == pytest.approx(together.history[k], rel=1e-12)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="u0 must be"):
        levenberg_marquardt(lambda u, f: u, torch.zeros(3))
    with pytest.raises(ValueError, match="h > 0"):
        levenberg_marquardt(lambda u, f: u, torch.zeros(1, 2), h=0.0)


def test_a_polish_in_two_parts_takes_the_steps_of_one():
    # The Rosenbrock valley from two starts, the near one out of descent directions within
    # the first part: 15 + 15 iterations, the second part given the first's damping and
    # reasons, end where 30 do.
    def residual(u, fold):
        w, v = 2 * u[:, 0] - 0.5, 2 * u[:, 1] - 0.5
        return torch.stack([10 * (v - w * w), 1 - w], 1)

    u0 = torch.tensor([[0.1, 0.6], [0.75, 0.7501]])
    whole = levenberg_marquardt(residual, u0, iterations=30)
    first = levenberg_marquardt(residual, u0, iterations=15)
    assert first.reason == ["iterations", "no descent"]
    rest = levenberg_marquardt(
        residual, first.u, iterations=15, damping=first.damping, stopped=first.reason
    )
    assert torch.equal(rest.u, whole.u) and torch.equal(rest.damping, whole.damping)
    assert rest.reason == whole.reason
    assert rest.history[0] == whole.history[0][15:]
