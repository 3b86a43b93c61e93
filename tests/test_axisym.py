"""The axisymmetric fast path is the full model restricted to rotation-symmetric states."""

import math
from dataclasses import replace

import pytest
import torch

from torchcell import axisym, axisym_kernel
from torchcell.forces import ModelConfig, internal_force
from torchcell.integrate import COLLAPSED, EXPLODED, NONFINITE, OK
from torchcell.mesh import build_mesh
from torchcell.params import log_uniform, make_params
from torchcell.simulate import simulate

BACKENDS = ["kernel", "torch"] if axisym_kernel.available() else ["torch"]
CONFIGS = [
    ModelConfig(),
    ModelConfig(pressure="normal"),
    ModelConfig(pressure="normal", volume="disks"),
]


def _typical(**over):
    genes = dict(m=1e-7, m_c=1e-7, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)
    genes.update(over)
    return make_params(**genes)


def _random_symmetric_states(config, centre, seed, batch, dq, dv):
    """A 5x10 mesh, its axisymmetric geometry, random in-bound genes and random states
    ``q`` (rest ± ``dq`` µm) and ``q̇`` (± ``dv`` µm/s)."""
    mesh = build_mesh(5, 10, centre=centre, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, config)
    gen = torch.Generator().manual_seed(seed)
    p = log_uniform(batch, gen)
    noise = torch.randn(batch, geo.n_dof, generator=gen, dtype=torch.float64)
    q = axisym.rest_state(geo, batch) + dq * noise
    qd = dv * torch.randn(batch, geo.n_dof, generator=gen, dtype=torch.float64)
    return mesh, geo, p, q, qd


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("centre", [True, False])
def test_generalized_force_equals_the_full_models_force_on_a_symmetric_state(config, centre):
    mesh, geo, p, q, qd = _random_symmetric_states(config, centre, seed=3, batch=4, dq=15, dv=40)
    x, v = axisym.expand(q, mesh), axisym.expand(qd, mesh)
    v[:, mesh.bottom] = 0.0  # expand() places the bottom pole at -R; its velocity is 0
    full = internal_force(x, v, p, mesh, config)
    reduced = axisym.generalized_force(q, qd, p, geo, config)
    scale = full.abs().max()
    assert (axisym.reduce(full, mesh) - reduced).abs().max() < 1e-11 * scale
    # By symmetry the full force on each ring's slot-0 particle has no azimuthal component.
    slot0 = full[:, 1 : mesh.bottom : mesh.n_per_ring, 1]
    assert slot0.abs().max() < 1e-11 * scale


@pytest.mark.parametrize("config", CONFIGS)
def test_rest_state_feels_no_force_and_has_the_meshs_volume(config):
    mesh = build_mesh(6, 12, dtype=torch.float32)
    geo = axisym.axisym_geometry(mesh, config)
    q = axisym.rest_state(geo, 2)
    f = axisym.generalized_force(
        q, torch.zeros_like(q), _typical(kappa=1e-4)[None].float().expand(2, -1), geo, config
    )
    assert f.abs().max() < 1e-3  # µN, with the stiffest pressure in bounds
    v0 = mesh.v0_polyhedral if config.volume == "polyhedral" else mesh.v0_disks
    assert geo.v0 == pytest.approx(v0, rel=1e-6)  # float32 rounding of the rest positions


def test_expand_then_reduce_is_the_identity_and_matches_the_mesh_at_rest():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, ModelConfig())
    q = axisym.rest_state(geo, 1)
    assert torch.allclose(axisym.expand(q, mesh)[0], mesh.x0, atol=1e-10)
    q2 = q + torch.randn_like(q)
    assert torch.equal(axisym.reduce(axisym.expand(q2, mesh), mesh), q2)


