"""The compiled step (torchcell.axisym_kernel) is the eager axisymmetric step, individual by
individual: same states, forces and held sets along trajectories that land on the floor."""

import numpy as np
import pytest
import torch

from torchcell import axisym, axisym_kernel
from torchcell.forces import ModelConfig
from torchcell.integrate import OK, State, guard
from torchcell.mesh import build_mesh
from torchcell.params import KAPPA, log_uniform, make_params

pytestmark = pytest.mark.skipif(not axisym_kernel.available(), reason="numba is not installed")

CONFIGS = [
    ModelConfig(),
    ModelConfig(pressure="normal"),
    ModelConfig(pressure="normal", volume="disks"),
    ModelConfig(floor=False),
]
STEPS = {"bdf2": axisym.bdf2_step, "semi_implicit": axisym.semi_implicit_step}


def _cohort(batch=6, seed=0):
    """Random in-bound genes plus two typical sets (soft enough to land rings on the floor)."""
    typical = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=1.0)
    soft = make_params(m=1e-8, m_c=1e-6, k1=0.05, k2=0.01, b1=1e-4, b2=1e-2, kappa=0.05)
    return torch.cat(
        [log_uniform(batch, torch.Generator().manual_seed(seed)), typical[None], soft[None]]
    )


def _mechanical(p: torch.Tensor) -> torch.Tensor:
    """``p`` extended with the mechanical effects (torchcell.params.MECHANICS: beta, p0, c_h,
    k_r, tau_r, r_tip), row by row: none, stiffening, prestress, holder compliance,
    relaxation, tip contact, all five, then cycling."""
    sets = [
        (0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
        (50.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        (0.0, 1e-3, 0.0, 0.0, 0.0, 0.0),
        (0.0, 0.0, 0.3, 0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0, 0.5, 0.3, 0.0),
        (0.0, 0.0, 0.0, 0.0, 0.0, 40.0),
        (20.0, 5e-4, 0.1, 0.2, 2.0, 30.0),
    ]
    extra = torch.tensor([sets[i % len(sets)] for i in range(p.shape[0])], dtype=p.dtype)
    return torch.cat([p, extra], 1)


def _rows(state: State, rows) -> State:
    """The individuals ``rows`` of ``state`` (its history and internal variables too)."""

    def take(t):
        return None if t is None else t[rows]

    warm = None if state.warm is None else tuple(take(w) for w in state.warm)
    return State(
        x=state.x[rows],
        v=state.v[rows],
        t=state.t,
        status=state.status[rows],
        warm=warm,
        internal=take(state.internal),
    )


@pytest.mark.parametrize("method", list(STEPS))
@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.pressure}-{c.volume}-{c.floor}")
@pytest.mark.parametrize("centre", [True, False])
def test_kernel_and_eager_steps_agree_along_a_trajectory_with_floor_landings(
    method, config, centre
):
    _assert_kernel_follows_eager(method, config, centre, _cohort())


@pytest.mark.parametrize("method", list(STEPS))
def test_kernel_and_eager_steps_agree_with_the_mechanical_extensions(method):
    # Plus genes like the real fits', whose first ring closes in on the axis above the tip
    # (to 61 µm at 300 µm on 6 x 12), with a pipette wide enough to meet it.
    real = make_params(m=3e-8, m_c=6e-10, k1=0.0096, k2=3.1, b1=0.015, b2=0.22, kappa=1.6)
    walled = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 80.0], [20.0, 5e-4, 0.1, 0.2, 2.0, 80.0]])
    real = torch.cat([real[None].expand(2, -1), walled.double()], 1)
    p = torch.cat([_mechanical(_cohort(batch=8)), real])
    _assert_kernel_follows_eager(method, ModelConfig(), True, p)


