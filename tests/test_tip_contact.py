"""Tip contact (torchcell.params.MECHANICS r_tip): the pipette's body, a frictionless
cylinder of radius r_tip above the driven top pole, which the baseline's point load lets
the membrane close over. It is the baseline at r_tip = 0 (tests/test_mechanics.py), keeps every ring above the tip
out of the pipette, and both backends hold the rings on its wall alike (the step-by-step
comparison is in tests/test_axisym_kernel.py). Without it a strongly prestressed cell
closes over the point load and is flagged collapsed, at a depth the step does not set."""

import pytest
import torch

from torchcell import axisym_kernel
from torchcell.integrate import COLLAPSED, OK
from torchcell.mesh import build_mesh
from torchcell.params import P0, R_TIP, extend, make_params
from torchcell.simulate import simulate

BACKENDS = ["kernel", "torch"] if axisym_kernel.available() else ["torch"]
# Genes like the real fits' (k1 ≈ 0.01): ring 1 closes in on the axis above the tip.
REAL = make_params(m=3e-8, m_c=6e-10, k1=0.0096, k2=3.1, b1=0.015, b2=0.22, kappa=1.6)
TIMES = [d / 120.0 for d in (100.0, 200.0, 300.0)]


def _tipped(p: torch.Tensor, r_tip: float) -> torch.Tensor:
    row = extend(p[None] if p.ndim == 1 else p).clone()
    row[:, R_TIP] = r_tip
    return row


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_pipette_keeps_every_ring_above_its_tip_out_of_its_body(backend):
    mesh = build_mesh(6, 12, dtype=torch.float64)
    r_tip = 80.0

    def rings(p):  # radius and height above the tip of every ring, [T, R]
        out = simulate(p, 120.0, [300.0], mesh, dt=5e-3, position_times=TIMES, backend=backend)
        pos = out.positions[0]
        ring = pos[:, 1 : 1 + mesh.n_rings * mesh.n_per_ring : mesh.n_per_ring]
        rho = torch.hypot(ring[..., 0], ring[..., 1])
        return rho, ring[..., 2] - pos[:, mesh.top, 2, None], out.force

    rho, above, free_force = rings(REAL[None])
    assert float(rho[-1, 0]) < 0.8 * r_tip  # the baseline's ring 1 goes in (61 µm at 300 µm)
    rho, above, walled_force = rings(_tipped(REAL, r_tip))
    assert bool((rho[above > 0] >= r_tip * (1 - 1e-9)).all())
    assert float(rho[-1, 0]) == pytest.approx(r_tip, rel=1e-9)  # resting on the wall
    # A frictionless wall pushes sideways only: the force changes through the shape alone.
    assert not torch.equal(walled_force, free_force)


def test_the_wall_needs_the_axisymmetric_model_and_a_linearly_implicit_step():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match="axisymmetric model only"):
        simulate(_tipped(REAL, 15.0), 100.0, [10.0], mesh, model="full")
    with pytest.raises(ValueError, match="tip contact"):
        simulate(_tipped(REAL, 15.0), 100.0, [10.0], mesh, method="rk4", dt=1e-5)


def test_a_prestressed_cell_closes_over_the_point_load_whatever_the_step_and_the_body_holds_it():
    # p0 at its upper bound (2e-3 MPa) on a membrane as soft as k1's lower bound: the
    # pretension dominates, and the rings next to the point-loaded pole close over it and
    # cross the axis (seed 60's carried prestress, session 41). The depth is the state's,
    # not the step's: halving dt moves it by one 5 µm sample at most. The pipette's body
    # (r_tip 15 µm, the thesis's 30 µm tip) keeps the rings off the axis; the curve goes on.
    soft = make_params(m=1e-10, m_c=6e-9, k1=1e-3, k2=3.3, b1=0.0066, b2=0.042, kappa=1.75)
    row = extend(soft[None]).clone()
    row[:, P0] = 2e-3
    mesh = build_mesh(12, 24, dtype=torch.float64)
    d = torch.arange(0.0, 205.0, 5.0)

    def failed_at(p, dt):  # status and the first deformation (µm) whose force is NaN
        out = simulate(p, 100.0, d, mesh, dt=dt)
        lost = torch.isnan(out.force[0])
        return int(out.status[0]), float(d[lost][0]) if bool(lost.any()) else None

    status, depth = failed_at(row, 5e-3)
    assert status == COLLAPSED and 50.0 < depth < 200.0
    status_fine, depth_fine = failed_at(row, 2.5e-3)
    assert status_fine == COLLAPSED and abs(depth_fine - depth) <= 5.0
    assert failed_at(_tipped(row, 15.0), 5e-3) == (OK, None)
    assert failed_at(soft[None], 5e-3) == (OK, None)  # without the prestress: no collapse
