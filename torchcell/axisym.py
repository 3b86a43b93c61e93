"""The same particle model, written in its axisymmetric coordinates: the fast path.

The thesis's load case is symmetric under the mesh's rotations about the z axis: the sphere,
the pipette pushing the top pole straight down, the bottom pole fixed, the floor. The
equations of motion preserve that symmetry, so at every instant ring ``r``'s particles are
one particle ``(ρ_r, 0, z_r)`` rotated by ``2π s / n_per_ring`` — and the centre particle
stays on the axis. The state of the full ``[B, P, 3]`` system is then exactly

    q = (ρ_1 … ρ_R, z_1 … z_R, z_centre, z_top)   [B, 2R + 2]

and the force on ring ``r``'s representative particle is the full model's force on it,
evaluated in closed form from the symmetry (its y component vanishes). Nothing is
approximated: :func:`expand` rebuilds every particle's position, and the tests check the
forces and trajectories against the full 3-D model (:mod:`torchcell.forces`).

Why: a step then costs one small solve per individual ([B, 2R+2, 2R+2]; dense here, by
structure in the compiled CPU step of :mod:`torchcell.axisym_kernel`) with the *exact*
Jacobian (assembled analytically, :func:`jacobians`; checked against forward-mode
autodiff, :func:`jacobians_autodiff`), instead of a conjugate-gradient solve over all 3·P
degrees of freedom — two orders of magnitude less work, independent of ``n_per_ring``.
Its limit: it is valid only for axisymmetric loads and states; an off-axis pipette or a
symmetry-breaking (buckling) response needs the full model, and the full model does buckle
for some parameter sets under deep indentation (see the README).

Index layout of ``q``: ``RHO = [0, R)``, ``Z = [R, 2R)``, ``ZC = 2R``, ``ZTOP = 2R + 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from torchcell import axisym_kernel
from torchcell.forces import ModelConfig
from torchcell.integrate import COLLAPSE_FRACTION, State
from torchcell.mesh import Mesh
from torchcell.params import (
    B1,
    B2,
    BETA,
    C_H,
    K1,
    K2,
    K_R,
    KAPPA,
    M_C,
    N_EXTENDED,
    P0,
    R_TIP,
    TAU_R,
    M,
)  # fmt: skip


@dataclass(frozen=True)
class Axisym:
    """Rest geometry of a mesh in axisymmetric coordinates (float tensors on one device).

    ``rho0, z0 [R]`` ring radii and heights; ``meridian_rest [R+1]`` rest lengths of the
    links between consecutive levels (top pole, rings, bottom pole); ``hoop_rest [R]`` of
    the links along each ring; ``shape`` the ratio of a ring polygon's area to ``ρ²``.
    ``prestress_meridian [R+1]`` and ``prestress_hoop [R]``: the links' pretension per unit
    internal pressure at rest (µm; :func:`prestress_pattern`).
    """

    n_rings: int
    n_per_ring: int
    radius: float
    centre: bool
    rho0: torch.Tensor
    z0: torch.Tensor
    meridian_rest: torch.Tensor
    hoop_rest: torch.Tensor
    half_angle_sin: float
    shape: float
    area: float
    v0: float
    prestress_meridian: torch.Tensor | None = None
    prestress_hoop: torch.Tensor | None = None
    jacobian_layout: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_dof(self) -> int:
        return 2 * self.n_rings + 2

    @property
    def zc(self) -> int:
        return 2 * self.n_rings

    @property
    def ztop(self) -> int:
        return 2 * self.n_rings + 1


def axisym_geometry(mesh: Mesh, config: ModelConfig) -> Axisym:
    """The :class:`Axisym` of ``mesh`` (its dtype and device)."""
    r, n = mesh.n_rings, mesh.n_per_ring
    ring0 = mesh.x0[1 : 1 + r * n : n]  # slot 0 of every ring, [R, 3]
    rho0, z0 = ring0[:, 0], ring0[:, 2]
    zeros = torch.zeros(1, dtype=rho0.dtype, device=rho0.device)
    lev_rho = torch.cat([zeros, rho0, zeros])
    lev_z = torch.cat([mesh.x0[mesh.top, 2:], z0, mesh.x0[mesh.bottom, 2:]])
    meridian_rest = torch.hypot(lev_rho[1:] - lev_rho[:-1], lev_z[1:] - lev_z[:-1])
    half = math.sin(math.pi / n)
    shape = 0.5 * n * math.sin(2 * math.pi / n) if config.volume == "polyhedral" else math.pi
    geo = Axisym(
        n_rings=r,
        n_per_ring=n,
        radius=mesh.radius,
        centre=mesh.centre,
        rho0=rho0,
        z0=z0,
        meridian_rest=meridian_rest,
        hoop_rest=2.0 * rho0 * half,
        half_angle_sin=half,
        shape=shape,
        area=mesh.area,
        v0=math.nan,
    )
    # The rest volume of the rest state as stored (float32 rounding included), in float64,
    # so that V − V0 is exactly zero at rest in every dtype.
    geo = replace(geo, v0=float(volume(rest_state(geo, 1).double(), geo)[0]))
    meridian, hoop = prestress_pattern(geo, config)
    return replace(geo, prestress_meridian=meridian.to(rho0), prestress_hoop=hoop.to(rho0))


def prestress_pattern(geo: Axisym, config: ModelConfig):
    """The link tensions that hold the rest sphere in equilibrium against a unit internal
    pressure: per membrane link its tension per unit pressure (µm; ``[R+1]`` meridian,
    ``[R]`` hoop, all positive).

    With prestress ``p0`` (µN/µm²) every membrane link carries a constant pretension
    ``p0 τ`` on top of its elastic tension, and the interior's pressure at rest is ``p0``:
    the sphere stays exactly in equilibrium (:func:`generalized_force` vanishes at rest), so
    the contact point does not move, and the prestress does not depend on ``k1`` (which the
    fits to the real data drive to ~0.01 µN/µm). Solved once per geometry: the ring and
    top-pole force balances (2R + 1 equations) are linear in the 2R + 1 link tensions. On
    a sphere the tension per unit length would be Laplace's ``p0 R / 2``; on the mesh the
    pattern is not uniform (its poles are denser in links): an equal tension in every link
    would not be in equilibrium and would first pull the cell down onto its fixed pole."""
    r, n = geo.n_rings, geo.n_per_ring
    q0 = rest_state(geo, 1).double()
    rho, z = levels(q0, geo)
    rho, z = rho[0], z[0]
    d = geo.n_dof
    a = torch.zeros(d, 2 * r + 1, dtype=torch.float64)
    rho_dof, z_dof, _ = _level_dofs(geo)
    for i in range(r + 1):  # a unit tension in meridian band i pulls its two levels together
        dr, dz = float(rho[i + 1] - rho[i]), float(z[i + 1] - z[i])
        length = math.hypot(dr, dz)
        for lev, sign in ((i, 1.0), (i + 1, -1.0)):
            mult = n if lev == 0 else 1.0  # the top pole holds n meridian links
            if rho_dof[lev] >= 0:
                a[rho_dof[lev], i] += sign * mult * dr / length
            if z_dof[lev] >= 0:
                a[z_dof[lev], i] += sign * mult * dz / length
    for j in range(r):  # a unit hoop tension pulls its ring towards the axis
        a[j, r + 1 + j] = -2.0 * geo.half_angle_sin
    g_rho, g_z, g_top = _pressure_direction(rho[None], z[None], geo, config)
    g = torch.cat([g_rho[0], g_z[0], g_top.new_zeros(1), g_top])
    rows = [i for i in range(d) if i != geo.zc]  # the centre's balance holds by symmetry
    tension = torch.linalg.solve(a[rows], -g[rows])  # per unit pressure, µm
    if not bool((tension > 0).all()):
        raise ValueError("prestress_pattern: this mesh has no all-tensile balancing pattern")
    return tension[: r + 1], tension[r + 1 :]


def rest_state(geo: Axisym, batch: int) -> torch.Tensor:
    """``q [B, 2R+2]`` of the undeformed sphere."""
    q = torch.cat(
        [geo.rho0, geo.z0, geo.rho0.new_tensor([0.0, geo.radius])],
    )
    return q.expand(batch, -1).clone()


def levels(q: torch.Tensor, geo: Axisym) -> tuple[torch.Tensor, torch.Tensor]:
    """Radii and heights ``[B, R+2]`` of the levels top pole, rings 1…R, bottom pole."""
    r = geo.n_rings
    zero = torch.zeros_like(q[:, :1])
    rho = torch.cat([zero, q[:, :r], zero], 1)
    z = torch.cat([q[:, geo.ztop : geo.ztop + 1], q[:, r : 2 * r], zero - geo.radius], 1)
    return rho, z


def volume(q: torch.Tensor, geo: Axisym) -> torch.Tensor:
    """Enclosed volume ``[B]``: the stack of ring-polygon frusta (exact for the mesh)."""
    rho, z = levels(q, geo)
    a, b = rho[:, :-1], rho[:, 1:]
    return (geo.shape / 3.0 * (z[:, :-1] - z[:, 1:]) * (a * a + a * b + b * b)).sum(1)


def collapsed(q: torch.Tensor, geo: Axisym) -> torch.Tensor:
    """``[B]``: a ring crossed the axis or the volume fell below ``COLLAPSE_FRACTION · V0``
    (the membrane folded through itself; see :data:`torchcell.integrate.COLLAPSE_FRACTION`),
    or the centre particle left the cell: it is no longer between the two poles on the axis.

    The last is the pipette driving the top pole through the centre particle (or the centre
    falling through the fixed bottom pole). The centre is then outside the membrane, in the
    dimple above the pole, and its link to that pole has passed through zero length, where
    the link's force ``k2 (l − R) u`` turns round: the indentation force jumps by
    ``2 k2 (R − l) ≈ 2 k2 R`` (2.65 mN at k2 = 3.79 µN/µm), the light centre particle is
    kicked and the membrane turns inside out at a constant volume, which the volume test
    does not see. Without centre links (``geo.centre`` False) the centre particle is free and
    nothing happens there."""
    crossed = (q[:, : geo.n_rings] < 0).any(1)
    if geo.centre:
        zc = q[:, geo.zc]
        crossed = crossed | (zc >= q[:, geo.ztop]) | (zc <= -geo.radius)
    return crossed | (volume(q.double(), geo) < COLLAPSE_FRACTION * geo.v0)


def generalized_force(
    q: torch.Tensor,
    qd: torch.Tensor,
    params: torch.Tensor,
    geo: Axisym,
    config: ModelConfig,
    arm: tuple | None = None,
) -> torch.Tensor:
    """The full model's force on each representative particle, ``[B, 2R+2]`` (µN).

    Entries: radial and vertical force on one particle of each ring, the vertical force on
    the centre particle, and the vertical internal force on the top pole (the indentation
    force, eq. 3.31). ``params [B, 7]`` or ``[B, 13]`` (with the stiffening ``beta`` and the
    prestress ``p0`` of :mod:`torchcell.params` in the membrane links and the pressure; the
    holder's spring is not an internal force, :func:`pipette_spring`). ``arm``: the
    relaxation arms as springs (:func:`arms`; ``None``: none).
    """
    r, n = geo.n_rings, geo.n_per_ring
    k1, k2 = params[:, K1, None], params[:, K2, None]
    b1, b2 = params[:, B1, None], params[:, B2, None]
    beta, pre_meridian, pre_hoop, p0 = _membrane(params, geo)
    rho, z = levels(q, geo)
    rho_d, z_d = levels(qd, geo)
    z_d = z_d.clone()
    z_d[:, -1] = 0.0  # the fixed bottom pole
    zc, zc_d = q[:, geo.zc : geo.zc + 1], qd[:, geo.zc : geo.zc + 1]

    # Meridian springs between consecutive levels: force on the upper level of each band.
    d_rho, d_z = rho[:, 1:] - rho[:, :-1], z[:, 1:] - z[:, :-1]
    length = torch.hypot(d_rho, d_z)
    arm_meridian, arm_hoop = _arm_parts(arm)
    tension = _link_tension(length, geo.meridian_rest, k1, beta, pre_meridian, arm_meridian)
    tension = tension / length
    band_rho, band_z = tension * d_rho, tension * d_z  # [B, R+1]
    f_rho = band_rho[:, 1:] - band_rho[:, :-1]  # rings: band below minus band above
    f_z = band_z[:, 1:] - band_z[:, :-1]
    top_z = n * band_z[:, 0]

    # Hoop springs to the two ring neighbours: their sum points to the axis.
    hoop = 2.0 * geo.half_angle_sin * q[:, :r]
    f_rho = f_rho - 2.0 * geo.half_angle_sin * _link_tension(
        hoop, geo.hoop_rest, k1, beta, pre_hoop, arm_hoop
    )

    # Isotropic membrane damping.
    f_rho = f_rho - b1 * qd[:, :r]
    f_z = f_z - b1 * qd[:, r : 2 * r]
    top_z = top_z - b1[:, 0] * qd[:, geo.ztop]

    # Centre springs and Kelvin–Voigt dashpots, from every level to the centre particle.
    centre_z = torch.zeros_like(top_z)
    if geo.centre:
        c_rho, c_z = -rho, zc - z
        c_len = torch.hypot(c_rho, c_z)
        u_rho, u_z = c_rho / c_len, c_z / c_len
        rel = u_rho * (-rho_d) + u_z * (zc_d - z_d)
        mag = k2 * (c_len - geo.radius) + b2 * rel
        fc_rho, fc_z = mag * u_rho, mag * u_z  # on each level's particle, [B, R+2]
        f_rho = f_rho + fc_rho[:, 1:-1]
        f_z = f_z + fc_z[:, 1:-1]
        top_z = top_z + fc_z[:, 0]
        multiplicity = fc_z.new_ones(r + 2)
        multiplicity[1:-1] = n
        centre_z = -(fc_z * multiplicity).sum(1)

    # Hydraulic pressure.
    # V − V0 is a small difference of large numbers: form it in float64 whatever the dtype.
    dp = p0 - (volume(q.double(), geo) - geo.v0).to(q.dtype) / (params[:, KAPPA] * geo.v0)
    g_rho, g_z, g_top = _pressure_direction(rho, z, geo, config)
    f_rho = f_rho + dp[:, None] * g_rho
    f_z = f_z + dp[:, None] * g_z
    top_z = top_z + dp * g_top
    return torch.cat([f_rho, f_z, centre_z[:, None], top_z[:, None]], 1)


def _membrane(params: torch.Tensor, geo: Axisym):
    """The membrane links' stiffening ``beta [B, 1]``, pretensions ``[B, R+1]`` (meridian)
    and ``[B, R]`` (hoop) and the pressure at rest ``p0 [B]`` of the prestress
    (:func:`prestress_pattern`); ``None``, ``None``, ``None`` and 0 for a baseline row
    ``[B, 7]``."""
    if params.shape[1] < N_EXTENDED:
        return None, None, None, 0.0
    p0 = params[:, P0]
    return (
        params[:, BETA, None],
        p0[:, None] * geo.prestress_meridian,
        p0[:, None] * geo.prestress_hoop,
        p0,
    )


def _link_tension(length, rest, k, beta, pre=None, arm=None):
    """A membrane link's tension ``k (l − L)(1 + β ε²) + T_pre + k_a (l − L_a)``,
    ``ε = (l − L)/L`` (β, the pretension ``pre`` and the relaxation ``arm = (k_a, L_a)``
    ``None``: 0)."""
    stretch = length - rest
    if beta is None:
        elastic = k * stretch
    else:
        elastic = k * stretch * (1.0 + beta * (stretch / rest) ** 2)
    if pre is not None:
        elastic = elastic + pre
    return elastic if arm is None else elastic + arm[0] * (length - arm[1])


def _link_stiffness(length, rest, k, beta, arm=None):
    """``d tension / d l`` of :func:`_link_tension`: ``k (1 + 3 β ε²) + k_a``."""
    if beta is None:
        stiffness = k.expand_as(length)
    else:
        stiffness = k * (1.0 + 3.0 * beta * ((length - rest) / rest) ** 2)
    return stiffness if arm is None else stiffness + arm[0]


def relaxing(params: torch.Tensor) -> torch.Tensor:
    """``[B]`` bool: rows with a relaxation arm ``k_r`` > 0 on their membrane links."""
    if params.shape[1] < N_EXTENDED:
        return torch.zeros(params.shape[0], dtype=torch.bool, device=params.device)
    return params[:, K_R] > 0


def membrane_lengths(q: torch.Tensor, geo: Axisym) -> torch.Tensor:
    """``[B, 2R+1]``: every membrane link's length, the R + 1 meridian links (top pole
    down) then the R hoop links; :func:`rest_lengths` at rest."""
    rho, z = levels(q, geo)
    meridian = torch.hypot(rho[:, 1:] - rho[:, :-1], z[:, 1:] - z[:, :-1])
    return torch.cat([meridian, 2.0 * geo.half_angle_sin * q[:, : geo.n_rings]], 1)


def rest_lengths(geo: Axisym) -> torch.Tensor:
    """``[2R+1]``: the membrane links' rest lengths in the order of :func:`membrane_lengths`."""
    return torch.cat([geo.meridian_rest, geo.hoop_rest])


