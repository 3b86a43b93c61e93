"""The axisymmetric linearly implicit step compiled as one loop over the batch: the CPU path.

:func:`torchcell.axisym.semi_implicit_step` and :func:`~torchcell.axisym.bdf2_step` written
in eager PyTorch cost some 250 small tensor operations per step; at the GA's batch sizes
(13–26 numbers per individual) the time goes to dispatching them, not to arithmetic. Here
the same step — forces, exact Jacobians, the step matrix, the solve with held coordinates,
the re-solve of floor landings, the boundary conditions — is one numba-compiled function
per individual, run over the batch in parallel. It is the same integrator, not a second
model: each formula below is the one of :mod:`torchcell.axisym` (named in the comments),
and ``tests/test_axisym_kernel.py`` holds the two to each other step by step, in every
model switch, with floor landings.

Differences from the eager step, all deliberate:
- every number is computed in float64 whatever the state's dtype (the state is stored back
  in its own dtype; :func:`torchcell.simulate.simulate` carries it in float64 on this path);
- the solve uses the matrix's structure (:func:`_solve_with_held`: banded local terms, the
  centre's border, the pressure's rank-one term) instead of a dense LU; a singular or
  non-finite system gives non-finite velocities, which :func:`torchcell.integrate.guard`
  marks, instead of an exception for the whole batch.

It runs on CPU tensors only and does not record autograd; :func:`usable` says whether it can
take given tensors, and :func:`torchcell.axisym.use_kernel` decides (the steps' ``backend``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from torchcell.params import extend

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps torch usable alone
    numba = None


def available() -> bool:
    """Whether numba is importable (it is a dependency of torchcell)."""
    return numba is not None


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the compiled step can take these tensors: CPU, no gradient wanted, numba."""
    return available() and all(t.device.type == "cpu" and not t.requires_grad for t in tensors)


# error_model="numpy": a division by zero gives inf or NaN, which the guard marks in that
# individual, where Python's model raises ZeroDivisionError for the whole batch.
JIT_OPTIONS = {"cache": True, "error_model": "numpy"}


def _jit(fn):
    return numba.njit(**JIT_OPTIONS)(fn) if numba is not None else fn


def _prange(n):  # pragma: no cover - replaced by numba.prange inside the compiled loop
    return range(n)


# Layout of ``q`` (as in torchcell.axisym): ρ_1…ρ_R, z_1…z_R, z_centre, z_top. Levels are
# the top pole (0), rings 1…R, the bottom pole (R+1).


@_jit
def _rho_dof(level, r):
    return level - 1 if 1 <= level <= r else -1


@_jit
def _z_dof(level, r):
    if level == 0:
        return 2 * r + 1
    return r + level - 1 if level <= r else -1


@_jit
def _levels(q, r, radius, rho, z):
    """:func:`torchcell.axisym.levels`: radii and heights of the R + 2 levels."""
    rho[0] = 0.0
    z[0] = q[2 * r + 1]
    for j in range(r):
        rho[j + 1] = q[j]
        z[j + 1] = q[r + j]
    rho[r + 1] = 0.0
    z[r + 1] = -radius


@_jit
def _volume(rho, z, shape):
    """:func:`torchcell.axisym.volume`: the stack of ring-polygon frusta."""
    v = 0.0
    for i in range(rho.shape[0] - 1):
        a, b = rho[i], rho[i + 1]
        v += shape / 3.0 * (z[i] - z[i + 1]) * (a * a + a * b + b * b)
    return v


@_jit
def _pressure_vectors(rho, z, r, n, shape, area, gradient, g, dv):
    """``g`` (:func:`torchcell.axisym._pressure_direction`, laid out as ``q``) and ``∂V/∂q``
    (:func:`torchcell.axisym._volume_gradient`), both ``[D]``."""
    s = shape / 3.0
    g[:] = 0.0
    dv[:] = 0.0
    for j in range(r):  # ring j is level j + 1, between bands j (above) and j + 1 (below)
        a_up, b_up = rho[j], rho[j + 1]
        a_lo, b_lo = rho[j + 1], rho[j + 2]
        quad_up = a_up * a_up + a_up * b_up + b_up * b_up
        quad_lo = a_lo * a_lo + a_lo * b_lo + b_lo * b_lo
        dv[j] = s * (
            (z[j + 1] - z[j + 2]) * (2 * a_lo + b_lo) + (z[j] - z[j + 1]) * (2 * b_up + a_up)
        )
        dv[r + j] = s * (quad_lo - quad_up)
    quad_top = rho[0] * rho[0] + rho[0] * rho[1] + rho[1] * rho[1]
    dv[2 * r + 1] = s * quad_top
    if gradient:
        for j in range(r):
            g[j] = dv[j] / n
            g[r + j] = dv[r + j] / n
        g[2 * r + 1] = dv[2 * r + 1]
        return
    # The thesis's ΔP · A · n_p with the four-neighbour normal.
    centroid = z[0] + z[r + 1]
    for j in range(r):
        centroid += n * z[j + 1]
    centroid /= r * n + 2
    for j in range(r):
        nr = z[j] - z[j + 2]
        nz = -(rho[j] - rho[j + 2])
        norm = max(math.hypot(nr, nz), 1e-30)
        nr, nz = nr / norm, nz / norm
        outward = np.sign(nr * rho[j + 1] + nz * (z[j + 1] - centroid))
        if outward == 0:
            outward = 1.0
        g[j] = area * nr * outward
        g[r + j] = area * nz * outward
    g[2 * r + 1] = area * np.sign(z[0] - centroid)


