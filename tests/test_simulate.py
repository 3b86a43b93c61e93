"""Tests for torchcell.simulate on the full 3-D model: the indentation force curve."""

from __future__ import annotations

import math

import pytest
import torch

from torchcell.forces import ModelConfig, indentation_force, internal_force, pressure_change
from torchcell.integrate import OK
from torchcell.mesh import build_mesh
from torchcell.params import make_params
from torchcell.simulate import simulate

F64 = torch.float64
FULL = {"model": "full"}  # these tests cover the full 3-D path, not the axisymmetric one


def _typical(**over) -> torch.Tensor:
    """A mid-range individual: physical masses, so the curve is quasi-static."""
    genes = dict(m=1e-9, m_c=1e-9, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)
    genes.update(over)
    return make_params(**genes)


def _rms_over_peak(a: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return ((a - ref) ** 2).mean(-1).sqrt() / ref.abs().amax(-1)


def test_force_at_zero_deformation_is_the_viscous_drag_of_the_moving_pole(mesh48):
    """At t = 0 the cell is undeformed; only the top pole moves, so F = (b1 + b2)·speed."""
    p = torch.stack([_typical(b1=1e-3, b2=1e-2), _typical(b1=4e-3, b2=2e-2)])
    speed = torch.tensor([100.0, 120.0], dtype=F64)
    r = simulate(p, speed, [0.0, 1.0], mesh48, **FULL)
    assert r.force[:, 0].tolist() == pytest.approx([0.011 * 100.0, 0.024 * 120.0], rel=1e-12)
    no_centre = build_mesh(4, 8, centre=False, dtype=F64)
    r = simulate(p, speed, [0.0, 1.0], no_centre, **FULL)
    assert r.force[:, 0].tolist() == pytest.approx([1e-3 * 100.0, 4e-3 * 120.0], rel=1e-12)


def test_indentation_force_grows_with_deformation(mesh48):
    p = _typical()[None]
    d = torch.linspace(0.0, 50.0, 11)
    r = simulate(p, 100.0, d, mesh48, **FULL)
    assert r.status.tolist() == [OK]
    f = r.force[0]
    assert torch.all(f[1:] > f[:-1])
    viscous = float(f[0])
    assert viscous == pytest.approx(1.1, rel=1e-12)
    assert f[-1] > 4 * viscous  # the elastic response dominates after 50 µm
    assert f[-1] < 1e3  # and stays in the data's range (µN)


def test_inertia_is_negligible_at_physical_masses(mesh48):
    """m = 1e-9 kg and 1e-7 kg give the same curve: the indentation is quasi-static."""
    p = torch.stack([_typical(m=1e-9, m_c=1e-9), _typical(m=1e-7, m_c=1e-7)])
    r = simulate(p, 100.0, torch.linspace(0.0, 40.0, 9), mesh48, **FULL)
    assert torch.allclose(r.force[0], r.force[1], rtol=0, atol=1e-3 * r.force.abs().max())


def test_force_scales_with_the_moduli_in_the_quasi_static_limit(mesh48):
    """Multiplying k1, k2, b1, b2 and 1/κ by 4 multiplies every force, hence the curve, by 4."""
    p = _typical()[None]
    stiff = p.clone()
    stiff[:, 2:6] *= 4.0
    stiff[:, 6] /= 4.0
    r = simulate(torch.cat([p, stiff]), 100.0, torch.linspace(0.0, 40.0, 9), mesh48, **FULL)
    assert torch.allclose(r.force[1], 4.0 * r.force[0], rtol=1e-4)


def test_float32_and_float64_agree(mesh48):
    p = torch.stack(
        [
            _typical(kappa=1.0),
            _typical(kappa=10.0),
            make_params(m=5e-4, m_c=2e-3, k1=3.0, k2=0.05, b1=5e-3, b2=2e-2, kappa=3.0),
        ]
    )
    d = torch.linspace(0.0, 50.0, 11)
    r64 = simulate(p, 100.0, d, mesh48, **FULL)
    r32 = simulate(p.float(), 100.0, d, mesh48.to(dtype=torch.float32), **FULL)
    assert r32.force.dtype == torch.float32
    err = (r32.force.double() - r64.force).abs().amax(-1) / r64.force.abs().amax(-1)
    assert err.max() < 1e-3


def test_semi_implicit_matches_a_converged_rk4_reference(mesh48):
    """Two damped individuals whose RK4 limit is affordable (ω_max ≲ 2e3 rad/s)."""
    p = torch.stack(
        [
            make_params(m=5e-4, m_c=2e-3, k1=3.0, k2=0.05, b1=5e-3, b2=2e-2, kappa=3.0),
            make_params(m=1e-3, m_c=1e-3, k1=0.5, k2=0.5, b1=2e-3, b2=5e-2, kappa=30.0),
        ]
    )
    d = torch.linspace(0.0, 60.0, 25)
    ref = simulate(p, 100.0, d, mesh48, method="rk4", dt=1.25e-3, **FULL)
    semi = simulate(p, 100.0, d, mesh48, method="semi_implicit", **FULL)
    assert ref.status.tolist() == [OK, OK] and semi.status.tolist() == [OK, OK]
    assert _rms_over_peak(semi.force, ref.force).max() < 0.01
    assert torch.all(ref.force[:, -1] > 2 * ref.force[:, 0])  # a real curve, not a constant


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"params": torch.ones(2, 6)}, r"params must be \[batch, 7\]"),
        ({"params": torch.ones(7)}, r"params must be \[batch, 7\]"),
        ({"params": _typical(k1=-1.0)[None]}, "row 0 gene k1"),
        ({"params": _typical(kappa=0.0)[None]}, "row 0 gene kappa"),
        ({"params": _typical(b2=math.nan)[None]}, "finite and positive"),
        ({"deformation": [0.0, -5.0]}, "deformation must be finite and >= 0"),
        ({"deformation": [0.0, math.inf]}, "deformation must be finite and >= 0"),
        ({"deformation": torch.zeros(3, 4)}, r"deformation must be \[S\] or \[1, S\]"),
        ({"method": "euler"}, "method for the axisymmetric model must be one of"),
        ({"method": "bdf2", "model": "full"}, "method for the full model must be one of"),
        ({"model": "2d"}, "model must be one of"),
        ({"dt": 0.0}, "dt must be > 0"),
        ({"speed": 0.0}, "speed must be > 0"),
        ({"speed": [100.0, 120.0]}, r"speed must be a scalar or \[1\]"),
    ],
)
def test_simulate_rejects_bad_inputs_naming_the_problem(mesh48, kwargs, match):
    call = {"params": _typical()[None], "speed": 100.0, "deformation": [0.0, 10.0]}
    call.update(kwargs)
    with pytest.raises(ValueError, match=match):
        simulate(call.pop("params"), call.pop("speed"), call.pop("deformation"), mesh48, **call)