def arms(params: torch.Tensor, internal, geo: Axisym, bh=None):
    """The relaxation arms (:data:`torchcell.params.MECHANICS` ``k_r``, ``tau_r``) as springs
    ``(stiffness [B, 1], rest lengths [B, 2R+1])`` added to the membrane links, or ``None``
    where no row relaxes.

    An arm is a spring ``k_r`` in series with a dashpot ``η = k_r τ_r``; ``internal [B, 2R+1]``
    holds its dashpot's extension ``s`` (``None``: 0), so its tension is
    ``k_r (l − L − s)`` (``bh`` None: the tension at that state). Over a step ``bh`` of the
    linearly implicit methods the dashpot's law ``η ṡ = k_r (l − L − s)`` is taken implicitly
    at the step's end: ``s' = (τ s* + βh (l' − L)) / (τ + βh)`` (:func:`relax`), so the
    arm's tension at the end is ``k_r τ / (τ + βh) · (l' − L − s*)``, a spring in ``l'`` of
    that stiffness and rest length ``L + s*``; that spring is what the step linearises."""
    if not bool(relaxing(params).any()):
        return None
    k = params[:, K_R, None]
    if bh is not None:
        tau = params[:, TAU_R, None]
        k = k * tau / (tau + torch.as_tensor(bh, dtype=k.dtype, device=k.device).reshape(-1, 1))
    rest = rest_lengths(geo).expand(params.shape[0], -1)
    return k, rest if internal is None else rest + internal