@_jit
def _link_tension(length, rest, k, beta, pre, k_arm, arm_rest):
    """:func:`torchcell.axisym._link_tension`: ``k (l − L)(1 + β ε²) + T_pre + k_a (l − L_a)``."""
    stretch = length - rest
    tension = k * stretch * (1.0 + beta * (stretch / rest) ** 2) + pre
    return tension + k_arm * (length - arm_rest) if k_arm != 0.0 else tension


@_jit
def _link_stiffness(length, rest, k, beta, k_arm):
    """:func:`torchcell.axisym._link_stiffness`: ``k (1 + 3 β ε²) + k_a``."""
    return k * (1.0 + 3.0 * beta * ((length - rest) / rest) ** 2) + k_arm


@_jit
def _inside_pipette(rho, z, z_top, wall, touching, radius):
    """:func:`torchcell.axisym.inside_pipette` for one ring at ``(rho, z)``."""
    within = rho <= wall + 1e-6 * radius if touching else rho < wall
    return within and z > z_top and wall > 0.0


@_jit
def _membrane_lengths(q, r, radius, half, rho, z, out):
    """:func:`torchcell.axisym.membrane_lengths` into ``out [2R+1]`` (``rho``, ``z``: level
    buffers ``[R+2]``)."""
    _levels(q, r, radius, rho, z)
    for i in range(r + 1):
        out[i] = math.hypot(rho[i + 1] - rho[i], z[i + 1] - z[i])
    for j in range(r):
        out[r + 1 + j] = 2.0 * half * q[j]


@_jit
def _force(q, qd, params, model, with_velocity, f, k_arm, arm_rest):
    """:func:`torchcell.axisym.generalized_force` into ``f [D]`` (the velocities taken as
    zero unless ``with_velocity``); ``params [13]`` (:func:`torchcell.params.extend`),
    ``model`` from :func:`_model`; the relaxation arms (:func:`torchcell.axisym.arms`) as
    springs of stiffness ``k_arm`` and rest lengths ``arm_rest [2R+1]``."""
    r, n, radius, meridian_rest, hoop_rest, half, shape, area, v0, centre, gradient = model[:11]
    pre_meridian, pre_hoop = model[11:]
    m_levels = r + 2
    k1, k2, b1, b2, kappa = params[2], params[3], params[4], params[5], params[6]
    beta, p0 = params[7], params[8]
    rho = np.empty(m_levels)
    z = np.empty(m_levels)
    rho_d = np.zeros(m_levels)
    z_d = np.zeros(m_levels)
    _levels(q, r, radius, rho, z)
    if with_velocity:
        _levels(qd, r, radius, rho_d, z_d)
        z_d[r + 1] = 0.0  # the fixed bottom pole
        rho_d[r + 1] = 0.0
    zc = q[2 * r]
    zc_d = qd[2 * r] if with_velocity else 0.0
    f[:] = 0.0
    top = 2 * r + 1
    # Meridian springs: band i between levels i and i + 1.
    for i in range(r + 1):
        d_rho, d_z = rho[i + 1] - rho[i], z[i + 1] - z[i]
        length = math.hypot(d_rho, d_z)
        pre = p0 * pre_meridian[i]
        tension = _link_tension(length, meridian_rest[i], k1, beta, pre, k_arm, arm_rest[i])
        tension /= length
        if i >= 1:  # on ring i (level i): the band below pulls it down the meridian
            f[i - 1] += tension * d_rho
            f[r + i - 1] += tension * d_z
        else:
            f[top] += n * tension * d_z
        if i + 1 <= r:  # on ring i + 1: the band above
            f[i] -= tension * d_rho
            f[r + i] -= tension * d_z
    for j in range(r):
        # Hoop springs, and membrane damping.
        pre = p0 * pre_hoop[j]
        hoop = _link_tension(
            2.0 * half * q[j], hoop_rest[j], k1, beta, pre, k_arm, arm_rest[r + 1 + j]
        )
        f[j] -= 2.0 * half * hoop
        if with_velocity:
            f[j] -= b1 * qd[j]
            f[r + j] -= b1 * qd[r + j]
    if with_velocity:
        f[top] -= b1 * qd[top]
    if centre:  # centre springs and Kelvin–Voigt dashpots from every level
        total = 0.0
        for lev in range(m_levels):
            c_rho, c_z = -rho[lev], zc - z[lev]
            c_len = math.hypot(c_rho, c_z)
            u_rho, u_z = c_rho / c_len, c_z / c_len
            rel = u_rho * (-rho_d[lev]) + u_z * (zc_d - z_d[lev])
            mag = k2 * (c_len - radius) + b2 * rel
            if lev == 0:
                f[top] += mag * u_z
                total += mag * u_z
            elif lev <= r:
                f[lev - 1] += mag * u_rho
                f[r + lev - 1] += mag * u_z
                total += n * mag * u_z
            else:
                total += mag * u_z
        f[2 * r] = -total
    # Hydraulic pressure, V − V0 in float64.
    g = np.empty(2 * r + 2)
    dv = np.empty(2 * r + 2)
    _pressure_vectors(rho, z, r, n, shape, area, gradient, g, dv)
    dp = p0 - (_volume(rho, z, shape) - v0) / (kappa * v0)
    for i in range(2 * r):
        f[i] += dp * g[i]
    f[top] += dp * g[top]