def test_exact_jacobians_match_finite_differences():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    config = ModelConfig()
    geo = axisym.axisym_geometry(mesh, config)
    gen = torch.Generator().manual_seed(0)
    p = log_uniform(2, gen)
    q = axisym.rest_state(geo, 2) + 5 * torch.randn(
        2, geo.n_dof, generator=gen, dtype=torch.float64
    )
    qd = torch.randn(2, geo.n_dof, generator=gen, dtype=torch.float64)
    force, jq, jv = axisym.jacobians(q, qd, p, geo, config)
    eps = 1e-5
    atol = 1e-9 * float(force.abs().max()) / eps  # round-off of the central differences
    for j in range(geo.n_dof):
        e = torch.zeros_like(q)
        e[:, j] = eps
        fd_q = (
            axisym.generalized_force(q + e, qd, p, geo, config)
            - axisym.generalized_force(q - e, qd, p, geo, config)
        ) / (2 * eps)
        fd_v = (
            axisym.generalized_force(q, qd + e, p, geo, config)
            - axisym.generalized_force(q, qd - e, p, geo, config)
        ) / (2 * eps)
        assert torch.allclose(jq[..., j], fd_q, rtol=1e-5, atol=atol)
        assert torch.allclose(jv[..., j], fd_v, rtol=1e-5, atol=atol)


def test_axisymmetric_and_full_models_follow_the_same_trajectory_before_any_buckling():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    # Slow dynamics and a converged RK4 in both, so that only the state representation differs.
    p = torch.stack([_typical(m=1e-3, m_c=1e-3), _typical(m=1e-3, m_c=1e-3, k1=3.0, b2=0.05)])
    d = torch.linspace(0.0, 60.0, 7)
    kw = dict(dt=1e-3, method="rk4", position_times=[0.3, 0.6])
    full = simulate(p, torch.tensor([100.0, 120.0]), d, mesh, model="full", **kw)
    fast = simulate(p, torch.tensor([100.0, 120.0]), d, mesh, model="axisymmetric", **kw)
    assert (full.status == OK).all() and (fast.status == OK).all()
    assert torch.allclose(fast.force, full.force, rtol=1e-5, atol=1e-6 * full.force.abs().max())
    assert (fast.positions - full.positions).abs().max() < 1e-5


@pytest.mark.parametrize("method, order", [("rk4", 4), ("semi_implicit", 1), ("bdf2", 2)])
def test_measured_convergence_order_matches_the_declared_order(method, order):
    mesh = build_mesh(4, 8, dtype=torch.float64)
    config = ModelConfig(floor=False)
    geo = axisym.axisym_geometry(mesh, config)
    step = axisym.METHODS[method]
    assert step.order == order
    p = _typical(m=1e-3, m_c=1e-3, b1=1e-2)[None]  # slow, smooth dynamics
    speed = torch.tensor([100.0], dtype=torch.float64)

    def run(h, fn, t_end=0.4):
        s = axisym.initial_state(geo, speed)
        for _ in range(round(t_end / h)):
            s, _ = fn(s, p, speed, geo, config, h)
        return s.x

    ref = run(6.25e-5, axisym.rk4_step, t_end=0.05)
    hs = [1e-3, 5e-4, 2.5e-4] if method == "rk4" else [0.01, 0.005, 0.0025]
    errs = [float((run(h, step, t_end=0.05) - ref).abs().max()) for h in hs]
    slope = math.log(errs[0] / errs[-1]) / math.log(hs[0] / hs[-1])
    assert abs(slope - order) < 0.5, (errs, slope)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["bdf2", "semi_implicit"])
def test_a_batch_equals_its_individuals_run_alone(method, backend):
    mesh = build_mesh(4, 8, dtype=torch.float64)
    p = torch.stack([_typical(), _typical(k1=0.3, kappa=0.1), _typical(m=1e-9, b2=0.1)])
    speed = torch.tensor([100.0, 120.0, 100.0])
    d = torch.linspace(0.0, 100.0, 11)
    batch = simulate(p, speed, d, mesh, dt=1e-2, method=method, backend=backend)
    for i in range(3):
        alone = simulate(
            p[i : i + 1], speed[i : i + 1], d, mesh, dt=1e-2, method=method, backend=backend
        )
        assert torch.allclose(batch.force[i], alone.force[0], rtol=1e-10, atol=1e-10)


