"""Tests for torchcell.mesh: topology, rest geometry and the two volume measures."""

from __future__ import annotations

import math

import pytest
import torch

from torchcell.mesh import (
    CENTRE,
    MEMBRANE,
    Mesh,
    build_mesh,
    disk_volume,
    parse_mesh_spec,
    polyhedral_volume,
    polyhedron_volume_closed_form,
    volume_gradient,
)

F64 = torch.float64


def _degree(mesh: Mesh, kind: int) -> torch.Tensor:
    """Number of links of ``kind`` at every particle, ``[P]``."""
    links = mesh.links[mesh.kind == kind]
    return torch.bincount(links.flatten(), minlength=mesh.n_particles)


def _tetrahedron() -> Mesh:
    """The unit right tetrahedron as a hand-made closed surface (outward triangles)."""
    x0 = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=F64)
    triangles = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    empty = torch.zeros(0, 2, dtype=torch.long)
    return Mesh(
        n_rings=0,
        n_per_ring=2,
        radius=1.0,
        centre=False,
        x0=x0,
        links=empty,
        rest=torch.zeros(0, dtype=F64),
        kind=torch.zeros(0, dtype=torch.long),
        triangles=triangles,
        triangle_weight=torch.ones(4, dtype=F64),
        quad=torch.zeros(0, 4, dtype=torch.long),
    )


@pytest.mark.parametrize("rings, per_ring", [(1, 3), (4, 8), (6, 12), (12, 24)])
@pytest.mark.parametrize("centre", [True, False])
def test_mesh_counts_follow_the_thesis_formula(rings, per_ring, centre):
    mesh = build_mesh(rings, per_ring, centre=centre, dtype=F64)
    n = rings * per_ring + 2
    assert mesh.n_membrane == n
    assert mesh.n_particles == n + 1
    assert mesh.x0.shape == (n + 1, 3)
    # ring links + meridians between rings + the two pole fans (+ one centre link each)
    membrane_links = per_ring * rings + per_ring * (rings - 1) + 2 * per_ring
    assert int((mesh.kind == MEMBRANE).sum()) == membrane_links
    assert int((mesh.kind == CENTRE).sum()) == (n if centre else 0)
    # one triangulation's worth of (weighted) triangles: two per quad, one per cap sector
    assert float(mesh.triangle_weight.sum()) == 2 * per_ring * rings
    assert mesh.triangle_weight.shape == (mesh.triangles.shape[0],)
    assert mesh.area == pytest.approx(4 * math.pi * 350.0**2 / n)


def test_every_ring_particle_has_four_membrane_neighbours_and_poles_a_full_ring(mesh48):
    deg = _degree(mesh48, MEMBRANE)
    assert int(deg[mesh48.top]) == mesh48.n_per_ring
    assert int(deg[mesh48.bottom]) == mesh48.n_per_ring
    assert torch.all(deg[1 : mesh48.bottom] == 4)
    assert int(deg[mesh48.centre_index]) == 0
    centre_deg = _degree(mesh48, CENTRE)
    assert torch.all(centre_deg[: mesh48.n_membrane] == 1)
    assert int(centre_deg[mesh48.centre_index]) == mesh48.n_membrane


def test_particles_sit_on_the_sphere_at_the_thesis_angles():
    rings, per_ring, radius = 6, 12, 350.0
    mesh = build_mesh(rings, per_ring, radius=radius, dtype=F64)
    x = mesh.x0
    assert torch.allclose(x[: mesh.n_membrane].norm(dim=-1), torch.tensor(radius, dtype=F64))
    assert torch.equal(x[mesh.centre_index], torch.zeros(3, dtype=F64))
    assert x[mesh.top].tolist() == [0.0, 0.0, radius]
    assert x[mesh.bottom].tolist() == [0.0, 0.0, -radius]
    r, s = 3, 5  # ring 3, slot 5
    theta, phi = r * math.pi / (rings + 1), 2 * math.pi * s / per_ring
    expected = radius * torch.tensor(
        [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)],
        dtype=F64,
    )
    assert torch.allclose(x[1 + (r - 1) * per_ring + s], expected, atol=1e-12)