# --- behaviours once broken, and one known float32 limit ---


def test_position_times_on_the_same_step_record_the_same_frame(mesh48):
    p = _typical()[None]
    r = simulate(p, 100.0, [20.0], mesh48, position_times=[0.1, 0.1001], **FULL)
    assert torch.equal(r.positions[0, 0], r.positions[0, 1])


def test_a_float32_cell_at_rest_feels_no_pressure():
    mesh = build_mesh(4, 8, dtype=torch.float32)
    p = _typical(kappa=1e-4).float()[None]
    x = mesh.x0[None]
    assert float(pressure_change(x, p, mesh, ModelConfig()).abs()) < 1e-6
    f = internal_force(x, torch.zeros_like(x), p, mesh, ModelConfig())
    assert abs(float(indentation_force(f, mesh))) < 1e-2


@pytest.mark.xfail(
    reason="float32 pressure at stiff compressibility: V − V0 is now formed in float64, but the "
    "positions themselves are float32 (rounding ~3e-5 µm at R = 350 µm); at κ = 1e-2 µm²/µN the "
    "rounded volume still shifts the force by several % of peak. Storing displacements from the "
    "rest state instead of positions would fix it; until then use float64 for stiff κ",
    raises=AssertionError,
    strict=True,
)
def test_float32_and_float64_agree_at_stiff_compressibility(mesh48):
    p = _typical(kappa=1e-2)[None]
    d = torch.linspace(0.0, 20.0, 5)
    r64 = simulate(p, 100.0, d, mesh48, **FULL)
    r32 = simulate(p.float(), 100.0, d, mesh48.to(dtype=torch.float32), **FULL)
    err = (r32.force.double() - r64.force).abs().max() / r64.force.abs().max()
    assert err < 1e-3