def test_an_exploding_individual_is_frozen_and_flagged_without_touching_its_batch_mates():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    good = torch.stack([_typical(m=1e-3, m_c=1e-3), _typical(m=1e-3, m_c=1e-3, k1=2.0)])
    # RK4 far above the stability limit of a light, stiff cell blows up.
    bad = _typical(m=1e-10, m_c=1e-10, k1=100.0, b1=1e-6, b2=1e-5)[None]
    d = torch.linspace(0.0, 20.0, 5)
    alone = simulate(good, 100.0, d, mesh, method="rk4", dt=1e-3)
    mixed = simulate(torch.cat([good, bad]), 100.0, d, mesh, method="rk4", dt=1e-3)
    assert int(mixed.status[2]) in (NONFINITE, EXPLODED, COLLAPSED)
    # Its force stands up to its last good state (d = 0 here) and is NaN after it.
    assert torch.isfinite(mixed.force[2, 0]) and torch.isnan(mixed.force[2, 1:]).all()
    assert torch.equal(mixed.force[:2], alone.force)
    assert (mixed.status[:2] == OK).all()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["bdf2", "semi_implicit"])
def test_floor_is_never_crossed(method, backend):
    mesh = build_mesh(4, 8, dtype=torch.float64)
    p = _typical(kappa=0.1)[None]
    times = [1.0, 2.0, 3.0]
    r = simulate(
        p, 100.0, [300.0], mesh, dt=5e-3, method=method, position_times=times, backend=backend
    )
    assert r.status[0] == OK
    assert r.positions[..., 2].min() >= -mesh.radius
    # ... while the rings do reach it (so the check above is not vacuous).
    assert r.positions[:, -1, :, 2].min() <= -mesh.radius * (1 - 1e-6)


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("centre", [True, False])
def test_analytic_jacobians_equal_the_autodiff_ones(config, centre):
    _, geo, p, q, qd = _random_symmetric_states(config, centre, seed=1, batch=3, dq=20, dv=50)
    f_ad, jq_ad, jv_ad = axisym.jacobians_autodiff(q, qd, p, geo, config)
    for _ in range(2):  # the second call reuses the cached assembly layout
        f, jq, jv = axisym.jacobians(q, qd, p, geo, config)
        assert torch.allclose(f, f_ad, rtol=1e-14, atol=0)
        scale_q = jq_ad.abs().amax((1, 2), keepdim=True)
        scale_v = jv_ad.abs().amax((1, 2), keepdim=True)
        assert ((jq - jq_ad).abs() / scale_q).max() < 1e-12
        assert ((jv - jv_ad).abs() / scale_v).max() < 1e-12


def _moving_state(config, seed):
    """A random symmetric state of 3 individuals, floor off, the top pole at its speed."""
    cfg = replace(config, floor=False)
    _, geo, p, q, qd = _random_symmetric_states(cfg, True, seed=seed, batch=3, dq=10, dv=30)
    return cfg, geo, p, q, qd, -qd[:, geo.ztop]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("config", CONFIGS)
def test_step_solves_the_linearised_backward_euler_system(config, backend):
    # The step solves for the new velocity, (M − hD − h²K) q̇' = M q̇ + h F(q, 0); that is the
    # textbook (M − hD − h²K) Δq̇ = h (F + h K q̇) only because F is affine in q̇. Check the
    # textbook residual with the separately assembled Jacobians (no floor, top pole held).
    cfg, geo, p, q, qd, speed = _moving_state(config, seed=5)
    h = 1e-3
    state = axisym.State(x=q, v=qd, t=0.0, status=torch.zeros(3, dtype=torch.long))
    new, _ = axisym.semi_implicit_step(state, p, speed, geo, cfg, h, backend=backend)
    force, jq, jv = axisym.jacobians(q, qd, p, geo, cfg)
    mass = axisym.coordinate_mass(p, geo)
    dqd = new.v - qd
    lhs = mass * dqd - h * (jv @ dqd[..., None])[..., 0] - h * h * (jq @ dqd[..., None])[..., 0]
    rhs = h * (force + h * (jq @ qd[..., None])[..., 0])
    free = slice(0, geo.ztop)  # the top pole's row is replaced by its prescribed speed
    scale = rhs[:, free].abs().max()
    assert ((lhs - rhs)[:, free].abs().max() / scale) < 1e-10
    assert torch.equal(new.v[:, geo.ztop], -speed)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("config", CONFIGS)
