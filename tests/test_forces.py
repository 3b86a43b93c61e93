"""Tests for torchcell.forces: analytic springs, force = −∇energy, invariances, pressure."""

from __future__ import annotations

import math

import pytest
import torch

from torchcell.forces import (
    ModelConfig,
    centre_damping_force,
    indentation_force,
    internal_force,
    linearize,
    membrane_damping_force,
    pressure_change,
    pressure_direction,
    pressure_energy,
    pressure_force,
    spring_energy,
    spring_force,
    thesis_normals,
)
from torchcell.integrate import _jacobi_diagonal, _link_apply, _link_coefficients
from torchcell.mesh import CENTRE, MEMBRANE, Mesh, build_mesh, polyhedral_volume
from torchcell.params import B1, B2, K1, K2, KAPPA, make_params

F64 = torch.float64
# torch.func.jvp traces through torch.jit internals that warn on this torch version
quiet_jit = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")
GRADIENT = ModelConfig(pressure="gradient", floor=False)
NORMAL = ModelConfig(pressure="normal", floor=False)
NORMAL_DISKS = ModelConfig(pressure="normal", volume="disks", floor=False)


def _params(batch: int = 1, **over) -> torch.Tensor:
    genes = dict(m=1e-6, m_c=2e-6, k1=1.5, k2=0.3, b1=1e-3, b2=2e-2, kappa=0.5)
    genes.update(over)
    return make_params(**genes).expand(batch, -1).clone()


def _random_params(batch: int, gen: torch.Generator) -> torch.Tensor:
    """Distinct positive genes per individual (order-one spread around :func:`_params`)."""
    return _params(batch) * torch.exp(torch.randn(batch, 7, generator=gen, dtype=F64) * 0.5)


def _perturbed(mesh: Mesh, batch: int, scale: float, gen: torch.Generator) -> torch.Tensor:
    """``x0`` plus Gaussian noise of ``scale`` µm on every particle, ``[batch, P, 3]``."""
    noise = torch.randn(batch, mesh.n_particles, 3, generator=gen, dtype=F64)
    return mesh.x0[None] + scale * noise


def _rotation(gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=F64))
    q = q * torch.sign(torch.diagonal(r))
    return q * torch.sign(torch.linalg.det(q))


def _two_particles(rest: tuple[float, float, float]) -> Mesh:
    """Hand-made mesh: particles 0 and 1 (membrane), 2 (centre); links 0–1, 0–2, 1–2."""
    return Mesh(
        n_rings=0,
        n_per_ring=1,
        radius=1.0,
        centre=True,
        x0=torch.zeros(3, 3, dtype=F64),
        links=torch.tensor([[0, 1], [0, 2], [1, 2]]),
        rest=torch.tensor(rest, dtype=F64),
        kind=torch.tensor([MEMBRANE, CENTRE, CENTRE]),
        triangles=torch.zeros(0, 3, dtype=torch.long),
        triangle_weight=torch.zeros(0, dtype=F64),
        quad=torch.zeros(2, 4, dtype=torch.long),
    )


# --- springs -------------------------------------------------------------------------------


def test_two_particle_spring_has_the_hookean_value():
    """A 3-4-5 triangle: |d| = 5, L = 2, k1 = 2 gives 2·3·(0.6, 0.8, 0) on particle 0."""
    mesh = _two_particles(rest=(2.0, 1.0, math.sqrt(20.0)))
    x = torch.tensor([[[0.0, 0, 0], [3, 4, 0], [0, 0, -2]]], dtype=F64)
    p = _params(k1=2.0, k2=0.5)
    f = spring_force(x, p, mesh)[0]
    # particle 0: membrane link stretched by 3 toward particle 1, centre link stretched by 1
    u01 = torch.tensor([0.6, 0.8, 0.0], dtype=F64)
    expected0 = 2.0 * 3.0 * u01 + 0.5 * 1.0 * torch.tensor([0, 0, -1.0], dtype=F64)
    # particle 1: the membrane link pulls it back; its centre link (length √29) is stretched
    u12 = torch.tensor([-3.0, -4.0, -2.0], dtype=F64) / math.sqrt(29)
    expected1 = -2.0 * 3.0 * u01 + 0.5 * (math.sqrt(29) - math.sqrt(20)) * u12
    assert torch.allclose(f[0], expected0, rtol=1e-14, atol=1e-14)
    assert torch.allclose(f[1], expected1, rtol=1e-14, atol=1e-14)
    assert torch.allclose(f.sum(0), torch.zeros(3, dtype=F64), atol=1e-14)
    energy = (
        0.5 * 2.0 * 3.0**2 + 0.5 * 0.5 * 1.0**2 + 0.5 * 0.5 * (math.sqrt(29) - math.sqrt(20)) ** 2
    )
    assert float(spring_energy(x, p, mesh)[0]) == pytest.approx(energy, rel=1e-14)


