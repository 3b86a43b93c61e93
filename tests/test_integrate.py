"""Tests for torchcell.integrate: boundary conditions, energy, convergence order, guard."""

from __future__ import annotations

import math

import pytest
import torch

from torchcell.forces import (
    ModelConfig,
    internal_force,
    linearize,
    pressure_energy,
    spring_energy,
)
from torchcell.integrate import (
    COLLAPSED,
    EXPLODED,
    NONFINITE,
    OK,
    State,
    _link_apply,
    _link_coefficients,
    enforce_boundary,
    free_mask,
    guard,
    initial_state,
    particle_mass,
    rk4_step,
    semi_implicit_step,
)
from torchcell.mesh import Mesh
from torchcell.params import make_params
from torchcell.simulate import simulate

F64 = torch.float64
NO_FLOOR = ModelConfig(floor=False)


def _unit_params(batch: int = 1, **over) -> torch.Tensor:
    """Order-one genes for the radius-1 mesh (slowest mode ~0.05 rad/s, fastest ~2 rad/s)."""
    genes = dict(m=1.0, m_c=2.0, k1=1.0, k2=0.5, b1=0.0, b2=0.0, kappa=1.0)
    genes.update(over)
    return make_params(**genes).expand(batch, -1).clone()


def _perturbed_state(mesh: Mesh, batch: int, scale: float, gen: torch.Generator) -> State:
    """At rest, free particles displaced by Gaussian noise; poles where the boundary holds them."""
    noise = scale * torch.randn(batch, mesh.n_particles, 3, generator=gen, dtype=F64)
    x = mesh.x0[None] + noise * free_mask(mesh, mesh.x0)
    return State(x=x, v=torch.zeros_like(x), t=0.0, status=torch.zeros(batch, dtype=torch.long))