def relax(internal, q_new: torch.Tensor, params: torch.Tensor, geo: Axisym, bh) -> torch.Tensor:
    """The arms' dashpot extensions ``[B, 2R+1]`` at the end of a step of size ``bh`` (a
    float or ``[B]``) from ``internal`` (at ``q*``; ``None``: 0) to ``q_new``, by the
    implicit law of :func:`arms`; 0 in rows that do not relax."""
    tau = params[:, TAU_R, None]
    bh = torch.as_tensor(bh, dtype=q_new.dtype, device=q_new.device).reshape(-1, 1)
    stretch = membrane_lengths(q_new, geo) - rest_lengths(geo)
    start = torch.zeros_like(stretch) if internal is None else internal
    return torch.where(relaxing(params)[:, None], (tau * start + bh * stretch) / (tau + bh), 0.0)


def _arm_parts(arm):
    """The meridian and hoop parts ``(k_a, L_a)`` of :func:`arms`' springs (``None``, ``None``
    for no arm)."""
    if arm is None:
        return None, None
    k, rest = arm
    r = (rest.shape[1] - 1) // 2
    return (k, rest[:, : r + 1]), (k, rest[:, r + 1 :])


def _pressure_direction(rho, z, geo: Axisym, config: ModelConfig):
    """Per-particle pressure vector ``g`` on ring particles (ρ, z) and the top pole (z)."""
    n = geo.n_per_ring
    if config.pressure == "gradient":
        # ∂V/∂(ρ_i, z_i) of the frustum stack, per particle (a ring holds n particles).
        a, b = rho[:, :-1], rho[:, 1:]
        dz = z[:, :-1] - z[:, 1:]
        quad = a * a + a * b + b * b
        s = geo.shape / 3.0
        dv_dz = s * (
            torch.cat([quad, torch.zeros_like(quad[:, :1])], 1)
            - torch.cat([torch.zeros_like(quad[:, :1]), quad], 1)
        )
        dv_drho_upper = s * dz * (2 * a + b)  # band i's derivative wrt its upper radius
        dv_drho_lower = s * dz * (2 * b + a)
        dv_drho = dv_drho_upper[:, 1:] + dv_drho_lower[:, :-1]  # rings 1..R
        return dv_drho / n, dv_dz[:, 1:-1] / n, dv_dz[:, 0]
    # The thesis's ΔP · A · n_p with the four-neighbour normal (3.20).
    up_rho, down_rho = rho[:, :-2], rho[:, 2:]
    up_z, down_z = z[:, :-2], z[:, 2:]
    nr, nz = up_z - down_z, -(up_rho - down_rho)
    norm = torch.hypot(nr, nz).clamp_min(1e-30)
    nr, nz = nr / norm, nz / norm
    n_membrane = geo.n_rings * n + 2
    centroid = (z[:, 0] + z[:, -1] + n * z[:, 1:-1].sum(1)) / n_membrane
    outward = torch.sign(nr * rho[:, 1:-1] + nz * (z[:, 1:-1] - centroid[:, None]))
    outward = torch.where(outward == 0, torch.ones_like(outward), outward)
    top = torch.sign(z[:, 0] - centroid)
    return geo.area * nr * outward, geo.area * nz * outward, geo.area * top