def _assert_kernel_follows_eager(method, config, centre, p):
    mesh = build_mesh(6, 12, centre=centre, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, config)
    speed = torch.full((p.shape[0],), 120.0, dtype=torch.float64)
    state = axisym.initial_state(geo, speed)
    rest = axisym.rest_state(geo, 1)[0]
    step = STEPS[method]
    landings = walls = 0
    for _ in range(250):  # 300 µm of travel at dt 1e-2 s
        eager, f_eager = step(state, p, speed, geo, config, 1e-2, backend="torch")
        kernel, f_kernel = step(state, p, speed, geo, config, 1e-2, backend="kernel")
        finite = torch.isfinite(eager.x).all(1) & torch.isfinite(eager.v).all(1)
        assert torch.equal(
            finite, torch.isfinite(kernel.x).all(1) & torch.isfinite(kernel.v).all(1)
        )
        # As in simulate: a failed individual is frozen, and only the others are compared.
        eager = guard(state, eager, rest, geo.radius, axisym.collapsed(eager.x, geo))
        ok = eager.status == OK
        # Two solvers of one system agree to its forward rounding error, eps · cond · |x|
        # (cond reaches 1e8 here), times a constant for the dimension (LU bounds grow with n).
        matrix = axisym.step_matrix(state.x, state.v, p, geo, config, 1e-2)
        rounding = 100 * torch.finfo(torch.float64).eps * torch.linalg.cond(matrix)[ok]
        x_tol = rounding * eager.x[ok].abs().amax(1) + 1e-12 * geo.radius
        assert ((kernel.x - eager.x)[ok].abs().amax(1) / x_tol).max() < 1.0
        v_tol = rounding * (eager.v[ok].abs().amax(1) + speed[ok]) + 1e-12
        assert ((kernel.v - eager.v)[ok].abs().amax(1) / v_tol).max() < 1.0
        # The force's own rounding: V − V0 is known to ~1e-15 V0, i.e. ΔP to ~1e-15/κ, and
        # the pressure acts through |∂V/∂q| ≲ 10 A on the top pole.
        pressure = 1e-15 / p[ok, KAPPA] * 10 * geo.area
        tol = 1e-8 * (f_eager[ok].abs() + 1.0) + pressure
        assert ((f_kernel - f_eager)[ok].abs() / tol).max() < 1.0
        if p.shape[1] > 7 and bool((p[:, 10] > 0).any()):  # the relaxation arms
            s_tol = rounding * eager.internal[ok].abs().amax(1) + 1e-12 * geo.radius
            assert ((kernel.internal - eager.internal)[ok].abs().amax(1) / s_tol).max() < 1.0
        else:
            assert kernel.internal is None and eager.internal is None
        if method == "bdf2":
            for w_kernel, w_eager in zip(kernel.warm, eager.warm, strict=True):
                assert (w_kernel is None and w_eager is None) or torch.equal(
                    w_kernel[ok], w_eager[ok]
                )
            landings += int((eager.warm[3][ok, geo.n_rings : geo.zc] == 0).sum())
            walls += int((eager.warm[3][ok, : geo.n_rings] == 0).sum())
        state = eager
    if config.floor and method == "bdf2":
        assert landings > 0  # the comparison covered rings held on the floor
    if method == "bdf2" and p.shape[1] > 7 and bool((p[:, 12] > 0).any()):
        assert walls > 0  # and rings held on the pipette's wall


def test_a_batch_equals_its_individuals_stepped_alone_bit_for_bit():
    mesh = build_mesh(6, 12, dtype=torch.float64)
    config = ModelConfig()
    geo = axisym.axisym_geometry(mesh, config)
    p = _mechanical(_cohort(batch=4, seed=1))
    speed = torch.linspace(100.0, 120.0, p.shape[0], dtype=torch.float64)
    state = axisym.initial_state(geo, speed)
    for _ in range(20):
        state, _ = axisym.bdf2_step(state, p, speed, geo, config, 1e-2, backend="kernel")
    batch, f_batch = axisym.bdf2_step(state, p, speed, geo, config, 1e-2, backend="kernel")
    assert batch.internal is not None  # the cohort has relaxing rows
    for i in range(p.shape[0]):
        one = _rows(state, slice(i, i + 1))
        alone, f_alone = axisym.bdf2_step(
            one, p[i : i + 1], speed[i : i + 1], geo, config, 1e-2, backend="kernel"
        )
        assert torch.equal(batch.x[i], alone.x[0]) and torch.equal(batch.v[i], alone.v[0])
        assert torch.equal(f_batch[i], f_alone[0])
        if alone.internal is not None:
            assert torch.equal(batch.internal[i], alone.internal[0])
        else:  # a row that does not relax keeps no extensions
            assert not batch.internal[i].any()


