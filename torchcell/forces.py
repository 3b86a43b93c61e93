"""Forces of the embryo model, one pure function per physical term (``model-spec.md``).

Shapes: positions and velocities ``x, v [B, P, 3]`` (µm, µm/s), parameters ``params [B, 7]``
(gene order of :mod:`torchcell.params`), forces ``[B, P, 3]`` (µN), energies ``[B]`` (µN·µm).
Conservative terms have an energy beside their force; the tests check force = −∇energy.

:func:`linearize` gives the pieces of the force Jacobian that the semi-implicit integrator
inverts (:mod:`torchcell.integrate`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchcell.mesh import CENTRE, Mesh, disk_volume, polyhedral_volume, volume_gradient
from torchcell.params import B1, B2, K1, K2, KAPPA

PRESSURE_MODES = ("gradient", "normal")
VOLUME_MODES = ("polyhedral", "disks")


@dataclass(frozen=True)
class ModelConfig:
    """Switches of the model that are not genes.

    - ``pressure``: ``"gradient"`` (default) applies ``ΔP ∂V/∂x_p``, the exact work-conjugate
      of the mesh volume, so pressure has an energy ``(V − V0)² / (2κV0)``; ``"normal"`` is the
      thesis's ``ΔP · A · n_p`` with the equal-area share ``A = 4πR²/N`` and the four-neighbour
      normal (not the gradient of an energy). Their total work agrees as the mesh refines,
      but particle by particle they differ by 30–40 % on the lat/long mesh: near the poles a
      particle owns far less area than the equal share.
    - ``volume``: ``"polyhedral"`` (default; exact for the mesh) or the thesis's ``"disks"``
      (frusta between ring levels). ``"gradient"`` pressure needs ``"polyhedral"``.
    - ``floor``: keep every particle at or above the floor ``z = −R``.
    """

    pressure: str = "gradient"
    volume: str = "polyhedral"
    floor: bool = True

    def __post_init__(self):
        if self.pressure not in PRESSURE_MODES:
            raise ValueError(
                f"ModelConfig.pressure must be one of {PRESSURE_MODES}; got {self.pressure!r}"
            )
        if self.volume not in VOLUME_MODES:
            raise ValueError(
                f"ModelConfig.volume must be one of {VOLUME_MODES}; got {self.volume!r}"
            )
        if self.pressure == "gradient" and self.volume != "polyhedral":
            raise ValueError("ModelConfig: pressure='gradient' needs volume='polyhedral'")


def _scatter_links(values: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Per-link vectors ``[..., E, 3]`` acting on ``i`` (and −that on ``j``) -> ``[..., P, 3]``."""
    shape = (*values.shape[:-2], mesh.n_particles, 3)
    out = torch.zeros(shape, dtype=values.dtype, device=values.device)
    dim = values.ndim - 2
    out.index_add_(dim, mesh.links[:, 0], values)
    out.index_add_(dim, mesh.links[:, 1], -values)
    return out


def link_vectors(x: torch.Tensor, mesh: Mesh) -> tuple[torch.Tensor, torch.Tensor]:
    """``d = x_j − x_i [B, E, 3]`` and its length ``[B, E]`` for every link ``(i, j)``."""
    d = x[:, mesh.links[:, 1]] - x[:, mesh.links[:, 0]]
    return d, d.norm(dim=-1)