def expand(q: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Every particle's position ``[B, P, 3]`` (the full model's layout) from ``q``."""
    r, n = mesh.n_rings, mesh.n_per_ring
    phi = torch.arange(n, dtype=q.dtype, device=q.device) * (2 * math.pi / n)
    rho, z = q[:, :r, None], q[:, r : 2 * r, None]
    rings = torch.stack(
        [rho * torch.cos(phi), rho * torch.sin(phi), z.expand(-1, -1, n)], -1
    ).reshape(q.shape[0], r * n, 3)
    zeros = torch.zeros_like(q[:, :1])
    top = torch.cat([zeros, zeros, q[:, -1:]], 1)[:, None]
    bottom = torch.cat([zeros, zeros, zeros - mesh.radius], 1)[:, None]
    centre = torch.cat([zeros, zeros, q[:, 2 * r : 2 * r + 1]], 1)[:, None]
    return torch.cat([top, rings, bottom, centre], 1)


def reduce(x: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """``q`` from full positions ``x [B, P, 3]`` (slot 0 of each ring; exact if symmetric)."""
    r, n = mesh.n_rings, mesh.n_per_ring
    ring0 = x[:, 1 : 1 + r * n : n]
    return torch.cat(
        [ring0[..., 0], ring0[..., 2], x[:, mesh.centre_index, 2:], x[:, mesh.top, 2:]], 1
    )


def initial_state(geo: Axisym, speed: torch.Tensor) -> State:
    """The sphere at rest, the top pole moving at ``−speed ẑ``; ``speed [B]`` (µm/s)."""
    q = rest_state(geo, speed.shape[0]).to(speed.dtype)
    q, qd = enforce_boundary(q, torch.zeros_like(q), 0.0, speed, geo, ModelConfig(floor=False))
    return State(x=q, v=qd, t=0.0, status=torch.zeros_like(speed, dtype=torch.long))


def compliant(params: torch.Tensor) -> torch.Tensor:
    """``[B]`` bool: rows with a holder compliance ``c_h`` > 0 (the top pole moves freely,
    pulled along the pipette's path by the holder's spring, :func:`pipette_spring`)."""
    if params.shape[1] < N_EXTENDED:
        return torch.zeros(params.shape[0], dtype=torch.bool, device=params.device)
    return params[:, C_H] > 0


def pipette_path(t: float, speed, geo: Axisym) -> torch.Tensor:
    """The pipette's height ``[B]`` at time ``t``: ``R − speed·t``."""
    return geo.radius - speed * t


def holder_stiffness(params: torch.Tensor) -> torch.Tensor:
    """``[B]``: the holder spring's stiffness ``1 / c_h`` (µN/µm), 0 for a row without
    compliance."""
    if params.shape[1] < N_EXTENDED:
        return params.new_zeros(params.shape[0])
    c_h = params[:, C_H]
    return torch.where(c_h > 0, 1.0 / c_h.clamp_min(1e-300), 0.0)


def pipette_spring(params: torch.Tensor, z_top, z_path) -> torch.Tensor:
    """The holder's spring force on the top pole ``[B]`` (µN, upward positive):
    ``(z_path − z_top) / c_h``, zero for a row without compliance."""
    return holder_stiffness(params) * (z_path - z_top)


def tip_radius(params: torch.Tensor) -> torch.Tensor:
    """``[B]``: the pipette's radius ``r_tip`` (µm; 0, a point, for a row without it)."""
    if params.shape[1] < N_EXTENDED:
        return params.new_zeros(params.shape[0])
    return params[:, R_TIP]


def inside_pipette(
    q: torch.Tensor, params: torch.Tensor, geo: Axisym, touching: bool = False
) -> torch.Tensor:
    """``[B, R]`` bool: rings inside the pipette's body, closer to the axis than its radius
    :func:`tip_radius` while above its tip (the top pole); with ``touching``, also those
    resting on its wall (within ``1e-6 R``, the floor's tolerance)."""
    wall = tip_radius(params)[:, None]
    above = q[:, geo.n_rings : geo.zc] > q[:, geo.ztop, None]
    rho = q[:, : geo.n_rings]
    within = rho <= wall + 1e-6 * geo.radius if touching else rho < wall
    return within & above & (wall > 0)


def enforce_boundary(q, qd, t: float, speed, geo: Axisym, config: ModelConfig, params=None):
    """The boundary conditions of :func:`torchcell.integrate.enforce_boundary`, in ``q``.

    Top pole on the pipette's path (:func:`pipette_path`) at ``−speed`` —
    unless the row of ``params`` is :func:`compliant`, where it moves freely; the bottom
    pole is not a degree of freedom (fixed); ring particles below the floor ``z = −R`` are
    put back on it and lose their downward velocity, and rings inside the pipette
    (:func:`inside_pipette`) are put back on its wall and lose their inward velocity.
    """
    q, qd = q.clone(), qd.clone()
    path = pipette_path(t, speed, geo)
    if params is None or not bool(compliant(params).any()):
        q[:, geo.ztop] = path
        qd[:, geo.ztop] = -speed
    else:
        driven = ~compliant(params)
        q[:, geo.ztop] = torch.where(driven, path, q[:, geo.ztop])
        qd[:, geo.ztop] = torch.where(driven, -speed, qd[:, geo.ztop])
    if config.floor:
        z, zd = q[:, geo.n_rings : geo.zc], qd[:, geo.n_rings : geo.zc]
        below = z < -geo.radius
        q[:, geo.n_rings : geo.zc] = torch.where(below, torch.full_like(z, -geo.radius), z)
        qd[:, geo.n_rings : geo.zc] = torch.where(below, zd.clamp_min(0.0), zd)
    if params is not None and bool((tip_radius(params) > 0).any()):
        inside = inside_pipette(q, params, geo)
        rho, rho_d = q[:, : geo.n_rings], qd[:, : geo.n_rings]
        wall = tip_radius(params)[:, None].expand_as(rho)
        q[:, : geo.n_rings] = torch.where(inside, wall, rho)
        qd[:, : geo.n_rings] = torch.where(inside, rho_d.clamp_min(0.0), rho_d)
    return q, qd


def dof_mask(q: torch.Tensor, force: torch.Tensor, geo: Axisym, config: ModelConfig, params=None):  # fmt: skip
    """``[B, 2R+2]``: 1 for the coordinates the dynamics move this step.

    Excludes the driven top pole (free in a :func:`compliant` row of ``params``), the
    heights of rings resting on the floor and pushed into it (the rule of
    :func:`torchcell.integrate.floor_contact`), and the radii of rings above the tip
    resting on the pipette's wall (:func:`tip_radius`) and pushed into it.
    """
    mask = torch.ones_like(q)
    mask[:, geo.ztop] = 0.0 if params is None else compliant(params).to(q.dtype)
    if config.floor:
        rings = slice(geo.n_rings, geo.zc)
        contact = (q[:, rings] <= -geo.radius * (1.0 - 1e-6)) & (force[:, rings] <= 0)
        mask[:, rings] = (~contact).to(q.dtype)
    if params is not None and bool((tip_radius(params) > 0).any()):
        r = geo.n_rings
        on_wall = inside_pipette(q, params, geo, touching=True)
        mask[:, :r] = (~(on_wall & (force[:, :r] <= 0))).to(q.dtype)
    return mask