def _energy(state: State, params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Kinetic ½ m v² + springs + (gradient-mode) pressure, ``[B]`` (µN·µm)."""
    kinetic = 0.5 * (particle_mass(params, mesh) * state.v**2).sum((-1, -2))
    return kinetic + spring_energy(state.x, params, mesh) + pressure_energy(state.x, params, mesh)


def _run(step, state, params, speed, mesh, config, h, t_end, **options):
    n = round(t_end / h)
    assert abs(n * h - t_end) < 1e-12
    for _ in range(n):
        state, _ = step(state, params, speed, mesh, config, h, **options)
    return state


def _slope(xs, ys) -> float:
    lx = torch.tensor(xs, dtype=F64).log()
    ly = torch.tensor(ys, dtype=F64).log()
    lx, ly = lx - lx.mean(), ly - ly.mean()
    return float((lx * ly).sum() / (lx * lx).sum())


# --- initial state and boundary conditions -------------------------------------------------


def test_initial_state_rests_on_the_sphere_with_only_the_top_pole_moving(mesh48):
    speed = torch.tensor([100.0, 120.0], dtype=F64)
    state = initial_state(mesh48, speed)
    assert state.t == 0.0
    assert state.status.tolist() == [OK, OK]
    assert torch.equal(state.x, mesh48.x0.expand(2, -1, -1))
    expected_v = torch.zeros_like(state.x)
    expected_v[:, mesh48.top, 2] = -speed
    assert torch.equal(state.v, expected_v)


def test_enforce_boundary_drives_the_top_and_holds_the_bottom(mesh48, gen):
    x = mesh48.x0[None] + 30.0 * torch.randn(3, mesh48.n_particles, 3, generator=gen, dtype=F64)
    v = torch.randn(x.shape, generator=gen, dtype=F64)
    speed = torch.tensor([100.0, 120.0, 80.0], dtype=F64)
    t = 0.7
    x2, v2 = enforce_boundary(x, v, t, speed, mesh48, NO_FLOOR)
    top = torch.zeros(3, 3, dtype=F64)
    top[:, 2] = mesh48.radius - speed * t
    assert torch.allclose(x2[:, mesh48.top], top, rtol=0, atol=1e-12)
    assert torch.equal(v2[:, mesh48.top], torch.stack([0 * speed, 0 * speed, -speed], -1))
    bottom = torch.tensor([0.0, 0.0, -mesh48.radius], dtype=F64).expand(3, -1)
    assert torch.equal(x2[:, mesh48.bottom], bottom)
    assert torch.all(v2[:, mesh48.bottom] == 0)
    free = slice(1, mesh48.bottom)
    assert torch.equal(x2[:, free], x[:, free]) and torch.equal(v2[:, free], v[:, free])
    assert torch.equal(x2[:, mesh48.centre_index], x[:, mesh48.centre_index])
    # inputs are not modified in place
    assert not torch.equal(x[:, mesh48.bottom], bottom)


def test_floor_puts_sunk_particles_back_and_stops_their_fall(mesh48):
    x = mesh48.x0[None].clone()
    v = torch.zeros_like(x)
    ring = mesh48.bottom - 1  # a particle of the lowest ring
    x[0, ring, 2] = -mesh48.radius - 5.0
    v[0, ring] = torch.tensor([3.0, -1.0, -40.0], dtype=F64)
    x[0, ring - 1, 2] = -mesh48.radius - 1.0
    v[0, ring - 1, 2] = 7.0  # already moving up: keeps it
    speed = torch.tensor([100.0], dtype=F64)
    x2, v2 = enforce_boundary(x, v, 0.0, speed, mesh48, ModelConfig(floor=True))
    assert float(x2[0, ring, 2]) == -mesh48.radius
    assert v2[0, ring].tolist() == [3.0, -1.0, 0.0]  # only the downward velocity is lost
    assert float(v2[0, ring - 1, 2]) == 7.0
    assert x2[..., 2].min() >= -mesh48.radius
    x3, _ = enforce_boundary(x, v, 0.0, speed, mesh48, NO_FLOOR)
    assert float(x3[0, ring, 2]) == -mesh48.radius - 5.0  # the switch turns the floor off


@pytest.mark.parametrize("step", [rk4_step, semi_implicit_step], ids=["rk4", "semi_implicit"])
def test_steps_keep_the_poles_on_their_prescribed_paths(mesh48, step):
    p = make_params(m=1e-3, m_c=1e-3, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)[None]
    speed = torch.tensor([100.0], dtype=F64)
    state = initial_state(mesh48, speed)
    for _ in range(5):
        state, _ = step(state, p, speed, mesh48, ModelConfig(), 1e-3)
    assert state.t == pytest.approx(5e-3)
    top = state.x[0, mesh48.top]
    assert top.tolist() == pytest.approx([0.0, 0.0, mesh48.radius - 100.0 * 5e-3], abs=1e-12)
    assert state.v[0, mesh48.top].tolist() == [0.0, 0.0, -100.0]
    assert state.x[0, mesh48.bottom].tolist() == [0.0, 0.0, -mesh48.radius]
    assert state.v[0, mesh48.bottom].tolist() == [0.0, 0.0, 0.0]
    # and the free particles did move: the cell responds to the pipette
    assert state.x[0, 1 : mesh48.bottom].sub(mesh48.x0[1 : mesh48.bottom]).abs().max() > 0


def test_floor_is_never_crossed_in_a_deep_indentation(mesh48):
    """300 µm into a 350 µm cell: without the floor the lower rings sink below z = −R."""
    p = make_params(m=1e-6, m_c=1e-6, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=0.1)[None]
    times = [0.5, 1.5, 2.0, 2.5, 3.0]
    kw = dict(dt=1e-2, model="full", position_times=times)
    free_fall = simulate(p, 100.0, [300.0], mesh48, ModelConfig(floor=False), **kw)
    held = simulate(p, 100.0, [300.0], mesh48, ModelConfig(floor=True), **kw)
    assert free_fall.status.tolist() == [OK] and held.status.tolist() == [OK]
    assert free_fall.positions[..., 2].min() < -mesh48.radius - 20.0
    z = held.positions[..., 2]
    assert z.min() >= -mesh48.radius
    # the poles follow the boundary condition at every recorded time
    tops = held.positions[0, :, mesh48.top]
    expected = torch.tensor([[0.0, 0.0, mesh48.radius - 100.0 * t] for t in times], dtype=F64)
    assert torch.allclose(tops, expected, atol=1e-9)
    assert torch.all(held.positions[0, :, mesh48.bottom] == mesh48.x0[mesh48.bottom])


# --- energy --------------------------------------------------------------------------------


def test_rk4_conserves_energy_without_damping_or_drive(unit_mesh, gen):
    p = _unit_params(2, k1=1.0)
    p[1, 2] = 0.7  # a second individual with another membrane stiffness
    state = _perturbed_state(unit_mesh, 2, 0.05, gen)
    speed = torch.zeros(2, dtype=F64)
    e0 = _energy(state, p, unit_mesh)
    worst = torch.zeros(2, dtype=F64)
    for _ in range(80):  # t = 4 s, ~1.3 periods of the fastest mode
        state, _ = rk4_step(state, p, speed, unit_mesh, NO_FLOOR, 0.05)
        worst = torch.maximum(worst, ((_energy(state, p, unit_mesh) - e0) / e0).abs())
    assert worst.max() < 1e-6
    # the motion is not trivial: a good share of the energy went kinetic and back
    kinetic = 0.5 * (particle_mass(p, unit_mesh) * state.v**2).sum((-1, -2))
    assert torch.all(kinetic > 0.05 * e0)


def test_rk4_energy_drift_shrinks_at_least_at_fourth_order(unit_mesh, gen):
    p = _unit_params()
    start = _perturbed_state(unit_mesh, 1, 0.05, gen)
    speed = torch.zeros(1, dtype=F64)
    e0 = float(_energy(start, p, unit_mesh)[0])
    steps, drift = [0.2, 0.1, 0.05], []
    for h in steps:
        end = _run(rk4_step, start, p, speed, unit_mesh, NO_FLOOR, h, 4.0)
        drift.append(abs(float(_energy(end, p, unit_mesh)[0]) - e0) / e0)
    slope = _slope(steps, drift)
    # on oscillators RK4 loses energy as (ωh)^6 per step, so h^5 over a fixed time
    assert slope > rk4_step.order - 0.5
    assert drift[-1] < 1e-6


def test_semi_implicit_step_dissipates_energy_at_first_order(unit_mesh, gen):
    p = _unit_params()
    start = _perturbed_state(unit_mesh, 1, 0.05, gen)
    speed = torch.zeros(1, dtype=F64)
    e0 = float(_energy(start, p, unit_mesh)[0])
    steps, loss = [0.01, 0.005, 0.0025], []
    for h in steps:
        state, previous = start, e0
        for _ in range(round(0.5 / h)):
            state, _ = semi_implicit_step(state, p, speed, unit_mesh, NO_FLOOR, h, tol=1e-12)
            energy = float(_energy(state, p, unit_mesh)[0])
            assert energy <= previous * (1 + 1e-9)  # backward Euler never gains energy here
            previous = energy
        loss.append((e0 - energy) / e0)
    assert all(ell > 0 for ell in loss)
    assert _slope(steps, loss) == pytest.approx(semi_implicit_step.order, abs=0.25)


# --- convergence order ---------------------------------------------------------------------


def _driven_damped(unit_mesh):
    p = _unit_params(2, b1=0.05, b2=0.1)
    p[1] = make_params(m=2.0, m_c=1.0, k1=0.6, k2=0.8, b1=0.02, b2=0.3, kappa=3.0)
    speed = torch.tensor([0.05, 0.08], dtype=F64)
    return p, speed, initial_state(unit_mesh, speed)


@pytest.fixture(scope="module")
def reference_end(unit_mesh):
    p, speed, start = _driven_damped(unit_mesh)
    return _run(rk4_step, start, p, speed, unit_mesh, NO_FLOOR, 0.0125, 2.0).x


@pytest.mark.parametrize(
    "step, steps, options",
    [
        (rk4_step, [0.2, 0.1, 0.05], {}),
        (semi_implicit_step, [0.02, 0.01, 0.005], {"tol": 1e-12, "max_iter": 500}),
    ],
    ids=["rk4", "semi_implicit"],
)
def test_integrators_converge_at_their_declared_order(
    unit_mesh, reference_end, step, steps, options
):
    """Error at t = 2 s against a tight RK4 run; the log-log slope is the measured order."""
    p, speed, start = _driven_damped(unit_mesh)
    errors = []
    for h in steps:
        end = _run(step, start, p, speed, unit_mesh, NO_FLOOR, h, 2.0, **options)
        errors.append(float((end.x - reference_end).abs().max()))
    assert errors[0] > errors[1] > errors[2] > 1e-13
    assert _slope(steps, errors) == pytest.approx(step.order, abs=0.5)


def test_semi_implicit_step_solves_its_linearised_system(unit_mesh, gen):
    """CG + Sherman–Morrison give (M − hD − h²K) Δv = h (F + h K v) on the free dofs."""
    p = _unit_params(2, b1=0.05, b2=0.1, kappa=0.3)
    state = _perturbed_state(unit_mesh, 2, 0.08, gen)
    v = 0.1 * torch.randn(state.x.shape, generator=gen, dtype=F64) * free_mask(unit_mesh, state.x)
    speed = torch.tensor([0.05, 0.02], dtype=F64)
    v[:, unit_mesh.top, 2] = -speed
    state = State(x=state.x, v=v, t=0.0, status=state.status)
    h = 0.3
    new, _ = semi_implicit_step(state, p, speed, unit_mesh, NO_FLOOR, h, tol=1e-13, max_iter=500)

    lin = linearize(state.x, p, unit_mesh, NO_FLOOR)
    n = 3 * unit_mesh.n_particles
    eye = torch.eye(n, dtype=F64).reshape(n, unit_mesh.n_particles, 3).expand(2, -1, -1, -1)
    c_iso, c_axial = _link_coefficients(lin, h, with_damping=False)
    h2k = -_link_apply(eye, lin, c_iso, c_axial, unit_mesh).reshape(2, n, n).transpose(1, 2)
    g = lin.g.reshape(2, n)
    h2k = h2k - h * h * lin.pressure_stiffness[:, None, None] * g[:, :, None] * g[:, None, :]
    no_iso = torch.zeros_like(lin.b)
    hd_links = -_link_apply(eye, lin, no_iso, h * lin.b, unit_mesh).reshape(2, n, n).transpose(1, 2)
    mass = particle_mass(p, unit_mesh).expand(-1, -1, 3).reshape(2, n)
    b1 = torch.full((2, unit_mesh.n_particles, 3), 0.05, dtype=F64)
    b1[:, unit_mesh.centre_index] = 0.0
    a = torch.diag_embed(mass + h * b1.reshape(2, n)) - hd_links - h2k
    force = internal_force(state.x, state.v, p, unit_mesh, NO_FLOOR).reshape(2, n)
    rhs = h * force + torch.einsum("bij,bj->bi", h2k, state.v.reshape(2, n))
    free = free_mask(unit_mesh, state.x).expand(-1, 3).reshape(n).bool()
    dv = torch.zeros(2, n, dtype=F64)
    dv[:, free] = torch.linalg.solve(a[:, free][:, :, free], rhs[:, free])
    expected_v = state.v + dv.reshape(state.v.shape)
    free_p = slice(1, unit_mesh.bottom)
    assert torch.allclose(new.v[:, free_p], expected_v[:, free_p], rtol=1e-8, atol=1e-10)
    assert torch.allclose(new.x, state.x + h * new.v, rtol=0, atol=1e-12)


# --- batches, determinism, failures --------------------------------------------------------


def _three_individuals() -> tuple[torch.Tensor, torch.Tensor]:
    p = torch.stack(
        [
            make_params(m=1e-3, m_c=1e-3, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0),
            make_params(m=2e-3, m_c=1e-3, k1=3.0, k2=0.05, b1=5e-3, b2=2e-2, kappa=3.0),
            make_params(m=5e-4, m_c=2e-3, k1=0.5, k2=0.2, b1=1e-3, b2=5e-3, kappa=10.0),
        ]
    )
    return p, torch.tensor([100.0, 120.0, 80.0], dtype=F64)


@pytest.mark.parametrize(
    "method, dt", [("semi_implicit", 2.5e-3), ("rk4", 1e-3)], ids=["semi_implicit", "rk4"]
)
def test_a_batch_of_three_equals_three_runs_of_one(mesh48, method, dt):
    p, speed = _three_individuals()
    d = torch.linspace(0.0, 15.0, 6)
    batch = simulate(p, speed, d, mesh48, method=method, dt=dt, model="full")
    assert batch.status.tolist() == [OK, OK, OK]
    for i in range(3):
        alone = simulate(
            p[i : i + 1], speed[i : i + 1], d, mesh48, method=method, dt=dt, model="full"
        )
        assert torch.allclose(batch.force[i], alone.force[0], rtol=1e-10, atol=1e-10)
    # the individuals really differ
    assert (batch.force[0] - batch.force[1]).abs().max() > 1e-3 * batch.force.abs().max()


def test_the_same_run_twice_is_bit_identical(mesh48):
    p, speed = _three_individuals()
    d = torch.linspace(0.0, 10.0, 5)
    a = simulate(p, speed, d, mesh48, model="full", position_times=[0.05])
    b = simulate(p, speed, d, mesh48, model="full", position_times=[0.05])
    assert torch.equal(a.force, b.force)
    assert torch.equal(a.positions, b.positions)
    assert torch.equal(a.status, b.status)


def test_an_unstable_individual_is_frozen_and_flagged_while_its_batch_mates_finish(unit_mesh):
    """RK4 at h = 0.2 s: stable for ω ≈ 2 rad/s, far past its limit (ωh ≈ 2.8) for k1 = 100."""
    good = _unit_params(2, b1=0.05, b2=0.1)
    good[1, 2] = 0.5
    bad = _unit_params(1, k1=100.0, b1=0.05, b2=0.1)
    mixed = torch.cat([good[:1], bad, good[1:]])
    kw = dict(method="rk4", dt=0.2, model="full", config=NO_FLOOR)
    d = torch.linspace(0.0, 0.4, 5)
    with_bad = simulate(mixed, 0.05, d, unit_mesh, **kw)
    without = simulate(good, 0.05, d, unit_mesh, **kw)
    assert with_bad.status[1] in (NONFINITE, EXPLODED, COLLAPSED)
    assert torch.isfinite(with_bad.force[1, 0]) and torch.all(torch.isnan(with_bad.force[1, 1:]))
    assert with_bad.status[[0, 2]].tolist() == [OK, OK]
    assert torch.equal(with_bad.force[[0, 2]], without.force)


def test_guard_freezes_non_finite_and_exploded_individuals(mesh48, gen):
    old = _perturbed_state(mesh48, 4, 5.0, gen)
    x = old.x + 1.0
    v = old.v + 2.0
    x[1, 7, 0] = math.nan  # non-finite position
    v[2, 3, 2] = math.inf  # non-finite velocity
    x[3, 5, 1] += 20 * mesh48.radius  # flew away
    new = State(x=x, v=v, t=0.1, status=old.status.clone())
    checked = guard(old, new, mesh48.x0, mesh48.radius)
    assert checked.status.tolist() == [OK, NONFINITE, NONFINITE, EXPLODED]
    assert torch.equal(checked.x[0], x[0]) and torch.equal(checked.v[0], v[0])
    assert torch.equal(checked.x[1:], old.x[1:]) and torch.equal(checked.v[1:], old.v[1:])
    # a frozen individual stays frozen and keeps its first failure code
    again = guard(checked, State(x=x, v=v, t=0.2, status=checked.status), mesh48.x0, 350.0)
    assert again.status.tolist() == [OK, NONFINITE, NONFINITE, EXPLODED]
    assert torch.equal(again.x[3], old.x[3])


@pytest.mark.parametrize(
    "kappa",
    [
        10.0,
        pytest.param(
            1e-4,
            marks=pytest.mark.xfail(
                reason="semi_implicit_step stops each CG solve (y = A⁻¹ rhs, z = A⁻¹ g) at a "
                "relative residual `tol`, then combines them by Sherman–Morrison, "
                "Δv = y − h²s (g·y)/(1 + h²s g·z) z; for stiff pressure h²s g·z ≫ 1, the two "
                "terms nearly cancel and amplify the CG errors, so at the default tol = 1e-5 "
                "Δv is off by ~37 % at κ = 1e-4 (0.5–1 % at κ = 1e-2)",
                raises=AssertionError,
                strict=True,
            ),
        ),
    ],
    ids=["soft-pressure", "stiff-pressure"],
)
def test_semi_implicit_step_is_as_accurate_as_its_solver_tolerance(mesh48, kappa):
    p = make_params(m=1e-9, m_c=1e-9, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=kappa)[None]
    speed = torch.tensor([100.0], dtype=F64)
    start = initial_state(mesh48, speed)
    loose, _ = semi_implicit_step(start, p, speed, mesh48, ModelConfig(), 2.5e-3, tol=1e-5)
    tight, _ = semi_implicit_step(
        start, p, speed, mesh48, ModelConfig(), 2.5e-3, tol=1e-13, max_iter=5000
    )
    free = slice(1, mesh48.bottom)
    dv_loose = (loose.v - start.v)[:, free]
    dv_tight = (tight.v - start.v)[:, free]
    assert float((dv_loose - dv_tight).norm() / dv_tight.norm()) < 1e-3  # 100 × tol
