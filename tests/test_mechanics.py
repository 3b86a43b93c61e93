"""The mechanical extensions of the model (torchcell.params.MECHANICS: stiffening, prestress,
holder compliance): each is the baseline at its null, obeys its physical law, and has exact
Jacobians; both step backends implement them."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from torchcell import axisym, axisym_kernel
from torchcell.forces import ModelConfig
from torchcell.mesh import build_mesh
from torchcell.params import BETA, K_R, P0, TAU_R, check_params, extend, log_uniform, make_params
from torchcell.simulate import simulate

BACKENDS = ["kernel", "torch"] if axisym_kernel.available() else ["torch"]
ELASTIC = make_params(m=1e-9, m_c=1e-9, k1=1.0, k2=0.05, b1=1e-6, b2=1e-5, kappa=0.1)


def _with(p: torch.Tensor, beta=0.0, p0=0.0, c_h=0.0) -> torch.Tensor:
    row = extend(p[None] if p.ndim == 1 else p).clone()
    row[:, 7:10] = torch.tensor([beta, p0, c_h], dtype=row.dtype)
    return row


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_extension_at_its_null_is_the_baseline(backend):
    mesh = build_mesh(6, 12, dtype=torch.float64)
    p = log_uniform(3, torch.Generator().manual_seed(3))
    d = torch.linspace(0.0, 300.0, 7)
    plain = simulate(p, 110.0, d, mesh, dt=5e-3, backend=backend).force
    idle = extend(p).clone()
    idle[:, TAU_R] = 0.7  # a relaxation time without an arm (k_r = 0) is idle too
    extended = simulate(idle, 110.0, d, mesh, dt=5e-3, backend=backend).force
    if backend == "kernel":  # the kernel pads every row to [13] anyway
        assert torch.equal(plain, extended)
    else:  # the nonlinear tension law's arithmetic at β = 0: rounding apart
        assert torch.allclose(plain, extended, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("config", [ModelConfig(), ModelConfig(pressure="normal")])
def test_analytic_jacobians_with_the_membrane_extensions_equal_the_autodiff_ones(config):
    # Stiffening, prestress and the relaxation arms (as the step's springs, at a random
    # state of their dashpots), alone and together.
    mesh = build_mesh(5, 10, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, config)
    gen = torch.Generator().manual_seed(7)
    p = extend(log_uniform(4, gen))
    p[:, BETA] = torch.tensor([30.0, 0.0, 100.0, 0.0])
    p[:, P0] = torch.tensor([1e-3, 2e-4, 0.0, 0.0])
    p[:, K_R] = torch.tensor([0.0, 2.0, 0.5, 0.5])
    p[:, TAU_R] = torch.tensor([1.0, 1.0, 0.3, 0.3])
    extension = 4 * torch.randn(4, 2 * geo.n_rings + 1, generator=gen, dtype=torch.float64)
    arm = axisym.arms(p, extension, geo, 2.5e-3)
    q = axisym.rest_state(geo, 4) + 20 * torch.randn(4, geo.n_dof, generator=gen).double()
    qd = 50 * torch.randn(4, geo.n_dof, generator=gen).double()
    f_ad, jq_ad, jv_ad = axisym.jacobians_autodiff(q, qd, p, geo, config, arm)
    f, jq, jv = axisym.jacobians(q, qd, p, geo, config, arm)
    assert torch.allclose(f, f_ad, rtol=1e-14, atol=0)
    assert ((jq - jq_ad).abs() / jq_ad.abs().amax((1, 2), keepdim=True)).max() < 1e-12
    assert ((jv - jv_ad).abs() / jv_ad.abs().amax((1, 2), keepdim=True)).max() < 1e-12
    # The arms enter the force: without them it differs where k_r > 0.
    plain = axisym.generalized_force(q, qd, p, geo, config)
    differs = (plain - f).abs().amax(1) > 1e-9 * f.abs().amax(1)
    assert differs.tolist() == [False, True, True, True]


def test_a_stiffened_link_follows_the_cubic_tension_law():
    rest, k = torch.tensor([80.0]), torch.tensor([2.0])
    length = torch.tensor([96.0])  # strain 0.2
    for beta in (0.0, 25.0):
        tension = axisym._link_tension(length, rest, k, torch.tensor([beta]))
        assert torch.allclose(tension, k * 16.0 * (1 + beta * 0.04))
        slope = axisym._link_stiffness(length, rest, k, torch.tensor([beta]))
        assert torch.allclose(slope, k * (1 + 3 * beta * 0.04))


@pytest.mark.parametrize("backend", BACKENDS)
def test_stiffening_raises_the_force_more_the_deeper_the_indentation(backend):
    mesh = build_mesh(6, 12, dtype=torch.float64)
    p = torch.cat([_with(ELASTIC), _with(ELASTIC, beta=20.0), _with(ELASTIC, beta=80.0)])
    d = torch.tensor([10.0, 100.0, 200.0, 300.0])
    f = simulate(p, 100.0, d, mesh, dt=5e-3, backend=backend).force
    gain = f[1:] / f[:1]
    assert (gain >= 1.0 - 1e-9).all()
    assert (gain[:, 1:] > gain[:, :-1]).all()  # strains grow with depth, and so does β ε²
    assert (gain[1] > gain[0]).all()  # and with β
    assert gain[0, 0] < 1.01  # at 10 µm the links have barely stretched


@pytest.mark.parametrize("config", [ModelConfig(), ModelConfig(pressure="normal")])
@pytest.mark.parametrize("rings", [6, 12])
def test_a_prestressed_sphere_is_in_equilibrium_under_its_internal_pressure(config, rings):
    mesh = build_mesh(rings, 2 * rings, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, config)
    assert (geo.prestress_meridian > 0).all() and (geo.prestress_hoop > 0).all()
    p = torch.cat([_with(ELASTIC, p0=x) for x in (0.0, 1e-4, 2e-3)])
    q = axisym.rest_state(geo, 3)
    force = axisym.generalized_force(q, torch.zeros_like(q), p, geo, config)
    # Every link pulls, the interior pushes at p0, and the sphere does not move.
    # (Beyond the unstressed mesh's own rounding at rest, ~1e-14 µN.)
    pull = p[1:, 8] * geo.prestress_meridian.max()
    assert ((force[1:] - force[0]).abs().amax(1) <= 1e-12 * pull).all()
    assert force[0].abs().max() < 1e-12
    _, _, _, p0 = axisym._membrane(p, geo)
    assert torch.equal(p0, p[:, 8])
    if config.pressure == "gradient":
        # Laplace: a thin sphere's tension per unit length is p0 R / 2. The hoop links of a
        # mid-latitude ring carry it over their meridian spacing, to the mesh's accuracy.
        mid = rings // 2
        per_length = geo.prestress_hoop[mid] / geo.meridian_rest[mid]
        assert abs(float(per_length / (geo.radius / 2)) - 1) < 0.25


def test_an_equal_pretension_in_every_link_would_not_be_in_equilibrium_on_the_mesh():
    # Why the pattern is solved for: the same tension in every link leaves a net force.
    config = ModelConfig()
    mesh = build_mesh(12, 24, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, config)
    level = geo.prestress_hoop.mean()
    uniform = replace(
        geo,
        prestress_meridian=torch.full_like(geo.prestress_meridian, float(level)),
        prestress_hoop=torch.full_like(geo.prestress_hoop, float(level)),
        jacobian_layout={},
    )
    p = _with(ELASTIC, p0=1e-3)
    q = axisym.rest_state(geo, 1)
    force = axisym.generalized_force(q, torch.zeros_like(q), p, uniform, config)
    assert force.abs().max() > 0.1 * 1e-3 * level


@pytest.mark.parametrize("backend", BACKENDS)
def test_prestress_stiffens_the_cell_from_the_first_contact(backend):
    mesh = build_mesh(6, 12, dtype=torch.float64)
    p = torch.cat([_with(ELASTIC), _with(ELASTIC, p0=1e-3)])
    f = simulate(p, 100.0, torch.tensor([0.0, 20.0, 200.0]), mesh, dt=5e-3, backend=backend).force
    # At contact only the dashpots on the moving top pole act, (b1 + b2) v: the prestressed
    # membrane is in equilibrium at rest.
    assert torch.allclose(f[:, 0], (ELASTIC[4] + ELASTIC[5]) * 100.0, rtol=1e-9, atol=0)
    assert (f[1, 1:] > f[0, 1:]).all()  # a tense membrane resists indentation more


@pytest.mark.parametrize("backend", BACKENDS)
def test_holder_compliance_is_a_spring_in_series_with_the_cell(backend):
    # Quasi-static, nearly inviscid cell: with a spring of compliance c_h in series the
    # force at pipette travel d is the cell's force at its own deformation d − c_h F.
    mesh = build_mesh(6, 12, dtype=torch.float64)
    c_h = 0.5
    fine = torch.linspace(0.0, 300.0, 601)  # every 0.5 µm
    both = torch.cat([_with(ELASTIC), _with(ELASTIC, c_h=c_h)])  # one batch: one run's time
    stiff, soft = simulate(both, 20.0, fine, mesh, dt=5e-3, backend=backend).force
    d = torch.linspace(50.0, 300.0, 6)
    soft = soft[(d / 0.5).round().long()]  # at the travels d
    cell = d - c_h * soft
    expected = torch.from_numpy(np.interp(cell.numpy(), fine.numpy(), stiff.numpy()))
    assert (d - cell)[-1] > 10.0  # the spring takes a visible share of the travel
    assert ((soft - expected).abs() / stiff.abs().max()).max() < 2e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_vanishing_compliance_tends_to_the_driven_top_pole(backend):
    mesh = build_mesh(6, 12, dtype=torch.float64)
    base = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)
    d = torch.tensor([50.0, 150.0, 300.0])
    rows = torch.cat([_with(base), _with(base, c_h=1e-2), _with(base, c_h=1e-3)])  # one batch
    driven, *held = simulate(rows, 100.0, d, mesh, dt=5e-3, backend=backend).force
    errors = [float(((f - driven).abs() / driven.abs()).max()) for f in held]
    assert errors[1] < errors[0] / 5  # first order in c_h
    assert errors[1] < 1e-2


def test_mechanical_extensions_are_checked_and_refused_where_not_implemented():
    bad = _with(ELASTIC, beta=-1.0)
    with pytest.raises(ValueError, match="row 0 gene beta is -1.0"):
        check_params(bad)
    with pytest.raises(ValueError, match="row 0 gene p0 is nan"):
        check_params(_with(ELASTIC, p0=float("nan")))
    with pytest.raises(ValueError, match=r"\[batch, 7\].*\[batch, 13\]"):
        check_params(torch.ones(1, 8))
    mesh = build_mesh(4, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match="axisymmetric model only"):
        simulate(_with(ELASTIC, beta=1.0), 100.0, [10.0], mesh, model="full")
    with pytest.raises(ValueError, match="holder compliance"):
        simulate(_with(ELASTIC, c_h=0.1), 100.0, [10.0], mesh, method="rk4", dt=1e-5)