def coordinate_mass(params: torch.Tensor, geo: Axisym) -> torch.Tensor:
    """``[B, 2R+2]``: the mass behind each coordinate (``m``, or ``m_c`` for the centre)."""
    mass = params[:, M, None].expand(-1, geo.n_dof).clone()
    mass[:, geo.zc] = params[:, M_C]
    return mass


def rk4_step(state: State, params, speed, geo: Axisym, config: ModelConfig, h: float):
    """Classic RK4 on ``(q, q̇)`` (order 4); the reference integrator (of a driven top pole:
    a :func:`compliant` row is refused)."""
    if bool(compliant(params).any()):
        raise ValueError("axisym rk4_step: holder compliance (c_h > 0) needs bdf2 or semi_implicit")
    if bool(relaxing(params).any()):
        raise ValueError("axisym rk4_step: relaxation (k_r > 0) needs bdf2 or semi_implicit")
    if bool((tip_radius(params) > 0).any()):
        raise ValueError("axisym rk4_step: tip contact (r_tip > 0) needs bdf2 or semi_implicit")

    def accel(q, qd):
        f = generalized_force(q, qd, params, geo, config)
        return f, f / mass * dof_mask(q, f, geo, config)

    mass = coordinate_mass(params, geo)
    q, qd = state.x, state.v
    force, a1 = accel(q, qd)
    v2 = qd + 0.5 * h * a1
    _, a2 = accel(q + 0.5 * h * qd, v2)
    v3 = qd + 0.5 * h * a2
    _, a3 = accel(q + 0.5 * h * v2, v3)
    v4 = qd + h * a3
    _, a4 = accel(q + h * v3, v4)
    q_new = q + h / 6.0 * (qd + 2 * v2 + 2 * v3 + v4)
    qd_new = qd + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
    q_new, qd_new = enforce_boundary(q_new, qd_new, state.t + h, speed, geo, config)
    return replace(state, x=q_new, v=qd_new, t=state.t + h), force[:, geo.ztop]


rk4_step.order = 4


def jacobians_autodiff(q, qd, params, geo: Axisym, config: ModelConfig, arm=None):
    """``F``, ``∂F/∂q`` and ``∂F/∂q̇`` ``[B, D, D]`` by forward-mode autodiff.

    Exact but slow (2D tangent directions per individual); the oracle the tests hold
    :func:`jacobians` to.
    """
    b, d = q.shape
    eye = torch.eye(d, dtype=q.dtype, device=q.device)
    zero = torch.zeros(d, d, dtype=q.dtype, device=q.device)
    # 2D tangent directions per individual, stacked along the batch: [2D·B, D].
    tq = torch.cat([eye, zero]).repeat_interleave(b, 0)
    tv = torch.cat([zero, eye]).repeat_interleave(b, 0)

    if arm is not None:
        arm = (arm[0].repeat(2 * d, 1), arm[1].repeat(2 * d, 1))

    def f(qq, vv):
        return generalized_force(qq, vv, params.repeat(2 * d, 1), geo, config, arm)

    force, jvp = torch.func.jvp(f, (q.repeat(2 * d, 1), qd.repeat(2 * d, 1)), (tq, tv))
    cols = jvp.reshape(2 * d, b, d).permute(1, 2, 0)  # [B, D(row), 2D(col)]
    return force[:b], cols[..., :d], cols[..., d:]


def _level_dofs(geo: Axisym):
    """Per level (top, rings, bottom): its ρ and z coordinate indices (-1: none) and the
    number of particles it holds, as tensors ``[R+2]`` on the geometry's device."""
    r, dev = geo.n_rings, geo.rho0.device
    rho = torch.tensor([-1, *range(r), -1], device=dev)
    z = torch.tensor([geo.ztop, *range(r, 2 * r), -1], device=dev)
    mult = torch.tensor(
        [1.0, *([float(geo.n_per_ring)] * r), 1.0], dtype=geo.rho0.dtype, device=dev
    )
    return rho, z, mult


class _Assembly:
    """Collects entries ``(row, col, value [B, n])`` of a ``[B, D, D]`` matrix; an entry
    whose row or column is -1 (a coordinate that is not a degree of freedom) is dropped.

    The flat indices depend only on the geometry and the order of the ``add`` calls, so they
    are kept in ``layout`` (a list owned by the caller, filled by the first assembly). Each
    group of entries is scattered as it comes: one concatenation of all the values costs
    more than the scatters on the CPU.
    """

    def __init__(self, n_dof: int, layout: list, batch: int, like: torch.Tensor):
        self.n, self.layout, self.calls = n_dof, layout, 0
        self.flat = like.new_zeros(batch, n_dof * n_dof + 1)

    def add(self, row, col, value: torch.Tensor, factor: torch.Tensor | None = None) -> None:
        """Add ``value [B, ...]`` at ``(row, col)``, times ``factor [B]`` if given."""
        if self.calls == len(self.layout):
            row, col = torch.broadcast_tensors(row, col)
            index = torch.where((row < 0) | (col < 0), self.n * self.n, row * self.n + col)
            self.layout.append(index.reshape(-1))
        flat = value.reshape(value.shape[0], -1)
        self.flat.index_add_(
            1, self.layout[self.calls], flat if factor is None else flat * factor[:, None]
        )
        self.calls += 1

    def scaled(self, factor: torch.Tensor) -> _Scaled:
        """A view whose entries are added multiplied by ``factor [B]``."""
        return _Scaled(self, factor)

    def matrix(self) -> torch.Tensor:
        return self.flat[:, :-1].reshape(-1, self.n, self.n)


@dataclass(frozen=True)
class _Scaled:
    base: _Assembly
    factor: torch.Tensor

    def add(self, row, col, value) -> None:
        self.base.add(row, col, value, self.factor)


def _add_pair(out, dof_a, dof_b, mult_a, mult_b, s: torch.Tensor) -> None:
    """Add to ``out`` the blocks of a link whose force on a, ``f_a(x_b − x_a)``, has
    ``∂f_a/∂x_b = s`` ``[B, E, 2, 2]`` and whose force on b is ``−f_a``; ``dof_* [E, 2]``
    the (ρ, z) coordinates of each end, ``mult_* [E]`` the number of such links per particle."""
    ra, rb = dof_a[:, :, None], dof_b[:, :, None]
    ca, cb = dof_a[:, None, :], dof_b[:, None, :]
    ma, mb = mult_a[None, :, None, None], mult_b[None, :, None, None]
    out.add(ra, ca, -s * ma)
    out.add(ra, cb, s * ma)
    out.add(rb, ca, s * mb)
    out.add(rb, cb, -s * mb)


def _outer(u: torch.Tensor) -> torch.Tensor:
    """``u uᵀ [..., 2, 2]`` of 2-vectors ``u [..., 2]``, by components (a broadcast
    product of this shape is several times slower on the CPU)."""
    a, b = u[..., 0], u[..., 1]
    ab = a * b
    return torch.stack([a * a, ab, ab, b * b], -1).unflatten(-1, (2, 2))