@_jit
def _add_pair(mat, r, lev_a, lev_b, mult_a, mult_b, s, scale):
    """:func:`torchcell.axisym._add_pair` for one link between levels ``lev_a`` and
    ``lev_b`` (``lev_b`` = -1: the centre particle, whose only coordinate is ``z_c``), its
    entries times ``scale``."""
    dof_a = (_rho_dof(lev_a, r), _z_dof(lev_a, r))
    if lev_b >= 0:
        dof_b = (_rho_dof(lev_b, r), _z_dof(lev_b, r))
    else:
        dof_b = (-1, 2 * r)
    for i in range(2):
        for j in range(2):
            v = s[i, j] * scale
            ra, rb, ca, cb = dof_a[i], dof_b[i], dof_a[j], dof_b[j]
            if ra >= 0 and ca >= 0:
                mat[ra, ca] -= v * mult_a
            if ra >= 0 and cb >= 0:
                mat[ra, cb] += v * mult_a
            if rb >= 0 and ca >= 0:
                mat[rb, ca] += v * mult_b
            if rb >= 0 and cb >= 0:
                mat[rb, cb] -= v * mult_b


@_jit
def _spring_block(d_rho, d_z, k, rest, beta, pre, k_arm, arm_rest, s):
    """:func:`torchcell.axisym._spring_block` into ``s [2, 2]`` (``beta``, the pretension
    ``pre`` and the arm ``k_arm`` 0: linear)."""
    length = math.hypot(d_rho, d_z)
    u = (d_rho / length, d_z / length)
    if beta == 0.0 and pre == 0.0 and k_arm == 0.0:
        along, across = k, k * (1.0 - rest / length)
    else:
        along = _link_stiffness(length, rest, k, beta, k_arm)
        across = _link_tension(length, rest, k, beta, pre, k_arm, arm_rest) / length
    for i in range(2):
        for j in range(2):
            uu = u[i] * u[j]
            s[i, j] = along * uu + across * ((1.0 if i == j else 0.0) - uu)


