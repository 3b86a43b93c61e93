"""Time integration of a batch of embryo models: pure step functions with a declared order.

State is batch-first: ``x, v [B, P, 3]`` (µm, µm/s), one ``status [B]`` per individual.
Every step is ``step(state, params, speed, mesh, config, h) -> (state, force)`` where
``force [B]`` is the indentation force (µN) at the state the step *started* from.

- :func:`rk4_step` — classic explicit Runge–Kutta, order 4 (the thesis's method). The
  reference: stable only for steps below ~2.8/ω_max of the stiffest mode.
- :func:`semi_implicit_step` — linearised backward Euler (a Rosenbrock–W step of order 1,
  Baraff & Witkin's large-step mass–spring method). Each step solves

      (M − h D − h² K) Δv = h (F(x, v) + h K v),   v' = v + Δv,   x' = x + h v'

  with ``D = ∂F/∂v`` and ``K`` an approximation of ``∂F/∂x``: the springs' exact blocks with
  the compressive geometric part clamped to zero, and the pressure's rank-one part
  ``−g gᵀ/(κV0)``. The pressure's rank-one term is inverted exactly by Sherman–Morrison
  around a matrix-free, Jacobi-preconditioned conjugate gradient on the rest (which is
  symmetric positive definite), warm-started from the previous step. Replacing ``∂F/∂x`` by
  ``K`` keeps the order (1) and the unconditional stability of the linear problem.

Boundary conditions (top pole driven, bottom pole fixed, floor) are enforced in one place,
:func:`enforce_boundary`; the constrained particles are excluded from the solve
(:func:`free_mask`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from torchcell.forces import (
    Linearization,
    ModelConfig,
    _scatter_links,
    indentation_force,
    internal_force,
    linearize,
)
from torchcell.mesh import Mesh
from torchcell.params import M_C, M

OK, NONFINITE, EXPLODED, COLLAPSED = 0, 1, 2, 3
STATUS_NAMES = {OK: "ok", NONFINITE: "non-finite", EXPLODED: "exploded", COLLAPSED: "collapsed"}
EXPLODE_FACTOR = 10.0  # a particle farther than this many radii from its start has exploded
# A cell whose enclosed volume fell below this fraction of V0 has collapsed: its membrane has
# folded flat or through itself (a non-physical state of the particle model, not an
# integrator error). A soft, compressible cell may legitimately lose much of its volume
# under a 450 µm indentation, so the bar is low.
COLLAPSE_FRACTION = 0.1


@dataclass(frozen=True)
class State:
    """One instant of a batch: ``x, v [B, P, 3]``, time ``t`` (s), ``status [B]`` (int).

    ``warm`` carries what a step function keeps for the next step: the full model's last CG
    solutions ``[B, 2, P, 3]`` (warm start), the axisymmetric model's BDF2 history.
    ``internal`` the model's internal variables, if it has any: the axisymmetric model's
    relaxation arms' dashpot extensions ``[B, 2R+1]`` (µm; ``None`` is all zero, the rest
    state; see :func:`torchcell.axisym.arms`).
    """

    x: torch.Tensor
    v: torch.Tensor
    t: float
    status: torch.Tensor
    warm: object = None
    internal: torch.Tensor | None = None


def take(state: State, rows: torch.Tensor) -> State:
    """The individuals ``rows`` of ``state`` (every per-individual tensor indexed, the
    step functions' ``warm`` history included, whether one tensor or a tuple of them)."""

    def pick(value):
        if isinstance(value, torch.Tensor):
            return value[rows]
        if isinstance(value, tuple):
            return tuple(pick(v) for v in value)
        return value  # None

    return replace(
        state,
        x=state.x[rows],
        v=state.v[rows],
        status=state.status[rows],
        warm=pick(state.warm),
        internal=pick(state.internal),
    )


def initial_state(mesh: Mesh, speed: torch.Tensor) -> State:
    """Every particle at rest on the sphere except the top pole, moving at ``−speed ẑ``.

    ``speed [B]`` (µm/s) sets the batch size.
    """
    batch = speed.shape[0]
    x = mesh.x0.expand(batch, -1, -1).clone()
    v = torch.zeros_like(x)
    x, v = enforce_boundary(x, v, 0.0, speed, mesh, ModelConfig(floor=False))
    status = torch.zeros(batch, dtype=torch.long, device=x.device)
    return State(x=x, v=v, t=0.0, status=status)


def free_mask(mesh: Mesh, like: torch.Tensor) -> torch.Tensor:
    """``[P, 1]``: 1 for particles the dynamics move, 0 for the driven top and fixed bottom."""
    mask = torch.ones(mesh.n_particles, 1, dtype=like.dtype, device=like.device)
    mask[mesh.top] = 0.0
    mask[mesh.bottom] = 0.0
    return mask


def enforce_boundary(
    x: torch.Tensor,
    v: torch.Tensor,
    t: float,
    speed: torch.Tensor,
    mesh: Mesh,
    config: ModelConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The one place the boundary conditions act (spec 3.25–3.30, constraint 5).

    - top pole: ``x = (0, 0, R − speed·t)``, ``v = (0, 0, −speed)`` (driven by the pipette);
    - bottom pole: fixed at ``(0, 0, −R)``, at rest;
    - floor (``config.floor``): a particle below ``z = −R`` is put back on it and loses its
      downward velocity (an inelastic contact with the dish / holder plane). The
      semi-implicit steps already hold or land contacts inside their solve, so for them this
      is a safety net; RK4 relies on it (with its small steps the projection is harmless).
    """
    x, v = x.clone(), v.clone()
    x[:, mesh.top] = mesh.x0[mesh.top]
    x[:, mesh.top, 2] = mesh.x0[mesh.top, 2] - speed * t
    v[:, mesh.top] = 0.0
    v[:, mesh.top, 2] = -speed
    x[:, mesh.bottom] = mesh.x0[mesh.bottom]
    v[:, mesh.bottom] = 0.0
    if config.floor:
        below = x[..., 2] < -mesh.radius
        x[..., 2] = torch.where(below, torch.full_like(x[..., 2], -mesh.radius), x[..., 2])
        v[..., 2] = torch.where(below, v[..., 2].clamp_min(0.0), v[..., 2])
    return x, v


def floor_contact(x: torch.Tensor, force: torch.Tensor, mesh: Mesh, config: ModelConfig):
    """``[B, P]``: particles resting on the floor and pushed into it (held there this step).

    A particle on the floor (``z ≤ −R`` up to 1e-6 R) whose net force points down is in
    contact: its vertical velocity and acceleration are held at zero. One pulled up lifts off.
    """
    if not config.floor:
        return torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)
    on_floor = x[..., 2] <= -mesh.radius * (1.0 - 1e-6)
    return on_floor & (force[..., 2] <= 0)


def dof_mask(x: torch.Tensor, force: torch.Tensor, mesh: Mesh, config: ModelConfig):
    """``[B, P, 3]``: 1 for the degrees of freedom the dynamics move this step.

    Excludes the driven top and fixed bottom poles (:func:`free_mask`) and the vertical
    direction of particles in floor contact (:func:`floor_contact`).
    """
    mask = free_mask(mesh, x).expand(x.shape[0], -1, 3).clone()
    mask[..., 2] = mask[..., 2] * (~floor_contact(x, force, mesh, config)).to(x.dtype)
    return mask


def particle_mass(params: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    """``[B, P, 1]``: ``m`` on membrane particles, ``m_c`` on the centre (kg = µN·s²/µm)."""
    mass = params[:, M, None].expand(-1, mesh.n_particles).clone()
    mass[:, mesh.centre_index] = params[:, M_C]
    return mass[..., None]


def _acceleration(x, v, params, mesh, config, mass):
    force = internal_force(x, v, params, mesh, config)
    return force, force / mass * dof_mask(x, force, mesh, config)


def rk4_step(state: State, params, speed, mesh: Mesh, config: ModelConfig, h: float):
    """Classic fourth-order Runge–Kutta on ``(x, v)``; constrained particles do not accelerate."""
    mass = particle_mass(params, mesh)
    x, v = state.x, state.v
    force, a1 = _acceleration(x, v, params, mesh, config, mass)
    _, a2 = _acceleration(x + 0.5 * h * v, v + 0.5 * h * a1, params, mesh, config, mass)
    v2 = v + 0.5 * h * a1
    _, a3 = _acceleration(x + 0.5 * h * v2, v + 0.5 * h * a2, params, mesh, config, mass)
    v3 = v + 0.5 * h * a2
    _, a4 = _acceleration(x + h * v3, v + h * a3, params, mesh, config, mass)
    v4 = v + h * a3
    x_new = x + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4)
    v_new = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
    x_new, v_new = enforce_boundary(x_new, v_new, state.t + h, speed, mesh, config)
    return replace(state, x=x_new, v=v_new, t=state.t + h), indentation_force(force, mesh)


rk4_step.order = 4


def _link_coefficients(lin: Linearization, h: float, with_damping: bool = True):
    """Per-link ``(c_I, c_uu) [B, E]`` of ``h²K + hD`` restricted to the links."""
    c_iso = h * h * lin.k * lin.c
    c_axial = h * h * lin.k * (1.0 - lin.c)
    if with_damping:
        c_axial = c_axial + h * lin.b
    return c_iso, c_axial


def _link_apply(w: torch.Tensor, lin: Linearization, c_iso, c_axial, mesh: Mesh) -> torch.Tensor:
    """``Σ_links`` of ``−(c_I I + c_uu u uᵀ)(w_j − w_i)`` on i (and the opposite on j).

    ``w [B, K, P, 3]`` holds K right-hand sides; coefficients ``[B, E]``.
    """
    dw = w[:, :, mesh.links[:, 1]] - w[:, :, mesh.links[:, 0]]
    u = lin.u[:, None]
    along = (u * dw).sum(-1, keepdim=True)
    t = c_iso[:, None, :, None] * dw + c_axial[:, None, :, None] * along * u
    return -_scatter_links(t, mesh)


def _jacobi_diagonal(lin: Linearization, h: float, mass, mesh: Mesh) -> torch.Tensor:
    """``diag(M − hD − h²K)`` without the pressure term, ``[B, P, 3]``."""
    c_iso, c_axial = _link_coefficients(lin, h)
    per_link = c_iso[..., None] + c_axial[..., None] * lin.u**2
    diag = torch.zeros(mass.shape[0], mesh.n_particles, 3, dtype=mass.dtype, device=mass.device)
    diag.index_add_(1, mesh.links[:, 0], per_link)
    diag.index_add_(1, mesh.links[:, 1], per_link)
    damping = h * lin.b1[:, None, None].expand(-1, mesh.n_particles, 1).clone()
    damping[:, mesh.centre_index] = 0.0
    return diag + mass + damping


def conjugate_gradient(apply, b, x0, inv_diag, active, tol, max_iter):
    """Batched preconditioned CG for ``A y = b`` with ``A`` symmetric positive definite.

    ``b, x0 [B, K, P, 3]``; ``inv_diag [B, 1, P, 3]`` (0 on constrained dofs); ``active [B]``
    selects the individuals to solve (the others keep ``x0``). Each of the B·K systems stops
    when its residual norm falls below ``tol`` times its right-hand side's. Returns
    ``(y, iterations)``.
    """
    keep = active[:, None].to(b.dtype)

    def dot(a, c):
        return (a * c).sum((-1, -2))

    y = x0 * (inv_diag != 0)
    r = (b - apply(y)) * (inv_diag != 0)
    z = r * inv_diag
    p = z
    rz = dot(r, z)
    limit = (tol**2) * dot(b, b * (inv_diag != 0))
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        running = (dot(r, r) > limit) & (keep > 0)
        if not bool(running.any()):
            iterations -= 1
            break
        ap = apply(p) * (inv_diag != 0)
        pap = dot(p, ap)
        alpha = torch.where(running & (pap > 0), rz / pap.clamp_min(1e-300), torch.zeros_like(rz))
        y = y + alpha[..., None, None] * p
        r = r - alpha[..., None, None] * ap
        z = r * inv_diag
        rz_new = dot(r, z)
        beta = torch.where(running, rz_new / rz.clamp_min(1e-300), torch.zeros_like(rz))
        p = z + beta[..., None, None] * p
        rz = rz_new
    return y, iterations


def semi_implicit_step(
    state: State,
    params,
    speed,
    mesh: Mesh,
    config: ModelConfig,
    h: float,
    tol: float = 1e-5,
    max_iter: int = 200,
):
    """One linearised backward-Euler step (order 1); see the module docstring.

    Floor contact is an active set of velocity constraints inside the solve, as in
    :func:`torchcell.axisym.semi_implicit_step`: a particle resting on the floor and pushed
    into it ends the step at rest vertically, and one that would cross the floor is
    re-solved to land on it exactly.
    """
    x, v = state.x, state.v
    mass = particle_mass(params, mesh)
    force = internal_force(x, v, params, mesh, config)
    mask = dof_mask(x, force, mesh, config)
    lin = linearize(x, params, mesh, config)

    # h K v: springs (no damping in K) and the pressure's rank-one part.
    c_iso, c_axial = _link_coefficients(lin, h, with_damping=False)
    h2_kv = -_link_apply(v[:, None], lin, c_iso, c_axial, mesh)[:, 0]
    s = lin.pressure_stiffness
    hs = (h * h) * s
    gv = (lin.g * v).sum((-1, -2))
    h2_kv = h2_kv - (hs * gv)[:, None, None] * lin.g
    rhs = h * force + h2_kv

    c_iso, c_axial = _link_coefficients(lin, h)
    on_membrane = (torch.arange(mesh.n_particles, device=x.device) != mesh.centre_index).to(x.dtype)
    damping = h * lin.b1[:, None, None, None] * on_membrane[None, None, :, None]

    def apply(w):  # (M − hD − h²K) w without the pressure term, w [B, K, P, 3]
        return (mass[:, None] + damping) * w + _link_apply(w, lin, c_iso, c_axial, mesh)

    diagonal = _jacobi_diagonal(lin, h, mass, mesh)
    held = -v * (1.0 - mask)  # held coordinates end the step at rest ...
    held[:, mesh.top] = 0.0  # ... but the poles keep their prescribed motion
    held[:, mesh.bottom] = 0.0
    sol = state.warm
    for _ in range(mesh.n_rings + 1):  # at most one new landing per ring
        dv_held = held * (1.0 - mask)
        coupling = (
            apply(dv_held[:, None])[:, 0]
            + (hs * (lin.g * dv_held).sum((-1, -2)))[:, None, None] * lin.g
        )
        g = lin.g * mask
        b = torch.stack([(rhs - coupling) * mask, g], 1)
        warm = sol if sol is not None else torch.zeros_like(b)
        inv_diag = (mask / diagonal)[:, None]
        sol, _ = conjugate_gradient(apply, b, warm, inv_diag, state.status == OK, tol, max_iter)
        y, zg = sol[:, 0], sol[:, 1]
        factor = hs * (g * y).sum((-1, -2)) / (1.0 + hs * (g * zg).sum((-1, -2)))
        dv = (y - factor[:, None, None] * zg) * mask + dv_held
        if not config.floor:
            break
        z_new = x[..., 2] + h * (v[..., 2] + dv[..., 2])
        lands = (z_new < -mesh.radius) & (mask[..., 2] > 0)
        if not bool(lands.any()):
            break
        mask[..., 2] = mask[..., 2] * (~lands).to(x.dtype)
        landing = (-mesh.radius - x[..., 2]) / h - v[..., 2]
        held[..., 2] = torch.where(lands, landing, held[..., 2])

    v_new = v + dv
    x_new = x + h * v_new
    x_new, v_new = enforce_boundary(x_new, v_new, state.t + h, speed, mesh, config)
    new = replace(state, x=x_new, v=v_new, t=state.t + h, warm=sol)
    return new, indentation_force(force, mesh)


semi_implicit_step.order = 1

METHODS = {"rk4": rk4_step, "semi_implicit": semi_implicit_step}


def guard(
    old: State,
    new: State,
    x0: torch.Tensor,
    radius: float,
    collapsed: torch.Tensor | None = None,
) -> State:
    """Mark individuals that went non-finite, exploded or collapsed; freeze them at ``old``.

    ``x0`` is the rest state (any shape after the batch dimension, e.g. ``[P, 3]``); an
    individual has exploded when a coordinate moved more than ``EXPLODE_FACTOR`` radii.
    ``collapsed [B]`` (bool, optional) flags new states the model itself judges invalid
    (see :data:`COLLAPSE_FRACTION`). A frozen individual keeps its last good state and its
    status stays non-zero; the rest of the batch is untouched.
    """
    flat_x, flat_v = new.x.flatten(1), new.v.flatten(1)
    finite = torch.isfinite(flat_x).all(1) & torch.isfinite(flat_v).all(1)
    far = (flat_x - x0.flatten()).abs().amax(1) > EXPLODE_FACTOR * radius
    status = old.status.clone()
    status = torch.where((status == OK) & ~finite, torch.full_like(status, NONFINITE), status)
    status = torch.where((status == OK) & far, torch.full_like(status, EXPLODED), status)
    if collapsed is not None:
        status = torch.where((status == OK) & collapsed, torch.full_like(status, COLLAPSED), status)
    bad = (status != OK).reshape(-1, *([1] * (new.x.ndim - 1)))
    warm = new.warm
    if isinstance(warm, torch.Tensor):
        warm = torch.where(bad[:, None], torch.zeros_like(warm), warm)
    internal = new.internal
    if internal is not None:
        kept = torch.zeros_like(internal) if old.internal is None else old.internal
        internal = torch.where(bad.reshape(-1, 1), kept, internal)
    return State(
        x=torch.where(bad, old.x, new.x),
        v=torch.where(bad, old.v, new.v),
        t=new.t,
        status=status,
        warm=warm,
        internal=internal,
    )