def test_compressed_spring_pushes_the_particles_apart():
    mesh = _two_particles(rest=(10.0, 1.0, 1.0))
    x = torch.tensor([[[0.0, 0, 0], [0, 0, 4], [0, 0, 1]]], dtype=F64)
    f = spring_force(x, _params(k1=1.0, k2=0.0 + 1e-300), mesh)[0]
    assert f[0, 2] == pytest.approx(-6.0, rel=1e-12)  # 1·(4 − 10) along +ẑ, so downward
    assert f[1, 2] == pytest.approx(6.0, rel=1e-12)


def test_springs_are_at_rest_on_the_initial_sphere(mesh48):
    f = spring_force(mesh48.x0[None], _params(), mesh48)
    assert f.abs().max() < 1e-12
    assert float(spring_energy(mesh48.x0[None], _params(), mesh48)[0]) == 0.0


def test_membrane_and_centre_stiffness_act_on_their_own_links(mesh48):
    """Displacing the centre only strains centre links: its force scales with k2, not k1."""
    x = mesh48.x0[None].clone()
    x[0, mesh48.centre_index, 0] = 5.0
    f_a = spring_force(x, _params(k1=1.0, k2=0.3), mesh48)
    f_b = spring_force(x, _params(k1=50.0, k2=0.3), mesh48)
    f_c = spring_force(x, _params(k1=1.0, k2=0.6), mesh48)
    assert torch.allclose(f_a, f_b, rtol=1e-12, atol=1e-12)
    assert torch.allclose(f_c, 2 * f_a, rtol=1e-12, atol=1e-12)
    # to first order the centre springs restore with k2 Σ_p (x̂_p x̂_pᵀ) δ
    radial_x = mesh48.x0[: mesh48.n_membrane, 0] / mesh48.radius
    expected = -0.3 * float((radial_x**2).sum()) * 5.0
    assert float(f_a[0, mesh48.centre_index, 0]) == pytest.approx(expected, rel=1e-3)


@pytest.mark.parametrize("centre", [True, False])
def test_spring_force_is_minus_the_gradient_of_spring_energy(centre, gen):
    mesh = build_mesh(4, 8, centre=centre, dtype=F64)
    x = _perturbed(mesh, 3, 15.0, gen).requires_grad_(True)
    p = _random_params(3, gen)
    (grad,) = torch.autograd.grad(spring_energy(x, p, mesh).sum(), x)
    f = spring_force(x.detach(), p, mesh)
    assert torch.allclose(f, -grad, rtol=1e-10, atol=1e-10 * f.abs().max())


def test_pressure_force_is_minus_the_gradient_of_pressure_energy(mesh48, gen):
    x = _perturbed(mesh48, 3, 15.0, gen).requires_grad_(True)
    p = _random_params(3, gen)
    (grad,) = torch.autograd.grad(pressure_energy(x, p, mesh48).sum(), x)
    f = pressure_force(x.detach(), p, mesh48, GRADIENT)
    assert f.abs().max() > 0
    assert torch.allclose(f, -grad, rtol=1e-10, atol=1e-10 * f.abs().max())


def test_internal_force_at_rest_velocity_is_minus_the_gradient_of_the_total_energy(mesh48, gen):
    x = _perturbed(mesh48, 2, 10.0, gen).requires_grad_(True)
    p = _random_params(2, gen)
    energy = spring_energy(x, p, mesh48) + pressure_energy(x, p, mesh48)
    (grad,) = torch.autograd.grad(energy.sum(), x)
    v = torch.zeros_like(x)
    f = internal_force(x.detach(), v, p, mesh48, GRADIENT)
    assert torch.allclose(f, -grad, rtol=1e-10, atol=1e-10 * f.abs().max())