def _spring_block(
    d: torch.Tensor, k: torch.Tensor, rest: torch.Tensor, beta=None, pre=None, arm=None
) -> torch.Tensor:
    """``∂f_a/∂x_b`` of a spring ``T(|d|) d/|d|``, ``d = x_b − x_a`` ``[B, E, 2]``, with
    ``T`` the tension :func:`_link_tension` (linear, ``k (|d| − L)``, for ``beta`` and
    ``arm`` None)."""
    length = d.norm(dim=-1)
    uu = _outer(d / length[..., None])
    eye = torch.eye(2, dtype=d.dtype, device=d.device)
    if beta is None and arm is None:
        return k[..., None, None] * (uu + (1.0 - rest / length)[..., None, None] * (eye - uu))
    along = _link_stiffness(length, rest, k, beta, arm)
    across = _link_tension(length, rest, k, beta, pre, arm) / length
    return along[..., None, None] * uu + across[..., None, None] * (eye - uu)


def jacobians(q, qd, params, geo: Axisym, config: ModelConfig, arm=None):
    """``F [B, D]``, ``∂F/∂q`` and ``∂F/∂q̇`` ``[B, D, D]``, assembled analytically.

    Term by term as in :func:`generalized_force`: meridian springs and centre links as
    2 × 2 link blocks (with the multiplicity of the ring or pole they act on), hoop springs
    and membrane damping on the diagonal, and the pressure as ``ΔP ∂g/∂q`` (per-band
    Hessians of the frustum volume, or the derivative of the thesis's normal) plus the
    rank-one ``g ⊗ ∂ΔP/∂q``. The tests check it against :func:`jacobians_autodiff`.
    """
    layout = geo.jacobian_layout.setdefault(("jacobians", config, q.device), ([], []))
    jq, jv = (_Assembly(q.shape[1], part, q.shape[0], q) for part in layout)
    g, dp_dq = _jacobian_terms(q, qd, params, geo, config, jq, jv, arm)
    force = generalized_force(q, qd, params, geo, config, arm)
    return force, jq.matrix() + g[:, :, None] * dp_dq[:, None, :], jv.matrix()


def step_matrix(q, qd, params, geo: Axisym, config: ModelConfig, h, arm=None) -> torch.Tensor:
    """``M − h ∂F/∂q̇ − h² ∂F/∂q`` ``[B, D, D]``, the matrix of the linearly implicit steps,
    assembled in one scatter (the same entries as :func:`jacobians`); ``h`` a float or one
    step per individual ``[B]``. (The holder's spring of a :func:`compliant` row is not an
    internal force: the step adds its ``h²/c_h`` to the top pole's diagonal.)"""
    h = torch.as_tensor(h, dtype=q.dtype, device=q.device).expand(q.shape[0])
    layout = geo.jacobian_layout.setdefault(("step", config, q.device), [])
    a = _Assembly(q.shape[1], layout, q.shape[0], q)
    g, dp_dq = _jacobian_terms(q, qd, params, geo, config, a.scaled(-h * h), a.scaled(-h), arm)
    diagonal = torch.arange(q.shape[1], device=q.device)
    a.add(diagonal, diagonal, coordinate_mass(params, geo))
    return a.matrix().addcmul_(g[:, :, None] * (-h * h)[:, None, None], dp_dq[:, None, :])


def _jacobian_terms(q, qd, params, geo: Axisym, config: ModelConfig, jq, jv, arm=None):
    """Add the local entries of ``∂F/∂q`` to ``jq`` and of ``∂F/∂q̇`` to ``jv``; return the
    pressure's rank-one factors ``g, ∂ΔP/∂q`` ``[B, D]`` (``arm``: :func:`arms`)."""
    r = geo.n_rings
    n = geo.n_per_ring
    rho_dof, z_dof, mult = _level_dofs(geo)
    dofs = torch.stack([rho_dof, z_dof], 1)  # [R+2, 2]
    rho, z = levels(q, geo)
    x = torch.stack([rho, z], -1)  # [B, R+2, 2] level positions
    k1, k2 = params[:, K1, None], params[:, K2, None]
    beta, pre_meridian, _, p0 = _membrane(params, geo)

    # Meridian springs between consecutive levels.
    arm_meridian, arm_hoop = _arm_parts(arm)
    s = _spring_block(
        x[:, 1:] - x[:, :-1],
        k1.expand(-1, r + 1),
        geo.meridian_rest,
        beta,
        pre_meridian,
        arm_meridian,
    )
    # A pole has n meridian links (one per particle of its ring), a ring particle one each way.
    _add_pair(jq, dofs[:-1], dofs[1:], n / mult[:-1], n / mult[1:], s)
    ring_rho = torch.arange(r, device=q.device)
    hoop = 2.0 * geo.half_angle_sin * q[:, :r]
    stiffness = _link_stiffness(hoop, geo.hoop_rest, k1, beta, arm_hoop)  # pretension: constant
    jq.add(ring_rho, ring_rho, -4.0 * geo.half_angle_sin**2 * stiffness)

    # Membrane damping on rings and the top pole (not on the centre).
    moving = torch.cat(
        [torch.arange(2 * r, device=q.device), torch.tensor([geo.ztop], device=q.device)]
    )
    jv.add(moving, moving, -params[:, B1, None].expand(-1, 2 * r + 1))

    if geo.centre:
        centre = torch.tensor([[-1, geo.zc]], device=q.device).expand(r + 2, 2)
        xc = torch.stack([torch.zeros_like(q[:, geo.zc]), q[:, geo.zc]], -1)[:, None]
        d = xc - x  # [B, R+2, 2]: from each level to the centre
        length = d.norm(dim=-1, keepdim=True)
        u = d / length
        vel = torch.stack(levels(qd, geo), -1)
        vel[:, -1] = 0.0
        vc = torch.stack([torch.zeros_like(qd[:, geo.zc]), qd[:, geo.zc]], -1)[:, None]
        dv = vc - vel
        along = (u * dv).sum(-1, keepdim=True)
        eye = torch.eye(2, dtype=q.dtype, device=q.device)
        uu = _outer(u)
        proj = (eye - uu) / length[..., None]
        b2 = params[:, B2, None, None, None]
        # Dashpot b2 (u·Δv) u: its position dependence through u.
        proj_dv = (proj * dv[..., None, :]).sum(-1)  # proj @ dv, [B, R+2, 2]
        dash = b2 * (
            torch.stack([u[..., :1] * proj_dv, u[..., 1:] * proj_dv], -2) + along[..., None] * proj
        )
        s = _spring_block(d, k2.expand(-1, r + 2), torch.full_like(mult, geo.radius)) + dash
        ones = torch.ones_like(mult)
        _add_pair(jq, dofs, centre, ones, mult, s)
        _add_pair(jv, dofs, centre, ones, mult, b2 * uu)

    # Pressure: F = ΔP g.
    dp = p0 - (volume(q.double(), geo) - geo.v0).to(q.dtype) / (params[:, KAPPA] * geo.v0)
    g_rho, g_z, g_top = _pressure_direction(rho, z, geo, config)
    g = torch.cat([g_rho, g_z, torch.zeros_like(g_top[:, None]), g_top[:, None]], 1)
    dp_dq = -_volume_gradient(rho, z, geo) / (params[:, KAPPA, None] * geo.v0)
    if config.pressure == "gradient":
        # Per band i (levels i, i+1), ΔP times the Hessian of c Δz_i (a² + ab + b²) in
        # (a, z_i, b, z_i+1); rows divided by the multiplicity of their level. Built from
        # [B, R+1] components: a broadcast product of this shape is slow on the CPU.
        a, bb = rho[:, :-1], rho[:, 1:]
        cdp = (geo.shape / 3.0) * dp[:, None]
        e1, e2, e3 = cdp * (z[:, :-1] - z[:, 1:]), cdp * (2 * a + bb), cdp * (2 * bb + a)
        zero = torch.zeros_like(e1)
        upper, lower = 1.0 / mult[:-1], 1.0 / mult[1:]
        rows = [
            [2 * e1, e2, e1, -e2],
            [e2, zero, e3, zero],
            [e1, e3, 2 * e1, -e3],
            [-e2, zero, -e3, zero],
        ]
        h = torch.stack(
            [
                torch.stack(row, -1) * (upper if i < 2 else lower)[:, None]
                for i, row in enumerate(rows)
            ],
            -2,
        )  # [B, R+1, 4, 4]
        band_dofs = torch.cat([dofs[:-1], dofs[1:]], 1)  # [R+1, 4]: ρ_i, z_i, ρ_i+1, z_i+1
        jq.add(band_dofs[:, :, None], band_dofs[:, None, :], h)
    else:
        up_rho, down_rho, up_z, down_z = rho[:, :-2], rho[:, 2:], z[:, :-2], z[:, 2:]
        w = torch.stack([up_z - down_z, down_rho - up_rho], -1)  # [B, R, 2]
        norm = w.norm(dim=-1, keepdim=True)
        unit = torch.stack([g_rho, g_z], -1) / geo.area  # the oriented normal
        dn = (torch.eye(2, dtype=q.dtype, device=q.device) - _outer(unit)) / norm[..., None]
        sign = (unit * w).sum(-1).sign()[..., None, None]
        dg = dp[:, None, None, None] * geo.area * sign * dn  # ∂g/∂w, [B, R, 2, 2]
        rows = dofs[1:-1]  # rings
        for col, (wi, dirn) in {0: (0, 1.0), 2: (0, -1.0)}.items():  # z of the level above/below
            jq.add(rows, z_dof[col : col + r][:, None], dirn * dg[..., wi])
        for col, dirn in ((0, -1.0), (2, 1.0)):  # ρ of the level above/below
            jq.add(rows, rho_dof[col : col + r][:, None], dirn * dg[..., 1])
    return g, dp_dq