@_jit
def _step_matrix(q, qd, params, bh, model, k_arm, arm_rest, a, u, v):
    """:func:`torchcell.axisym.step_matrix` ``M − βh D − β²h² K`` as ``a + u vᵀ``: ``a [D, D]``
    the masses and the local terms of :func:`torchcell.axisym._jacobian_terms`, ``u, v [D]``
    the pressure's rank-one term ``−β²h² g ⊗ ∂ΔP/∂q``."""
    r, n, radius, meridian_rest, hoop_rest, half, shape, area, v0, centre, gradient = model[:11]
    pre_meridian = model[11]
    d_n = 2 * r + 2
    m_levels = r + 2
    k1, k2, b1, b2, kappa = params[2], params[3], params[4], params[5], params[6]
    beta, p0 = params[7], params[8]
    # Entries go straight into a: ∂F/∂q times −β²h², ∂F/∂q̇ times −βh.
    hq, hv = -bh * bh, -bh
    a[:, :] = 0.0
    s = np.empty((2, 2))
    rho = np.empty(m_levels)
    z = np.empty(m_levels)
    rho_d = np.empty(m_levels)
    z_d = np.empty(m_levels)
    _levels(q, r, radius, rho, z)
    _levels(qd, r, radius, rho_d, z_d)
    rho_d[r + 1] = 0.0
    z_d[r + 1] = 0.0
    mult = np.full(m_levels, float(n))
    mult[0] = 1.0
    mult[r + 1] = 1.0

    for i in range(r + 1):  # meridian springs
        d_rho, d_z = rho[i + 1] - rho[i], z[i + 1] - z[i]
        pre = p0 * pre_meridian[i]
        _spring_block(d_rho, d_z, k1, meridian_rest[i], beta, pre, k_arm, arm_rest[i], s)
        _add_pair(a, r, i, i + 1, n / mult[i], n / mult[i + 1], s, hq)
    for j in range(r):  # hoop springs; damping of rings and top pole
        hoop = _link_stiffness(2.0 * half * q[j], hoop_rest[j], k1, beta, k_arm)  # pre: constant
        a[j, j] += -4.0 * half * half * hoop * hq
        a[j, j] -= b1 * hv
        a[r + j, r + j] -= b1 * hv
    a[2 * r + 1, 2 * r + 1] -= b1 * hv

    proj = np.empty((2, 2))
    dg = np.empty((2, 2))
    if centre:
        zc, zc_d = q[2 * r], qd[2 * r]
        for lev in range(m_levels):
            d0, d1 = -rho[lev], zc - z[lev]
            length = math.hypot(d0, d1)
            e = (d0 / length, d1 / length)  # unit vector to the centre
            dv = (-rho_d[lev], zc_d - z_d[lev])
            along = e[0] * dv[0] + e[1] * dv[1]
            for i in range(2):
                for j in range(2):
                    proj[i, j] = ((1.0 if i == j else 0.0) - e[i] * e[j]) / length
            proj_dv = (
                proj[0, 0] * dv[0] + proj[0, 1] * dv[1],
                proj[1, 0] * dv[0] + proj[1, 1] * dv[1],
            )
            _spring_block(d0, d1, k2, radius, 0.0, 0.0, 0.0, 0.0, s)
            for i in range(2):
                for j in range(2):
                    s[i, j] += b2 * (e[i] * proj_dv[j] + along * proj[i, j])
            _add_pair(a, r, lev, -1, 1.0, mult[lev], s, hq)
            for i in range(2):
                for j in range(2):
                    s[i, j] = b2 * e[i] * e[j]
            _add_pair(a, r, lev, -1, 1.0, mult[lev], s, hv)

    g = np.empty(d_n)
    dvol = np.empty(d_n)
    _pressure_vectors(rho, z, r, n, shape, area, gradient, g, dvol)
    dp = p0 - (_volume(rho, z, shape) - v0) / (kappa * v0)
    if gradient:  # ΔP times the Hessian of each frustum, rows over their multiplicity
        cdp = shape / 3.0 * dp
        band = np.empty(4, dtype=np.int64)
        h = np.empty((4, 4))
        for i in range(r + 1):
            a_, b_ = rho[i], rho[i + 1]
            e1, e2, e3 = cdp * (z[i] - z[i + 1]), cdp * (2 * a_ + b_), cdp * (2 * b_ + a_)
            h[0, 0], h[0, 1], h[0, 2], h[0, 3] = 2 * e1, e2, e1, -e2
            h[1, 0], h[1, 1], h[1, 2], h[1, 3] = e2, 0.0, e3, 0.0
            h[2, 0], h[2, 1], h[2, 2], h[2, 3] = e1, e3, 2 * e1, -e3
            h[3, 0], h[3, 1], h[3, 2], h[3, 3] = -e2, 0.0, -e3, 0.0
            band[0], band[1] = _rho_dof(i, r), _z_dof(i, r)
            band[2], band[3] = _rho_dof(i + 1, r), _z_dof(i + 1, r)
            for row in range(4):
                scale = 1.0 / (mult[i] if row < 2 else mult[i + 1])
                for col in range(4):
                    if band[row] >= 0 and band[col] >= 0:
                        a[band[row], band[col]] += h[row, col] * scale * hq
    else:  # ΔP times the derivative of the thesis's normal in w = (z_up − z_down, ρ_down − ρ_up)
        for j in range(r):
            w0, w1 = z[j] - z[j + 2], rho[j + 2] - rho[j]
            norm = math.hypot(w0, w1)
            un = (g[j] / area, g[r + j] / area)
            sign = np.sign(un[0] * w0 + un[1] * w1)
            for i in range(2):
                for k in range(2):
                    dg[i, k] = dp * area * sign * ((1.0 if i == k else 0.0) - un[i] * un[k]) / norm
            rows = (j, r + j)
            z_above, z_below = _z_dof(j, r), _z_dof(j + 2, r)
            rho_above, rho_below = _rho_dof(j, r), _rho_dof(j + 2, r)
            for i in range(2):
                if z_above >= 0:
                    a[rows[i], z_above] += dg[i, 0] * hq
                if z_below >= 0:
                    a[rows[i], z_below] -= dg[i, 0] * hq
                if rho_above >= 0:
                    a[rows[i], rho_above] -= dg[i, 1] * hq
                if rho_below >= 0:
                    a[rows[i], rho_below] += dg[i, 1] * hq

    for i in range(d_n):  # the masses, and the rank-one factors (g_c = ∂V/∂z_c = 0)
        a[i, i] += params[1] if i == 2 * r else params[0]
        u[i] = hq * g[i]
        v[i] = -dvol[i] / (kappa * v0)


