"""Simulate the indentation of a batch of embryos and read the force off the top pole.

``simulate(params [B, 7], speed [B], deformation [S] or [B, S], mesh)`` returns the
indentation force at the requested deformations, ``[B, S]`` in µN (``mN = µN / 1000``).
Every individual has its own parameters and its own pipette speed; they share the mesh and
the time step. The deformation at the indentation point is ``d = speed · t``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torchcell import axisym, integrate
from torchcell.forces import ModelConfig, indentation_force, internal_force, rest_volume, volume
from torchcell.integrate import COLLAPSE_FRACTION, OK, guard
from torchcell.mesh import Mesh
from torchcell.params import check_params, extend, is_baseline

DEFAULT_DT = 2.5e-3  # s: 1,800 steps for the 4.5 s of a 450 µm curve at 100 µm/s
MODELS = ("axisymmetric", "full")
METHODS = {"axisymmetric": tuple(axisym.METHODS), "full": tuple(integrate.METHODS)}
DEFAULT_METHOD = {"axisymmetric": "bdf2", "full": "semi_implicit"}


@dataclass(frozen=True)
class SimResult:
    """``force [B, S]`` (µN) at the requested deformations (NaN after an individual failed:
    the samples reached before its last good state stand),
    ``status [B]`` (0 ok; see :data:`torchcell.integrate.STATUS_NAMES`; as of each
    individual's own last sample, where it stops being stepped), ``steps`` taken,
    ``dt`` (s), and, if asked, ``positions [B, T, P, 3]`` (µm) at ``position_times [T]`` (s).
    """

    force: torch.Tensor
    status: torch.Tensor
    steps: int
    dt: float
    positions: torch.Tensor | None = None
    position_times: torch.Tensor | None = None


def _as_batch(value, batch: int, name: str, like: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if t.ndim == 0:
        t = t.expand(batch)
    if t.shape != (batch,):
        raise ValueError(f"simulate: {name} must be a scalar or [{batch}]; got {tuple(t.shape)}")
    return t


def simulate(
    params: torch.Tensor,
    speed,
    deformation,
    mesh: Mesh,
    config: ModelConfig = ModelConfig(),
    method: str | None = None,
    dt: float = DEFAULT_DT,
    model: str = "axisymmetric",
    position_times: Sequence[float] | None = None,
    **step_options,
) -> SimResult:
    """Drive the top pole of every individual down to its largest requested deformation.

    ``params [B, 7]`` (genes of :mod:`torchcell.params`; ``[B, 13]`` with its mechanical
    extensions, axisymmetric model only), ``speed`` scalar or ``[B]`` (µm/s),
    ``deformation [S]`` or ``[B, S]`` (µm, ≥ 0), ``method`` the step (:data:`METHODS`; by
    default :data:`DEFAULT_METHOD`: linearly implicit BDF2, order 2, for the axisymmetric
    model, linearised backward Euler for the full one), ``dt`` the time step (s). ``model``
    picks the state the same particle system is stepped in: ``"axisymmetric"`` (default; exact for this centred load,
    see :mod:`torchcell.axisym`) or ``"full"`` (every particle in 3-D). ``step_options`` go
    to the step function (e.g. ``tol``, ``max_iter`` of the full model's CG solver, or the
    axisymmetric step's ``backend``). The force at each requested deformation is interpolated
    linearly in time between steps. On the axisymmetric model's compiled CPU step
    (:mod:`torchcell.axisym_kernel`) the state is carried in float64 whatever the mesh's
    dtype, which then sets only the outputs' dtype.
    """
    check_params(params)
    if model not in MODELS:
        raise ValueError(f"simulate: model must be one of {MODELS}; got {model!r}")
    if model == "full" and not is_baseline(params):
        raise ValueError(
            "simulate: the mechanical extensions (params columns 7-12: beta, p0, c_h, k_r, r_tip) "
            "are implemented in the axisymmetric model only; model='full' needs them at 0"
        )
    method = DEFAULT_METHOD[model] if method is None else method
    if method not in METHODS[model]:
        raise ValueError(
            f"simulate: method for the {model} model must be one of {METHODS[model]}; "
            f"got {method!r}"
        )
    if not dt > 0:
        raise ValueError(f"simulate: dt must be > 0 s; got {dt}")
    backend = "torch" if method == "rk4" else step_options.get("backend", "auto")
    out_dtype = mesh.x0.dtype
    if model == "axisymmetric" and axisym.use_kernel(backend, params, mesh.x0):
        # The compiled step computes in float64 whatever the dtype, so the state is carried in
        # float64 too: a float32 state's rounding (~3e-5 µm at R = 350 µm) moves the volume,
        # and at stiff κ the pressure, by up to tens of % of the peak force. The dtype then
        # sets only the outputs' precision.
        mesh = mesh.to(dtype=torch.float64)
        params = extend(params)  # the compiled step reads 13 columns: pad once, not per step
    params = params.to(device=mesh.x0.device, dtype=mesh.x0.dtype)
    batch = params.shape[0]
    speed = _as_batch(speed, batch, "speed", mesh.x0)
    if not bool((speed > 0).all()):
        raise ValueError(f"simulate: speed must be > 0 µm/s; got {speed.tolist()}")
    d = torch.as_tensor(deformation, dtype=mesh.x0.dtype, device=mesh.x0.device)
    d = d.expand(batch, -1) if d.ndim == 1 else d
    if d.ndim != 2 or d.shape[0] != batch:
        raise ValueError(f"simulate: deformation must be [S] or [{batch}, S]; got {tuple(d.shape)}")
    if not bool(torch.isfinite(d).all()) or bool((d < 0).any()):
        raise ValueError("simulate: deformation must be finite and >= 0 µm")

    sample_t = d / speed[:, None]
    duration = float(sample_t.max())
    steps = max(1, math.ceil(duration / dt - 1e-9))
    if model == "full":
        space, rest = mesh, mesh.x0
        state = integrate.initial_state(mesh, speed)
        step_fn = integrate.METHODS[method]

        def top_force(st, p, _):
            return indentation_force(internal_force(st.x, st.v, p, mesh, config), mesh)

        def positions(st):
            return st.x

        def collapsed(st):
            v = volume(st.x.double(), mesh.to(dtype=torch.float64), config)
            return v < COLLAPSE_FRACTION * rest_volume(mesh, config)
    else:
        space = axisym.axisym_geometry(mesh, config)
        rest = axisym.rest_state(space, 1)[0]
        state = axisym.initial_state(space, speed)
        step_fn = axisym.METHODS[method]

        def top_force(st, p, s):  # from the same implementation as the steps' forces
            return axisym.top_force(st, p, s, space, config, backend)

        def positions(st):
            return axisym.expand(st.x, mesh)

        def collapsed(st):
            return axisym.collapsed(st.x, space)

    record = sorted(position_times) if position_times is not None else []
    record_steps: dict[int, list[int]] = {}
    for i, t in enumerate(record):
        record_steps.setdefault(min(steps, round(t / dt)), []).append(i)
    frames: list[torch.Tensor | None] = [None] * len(record)

    # The individuals still stepped: an individual leaves the batch once its own last sample
    # is reached or it failed (frozen, its later samples NaN), so a batch of short and long
    # curves costs the steps each needs. (Rows are independent: the same numbers either way.)
    # With positions asked, every individual is stepped to the end.
    own_steps = torch.ceil(sample_t.amax(1) / dt - 1e-9).clamp(min=1).long()
    if record:
        own_steps = torch.full_like(own_steps, steps)
    alive = torch.arange(batch, device=speed.device)
    status = state.status.clone()
    history = []  # the force at every step, [B] each; a departed individual's is its last
    failed_at = torch.full_like(speed, math.inf)  # time of the last good state (s)
    for n in range(steps + 1):
        for i in record_steps.get(n, []):
            frames[i] = positions(state)
        if n == steps:
            history.append(_scatter(history, alive, top_force(state, params[alive], speed[alive])))
            break
        new, f = step_fn(state, params[alive], speed[alive], space, config, dt, **step_options)
        history.append(_scatter(history, alive, f))
        state = guard(state, new, rest, mesh.radius, collapsed(new))
        newly = (state.status != OK) & torch.isinf(failed_at[alive])
        failed_at[alive[newly]] = n * dt
        status[alive] = state.status
        leave = own_steps[alive] <= n
        if not record:
            leave |= state.status != OK
        if bool(leave.any()):
            kept = (~leave).nonzero()[:, 0]
            state, alive = integrate.take(state, kept), alive[kept]
            if len(alive) == 0:  # every force needed is in the history
                break
    if len(history) == 1:  # every individual failed in the first step
        history.append(history[0])
    force_t = torch.stack(history, 1)  # [B, ≤ steps + 1], at t = n dt
    force = _interpolate_in_time(force_t, sample_t, dt)
    # Samples up to the last good state stand; later ones are NaN.
    valid = sample_t <= failed_at[:, None] * (1 + 1e-9)
    force = torch.where(valid, force, torch.full_like(force, math.nan))
    return SimResult(
        force=force.to(out_dtype),
        status=status,
        steps=steps,
        dt=dt,
        positions=torch.stack(frames, 1).to(out_dtype) if record else None,
        position_times=torch.tensor(record) if record else None,
    )


def _scatter(history: list, rows: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """This step's force ``[B]``: ``values`` at the individuals ``rows`` still stepped, the
    last step's elsewhere (an individual that left keeps its last force, so that reading it
    at its last sample, with zero weight on the next step, gives that sample exactly)."""
    if not history:
        return values
    out = history[-1].clone()
    out[rows] = values
    return out


def _interpolate_in_time(series: torch.Tensor, t: torch.Tensor, dt: float) -> torch.Tensor:
    """Linear interpolation of ``series [B, T]`` sampled at ``n dt`` to times ``t [B, S]``."""
    pos = (t / dt).clamp(0, series.shape[1] - 1)
    lo = pos.floor().long().clamp(max=series.shape[1] - 2)
    w = pos - lo
    a = torch.gather(series, 1, lo)
    b = torch.gather(series, 1, lo + 1)
    return a + w * (b - a)