def _volume_gradient(rho, z, geo: Axisym) -> torch.Tensor:
    """``∂V/∂q [B, D]`` of :func:`volume` (zero for the centre)."""
    a, b = rho[:, :-1], rho[:, 1:]
    dz = z[:, :-1] - z[:, 1:]
    c = geo.shape / 3.0
    quad = a * a + a * b + b * b
    pad = torch.zeros_like(quad[:, :1])
    dv_dz = c * (torch.cat([quad, pad], 1) - torch.cat([pad, quad], 1))  # levels 0..R+1
    dv_drho = c * (dz[:, 1:] * (2 * a[:, 1:] + b[:, 1:]) + dz[:, :-1] * (2 * b[:, :-1] + a[:, :-1]))
    return torch.cat([dv_drho, dv_dz[:, 1:-1], pad, dv_dz[:, :1]], 1)


def semi_implicit_step(
    state: State, params, speed, geo: Axisym, config: ModelConfig, h: float, backend: str = "auto"
):
    """Linearly implicit Euler (a Rosenbrock–W method), order 1.

    ``(M − h D − h² K) Δq̇ = h (F + h K q̇)``, ``q̇' = q̇ + Δq̇``, ``q' = q + h q̇'`` with
    ``K = ∂F/∂q`` and ``D = ∂F/∂q̇`` evaluated exactly every step. The force is affine in
    the velocities (every damper is linear), ``F(q, q̇) = F(q, 0) + D q̇``, so the same step
    reads ``(M − h D − h² K) q̇' = M q̇ + h F(q, 0)``: solved for the new velocity directly,
    with no matrix–vector product. (Reusing the Jacobian for 4 steps was tried and cost
    stability: 4.8 % of 1,000 random in-bound sets failed against 1.2 %; see the README.)
    The driven top pole and floor contacts are held (:func:`_linearly_implicit`).
    ``backend``: see :func:`_linearly_implicit`.
    """
    return _linearly_implicit(state, params, speed, geo, config, h, bdf=False, backend=backend)


semi_implicit_step.order = 1


def bdf2_step(
    state: State, params, speed, geo: Axisym, config: ModelConfig, h: float, backend: str = "auto"
):
    """Linearly implicit BDF2, order 2, at the cost of :func:`semi_implicit_step`.

    BDF2 reads ``q' = q* + βh q̇'`` and ``M q̇' = M v* + βh F(q', q̇')`` with the history
    ``q* = (4q − q₋)/3``, ``v* = (4q̇ − q̇₋)/3`` and ``β = 2/3``. One Newton step about
    ``q*`` — ``F(q', q̇') ≈ F(q*, 0) + K (q' − q*) + D q̇'``, exact Jacobians at ``q*`` — gives
    ``(M − βh D − β²h² K) q̇' = M v* + βh F(q*, 0)``: the Euler step's system with ``q*``,
    ``v*`` and ``βh`` in place of ``q``, ``q̇`` and ``h``. The linearisation error is
    ``O(h²)`` in the force, so the local error stays ``O(h³)``: order 2. BDF2 is A- and
    L-stable, so the stiff pressure and dashpot modes are damped as by Euler.

    BDF2 needs a smooth past. An individual restarts with one Euler step (``q₋ = q``,
    ``β = 1``) on the first step and whenever its set of held coordinates changes (a ring
    lands on the floor or leaves it), since its history then spans a contact impulse; a
    held ring ends each step at rest. ``state.warm`` carries the history ``(q₋, q̇₋)`` and
    the last step's held sets (at its start, and after its landings). ``backend``: see
    :func:`_linearly_implicit`.
    """
    return _linearly_implicit(state, params, speed, geo, config, h, bdf=True, backend=backend)


bdf2_step.order = 2


BACKENDS = ("auto", "kernel", "torch")


def use_kernel(backend: str, *tensors: torch.Tensor) -> bool:
    """Whether ``backend`` (:data:`BACKENDS`) runs :mod:`torchcell.axisym_kernel` on these
    tensors: ``"kernel"`` always (an error where it cannot), ``"auto"`` where it can (CPU,
    no autograd), ``"torch"`` never."""
    if backend not in BACKENDS:
        raise ValueError(f"axisym step: backend must be one of {BACKENDS}; got {backend!r}")
    usable = backend != "torch" and axisym_kernel.usable(*tensors)
    if backend == "kernel" and not usable:
        raise ValueError(
            "axisym step: backend='kernel' needs numba and CPU tensors that do not require "
            f"grad; got devices {sorted({str(t.device) for t in tensors})}, requires_grad "
            f"{any(t.requires_grad for t in tensors)}"
        )
    return usable


def top_force(state: State, params, speed, geo: Axisym, config: ModelConfig, backend="auto"):
    """The indentation force ``[B]`` (µN) of ``state``, from the same implementation as the
    step of that ``backend`` (the steps return it for the state they start from): the
    internal force on the driven top pole, or in a :func:`compliant` row the holder
    spring's (what a load cell in series reads)."""
    if use_kernel(backend, state.x, state.v, params, speed):
        return axisym_kernel.top_force(state, params, speed, geo, config)
    arm = arms(params, state.internal, geo)
    internal = generalized_force(state.x, state.v, params, geo, config, arm)[:, geo.ztop]
    return _measured(state, internal, params, speed, geo)