def test_a_failed_individual_keeps_the_force_it_reached_before_failing():
    # The soft, light set collapses somewhere before 450 µm: the samples before that stand
    # (equal to a run that stops short of the failure), the ones after are NaN.
    mesh = build_mesh(12, 24, dtype=torch.float64)
    soft = make_params(
        m=2.54e-09, m_c=2.94e-09, k1=5.17e-03, k2=0.347, b1=1.51e-06, b2=6.81e-05, kappa=2.65e-04
    )[None]
    d = torch.linspace(0.0, 450.0, 46)
    far = simulate(soft, 100.0, d, mesh)
    assert int(far.status[0]) != 0
    good = torch.isfinite(far.force[0])
    n_good = int(good.sum())
    assert 1 < n_good < len(d) and bool(good[:n_good].all())  # a prefix
    short = simulate(soft, 100.0, d[:n_good], mesh)
    assert int(short.status[0]) == 0
    assert torch.allclose(far.force[0, :n_good], short.force[0], rtol=1e-12, atol=1e-9)


def test_the_compiled_step_carries_a_float32_run_in_float64():
    # At stiff κ a float32 state's rounding moves the pressure by % of peak (the eager step,
    # and the xfail above for the full model); on the compiled CPU step a float32 run is the
    # float64 run on the same mesh, rounded at the end.
    mesh32 = build_mesh(12, 24)
    p = _typical(kappa=1.3e-4)[None]
    d = torch.linspace(0.0, 200.0, 21)
    low = simulate(p.float(), 100.0, d, mesh32)
    high = simulate(p.float().double(), 100.0, d, mesh32.to(dtype=torch.float64))
    assert low.force.dtype == torch.float32
    assert torch.equal(low.force, high.force.float())


@pytest.mark.parametrize(
    "options",
    [{}, {"backend": "torch"}, {"model": "full"}],
    ids=["axisym-compiled", "axisym-eager", "full"],
)
def test_individuals_leave_the_batch_at_their_own_end_with_the_same_numbers(options):
    # A short curve, a long one and a set that fails on the way: each individual stops being
    # stepped at its own last sample or its failure. Asking for positions keeps every one
    # stepped to the end of the longest, so the two runs must agree: to the bit on the
    # compiled step (one individual at a time); the eager steps' batched linear algebra
    # moves the last digits with the batch's make-up (1e-11 relative, as in
    # tests/test_integrate.py).
    mesh = build_mesh(6, 12, dtype=torch.float64)
    soft = make_params(
        m=2.54e-09, m_c=2.94e-09, k1=5.17e-03, k2=0.347, b1=1.51e-06, b2=6.81e-05, kappa=2.65e-04
    )
    p = torch.stack([_typical(), _typical(k1=2.0), soft])
    steps = torch.linspace(0.0, 1.0, 21, dtype=F64)
    d = torch.stack([60.0 * steps, 300.0 * steps, 450.0 * steps])
    speed = torch.tensor([100.0, 120.0, 100.0], dtype=F64)
    fast = simulate(p, speed, d, mesh, **options)
    stepped = simulate(p, speed, d, mesh, position_times=[0.0], **options)
    assert torch.equal(fast.status, stepped.status)
    assert fast.status[:2].tolist() == [OK, OK] and int(fast.status[2]) != OK
    tol = 0.0 if not options else 1e-10
    assert torch.allclose(fast.force, stepped.force, rtol=tol, atol=0, equal_nan=True)