# --- invariances ---------------------------------------------------------------------------


def test_rigidly_moved_rest_cell_feels_no_internal_force(mesh48, gen):
    q = _rotation(gen)
    x = mesh48.x0[None] @ q.T + torch.tensor([40.0, -25.0, 60.0], dtype=F64)
    p = _params()
    scale = p[0, K1] * mesh48.radius
    assert spring_force(x, p, mesh48).abs().max() < 1e-10 * scale
    assert abs(float(pressure_change(x, p, mesh48, GRADIENT)[0])) < 1e-12
    assert pressure_force(x, p, mesh48, GRADIENT).abs().max() < 1e-8
    assert internal_force(x, torch.zeros_like(x), p, mesh48, GRADIENT).abs().max() < 1e-8
    assert internal_force(x, torch.zeros_like(x), p, mesh48, NORMAL).abs().max() < 1e-8


@pytest.mark.parametrize("config", [GRADIENT, NORMAL], ids=["gradient", "normal"])
def test_forces_rotate_and_translate_with_the_cell(mesh48, gen, config):
    """Frame indifference: F(x Qᵀ + t) = F(x) Qᵀ for a deformed cell."""
    x = _perturbed(mesh48, 2, 15.0, gen)
    p = _random_params(2, gen)
    q = _rotation(gen)
    shift = torch.tensor([30.0, 10.0, -45.0], dtype=F64)
    v = torch.zeros_like(x)
    f = internal_force(x, v, p, mesh48, config)
    f_moved = internal_force(x @ q.T + shift, v, p, mesh48, config)
    assert torch.allclose(f_moved, f @ q.T, rtol=1e-9, atol=1e-9 * f.abs().max())


def test_conservative_forces_have_zero_net_force_and_torque(mesh48, gen):
    """Springs, centre dashpots and gradient pressure conserve momentum and angular momentum."""
    x = _perturbed(mesh48, 3, 15.0, gen)
    v = 50.0 * torch.randn(x.shape, generator=gen, dtype=F64)
    p = _random_params(3, gen)
    for f in (
        spring_force(x, p, mesh48),
        pressure_force(x, p, mesh48, GRADIENT),
        centre_damping_force(x, v, p, mesh48),
    ):
        scale = f.abs().max()
        assert scale > 0
        assert f.sum(1).abs().max() < 1e-10 * scale * mesh48.n_particles
        torque = torch.linalg.cross(x, f).sum(1)
        assert torque.abs().max() < 1e-10 * scale * mesh48.radius * mesh48.n_particles


def test_thesis_pressure_has_no_net_force_on_a_uniformly_scaled_sphere(mesh48):
    x = 0.97 * mesh48.x0[None]
    p = _params()
    f = pressure_force(x, p, mesh48, NORMAL)
    assert f.abs().max() > 0
    assert f.sum(1).abs().max() < 1e-9 * f.abs().max()


# --- damping -------------------------------------------------------------------------------


def test_damping_vanishes_at_rest(mesh48, gen):
    x = _perturbed(mesh48, 2, 15.0, gen)
    v = torch.zeros_like(x)
    p = _random_params(2, gen)
    assert torch.all(membrane_damping_force(v, p, mesh48) == 0)
    assert torch.all(centre_damping_force(x, v, p, mesh48) == 0)


def test_centre_dashpot_ignores_rigid_motion_but_membrane_damping_is_absolute(mesh48, gen):
    x = _perturbed(mesh48, 1, 15.0, gen)
    p = _params()
    translation = torch.tensor([3.0, -2.0, 7.0], dtype=F64).expand_as(x)
    omega = torch.tensor([0.3, -0.1, 0.2], dtype=F64)
    rotation = torch.linalg.cross(omega.expand_as(x), x)
    for v in (translation, rotation, translation + rotation):
        assert centre_damping_force(x, v, p, mesh48).abs().max() < 1e-12 * v.abs().max()
        f = membrane_damping_force(v, p, mesh48)
        expected = -p[0, B1] * v.clone()
        expected[:, mesh48.centre_index] = 0.0
        assert torch.allclose(f, expected, rtol=1e-15, atol=0)