def test_a_float32_state_is_stepped_in_float64_and_stored_back_in_float32():
    mesh = build_mesh(6, 12, dtype=torch.float32)
    config = ModelConfig()
    geo = axisym.axisym_geometry(mesh, config)
    p = _cohort(batch=3, seed=2)
    speed = torch.full((p.shape[0],), 100.0)
    state = axisym.initial_state(geo, speed)
    for _ in range(10):
        state, _ = axisym.bdf2_step(state, p.float(), speed, geo, config, 1e-2, backend="kernel")
    low, f_low = axisym.bdf2_step(state, p.float(), speed, geo, config, 1e-2, backend="kernel")
    as64 = State(
        x=state.x.double(),
        v=state.v.double(),
        t=state.t,
        status=state.status,
        warm=tuple(None if w is None else w.double() for w in state.warm),
    )
    high, f_high = axisym.bdf2_step(
        as64, p.float().double(), speed.double(), geo, config, 1e-2, backend="kernel"
    )
    assert low.x.dtype == torch.float32 and f_low.dtype == torch.float32
    assert torch.equal(low.x, high.x.float()) and torch.equal(low.v, high.v.float())
    assert torch.equal(f_low, f_high.float())


@pytest.mark.parametrize("fault", ["nan_coordinate", "zero_kappa"])
def test_a_broken_individual_gives_nonfinite_output_and_leaves_its_batch_mates_alone(fault):
    # A NaN coordinate, or kappa = 0, which divides by zero in the pressure (a bad row, found
    # in a bootstrap's table; numba's numpy error model gives inf there, where Python's
    # raises for the whole batch): that row's step is non-finite, for the guard to mark.
    mesh = build_mesh(6, 12, dtype=torch.float64)
    config = ModelConfig()
    geo = axisym.axisym_geometry(mesh, config)
    p = _cohort(batch=2, seed=3)
    speed = torch.full((p.shape[0],), 100.0, dtype=torch.float64)
    state = axisym.initial_state(geo, speed)
    good, _ = axisym.semi_implicit_step(state, p, speed, geo, config, 1e-2, backend="kernel")
    bad_p, x = p.clone(), state.x.clone()
    if fault == "nan_coordinate":
        x[1, 0] = float("nan")
    else:
        bad_p[1, KAPPA] = 0.0
    broken = State(x=x, v=state.v, t=state.t, status=state.status)
    new, _ = axisym.semi_implicit_step(broken, bad_p, speed, geo, config, 1e-2, backend="kernel")
    assert not torch.isfinite(new.v[1]).all()
    keep = torch.arange(p.shape[0]) != 1
    assert torch.equal(new.x[keep], good.x[keep]) and torch.equal(new.v[keep], good.v[keep])


def test_backend_errors_name_the_flag_and_what_was_expected():
    mesh = build_mesh(4, 8, dtype=torch.float64)
    config = ModelConfig()
    geo = axisym.axisym_geometry(mesh, config)
    p = _cohort(batch=1)
    speed = torch.full((p.shape[0],), 100.0, dtype=torch.float64)
    state = axisym.initial_state(geo, speed)
    with pytest.raises(ValueError, match="backend must be one of"):
        axisym.bdf2_step(state, p, speed, geo, config, 1e-2, backend="numba")
    with pytest.raises(ValueError, match="backend='kernel' needs"):
        axisym.bdf2_step(state, p.requires_grad_(), speed, geo, config, 1e-2, backend="kernel")
    # "auto" falls back to the eager step where the kernel cannot go (here: autograd).
    new, force = axisym.bdf2_step(state, p, speed, geo, config, 1e-2)
    assert force.requires_grad