def _measured(state: State, internal, params, speed, geo: Axisym) -> torch.Tensor:
    """The pipette's force ``[B]`` at ``state``: ``internal`` (the top pole's internal force)
    where the pole is driven, the holder spring's tension where it is :func:`compliant`."""
    path = pipette_path(state.t, speed, geo)
    spring = -pipette_spring(params, state.x[:, geo.ztop], path)
    return torch.where(compliant(params), spring, internal)


def _linearly_implicit(
    state, params, speed, geo: Axisym, config: ModelConfig, h: float, bdf: bool, backend="auto"
):
    """One step of :func:`semi_implicit_step` (``bdf`` False) or :func:`bdf2_step`: per
    individual, solve ``(M − βh D − β²h² K(q*)) q̇' = M v* + βh F(q*, 0)`` and move
    ``q' = q* + βh q̇'`` (Euler: ``q* = q``, ``v* = q̇``, ``β = 1``).

    ``backend``: ``"kernel"`` runs the step below as one compiled loop over the batch
    (:mod:`torchcell.axisym_kernel`: CPU tensors, no autograd, float64 arithmetic);
    ``"torch"`` runs it as written here, on any device and in the state's dtype; ``"auto"``
    (default) takes the kernel wherever it can.

    Held coordinates: the driven top pole moves at its speed, and a ring resting on the
    floor and pushed into it ends the step on the floor. A ring that would cross
    the floor during the step is re-solved (that individual alone) to land on it exactly.
    Either way the impulse reaches its neighbours through the implicit system, so the
    volume (and with a stiff κ the pressure) sees no jump; a projection after the step
    instead pumped energy into light, stiff cells until they blew up.
    """
    q, qd, internal = state.x, state.v, state.internal
    if use_kernel(backend, q, qd, params, speed):
        return axisym_kernel.linearly_implicit(state, params, speed, geo, config, h, bdf)
    force = generalized_force(q, qd, params, geo, config, arms(params, internal, geo))
    free = dof_mask(q, force, geo, config, params)
    held_start = free.clone()
    s_star = internal
    if bdf and state.warm is not None:
        q_prev, qd_prev, start_prev, end_prev, s_prev = state.warm
        # Smooth past: no landing during the last step and no contact made or left since.
        smooth = ((start_prev == end_prev) & (end_prev == free)).all(1, keepdim=True).to(q.dtype)
        q_star, v_star = q + smooth / 3 * (q - q_prev), qd + smooth / 3 * (qd - qd_prev)
        if internal is not None:
            before = torch.zeros_like(internal) if s_prev is None else s_prev
            s_star = internal + smooth / 3 * (internal - before)
        bh = h * (1.0 - smooth[:, 0] / 3)
    else:  # Euler (and BDF2's start)
        q_star, v_star, bh = q, qd, torch.full_like(q[:, 0], h)
    step_arm = arms(params, s_star, geo, bh)  # the arms as springs over this step
    a = step_matrix(q_star, qd, params, geo, config, bh, step_arm)
    rhs = coordinate_mass(params, geo) * v_star + bh[:, None] * generalized_force(
        q_star, torch.zeros_like(qd), params, geo, config, step_arm
    )
    if bool(compliant(params).any()):
        # The holder's spring on a free top pole, at the step's end time: its force at q* is
        # in the right-hand side, its stiffness 1/c_h in the matrix (−β²h² ∂F/∂z_top).
        path = pipette_path(state.t + h, speed, geo)
        spring = pipette_spring(params, q_star[:, geo.ztop], path)
        rhs[:, geo.ztop] = rhs[:, geo.ztop] + bh * spring
        a[:, geo.ztop, geo.ztop] = a[:, geo.ztop, geo.ztop] + bh * bh * holder_stiffness(params)
    # Held coordinates: the top pole keeps its speed; a ring on the floor ends on it, and
    # a ring on the pipette's wall ends on the wall.
    rings_rho, rings_z = slice(0, geo.n_rings), slice(geo.n_rings, geo.zc)
    wall = tip_radius(params)[:, None]
    walled = bool((wall > 0).any())
    held_qd = torch.zeros_like(qd)
    held_qd[:, geo.ztop] = -speed
    held_qd[:, rings_z] = (-geo.radius - q_star[:, rings_z]) / bh[:, None]
    held_qd[:, rings_rho] = (wall - q_star[:, rings_rho]) / bh[:, None]
    qd_new = _solve_with_held(a, rhs, free, held_qd)
    redo = torch.arange(q.shape[0], device=q.device)  # individuals still to settle
    contacts = geo.n_rings * (int(config.floor) + int(walled))  # at most one per ring and kind
    for _ in range(contacts):
        moved = q_star[redo] + bh[redo, None] * qd_new[redo]
        lands = (moved[:, rings_z] < -geo.radius) & (free[redo, rings_z] > 0) & config.floor
        touches = inside_pipette(moved, params[redo], geo) & (free[redo, rings_rho] > 0)
        landed = lands.any(1) | touches.any(1)
        if not bool(landed.any()):
            break
        redo, lands, touches = redo[landed], lands[landed], touches[landed]
        free[redo, rings_z] = free[redo, rings_z] * (~lands).to(q.dtype)
        free[redo, rings_rho] = free[redo, rings_rho] * (~touches).to(q.dtype)
        landing = (-geo.radius - q_star[redo, rings_z]) / bh[redo, None]
        held_qd[redo, rings_z] = torch.where(lands, landing, held_qd[redo, rings_z])
        qd_new[redo] = _solve_with_held(a[redo], rhs[redo], free[redo], held_qd[redo])
    q_new = q_star + bh[:, None] * qd_new
    warm = None
    if bdf:  # a held ring ends at rest, not at its held velocity
        qd_new[:, : geo.zc] = torch.where(free[:, : geo.zc] > 0, qd_new[:, : geo.zc], 0.0)
        warm = (q, qd, held_start, free, internal)
    q_new, qd_new = enforce_boundary(q_new, qd_new, state.t + h, speed, geo, config, params)
    relaxed = None if step_arm is None else relax(s_star, q_new, params, geo, bh)
    new = replace(state, x=q_new, v=qd_new, t=state.t + h, warm=warm, internal=relaxed)
    return new, _measured(state, force[:, geo.ztop], params, speed, geo)


def _solve_with_held(a, rhs, free, held_value):
    """Solve ``a x = rhs`` for the free coordinates (``free`` 1) with the others held at
    ``held_value``: a held coordinate's row becomes ``x_i = held_i`` (its column stays, so
    the free rows see the held values). Held coordinates come back exactly at their value."""
    a_held = a * free[:, :, None]
    a_held.diagonal(dim1=1, dim2=2).add_(1.0 - free)
    b = rhs * free + held_value * (1.0 - free)
    x = torch.linalg.solve(a_held, b[..., None])[..., 0]
    return torch.where(free > 0, x, held_value)  # exactly, not to the solver's rounding


METHODS = {"rk4": rk4_step, "semi_implicit": semi_implicit_step, "bdf2": bdf2_step}