def test_centre_dashpot_resists_radial_motion_with_b2(mesh48):
    """The top pole moving toward the centre at speed s feels b2·s upward, the centre −that."""
    x = mesh48.x0[None]
    v = torch.zeros_like(x)
    v[0, mesh48.top, 2] = -100.0
    p = _params(b2=0.02)
    f = centre_damping_force(x, v, p, mesh48)
    assert float(f[0, mesh48.top, 2]) == pytest.approx(0.02 * 100.0, rel=1e-14)
    assert float(f[0, mesh48.centre_index, 2]) == pytest.approx(-0.02 * 100.0, rel=1e-14)
    assert f[0, 1 : mesh48.centre_index].abs().max() == 0
    # a tangential velocity does not load the radial dashpot
    v_t = torch.zeros_like(x)
    v_t[0, mesh48.top, 0] = 100.0
    assert centre_damping_force(x, v_t, p, mesh48).abs().max() < 1e-12


def test_without_centre_connections_there_is_no_centre_dashpot(gen):
    mesh = build_mesh(4, 8, centre=False, dtype=F64)
    x = _perturbed(mesh, 1, 10.0, gen)
    v = torch.randn(x.shape, generator=gen, dtype=F64)
    assert torch.all(centre_damping_force(x, v, _params(), mesh) == 0)
    # and the centre particle then feels no spring either
    assert torch.all(spring_force(x, _params(), mesh)[:, mesh.centre_index] == 0)


# --- pressure ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "config", [GRADIENT, NORMAL, NORMAL_DISKS], ids=["gradient", "normal", "normal-disks"]
)
def test_pressure_pushes_out_when_the_cell_shrinks_and_in_when_it_swells(mesh48, config):
    p = _params(kappa=0.5)
    radial = mesh48.x0[None, : mesh48.n_membrane] / mesh48.radius
    for scale, sign in ((0.95, 1.0), (1.05, -1.0)):
        x = scale * mesh48.x0[None]
        dp = float(pressure_change(x, p, mesh48, config)[0])
        # ΔP = −(V − V0)/(κ V0) with V = s³ V0 under uniform scaling
        assert dp == pytest.approx(-(scale**3 - 1) / 0.5, rel=1e-10)
        f = pressure_force(x, p, mesh48, config)[:, : mesh48.n_membrane]
        assert torch.all(sign * (f * radial).sum(-1) > 0)


def test_pressure_change_scales_inversely_with_compressibility(mesh48, gen):
    x = _perturbed(mesh48, 1, 10.0, gen)
    dp1 = pressure_change(x, _params(kappa=1.0), mesh48, GRADIENT)
    dp2 = pressure_change(x, _params(kappa=0.25), mesh48, GRADIENT)
    assert torch.allclose(dp2, 4 * dp1, rtol=1e-12)


def test_thesis_normals_are_unit_outward_and_radial_on_the_sphere():
    mesh = build_mesh(6, 12, dtype=F64)
    x = mesh.x0[None]
    n = thesis_normals(x, mesh)[0]
    membrane = slice(0, mesh.n_membrane)
    radial = x[0, membrane] / mesh.radius
    assert torch.allclose(n[membrane].norm(dim=-1), torch.ones(mesh.n_membrane, dtype=F64))
    # on the initial sphere the (right − left) × (up − down) normal is exactly radial
    assert torch.allclose((n[membrane] * radial).sum(-1), torch.ones(mesh.n_membrane, dtype=F64))
    assert torch.all(n[mesh.centre_index] == 0)


def test_thesis_normals_stay_outward_and_near_radial_on_a_perturbed_cell(gen):
    mesh = build_mesh(6, 12, dtype=F64)
    x = _perturbed(mesh, 2, 3.0, gen)  # ~1 % of R
    n = thesis_normals(x, mesh)[:, : mesh.n_membrane]
    radial = x[:, : mesh.n_membrane] / x[:, : mesh.n_membrane].norm(dim=-1, keepdim=True)
    cosine = (n * radial).sum(-1)
    assert torch.allclose(n.norm(dim=-1), torch.ones_like(cosine))
    assert cosine.min() > math.cos(math.radians(15))
    # and they follow the cell under a rotation
    q = _rotation(gen)
    assert torch.allclose(thesis_normals(x @ q.T, mesh)[:, : mesh.n_membrane], n @ q.T)