def _kernel_matrices(config, centre, seed):
    """The kernel's ``a, u, v`` and the eager step matrix on random symmetric states."""
    mesh = build_mesh(5, 10, centre=centre, dtype=torch.float64)
    geo = axisym.axisym_geometry(mesh, config)
    gen = torch.Generator().manual_seed(seed)
    p = _mechanical(log_uniform(6, gen))  # stiffening, prestress, arms enter the matrix
    q = axisym.rest_state(geo, 6) + 15 * torch.randn(
        6, geo.n_dof, generator=gen, dtype=torch.float64
    )
    qd = 40 * torch.randn(6, geo.n_dof, generator=gen, dtype=torch.float64)
    h = 2.5e-3
    extension = 3 * torch.randn(6, 2 * geo.n_rings + 1, generator=gen, dtype=torch.float64)
    k_arm, arm_rest = axisym.arms(p, extension, geo, h)
    eager = axisym.step_matrix(q, qd, p, geo, config, h, (k_arm, arm_rest))
    out = []
    for b in range(6):
        a, u, v = np.empty((geo.n_dof, geo.n_dof)), np.empty(geo.n_dof), np.empty(geo.n_dof)
        model = axisym_kernel._model(geo, config)
        axisym_kernel._step_matrix(
            q[b].numpy(), qd[b].numpy(), p[b].numpy(), h, model, float(k_arm[b, 0]),
            arm_rest[b].numpy(), a, u, v,
        )  # fmt: skip
        out.append((a, u, v))
    return geo, eager, out


@pytest.mark.parametrize("config", CONFIGS[:3], ids=lambda c: f"{c.pressure}-{c.volume}")
@pytest.mark.parametrize("centre", [True, False])
def test_the_step_matrix_is_banded_local_terms_plus_a_rank_one_pressure_term(config, centre):
    # The structured solve rests on this: in the level-by-level order the local part has
    # half-bandwidth BAND, bordered by z_c, and the pressure adds u vᵀ.
    geo, eager, out = _kernel_matrices(config, centre, seed=4)
    order = axisym_kernel._banded_order(geo.n_rings)
    for b, (a, u, v) in enumerate(out):
        whole = torch.from_numpy(a + np.outer(u, v))
        assert torch.allclose(whole, eager[b], rtol=1e-12, atol=1e-12 * eager[b].abs().max())
        local = a[np.ix_(order, order)]
        i, j = np.nonzero(local)
        assert np.abs(i - j).max() <= axisym_kernel.BAND
        assert u[geo.zc] == 0 and v[geo.zc] == 0


def test_the_structured_solve_equals_dense_elimination_with_held_coordinates():
    geo, _, out = _kernel_matrices(ModelConfig(), True, seed=5)
    gen = np.random.default_rng(0)
    for a, u, v in out:
        free = (gen.random(geo.n_dof) > 0.3).astype(float)
        free[geo.ztop], free[geo.zc] = 0.0, 1.0
        rhs, held = gen.standard_normal(geo.n_dof), gen.standard_normal(geo.n_dof)
        fast, dense = np.empty(geo.n_dof), np.empty(geo.n_dof)
        axisym_kernel._solve_with_held(a, u, v, rhs, free, held, fast)
        axisym_kernel._solve_dense(a, u, v, rhs, free, held, dense)
        whole = (a + np.outer(u, v)) * free[:, None] + np.diag(1 - free)
        bound = 100 * np.finfo(float).eps * np.linalg.cond(whole) * np.abs(dense).max()
        assert np.abs(fast - dense).max() <= bound
        assert np.array_equal(fast[free == 0], held[free == 0])
