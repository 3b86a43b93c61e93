"""The relaxation extension (torchcell.params.MECHANICS k_r, tau_r): a Maxwell arm beside
every membrane link's spring, a standard linear solid. Its dashpot follows the Maxwell
law, its limits are the two springs it sits between, and both linearly implicit steps keep
their order of convergence with its internal variables. (Null = baseline and exact
Jacobians: tests/test_mechanics.py; kernel = eager: tests/test_axisym_kernel.py.)"""

import math

import pytest
import torch

from torchcell import axisym, axisym_kernel
from torchcell.forces import ModelConfig
from torchcell.integrate import OK, State, guard
from torchcell.mesh import build_mesh
from torchcell.params import K1, K_R, TAU_R, extend, make_params
from torchcell.simulate import simulate

BACKENDS = ["kernel", "torch"] if axisym_kernel.available() else ["torch"]
ELASTIC = make_params(m=1e-9, m_c=1e-9, k1=1.0, k2=0.05, b1=1e-6, b2=1e-5, kappa=0.1)
DEPTHS = torch.linspace(0.0, 300.0, 13)


def _relaxing(p: torch.Tensor, k_r: float, tau_r: float) -> torch.Tensor:
    row = extend(p[None] if p.ndim == 1 else p).clone()
    row[:, K_R], row[:, TAU_R] = k_r, tau_r
    return row


def _unrelaxed(k_r: float) -> torch.Tensor:
    """``ELASTIC`` with the arm's spring added to its links for good: ``k1 + k_r``."""
    stiffer = ELASTIC.clone()
    stiffer[K1] += k_r
    return stiffer[None]


def _force(p, mesh, backend="auto", **options) -> torch.Tensor:
    return simulate(p, 110.0, DEPTHS, mesh, backend=backend, **options).force


