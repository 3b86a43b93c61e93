"""The particle mesh of the embryo: a latitude/longitude sphere plus a centre particle.

Built once and shared by the whole batch (``model-spec.md``, "Geometry and mesh").

Particle indices, ``N = n_rings * n_per_ring + 2`` membrane particles then the centre:

- ``0``: top pole (driven by the micropipette);
- ``1 + (r - 1) * n_per_ring + s``: ring ``r`` (1 = next to the top), slot ``s`` (azimuth
  ``2π s / n_per_ring``);
- ``N - 1``: bottom pole (held fixed);
- ``N``: the centre particle.

Every spring is a *link* ``(i, j)`` with a rest length and a kind: ``MEMBRANE`` links join
neighbours on the sphere (stiffness ``k1``), ``CENTRE`` links join each membrane particle to the
centre particle (stiffness ``k2``, with the Kelvin–Voigt dashpot ``b2``). Without centre
connections the centre particle is still there but linked to nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

MEMBRANE = 0
CENTRE = 1


@dataclass(frozen=True)
class Mesh:
    """Topology and rest geometry, shared by every individual of a batch.

    Shapes: ``x0 [P, 3]`` (P = N + 1 particles, centre last), ``links [E, 2]``,
    ``rest [E]``, ``kind [E]``, ``triangles [T, 3]`` (outward-oriented) with weights
    ``triangle_weight [T]``, ``quad [N, 4]``
    (left, right, up, down neighbours used for the thesis's normals; -1 at the poles),
    and the rest volumes ``v0_polyhedral``, ``v0_disks``. Lengths in µm.

    Each quad between two rings is covered by both of its triangulations at weight 1/2: the
    enclosed volume is the same either way, but a single diagonal would make the volume's
    gradient (the pressure force) chiral, twisting the cell about its axis.
    """

    n_rings: int
    n_per_ring: int
    radius: float
    centre: bool
    x0: torch.Tensor
    links: torch.Tensor
    rest: torch.Tensor
    kind: torch.Tensor
    triangles: torch.Tensor
    triangle_weight: torch.Tensor
    quad: torch.Tensor
    v0_polyhedral: float = float("nan")
    v0_disks: float = float("nan")

    @property
    def n_membrane(self) -> int:
        return self.n_rings * self.n_per_ring + 2

    @property
    def n_particles(self) -> int:
        return self.n_membrane + 1

    @property
    def top(self) -> int:
        return 0

    @property
    def bottom(self) -> int:
        return self.n_membrane - 1

    @property
    def centre_index(self) -> int:
        return self.n_membrane

    @property
    def area(self) -> float:
        """Equal-area share of the sphere per membrane particle, ``4πR² / N`` (µm²)."""
        return 4.0 * math.pi * self.radius**2 / self.n_membrane

    def to(self, device=None, dtype=None) -> Mesh:
        """The same mesh with its tensors on ``device`` and floats in ``dtype``."""
        fl = {"device": device, "dtype": dtype}
        ix = {"device": device}
        mesh = Mesh(
            self.n_rings,
            self.n_per_ring,
            self.radius,
            self.centre,
            self.x0.to(**fl),
            self.links.to(**ix),
            self.rest.to(**fl),
            self.kind.to(**ix),
            self.triangles.to(**ix),
            self.triangle_weight.to(**fl),
            self.quad.to(**ix),
            self.v0_polyhedral,
            self.v0_disks,
        )
        return _with_rest_volumes(mesh)


def parse_mesh_spec(text: str) -> tuple[int, int]:
    """``"12x24"`` -> ``(12, 24)``: rings × particles per ring."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"mesh must look like RINGSxPER_RING, e.g. '12x24'; got {text!r}")
    return int(parts[0]), int(parts[1])


def build_mesh(
    n_rings: int = 12,
    n_per_ring: int = 24,
    radius: float = 350.0,
    centre: bool = True,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Mesh:
    """The thesis mesh: ``n_rings`` latitude circles of ``n_per_ring`` particles, two poles.

    Ring ``r`` sits at polar angle ``r π / (n_rings + 1)``. ``radius`` in µm (default 350 µm:
    the ~0.7 mm zebrafish egg). ``centre=False`` builds the model without centre connections.
    """
    if n_rings < 1 or n_per_ring < 3:
        raise ValueError(
            f"build_mesh needs n_rings >= 1 and n_per_ring >= 3; got {n_rings}x{n_per_ring}"
        )
    if not radius > 0:
        raise ValueError(f"build_mesh needs radius > 0 (µm); got {radius}")
    n = n_per_ring
    n_membrane = n_rings * n + 2
    top, bottom, centre_ix = 0, n_membrane - 1, n_membrane

    def ring(r: int, s: int) -> int:
        return 1 + (r - 1) * n + (s % n)

    x0 = torch.zeros(n_membrane + 1, 3, dtype=torch.float64)
    x0[top] = torch.tensor([0.0, 0.0, radius])
    x0[bottom] = torch.tensor([0.0, 0.0, -radius])
    for r in range(1, n_rings + 1):
        theta = r * math.pi / (n_rings + 1)
        for s in range(n):
            phi = 2.0 * math.pi * s / n
            x0[ring(r, s)] = radius * torch.tensor(
                [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)],
                dtype=torch.float64,
            )

    links: list[tuple[int, int]] = []
    kinds: list[int] = []
    triangles: list[tuple[int, int, int]] = []
    weights: list[float] = []
    quad = torch.full((n_membrane, 4), -1, dtype=torch.long)
    for s in range(n):
        links.append((top, ring(1, s)))
        links.append((bottom, ring(n_rings, s)))
        # Caps, oriented so that (b - a) x (c - a) points outwards.
        triangles.append((top, ring(1, s), ring(1, s + 1)))
        triangles.append((bottom, ring(n_rings, s + 1), ring(n_rings, s)))
        weights += [1.0, 1.0]
    for r in range(1, n_rings + 1):
        for s in range(n):
            links.append((ring(r, s), ring(r, s + 1)))
            if r < n_rings:
                links.append((ring(r, s), ring(r + 1, s)))
                a, b = ring(r, s), ring(r, s + 1)
                c, d = ring(r + 1, s), ring(r + 1, s + 1)
                # Both diagonals of the quad, each triangle at weight 1/2 (see Mesh).
                triangles += [(a, c, d), (a, d, b), (a, c, b), (c, d, b)]
                weights += [0.5] * 4
            up = top if r == 1 else ring(r - 1, s)
            down = bottom if r == n_rings else ring(r + 1, s)
            quad[ring(r, s)] = torch.tensor([ring(r, s - 1), ring(r, s + 1), up, down])
    kinds = [MEMBRANE] * len(links)
    if centre:
        links += [(p, centre_ix) for p in range(n_membrane)]
        kinds += [CENTRE] * n_membrane

    links_t = torch.tensor(links, dtype=torch.long)
    rest = (x0[links_t[:, 1]] - x0[links_t[:, 0]]).norm(dim=-1)
    mesh = Mesh(
        n_rings=n_rings,
        n_per_ring=n_per_ring,
        radius=float(radius),
        centre=centre,
        x0=x0,
        links=links_t,
        rest=rest,
        kind=torch.tensor(kinds, dtype=torch.long),
        triangles=torch.tensor(triangles, dtype=torch.long),
        triangle_weight=torch.tensor(weights, dtype=torch.float64),
        quad=quad,
    )
    return mesh.to(device=device, dtype=dtype)


def _with_rest_volumes(mesh: Mesh) -> Mesh:
    """The mesh with its rest volumes: those of ``x0`` *as stored* (after any rounding to
    float32), computed in float64, so that ``V(x0) − V0`` is zero in every dtype."""
    x0 = mesh.x0.double()[None]
    m64 = replace(mesh, x0=x0[0], triangle_weight=mesh.triangle_weight.double())
    return replace(
        mesh,
        v0_polyhedral=float(polyhedral_volume(x0, m64)[0]),
        v0_disks=float(disk_volume(x0, m64)[0]),
    )


def polyhedron_volume_closed_form(n_rings: int, n_per_ring: int, radius: float) -> float:
    """Exact volume (µm³) of the initial mesh polyhedron.

    Consecutive rings bound planar trapezoids, so the solid is a stack of frusta of regular
    ``n_per_ring``-gon pyramids (cones at the poles): ``Σ Δz/3 (a1 + a2 + √(a1 a2))`` with
    ``a = (n/2) ρ² sin(2π/n)`` the polygon area of a ring of radius ρ.
    """
    levels = [(radius, 0.0)]
    for r in range(1, n_rings + 1):
        theta = r * math.pi / (n_rings + 1)
        levels.append((radius * math.cos(theta), radius * math.sin(theta)))
    levels.append((-radius, 0.0))
    shape = 0.5 * n_per_ring * math.sin(2.0 * math.pi / n_per_ring)
    volume = 0.0
    for (z1, rho1), (z2, rho2) in zip(levels, levels[1:], strict=False):
        a1, a2 = shape * rho1**2, shape * rho2**2
        volume += (z1 - z2) / 3.0 * (a1 + a2 + math.sqrt(a1 * a2))
    return volume


def polyhedral_volume(x: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Volume enclosed by the triangulated membrane, ``(1/6) Σ_t x_a · (x_b × x_c)``, ``[B]``.

    Measured relative to the centre particle's initial place (the origin); any origin gives
    the same value for a closed surface.
    """
    t = mesh.triangles
    a, b, c = x[:, t[:, 0]], x[:, t[:, 1]], x[:, t[:, 2]]
    return ((a * torch.linalg.cross(b, c)).sum(-1) * mesh.triangle_weight).sum(-1) / 6.0


def volume_gradient(x: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """``∂V/∂x_p [B, P, 3]`` of :func:`polyhedral_volume` (zero on the centre particle)."""
    t, w = mesh.triangles, mesh.triangle_weight[:, None]
    a, b, c = x[:, t[:, 0]], x[:, t[:, 1]], x[:, t[:, 2]]
    out = torch.zeros_like(x)
    out.index_add_(1, t[:, 0], w * torch.linalg.cross(b, c))
    out.index_add_(1, t[:, 1], w * torch.linalg.cross(c, a))
    out.index_add_(1, t[:, 2], w * torch.linalg.cross(a, b))
    return out / 6.0


def disk_volume(x: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """The thesis's stacked-disk volume (3.13–3.14), ``[B]``.

    Each level (pole or ring) has a mean height ``z`` and a mean distance ``ρ`` from the
    pole-to-pole axis; consecutive levels bound a frustum ``π Δz (ρ1² + ρ1ρ2 + ρ2²)/3``.
    """
    n, r = mesh.n_per_ring, mesh.n_rings
    rings = x[:, 1 : 1 + r * n].reshape(x.shape[0], r, n, 3)
    top, bottom = x[:, mesh.top], x[:, mesh.bottom]
    axis = torch.stack([top, bottom], 1).mean(1)[:, None, None, :2]
    rho_rings = (rings[..., :2] - axis).norm(dim=-1).mean(-1)
    zero = torch.zeros_like(rho_rings[:, :1])
    rho = torch.cat([zero, rho_rings, zero], 1)
    z = torch.cat([top[:, None, 2], rings[..., 2].mean(-1), bottom[:, None, 2]], 1)
    dz = z[:, :-1] - z[:, 1:]
    r1, r2 = rho[:, :-1], rho[:, 1:]
    return (torch.pi * dz * (r1**2 + r1 * r2 + r2**2) / 3.0).sum(-1)