BAND = 3  # half-bandwidth of the local terms in the order of _banded_order


@_jit
def _banded_order(r):
    """The coordinates but ``z_c`` level by level: ``z_top, ρ_1, z_1, …, ρ_R, z_R``. Every local
    term couples a level with itself or its neighbours, so in this order the local part of the
    step matrix is banded (half-bandwidth :data:`BAND`), bordered by ``z_c``'s row and column."""
    order = np.empty(2 * r + 1, dtype=np.int64)
    order[0] = 2 * r + 1
    for j in range(r):
        order[2 * j + 1] = j
        order[2 * j + 2] = r + j
    return order


@_jit
def _solve_with_held(a, u, v, rhs, free, held, x):
    """:func:`torchcell.axisym._solve_with_held` for ``(a + u vᵀ) x = rhs``: a held coordinate's
    row becomes ``x_i = held_i``, and held coordinates come back exactly at their value.

    Solved by structure: a banded LU with partial pivoting of the local part, ``z_c``'s border
    by its Schur complement and the pressure's rank-one by Sherman–Morrison — about a fifth of
    the work of a dense 26 × 26 elimination. Should that give a non-finite answer (a singular
    local part while the whole system is not), the dense elimination decides.
    """
    d_n = a.shape[0]
    nb, zc = d_n - 1, d_n - 2
    order = _banded_order((d_n - 2) // 2)
    w = 2 * BAND  # the upper bandwidth after pivoting
    band = np.zeros((nb, nb))
    z = np.empty((nb, 3))  # right-hand sides: rhs, z_c's column, u
    row_c = np.empty(nb)  # z_c's row
    vb = np.empty(nb)
    for ii in range(nb):
        i = order[ii]
        row_c[ii] = a[zc, i]
        vb[ii] = v[i]
        if free[i] > 0:
            for jj in range(max(0, ii - BAND), min(nb, ii + BAND + 1)):
                band[ii, jj] = a[i, order[jj]]
            z[ii, 0], z[ii, 1], z[ii, 2] = rhs[i], a[i, zc], u[i]
        else:
            band[ii, ii] = 1.0
            z[ii, 0], z[ii, 1], z[ii, 2] = held[i], 0.0, 0.0
    for k in range(nb):
        last, right = min(nb - 1, k + BAND), min(nb - 1, k + w)
        p, best = k, abs(band[k, k])
        for i in range(k + 1, last + 1):
            if abs(band[i, k]) > best:
                p, best = i, abs(band[i, k])
        if p != k:
            for j in range(k, right + 1):
                band[k, j], band[p, j] = band[p, j], band[k, j]
            for m in range(3):
                z[k, m], z[p, m] = z[p, m], z[k, m]
        inverse = 1.0 / band[k, k]
        for i in range(k + 1, last + 1):
            factor = band[i, k] * inverse
            for j in range(k + 1, right + 1):
                band[i, j] -= factor * band[k, j]
            for m in range(3):
                z[i, m] -= factor * z[k, m]
    for i in range(nb - 1, -1, -1):
        for m in range(3):
            acc = z[i, m]
            for j in range(i + 1, min(nb, i + w + 1)):
                acc -= band[i, j] * z[j, m]
            z[i, m] = acc / band[i, i]
    # Sherman–Morrison for u vᵀ, then the Schur complement of z_c.
    sigma, v_b, v_c = 1.0, 0.0, 0.0
    for ii in range(nb):
        sigma += vb[ii] * z[ii, 2]
        v_b += vb[ii] * z[ii, 0]
        v_c += vb[ii] * z[ii, 1]
    num, den = rhs[zc], a[zc, zc]
    for ii in range(nb):
        z[ii, 0] -= z[ii, 2] * v_b / sigma
        z[ii, 1] -= z[ii, 2] * v_c / sigma
        num -= row_c[ii] * z[ii, 0]
        den -= row_c[ii] * z[ii, 1]
    x[zc] = num / den
    finite = np.isfinite(x[zc])
    for ii in range(nb):
        x[order[ii]] = z[ii, 0] - x[zc] * z[ii, 1]
        finite = finite and np.isfinite(x[order[ii]])
    if not finite:
        _solve_dense(a, u, v, rhs, free, held, x)
    for i in range(d_n):
        if free[i] <= 0:
            x[i] = held[i]


@_jit
def _solve_dense(a, u, v, rhs, free, held, x):
    """:func:`_solve_with_held` by Gaussian elimination with partial pivoting of the whole
    ``a + u vᵀ``."""
    d_n = a.shape[0]
    m = np.empty((d_n, d_n))
    b = np.empty(d_n)
    for i in range(d_n):
        mi, ai = m[i], a[i]
        if free[i] > 0:
            for j in range(d_n):
                mi[j] = ai[j] + u[i] * v[j]
            b[i] = rhs[i]
        else:
            for j in range(d_n):
                mi[j] = 0.0
            mi[i] = 1.0
            b[i] = held[i]
    for k in range(d_n):
        p, best = k, abs(m[k, k])
        for i in range(k + 1, d_n):
            if abs(m[i, k]) > best:
                p, best = i, abs(m[i, k])
        rk = m[k]
        if p != k:
            rp = m[p]
            for j in range(k, d_n):
                rk[j], rp[j] = rp[j], rk[j]
            b[k], b[p] = b[p], b[k]
        inverse = 1.0 / rk[k]
        for i in range(k + 1, d_n):
            ri = m[i]
            factor = ri[k] * inverse
            for j in range(k + 1, d_n):
                ri[j] -= factor * rk[j]
            b[i] -= factor * b[k]
    for i in range(d_n - 1, -1, -1):
        ri = m[i]
        acc = b[i]
        for j in range(i + 1, d_n):
            acc -= ri[j] * x[j]
        x[i] = acc / ri[i]


@_jit
def _pipette_force(q, f, params, speed, t, r, radius):
    """:func:`torchcell.axisym._measured`: the top pole's internal force ``f[top]``, or the
    holder spring's tension where the row has a compliance ``c_h`` > 0."""
    c_h = params[9]
    if c_h > 0.0:
        return (q[2 * r + 1] - (radius - speed * t)) / c_h
    return f[2 * r + 1]


def _step_batch(q, qd, params, speed, h, t, bdf, warm, q_prev, qd_prev, start_prev,
                end_prev, internal, s_prev, model, floor, q_out, qd_out, start_out, free_out,
                s_out, top_force):  # fmt: skip
    """:func:`torchcell.axisym._linearly_implicit` for every individual ``b`` (in parallel)
    from time ``t`` to ``t + h``; ``internal``, ``s_prev``, ``s_out [B, 2R+1]``: the
    relaxation arms' dashpot extensions now, a step ago and at the step's end."""
    r, radius, half = model[0], model[2], model[5]
    rest = _rest_lengths(model)
    d_n = 2 * r + 2
    top = 2 * r + 1
    t_next = t + h
    for b in _prange(q.shape[0]):
        f = np.empty(d_n)
        k_r, tau = params[b, 10], params[b, 11]
        relaxes = k_r > 0.0  # otherwise the arms are idle: no arrays made for them
        arm_rest = rest + internal[b] if relaxes else rest
        _force(q[b], qd[b], params[b], model, True, f, k_r, arm_rest)
        top_force[b] = _pipette_force(q[b], f, params[b], speed[b], t, r, radius)
        c_h = params[b, 9]  # holder compliance: the top pole free on the holder's spring
        wall = params[b, 12]  # the pipette's radius (torchcell.axisym.tip_radius)
        free = np.ones(d_n)  # torchcell.axisym.dof_mask
        free[top] = 1.0 if c_h > 0.0 else 0.0
        if floor:
            for j in range(r):
                if q[b, r + j] <= -radius * (1.0 - 1e-6) and f[r + j] <= 0.0:
                    free[r + j] = 0.0
        if wall > 0.0:
            for j in range(r):
                on_wall = _inside_pipette(q[b, j], q[b, r + j], q[b, top], wall, True, radius)
                if on_wall and f[j] <= 0.0:
                    free[j] = 0.0
        start_out[b] = free
        smooth = 0.0
        if bdf and warm:  # smooth past: no landing last step, no contact made or left since
            smooth = 1.0
            for i in range(d_n):
                if start_prev[b, i] != end_prev[b, i] or end_prev[b, i] != free[i]:
                    smooth = 0.0
        q_star = q[b] + smooth / 3.0 * (q[b] - q_prev[b])
        v_star = qd[b] + smooth / 3.0 * (qd[b] - qd_prev[b])
        bh = h * (1.0 - smooth / 3.0)
        # The arms as springs over the step (torchcell.axisym.arms).
        if relaxes:
            s_star = internal[b] + smooth / 3.0 * (internal[b] - s_prev[b])
            k_step = k_r * tau / (tau + bh)
            arm_rest = rest + s_star
        else:
            s_star, k_step = rest, 0.0  # (s_star unused: typed like the other branch)
        a = np.empty((d_n, d_n))
        u = np.empty(d_n)
        v = np.empty(d_n)
        _step_matrix(q_star, qd[b], params[b], bh, model, k_step, arm_rest, a, u, v)
        _force(q_star, qd[b], params[b], model, False, f, k_step, arm_rest)
        rhs = np.empty(d_n)
        for i in range(d_n):
            rhs[i] = (params[b, 1] if i == 2 * r else params[b, 0]) * v_star[i] + bh * f[i]
        if c_h > 0.0:  # the spring at the step's end time (torchcell.axisym._linearly_implicit)
            rhs[top] += bh * (radius - speed[b] * t_next - q_star[top]) / c_h
            a[top, top] += bh * bh / c_h
        held = np.zeros(d_n)
        held[top] = -speed[b]
        for j in range(r):
            held[r + j] = (-radius - q_star[r + j]) / bh
            held[j] = (wall - q_star[j]) / bh
        x = np.empty(d_n)
        _solve_with_held(a, u, v, rhs, free, held, x)
        contacts = r * ((1 if floor else 0) + (1 if wall > 0.0 else 0))
        for _ in range(contacts):  # at most one per ring and kind: re-solve with it held
            landed = False
            top_new = q_star[top] + bh * x[top]
            for j in range(r):
                z_new = q_star[r + j] + bh * x[r + j]
                if floor and free[r + j] > 0 and z_new < -radius:
                    free[r + j] = 0.0
                    landed = True
                rho_new = q_star[j] + bh * x[j]
                inside = _inside_pipette(rho_new, z_new, top_new, wall, False, radius)
                if free[j] > 0 and inside:
                    free[j] = 0.0
                    landed = True
            if not landed:
                break
            _solve_with_held(a, u, v, rhs, free, held, x)
        for i in range(d_n):
            q_out[b, i] = q_star[i] + bh * x[i]
            qd_out[b, i] = x[i]
        if bdf:  # a held ring ends at rest, not at its held velocity
            for j in range(2 * r):
                if free[j] <= 0:
                    qd_out[b, j] = 0.0
        free_out[b] = free
        # torchcell.axisym.enforce_boundary
        if c_h <= 0.0:
            q_out[b, top] = radius - speed[b] * t_next
            qd_out[b, top] = -speed[b]
        if floor:
            for j in range(r):
                if q_out[b, r + j] < -radius:
                    q_out[b, r + j] = -radius
                    qd_out[b, r + j] = max(qd_out[b, r + j], 0.0)
        if wall > 0.0:
            for j in range(r):
                if _inside_pipette(
                    q_out[b, j], q_out[b, r + j], q_out[b, top], wall, False, radius
                ):
                    q_out[b, j] = wall
                    qd_out[b, j] = max(qd_out[b, j], 0.0)
        # torchcell.axisym.relax
        if relaxes:
            _membrane_lengths(q_out[b], r, radius, half, np.empty(r + 2), np.empty(r + 2), s_out[b])
            for i in range(2 * r + 1):
                s_out[b, i] = (tau * s_star[i] + bh * (s_out[b, i] - rest[i])) / (tau + bh)
        else:
            s_out[b] = 0.0


@_jit
def _rest_lengths(model):
    """:func:`torchcell.axisym.rest_lengths` ``[2R+1]`` of ``model``."""
    r, meridian_rest, hoop_rest = model[0], model[3], model[4]
    out = np.empty(2 * r + 1)
    out[: r + 1] = meridian_rest
    out[r + 1 :] = hoop_rest
    return out


def _top_force_batch(q, qd, params, speed, t, internal, model, out):
    """The pipette's force (:func:`torchcell.axisym.top_force`) of every individual at time
    ``t`` into ``out [B]``."""
    r, radius = model[0], model[2]
    rest = _rest_lengths(model)
    for b in _prange(q.shape[0]):
        f = np.empty(2 * r + 2)
        k_r = params[b, 10]
        _force(q[b], qd[b], params[b], model, True, f, k_r, rest + internal[b] if k_r > 0 else rest)
        out[b] = _pipette_force(q[b], f, params[b], speed[b], t, r, radius)


if numba is not None:
    _prange = numba.prange  # noqa: F811 - the compiled loop runs its individuals in parallel
    _step_batch = numba.njit(parallel=True, **JIT_OPTIONS)(_step_batch)
    _top_force_batch = numba.njit(parallel=True, **JIT_OPTIONS)(_top_force_batch)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float64).contiguous().numpy()