def test_rest_lengths_are_the_analytic_chords_of_the_sphere():
    rings, per_ring, radius = 6, 12, 350.0
    mesh = build_mesh(rings, per_ring, radius=radius, dtype=F64)
    i, j = mesh.links[:, 0], mesh.links[:, 1]
    assert torch.allclose(mesh.rest, (mesh.x0[j] - mesh.x0[i]).norm(dim=-1), rtol=1e-14)
    dtheta = math.pi / (rings + 1)
    meridian = 2 * radius * math.sin(dtheta / 2)
    for (a, b), rest, kind in zip(
        mesh.links.tolist(), mesh.rest.tolist(), mesh.kind.tolist(), strict=True
    ):
        if kind == CENTRE:
            assert rest == pytest.approx(radius, rel=1e-14)
            continue
        ra, rb = (-1 if p in (0, mesh.bottom) else (p - 1) // per_ring + 1 for p in (a, b))
        if ra == rb:  # along a ring: chord of the ring circle
            theta = ra * dtheta
            chord = 2 * radius * math.sin(theta) * math.sin(math.pi / per_ring)
            assert rest == pytest.approx(chord, rel=1e-12)
        else:  # along a meridian (pole fans included)
            assert rest == pytest.approx(meridian, rel=1e-12)


@pytest.mark.parametrize("rings, per_ring", [(1, 3), (4, 8), (6, 12), (12, 24), (12, 36)])
def test_polyhedral_volume_of_the_initial_mesh_matches_the_closed_form(rings, per_ring):
    mesh = build_mesh(rings, per_ring, dtype=F64)
    exact = polyhedron_volume_closed_form(rings, per_ring, 350.0)
    volume = float(polyhedral_volume(mesh.x0[None], mesh)[0])
    assert volume == pytest.approx(exact, rel=1e-10)
    assert mesh.v0_polyhedral == pytest.approx(exact, rel=1e-10)


def test_tetrahedron_volume_is_one_sixth_wherever_it_sits():
    mesh = _tetrahedron()
    x = mesh.x0[None]
    shift = torch.tensor([3.0, -7.0, 11.0], dtype=F64)
    assert float(polyhedral_volume(x, mesh)[0]) == pytest.approx(1 / 6, rel=1e-14)
    assert float(polyhedral_volume(x + shift, mesh)[0]) == pytest.approx(1 / 6, rel=1e-12)
    assert float(polyhedral_volume(2 * x, mesh)[0]) == pytest.approx(8 / 6, rel=1e-14)


def test_polyhedral_volume_converges_to_the_sphere_at_second_order():
    """Equal angular spacing Δ = π/(rings+1) on both angles; the error should go as Δ²."""
    radius = 350.0
    sphere = 4 * math.pi * radius**3 / 3
    spacing, error = [], []
    for rings in (3, 7, 15, 31, 63):
        per_ring = 2 * (rings + 1)
        v = polyhedron_volume_closed_form(rings, per_ring, radius)
        spacing.append(math.pi / (rings + 1))
        error.append((sphere - v) / sphere)
    assert all(e > 0 for e in error)  # inscribed polyhedra are smaller than the sphere
    assert all(b < a for a, b in zip(error, error[1:], strict=False))
    slope = _fit_slope(spacing, error)
    assert slope == pytest.approx(2.0, abs=0.1)
    assert error[-1] < 0.5 * spacing[-1] ** 2  # leading coefficient ≈ 0.41


def test_built_meshes_refine_toward_the_sphere_volume():
    sphere = 4 * math.pi * 350.0**3 / 3
    errors = [
        abs(build_mesh(r, 2 * (r + 1), dtype=F64).v0_polyhedral - sphere) / sphere
        for r in (3, 7, 15)
    ]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.02


def test_triangles_face_outward(mesh48):
    x = mesh48.x0
    t = mesh48.triangles
    a, b, c = x[t[:, 0]], x[t[:, 1]], x[t[:, 2]]
    normal = torch.linalg.cross(b - a, c - a)
    centroid = (a + b + c) / 3
    assert torch.all((normal * centroid).sum(-1) > 0)
    assert float(polyhedral_volume(x[None], mesh48)[0]) > 0


def test_triangles_close_the_surface_with_consistent_orientation():
    """Weighted, every directed edge is matched by its reverse: the surface has no boundary.

    That is what makes the divergence-theorem volume independent of the origin.
    """
    mesh = build_mesh(6, 12, dtype=F64)
    flow: dict[tuple[int, int], float] = {}
    for tri, w in zip(mesh.triangles.tolist(), mesh.triangle_weight.tolist(), strict=True):
        for k in range(3):
            a, b = tri[k], tri[(k + 1) % 3]
            flow[(a, b)] = flow.get((a, b), 0.0) + w
    assert all(flow.get((b, a), 0.0) == pytest.approx(w) for (a, b), w in flow.items())
    # every membrane spring is an edge of the triangulation; quad diagonals are not springs
    edges = {tuple(sorted(e)) for e in flow}
    springs = {tuple(sorted(e)) for e in mesh.links[mesh.kind == MEMBRANE].tolist()}
    assert springs <= edges
    assert mesh.n_membrane - len(springs) + mesh.n_per_ring * (mesh.n_rings + 1) == 2  # V−E+F


def test_pressure_gradient_has_no_twist_on_an_axisymmetric_cell(mesh48):
    """On a state symmetric about z, ∂V/∂x has no azimuthal part: the volume is achiral."""
    squeeze = torch.tensor([1.1, 1.1, 0.8], dtype=F64)
    x = mesh48.x0[None] * squeeze
    g = volume_gradient(x, mesh48)[0, : mesh48.n_membrane]
    azimuth = torch.stack([-x[0, : mesh48.n_membrane, 1], x[0, : mesh48.n_membrane, 0]], -1)
    twist = (g[:, :2] * azimuth).sum(-1)
    assert twist.abs().max() < 1e-9 * g.norm(dim=-1).max() * mesh48.radius


def test_volume_gradient_matches_autograd(mesh48, gen):
    x = mesh48.x0[None] + 20.0 * torch.randn(2, mesh48.n_particles, 3, generator=gen, dtype=F64)
    x.requires_grad_(True)
    (grad,) = torch.autograd.grad(polyhedral_volume(x, mesh48).sum(), x)
    assert torch.allclose(volume_gradient(x.detach(), mesh48), grad, rtol=1e-12, atol=1e-9)
    assert torch.all(volume_gradient(x.detach(), mesh48)[:, mesh48.centre_index] == 0)


def test_volume_is_invariant_under_rigid_motion_and_cubic_under_scaling(mesh48, gen):
    x = mesh48.x0[None] + 10.0 * torch.randn(1, mesh48.n_particles, 3, generator=gen, dtype=F64)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=F64))
    q = q * torch.sign(torch.linalg.det(q))  # a proper rotation
    moved = x @ q.T + torch.tensor([50.0, -20.0, 5.0], dtype=F64)
    v = polyhedral_volume(x, mesh48)
    assert torch.allclose(polyhedral_volume(moved, mesh48), v, rtol=1e-12)
    assert torch.allclose(polyhedral_volume(1.1 * x, mesh48), 1.331 * v, rtol=1e-12)