def link_stiffness(params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Stiffness of every link ``[B, E]``: ``k1`` on membrane links, ``k2`` on centre links."""
    is_centre = (mesh.kind == CENTRE).to(params.dtype)
    return params[:, K1, None] * (1 - is_centre) + params[:, K2, None] * is_centre


def spring_energy(x: torch.Tensor, params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """``Σ_links ½ k (|x_j − x_i| − L)²`` (eqs. 3.10–3.12), ``[B]``."""
    _, length = link_vectors(x, mesh)
    return 0.5 * (link_stiffness(params, mesh) * (length - mesh.rest) ** 2).sum(-1)


def spring_force(x: torch.Tensor, params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Membrane and centre springs: ``k (|d| − L) d/|d|`` on ``i``, the opposite on ``j``."""
    d, length = link_vectors(x, mesh)
    tension = link_stiffness(params, mesh) * (length - mesh.rest) / length
    return _scatter_links(tension[..., None] * d, mesh)


def membrane_damping_force(v: torch.Tensor, params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Isotropic damping ``−b1 v_p`` on every membrane particle (not on the centre)."""
    f = -params[:, B1, None, None] * v
    f[:, mesh.centre_index] = 0.0
    return f


def centre_damping_force(
    x: torch.Tensor, v: torch.Tensor, params: torch.Tensor, mesh: Mesh
) -> torch.Tensor:
    """Kelvin–Voigt dashpot of the centre links: ``b2 ((v_c − v_p)·u) u`` on ``p``, opposite on c."""
    if not mesh.centre:
        return torch.zeros_like(x)
    is_centre = mesh.kind == CENTRE
    d, length = link_vectors(x, mesh)
    u = d / length[..., None]
    dv = v[:, mesh.links[:, 1]] - v[:, mesh.links[:, 0]]
    coef = params[:, B2, None] * is_centre.to(x.dtype) * (u * dv).sum(-1)
    return _scatter_links(coef[..., None] * u, mesh)


def volume(x: torch.Tensor, mesh: Mesh, config: ModelConfig) -> torch.Tensor:
    """The enclosed volume ``[B]`` (µm³) by ``config.volume``."""
    return polyhedral_volume(x, mesh) if config.volume == "polyhedral" else disk_volume(x, mesh)


def rest_volume(mesh: Mesh, config: ModelConfig) -> float:
    """``V0``: the volume of the initial mesh by the configured method (µm³)."""
    return mesh.v0_polyhedral if config.volume == "polyhedral" else mesh.v0_disks


def pressure_change(
    x: torch.Tensor, params: torch.Tensor, mesh: Mesh, config: ModelConfig
) -> torch.Tensor:
    """``ΔP = −(V − V0) / (κ V0)`` (eq. 3.5), ``[B]``, in µN/µm²."""
    # V − V0 is a small difference of large numbers: form it in float64 whatever the dtype.
    v0 = rest_volume(mesh, config)
    dv = (volume(x.double(), mesh.to(dtype=torch.float64), config) - v0).to(x.dtype)
    return -dv / (params[:, KAPPA] * v0)


def pressure_energy(x: torch.Tensor, params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """``(V − V0)² / (2 κ V0)`` for the polyhedral volume, ``[B]``: the energy of ``"gradient"``."""
    v0 = mesh.v0_polyhedral
    dv = (polyhedral_volume(x.double(), mesh.to(dtype=torch.float64)) - v0).to(x.dtype)
    return dv**2 / (2.0 * params[:, KAPPA] * v0)


def thesis_normals(x: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """Outward unit normals ``[B, P, 3]`` from four neighbours (3.20); zero on the centre.

    ``normalize((x_right − x_left) × (x_up − x_down))``; at the poles the direction from the
    membrane's centroid.
    """
    q = mesh.quad
    ring = slice(1, mesh.bottom)
    left, right, up, down = (x[:, q[ring, k]] for k in range(4))
    n = torch.zeros_like(x)
    n[:, ring] = torch.linalg.cross(right - left, up - down)
    centroid = x[:, : mesh.n_membrane].mean(1, keepdim=True)
    for pole in (mesh.top, mesh.bottom):
        n[:, pole] = x[:, pole] - centroid[:, 0]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    outward = torch.sign(((x - centroid) * n).sum(-1, keepdim=True))
    n = n * torch.where(outward == 0, torch.ones_like(outward), outward)
    n[:, mesh.centre_index] = 0.0
    return n


def pressure_direction(x: torch.Tensor, mesh: Mesh, config: ModelConfig) -> torch.Tensor:
    """The vector ``g [B, P, 3]`` the pressure multiplies: ``∂V/∂x`` or ``A · n_p``."""
    if config.pressure == "gradient":
        return volume_gradient(x, mesh)
    return mesh.area * thesis_normals(x, mesh)


def pressure_force(
    x: torch.Tensor, params: torch.Tensor, mesh: Mesh, config: ModelConfig
) -> torch.Tensor:
    """Hydraulic (incompressibility) force ``ΔP · g`` (3.13–3.20)."""
    return pressure_change(x, params, mesh, config)[:, None, None] * pressure_direction(
        x, mesh, config
    )


def internal_force(
    x: torch.Tensor, v: torch.Tensor, params: torch.Tensor, mesh: Mesh, config: ModelConfig
) -> torch.Tensor:
    """All forces of the model on every particle ``[B, P, 3]``, summed in this one place."""
    return (
        spring_force(x, params, mesh)
        + membrane_damping_force(v, params, mesh)
        + centre_damping_force(x, v, params, mesh)
        + pressure_force(x, params, mesh, config)
    )


def indentation_force(force: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """The micropipette's push ``[B]`` (µN, positive into the cell) from the internal forces.

    The top pole does not accelerate, so the pipette force is minus the other forces on it
    (eq. 3.31); its component along −ẑ equals the internal forces' z component.
    """
    return force[:, mesh.top, 2]


@dataclass(frozen=True)
class Linearization:
    """The parts of ``∂F/∂x`` and ``∂F/∂v`` the semi-implicit step inverts, at one state.

    Per link: unit vector ``u [B, E, 3]``, stiffness ``k [B, E]``, the transverse factor
    ``c = max(0, 1 − L/|d|) [B, E]`` (the geometric stiffness, clamped at zero so the system
    stays positive definite under compression) and the dashpot ``b [B, E]`` (``b2`` on centre
    links, 0 on membrane links). Per particle the isotropic damping ``b1 [B]``. The pressure's
    Jacobian is kept as its rank-one part ``−g gᵀ / (κ V0)`` with ``g [B, P, 3]`` and
    ``pressure_stiffness = 1/(κ V0) [B]``; the curvature term ``ΔP ∂g/∂x`` is dropped.
    """

    u: torch.Tensor
    k: torch.Tensor
    c: torch.Tensor
    b: torch.Tensor
    b1: torch.Tensor
    g: torch.Tensor
    pressure_stiffness: torch.Tensor


def linearize(
    x: torch.Tensor, params: torch.Tensor, mesh: Mesh, config: ModelConfig
) -> Linearization:
    """The :class:`Linearization` of the model at positions ``x``."""
    d, length = link_vectors(x, mesh)
    is_centre = (mesh.kind == CENTRE).to(x.dtype)
    return Linearization(
        u=d / length[..., None],
        k=link_stiffness(params, mesh),
        c=(1.0 - mesh.rest / length).clamp_min(0.0),
        b=params[:, B2, None] * is_centre,
        b1=params[:, B1],
        g=pressure_direction(x, mesh, config),
        pressure_stiffness=1.0 / (params[:, KAPPA] * rest_volume(mesh, config)),
    )