def _model(geo, config) -> tuple:
    """What the compiled functions know of the model: ``(R, n_per_ring, radius, meridian rest
    lengths, hoop rest lengths, sin(π/n), ring shape factor, area share, V0, centre, gradient
    pressure, the prestress pattern's meridian and hoop pretensions per unit pressure)``, built
    once per geometry and config (kept in ``geo.jacobian_layout``)."""
    key = ("kernel", config)
    if key not in geo.jacobian_layout:
        geo.jacobian_layout[key] = (
            geo.n_rings, geo.n_per_ring, float(geo.radius), _numpy(geo.meridian_rest),
            _numpy(geo.hoop_rest), float(geo.half_angle_sin), float(geo.shape),
            float(geo.area), float(geo.v0), bool(geo.centre), config.pressure == "gradient",
            _numpy(geo.prestress_meridian), _numpy(geo.prestress_hoop),
        )  # fmt: skip
    return geo.jacobian_layout[key]


def _params(params: torch.Tensor) -> np.ndarray:
    return _numpy(extend(params))


def _internal(internal, batch: int, geo) -> np.ndarray:
    """The arms' dashpot extensions ``[B, 2R+1]`` in float64 (zero for ``None``)."""
    if internal is None:
        return np.zeros((batch, 2 * geo.n_rings + 1))
    return _numpy(internal)