def test_volume_gradient_satisfies_euler_homogeneity(mesh48, gen):
    """V is homogeneous of degree 3 in the positions, so Σ_p x_p · ∂V/∂x_p = 3V exactly."""
    x = mesh48.x0[None] + 15.0 * torch.randn(3, mesh48.n_particles, 3, generator=gen, dtype=F64)
    g = volume_gradient(x, mesh48)
    assert torch.allclose((x * g).sum((-1, -2)), 3 * polyhedral_volume(x, mesh48), rtol=1e-12)
    # and translation invariance: the gradients sum to zero
    assert torch.allclose(g.sum(1), torch.zeros(3, 3, dtype=F64), atol=1e-6)


@pytest.mark.parametrize("rings, per_ring", [(4, 8), (6, 12), (12, 24)])
def test_disk_volume_is_the_polyhedron_with_circles_for_polygons(rings, per_ring):
    """On the initial sphere each frustum's polygon area becomes a circle's: ratio π/shape."""
    mesh = build_mesh(rings, per_ring, dtype=F64)
    shape = 0.5 * per_ring * math.sin(2 * math.pi / per_ring)
    disks = float(disk_volume(mesh.x0[None], mesh)[0])
    assert disks == pytest.approx(mesh.v0_polyhedral * math.pi / shape, rel=1e-12)
    assert mesh.v0_disks == pytest.approx(disks, rel=1e-12)
    assert disks == pytest.approx(mesh.v0_polyhedral, rel=0.25)
    assert disks < 4 * math.pi * 350.0**3 / 3  # still inscribed in the sphere