def test_both_pressure_directions_carry_three_times_the_volume(mesh48):
    """Σ x·∂V/∂x = 3V exactly; the thesis's Σ x·A n = N·A·sR = 4πR²·sR on the scaled sphere."""
    x = 0.99 * mesh48.x0[None]
    p = _params(kappa=1.0)
    dp = float(pressure_change(x, p, mesh48, GRADIENT)[0])
    work_g = float((x * pressure_force(x, p, mesh48, GRADIENT)).sum()) / dp
    work_n = float((x * pressure_force(x, p, mesh48, NORMAL)).sum()) / dp
    assert work_g == pytest.approx(3 * float(polyhedral_volume(x, mesh48)[0]), rel=1e-12)
    # A = 4πR²/N stays the rest area share; normals are exactly radial on the scaled sphere
    assert work_n == pytest.approx(4 * math.pi * mesh48.radius**3 * 0.99, rel=1e-12)


def test_thesis_pressure_work_approaches_the_volume_gradient_as_the_mesh_refines():
    """Σ x·A n / (Σ x·∂V/∂x) = 4πR³ / 3V_mesh → 1 at O(Δ²).

    Only the total agrees: particle by particle the equal-area share A = 4πR²/N is off by
    O(1) on a latitude/longitude mesh (pole particles own far less than 4πR²/N).
    """
    ratio = []
    for rings, per_ring in ((4, 8), (6, 12), (12, 24)):
        mesh = build_mesh(rings, per_ring, dtype=F64)
        x = mesh.x0[None]
        work_g = (x * pressure_direction(x, mesh, GRADIENT)).sum()
        work_n = (x * pressure_direction(x, mesh, NORMAL)).sum()
        ratio.append(float(work_n / work_g))
    assert ratio[0] > ratio[1] > ratio[2] > 1.0
    assert ratio[2] < 1.03


def test_indentation_force_is_the_vertical_internal_force_on_the_top_pole(mesh48):
    force = torch.zeros(2, mesh48.n_particles, 3, dtype=F64)
    force[0, mesh48.top] = torch.tensor([1.0, 2.0, 3.5], dtype=F64)
    force[1, mesh48.top + 1, 2] = 9.0  # not the top: ignored
    assert indentation_force(force, mesh48).tolist() == [3.5, 0.0]


def test_model_config_rejects_unknown_or_inconsistent_switches():
    with pytest.raises(ValueError, match="pressure must be one of"):
        ModelConfig(pressure="radial")
    with pytest.raises(ValueError, match="volume must be one of"):
        ModelConfig(pressure="normal", volume="voxels")
    with pytest.raises(ValueError, match="needs volume='polyhedral'"):
        ModelConfig(pressure="gradient", volume="disks")


# --- linearization used by the semi-implicit step -------------------------------------------


def _stretched(mesh: Mesh, gen: torch.Generator, batch: int = 2) -> torch.Tensor:
    """Every link longer than its rest length: a 6 % swelling plus 1 µm noise."""
    x = 1.06 * mesh.x0[None] + torch.randn(batch, mesh.n_particles, 3, generator=gen, dtype=F64)
    x[:, mesh.centre_index] = torch.randn(batch, 3, generator=gen, dtype=F64)
    return x


@quiet_jit
def test_spring_linearization_is_the_exact_jacobian_when_no_link_is_compressed(mesh48, gen):
    x = _stretched(mesh48, gen)
    p = _random_params(2, gen)
    lin = linearize(x, p, mesh48, GRADIENT)
    assert torch.all(lin.c > 0)  # the clamp is inactive
    w = torch.randn(x.shape, generator=gen, dtype=F64)
    _, jvp = torch.func.jvp(lambda y: spring_force(y, p, mesh48), (x,), (w,))
    # h = 1: _link_apply gives −(h²K) w on the links
    c_iso, c_axial = _link_coefficients(lin, 1.0, with_damping=False)
    kw = -_link_apply(w[:, None], lin, c_iso, c_axial, mesh48)[:, 0]
    assert torch.allclose(kw, jvp, rtol=1e-10, atol=1e-10 * jvp.abs().max())