def top_force(state, params, speed, geo, config) -> torch.Tensor:
    """:func:`torchcell.axisym.top_force` through the compiled force (``[B]``, µN)."""
    q = state.x
    out = np.empty(q.shape[0])
    _top_force_batch(
        _numpy(q), _numpy(state.v), _params(params), _numpy(speed.expand(q.shape[0])),
        float(state.t), _internal(state.internal, q.shape[0], geo), _model(geo, config), out,
    )  # fmt: skip
    return torch.from_numpy(out).to(q.dtype)


def linearly_implicit(state, params, speed, geo, config, h: float, bdf: bool):
    """:func:`torchcell.axisym._linearly_implicit` through the compiled loop; same inputs,
    same outputs (the new :class:`~torchcell.integrate.State` and the top pole's force)."""
    q, qd = state.x, state.v
    batch, d_n = q.shape
    q64, qd64 = _numpy(q), _numpy(qd)
    warm = bdf and state.warm is not None
    internal = _internal(state.internal, batch, geo)
    if warm:
        q_prev, qd_prev, start_prev, end_prev = (_numpy(w) for w in state.warm[:4])
        s_prev = _internal(state.warm[4], batch, geo)
    else:
        q_prev = qd_prev = start_prev = end_prev = np.zeros((batch, d_n))
        s_prev = internal
    out = [np.empty((batch, d_n)) for _ in range(4)]
    s_out = np.empty_like(internal)
    top_force = np.empty(batch)
    params64 = _params(params)
    _step_batch(
        q64, qd64, params64, _numpy(speed.expand(batch)), float(h), float(state.t), bdf, warm, q_prev, qd_prev, start_prev, end_prev, internal, s_prev, _model(geo, config),
        bool(config.floor), *out, s_out, top_force,
    )  # fmt: skip
    q_new, qd_new, start, free = (torch.from_numpy(o).to(q.dtype) for o in out)
    relaxes = bool((params64[:, 10] > 0).any())  # torchcell.axisym.relaxing
    new = replace(
        state,
        x=q_new,
        v=qd_new,
        t=state.t + h,
        warm=(q, qd, start, free, state.internal) if bdf else None,
        internal=torch.from_numpy(s_out).to(q.dtype) if relaxes else None,
    )
    return new, torch.from_numpy(top_force).to(q.dtype)