def test_disk_volume_tracks_a_vertical_squeeze(mesh48):
    """Scaling z by s scales both volume measures by s (an affine map of the solid)."""
    squeeze = torch.tensor([1.0, 1.0, 0.8], dtype=F64)
    x = mesh48.x0[None] * squeeze
    assert float(disk_volume(x, mesh48)[0]) == pytest.approx(0.8 * mesh48.v0_disks, rel=1e-12)
    assert float(polyhedral_volume(x, mesh48)[0]) == pytest.approx(
        0.8 * mesh48.v0_polyhedral, rel=1e-12
    )


def test_float32_mesh_rest_volume_is_that_of_its_rounded_rest_positions():
    mesh = build_mesh(4, 8, dtype=torch.float32)
    assert mesh.x0.dtype == torch.float32 and mesh.rest.dtype == torch.float32
    assert mesh.links.dtype == torch.long
    # V0 is the float64 volume of the float32-rounded rest positions, so V(x0) - V0 = 0 ...
    m64 = mesh.to(dtype=torch.float64)
    assert mesh.v0_polyhedral == pytest.approx(
        float(polyhedral_volume(m64.x0[None], m64)[0]), rel=1e-14
    )
    # ... and it differs from the exact polyhedron only by that rounding.
    assert mesh.v0_polyhedral == pytest.approx(polyhedron_volume_closed_form(4, 8, 350.0), rel=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_rings": 0, "n_per_ring": 8}, "n_rings >= 1"),
        ({"n_rings": 4, "n_per_ring": 2}, "n_per_ring >= 3"),
        ({"n_rings": 4, "n_per_ring": 8, "radius": 0.0}, "radius > 0"),
        ({"n_rings": 4, "n_per_ring": 8, "radius": -350.0}, "radius > 0"),
        ({"n_rings": 4, "n_per_ring": 8, "radius": math.nan}, "radius > 0"),
    ],
)
def test_build_mesh_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        build_mesh(**kwargs)


def test_mesh_spec_parses_and_rejects():
    assert parse_mesh_spec("12x24") == (12, 24)
    assert parse_mesh_spec("12X36") == (12, 36)
    for bad in ("12", "12x", "12x24x2", "ax24", "12*24"):
        with pytest.raises(ValueError, match="RINGSxPER_RING"):
            parse_mesh_spec(bad)


def _fit_slope(xs, ys) -> float:
    lx = torch.tensor(xs, dtype=F64).log()
    ly = torch.tensor(ys, dtype=F64).log()
    lx, ly = lx - lx.mean(), ly - ly.mean()
    return float((lx * ly).sum() / (lx * lx).sum())