@quiet_jit
def test_dashpot_linearization_is_the_exact_velocity_jacobian(mesh48, gen):
    x = _perturbed(mesh48, 2, 10.0, gen)
    v = torch.randn(x.shape, generator=gen, dtype=F64)
    p = _random_params(2, gen)
    lin = linearize(x, p, mesh48, GRADIENT)
    w = torch.randn(x.shape, generator=gen, dtype=F64)
    _, jvp = torch.func.jvp(lambda u: centre_damping_force(x, u, p, mesh48), (v,), (w,))
    dw = -_link_apply(w[:, None], lin, torch.zeros_like(lin.b), lin.b, mesh48)[:, 0]
    assert torch.allclose(dw, jvp, rtol=1e-10, atol=1e-12 * jvp.abs().max())
    assert torch.allclose(lin.b1, p[:, B1])
    assert torch.allclose(lin.k[:, mesh48.kind == CENTRE], p[:, K2, None].expand(2, -1))
    assert torch.allclose(lin.k[:, mesh48.kind == MEMBRANE], p[:, K1, None].expand(2, -1))
    assert torch.allclose(lin.b[:, mesh48.kind == CENTRE], p[:, B2, None].expand(2, -1))
    assert torch.all(lin.b[:, mesh48.kind == MEMBRANE] == 0)


@quiet_jit
def test_pressure_linearization_is_the_exact_jacobian_at_the_rest_volume(mesh48, gen):
    """Where V = V0 the dropped curvature term ΔP ∂g/∂x vanishes: J w = −g (g·w)/(κV0)."""
    x = _perturbed(mesh48, 2, 10.0, gen)
    x = x * (mesh48.v0_polyhedral / polyhedral_volume(x, mesh48))[:, None, None] ** (1 / 3)
    p = _random_params(2, gen)
    assert pressure_change(x, p, mesh48, GRADIENT).abs().max() < 1e-10 / p[:, KAPPA].min()
    lin = linearize(x, p, mesh48, GRADIENT)
    w = torch.randn(x.shape, generator=gen, dtype=F64)
    _, jvp = torch.func.jvp(lambda y: pressure_force(y, p, mesh48, GRADIENT), (x,), (w,))
    rank_one = -(lin.pressure_stiffness * (lin.g * w).sum((-1, -2)))[:, None, None] * lin.g
    assert torch.allclose(rank_one, jvp, rtol=1e-8, atol=1e-8 * jvp.abs().max())
    expected_s = 1.0 / (p[:, KAPPA] * mesh48.v0_polyhedral)
    assert torch.allclose(lin.pressure_stiffness, expected_s, rtol=1e-14)


def _dense_operator(x, p, mesh, h):
    """``M − hD − h²K`` (no pressure) of the semi-implicit step as a dense ``[B, 3P, 3P]``."""
    lin = linearize(x, p, mesh, GRADIENT)
    c_iso, c_axial = _link_coefficients(lin, h)
    mass = torch.full((x.shape[0], mesh.n_particles, 1), 1.0, dtype=F64) * p[:, 0, None, None]
    mass[:, mesh.centre_index] = p[:, 1, None]
    damping = h * p[:, B1, None, None].expand(-1, mesh.n_particles, 1).clone()
    damping[:, mesh.centre_index] = 0.0
    n = 3 * mesh.n_particles
    basis = torch.eye(n, dtype=F64).reshape(n, mesh.n_particles, 3).expand(x.shape[0], -1, -1, -1)
    cols = (mass + damping)[:, None] * basis + _link_apply(basis, lin, c_iso, c_axial, mesh)
    return cols.reshape(x.shape[0], n, n).transpose(1, 2), lin, mass


def test_semi_implicit_operator_is_symmetric_positive_definite_even_under_compression(mesh48, gen):
    x = 0.9 * mesh48.x0[None] + 5.0 * torch.randn(
        2, mesh48.n_particles, 3, generator=gen, dtype=F64
    )
    p = _random_params(2, gen)
    h = 1e-2
    a, lin, mass = _dense_operator(x, p, mesh48, h)
    assert torch.any(lin.c == 0)  # some links are compressed: the clamp is active
    assert torch.allclose(a, a.transpose(1, 2), rtol=1e-12, atol=1e-12 * a.abs().max())
    assert torch.linalg.eigvalsh(a).min() > 0
    diag = _jacobi_diagonal(lin, h, mass, mesh48).reshape(2, -1)
    assert torch.allclose(diag, torch.diagonal(a, dim1=1, dim2=2), rtol=1e-12)