def test_an_arm_stretched_at_a_constant_rate_follows_the_maxwell_law():
    # Every link stretched at the same rate: the sphere scaled about the fixed bottom pole.
    # A Maxwell arm stretched at rate c L from rest carries k_r τ c L (1 − exp(−t/τ)); the
    # implicit law of torchcell.axisym.relax converges to it at first order (Euler steps).
    mesh = build_mesh(4, 8, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, ModelConfig())
    p = _relaxing(ELASTIC, 0.8, 0.4)
    rest, rate, duration = axisym.rest_state(geo, 1), 0.05, 1.2
    lengths = axisym.rest_lengths(geo)

    def scaled(t):  # every level's (ρ, z + R) times 1 + rate t
        q = rest.clone()
        lam = 1.0 + rate * t
        q[:, : geo.n_rings] *= lam
        q[:, geo.n_rings :] = (q[:, geo.n_rings :] + geo.radius) * lam - geo.radius
        return q

    errors = []
    for steps in (40, 80, 160):
        h = duration / steps
        s = None
        for n in range(steps):
            s = axisym.relax(s, scaled((n + 1) * h), p, geo, h)
        arm_k, arm_rest = axisym.arms(p, s, geo)
        tension = arm_k * (axisym.membrane_lengths(scaled(duration), geo) - arm_rest)
        tau = float(p[0, TAU_R])
        exact = float(p[0, K_R]) * tau * rate * lengths * (1 - math.exp(-duration / tau))
        errors.append(float(((tension[0] - exact) / exact).abs().max()))
    assert errors[0] < 0.05
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.1)
    assert errors[1] / errors[2] == pytest.approx(2.0, rel=0.1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_slow_arm_is_an_added_spring_and_a_fast_one_vanishes(backend):
    # τ ≫ the indentation's 2.7 s: the arm never relaxes, the link is a spring k1 + k_r, to
    # first order in t/τ. τ ≪ h: the arm relaxes within a step and the link is k1 alone.
    mesh = build_mesh(6, 12, dtype=torch.float64)
    k_r = 0.5
    spring = _force(_unrelaxed(k_r), mesh, backend, dt=5e-3)
    plain = _force(ELASTIC[None], mesh, backend, dt=5e-3)
    assert (spring - plain).abs().max() > 0.1 * plain.abs().max()  # the arm's size matters
    gaps = []
    for tau in (1e3, 1e4):
        slow = _force(_relaxing(ELASTIC, k_r, tau), mesh, backend, dt=5e-3)
        gaps.append(float((slow - spring).abs().max()))
    assert gaps[0] < 1e-2 * float(spring.abs().max())
    assert gaps[0] / gaps[1] == pytest.approx(10.0, rel=0.05)
    fast = _force(_relaxing(ELASTIC, k_r, 1e-8), mesh, backend, dt=5e-3)
    assert (fast - plain).abs().max() < 1e-4 * plain.abs().max()


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_force_lies_between_the_relaxed_and_the_unrelaxed_link_and_grows_with_tau(backend):
    mesh = build_mesh(6, 12, dtype=torch.float64)
    k_r = 0.5
    # From 125 µm on (index 5): before, the contact's transient rings in these light cells.
    upper = _force(_unrelaxed(k_r), mesh, backend, dt=5e-3)[0, 5:]
    lower = _force(ELASTIC[None], mesh, backend, dt=5e-3)[0, 5:]
    taus = (0.1, 0.5, 2.5)
    rows = torch.cat([_relaxing(ELASTIC, k_r, tau) for tau in taus])
    between = _force(rows, mesh, backend, dt=5e-3)[:, 5:]
    assert bool((between > lower).all()) and bool((between < upper).all())
    assert bool((between[1:] > between[:-1]).all())


@pytest.mark.parametrize("method, low, high", [("semi_implicit", 1.8, 3.6), ("bdf2", 3.6, 4.4)])
def test_the_steps_keep_their_order_with_relaxing_links(method, low, high):
    # BDF2 halves its error 4 times per halved step (measured 4.12, 4.03); Euler is first
    # order, here still pre-asymptotic (measured 3.46, 3.16, trending to 2 at smaller steps).
    mesh = build_mesh(6, 12, dtype=torch.float64)
    p = _relaxing(ELASTIC, 0.5, 0.2)
    d = torch.linspace(20.0, 200.0, 10)

    def run(dt):
        return simulate(p, 110.0, d, mesh, method=method, dt=dt).force[0]

    reference = run(7.8125e-5)
    errors = [float((run(dt) - reference).abs().max()) for dt in (1e-2, 5e-3, 2.5e-3)]
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(low < r < high for r in ratios), ratios


def test_the_eager_and_compiled_steps_carry_the_same_arms():
    if not axisym_kernel.available():
        pytest.skip("numba is not installed")
    mesh = build_mesh(6, 12, dtype=torch.float64)
    p = torch.cat([_relaxing(ELASTIC, 0.5, 0.3), _relaxing(ELASTIC, 0.0, 1.0)])
    eager = _force(p, mesh, "torch", dt=5e-3)
    kernel = _force(p, mesh, "kernel", dt=5e-3)
    assert torch.allclose(eager, kernel, rtol=1e-9, atol=1e-9)


def test_relaxation_is_refused_where_it_is_not_implemented():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    p = _relaxing(ELASTIC, 0.5, 1.0)
    with pytest.raises(ValueError, match="relaxation"):
        simulate(p, 100.0, [10.0], mesh, method="rk4", dt=1e-5)
    with pytest.raises(ValueError, match="axisymmetric model only"):
        simulate(p, 100.0, [10.0], mesh, model="full")
    with pytest.raises(ValueError, match="row 0 gene tau_r is -1.0"):
        simulate(_relaxing(ELASTIC, 0.5, -1.0), 100.0, [10.0], mesh)


def test_a_failed_individual_keeps_its_arms_where_it_failed():
    x = torch.zeros(2, 4, dtype=torch.float64)
    old = State(x=x, v=x, t=0.0, status=torch.zeros(2, dtype=torch.long), internal=None)
    broken = x.clone()
    broken[1, 0] = math.nan
    arms = torch.ones(2, 3, dtype=torch.float64)
    new = guard(old, State(x=broken, v=x, t=0.1, status=old.status, internal=arms), x[0], 1.0)
    assert new.status.tolist()[0] == OK and new.status.tolist()[1] != OK
    assert new.internal[0].tolist() == [1.0] * 3  # moved on
    assert new.internal[1].tolist() == [0.0] * 3  # frozen at its last good (rest) state