def test_bdf2_step_solves_its_linearised_system(config, backend):
    # BDF2: M (q̇' − v*) = βh F(q', q̇') with q' = q* + βh q̇', linearised about (q*, q̇):
    # F(q', q̇') ≈ F(q*, q̇) + K (q' − q*) + D (q̇' − q̇), with K, D assembled separately.
    cfg, geo, p, q, qd, speed = _moving_state(config, seed=6)
    h = 1e-3
    status = torch.zeros(3, dtype=torch.long)
    q_prev, qd_prev = q - h * qd, qd * 0.9  # a past one step back
    free = axisym.dof_mask(q, axisym.generalized_force(q, qd, p, geo, cfg), geo, cfg)
    state = axisym.State(x=q, v=qd, t=0.0, status=status, warm=(q_prev, qd_prev, free, free, None))
    new, _ = axisym.bdf2_step(state, p, speed, geo, cfg, h, backend=backend)
    q_star, v_star, bh = (4 * q - q_prev) / 3, (4 * qd - qd_prev) / 3, 2 * h / 3
    force, jq, jv = axisym.jacobians(q_star, qd, p, geo, cfg)

    def mv(m, x):
        return (m @ x[..., None])[..., 0]

    mass = axisym.coordinate_mass(p, geo)
    lhs = mass * (new.v - v_star)
    # The solve moves every coordinate by q' − q* = βh q̇' (then the top pole is put on its path).
    rhs = bh * (force + mv(jq, bh * new.v) + mv(jv, new.v - qd))
    rows = slice(0, geo.ztop)  # the top pole's row is replaced by its prescribed speed
    terms = [mass * new.v, mass * v_star, bh * force, bh * mv(jq, bh * new.v), bh * mv(jv, new.v)]
    scale = max(float(t[:, rows].abs().max()) for t in terms)  # the residual is a difference
    assert (lhs - rhs)[:, rows].abs().max() / scale < 1e-10
    assert torch.allclose(new.x[:, rows], q_star[:, rows] + bh * new.v[:, rows], rtol=1e-12)
    assert torch.allclose(new.x[:, geo.ztop], geo.radius - speed * h, rtol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bdf2_restarts_with_an_euler_step_first_and_when_contacts_change(backend):
    cfg = ModelConfig(floor=False)
    _, geo, p, q, qd = _random_symmetric_states(cfg, True, seed=7, batch=2, dq=5, dv=10)
    speed = -qd[:, geo.ztop]
    start = axisym.State(x=q, v=qd, t=0.0, status=torch.zeros(2, dtype=torch.long))
    h = 1e-3
    first, _ = axisym.bdf2_step(start, p, speed, geo, cfg, h, backend=backend)
    euler, _ = axisym.semi_implicit_step(start, p, speed, geo, cfg, h, backend=backend)
    assert torch.equal(first.x, euler.x) and torch.equal(first.v, euler.v)
    # With a smooth past, the second step is BDF2's, not Euler's ...
    smooth, _ = axisym.bdf2_step(first, p, speed, geo, cfg, h, backend=backend)
    euler, _ = axisym.semi_implicit_step(
        replace(first, warm=None), p, speed, geo, cfg, h, backend=backend
    )
    assert (smooth.x - euler.x).abs().amax(1).min() > 1e-9
    # ... but an individual whose held set changed in the last step (a landing) restarts.
    q_prev, qd_prev, held_start, held_end, _ = first.warm
    landed = held_end.clone()
    landed[1, geo.n_rings] = 0.0
    kicked, _ = axisym.bdf2_step(
        replace(first, warm=(q_prev, qd_prev, held_start, landed, None)),
        p,
        speed,
        geo,
        cfg,
        h,
        backend=backend,
    )
    assert torch.equal(kicked.x[0], smooth.x[0])
    assert torch.allclose(kicked.x[1], euler.x[1], rtol=1e-13, atol=1e-13)


def test_a_light_stiff_cell_landing_on_the_floor_is_not_pumped_to_an_explosion():
    # This set blew up when floor contact was a projection after the step: each landing
    # removed volume, the stiff pressure kicked back, and the ring chattered with growing energy.
    mesh = build_mesh(12, 24, dtype=torch.float64)
    p = make_params(
        m=4.68e-09, m_c=2.33e-06, k1=86.3, k2=5.94e-04, b1=8.76e-06, b2=1.18e-04, kappa=9.99e-03
    )
    r = simulate(p[None], 100.0, torch.linspace(0.0, 200.0, 21), mesh, position_times=[2.0])
    assert r.status[0] == OK
    assert r.positions[0, 0, :, 2].min() >= -mesh.radius
    assert (
        r.positions[0, 0, :, 2] <= -mesh.radius * (1 - 1e-6)
    ).sum() > mesh.n_per_ring  # rings rest on it
    assert r.force[0].max() < 5e3  # µN: no pressure kicks (it reached 1e5-1e6 when it failed)


def test_a_membrane_folding_through_itself_is_flagged_collapsed():
    mesh = build_mesh(12, 24, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, ModelConfig())
    q = axisym.rest_state(geo, 3)
    q[1, 0] = -1.0  # ring 1 across the axis
    q[2, geo.n_rings : geo.zc] = 0.0  # every ring squashed flat onto the equator plane
    q[2, geo.ztop] = 0.0
    assert axisym.collapsed(q, geo).tolist() == [False, True, True]
    # ... and such an individual ends with the COLLAPSED status, not as a silent garbage curve.
    soft = make_params(
        m=2.54e-09, m_c=2.94e-09, k1=5.17e-03, k2=0.347, b1=1.51e-06, b2=6.81e-05, kappa=2.65e-04
    )
    r = simulate(soft[None], 100.0, [450.0], mesh)
    assert int(r.status[0]) == COLLAPSED and torch.isnan(r.force).all()


def test_the_centre_particle_leaving_the_cell_is_flagged_collapsed():
    mesh = build_mesh(6, 12, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, ModelConfig())
    q = axisym.rest_state(geo, 3)
    q[:, geo.ztop] = -100.0  # a deep indentation: the top pole 100 µm below the equator,
    q[:, geo.zc] = -150.0  # the centre pushed down ahead of it (still inside the cell)
    q[1, geo.zc] = -100.0  # the pole driven onto the centre: from here on it is in the dimple
    q[2, geo.zc] = -mesh.radius  # the centre on the fixed bottom pole
    assert axisym.collapsed(q, geo).tolist() == [False, True, True]
    # Without centre links the centre particle is free: where it sits is no failure.
    free = axisym.axisym_geometry(
        build_mesh(6, 12, centre=False, dtype=torch.float64), ModelConfig()
    )
    assert not axisym.collapsed(q, free).any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_pole_driven_through_the_centre_particle_ends_the_curve_as_collapsed(backend):
    # Fitted genes (a LOOCV fold on synthetic data) whose top pole reaches the centre particle
    # at 504.75 µm, both 195 µm above the bottom pole. The centre link's force turns round
    # there: at dt 2.5 ms the force fell from +1.67 to -0.98 mN in one step, then read from
    # -17.6 kN to +125 N (0.09 mN at 510 µm) with the status OK until the cell blew up near
    # 512 µm; at the 5 ms here (the same crossing, half the steps) it read -383 mN at 510 µm.
    mesh = build_mesh(6, 12, dtype=torch.float64)
    p = make_params(m=1e-5, m_c=3.07e-09, k1=0.152, k2=3.79, b1=1.56e-03, b2=1e-5, kappa=1e-4)[None]
    d = torch.linspace(400.0, 520.0, 13)
    r = simulate(p, 100.0, d, mesh, dt=5e-3, backend=backend)
    assert int(r.status[0]) == COLLAPSED
    good = torch.isfinite(r.force[0])
    n_good = int(good.sum())
    assert n_good == 11 and bool(good[:n_good].all())  # up to 500 µm, NaN from 510 µm
    assert bool((r.force[0, :n_good] > 1e3).all())  # µN: still pushing back, no sign flip
    short = simulate(p, 100.0, d[:n_good], mesh, dt=5e-3, backend=backend)
    assert int(short.status[0]) == OK and torch.equal(r.force[0, :n_good], short.force[0])
