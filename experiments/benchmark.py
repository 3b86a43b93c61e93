"""Benchmark the simulator side by side in one run (a benchmark, not a test).

    python experiments/benchmark.py [--quick] [--out logs/bench] [--device cpu|cuda]
        [--dtype float32|float64] [--seed N] [--backend auto|kernel|torch]
        [--skip-accuracy] [--skip-throughput]

Writes OUT/benchmark.json and OUT/step_error.png and prints the tables. On the 12 × 24 mesh
and a full 100 µm/s curve (450 µm of travel, 4.5 s):

1. accuracy: the linearly implicit steps (BDF2, the default, and Euler) against a converged
   reference on parameter sets drawn log-uniformly inside the GA bounds, RMS over the curve /
   peak force, for several steps.
   Most in-bound sets are far too stiff for explicit RK4 (a converged RK4 curve needs up to
   ~1e6-1e10 steps), so the reference is scipy's Radau IIA (an implicit Runge–Kutta method of
   order 5) at rtol 1e-7, itself checked against converged RK4 on slow (heavy) sets.
   The floor is off in this part (the reference ODE must be smooth). Then the real model,
   floor on, on 40 sets none filtered out, against BDF2 at dt/16 (checked against Euler at
   dt/32);
2. the batched default step at batch 1, 20, 200, 1000 (curves/s, peak RSS), and the same
   step in eager PyTorch at batch 200 (on the CPU the default is the compiled kernel);
3. the same step looped over individuals (batch 1 each);
4. scipy's stiff BDF (analytic Jacobian) on one individual at a time, on the same equations;
5. the full 3-D model's step (conjugate gradient), timed over a few steps;
6. cost against mesh size at batch 200.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time
from pathlib import Path

import numpy as np
import torch

from torchcell import axisym
from torchcell.figures import subplots
from torchcell.forces import ModelConfig
from torchcell.integrate import OK, guard
from torchcell.integrate import initial_state as full_initial_state
from torchcell.integrate import semi_implicit_step as full_step
from torchcell.mesh import build_mesh, parse_mesh_spec
from torchcell.params import log_uniform, make_params
from torchcell.simulate import DEFAULT_DT, simulate

TRAVEL_UM = 450.0
SPEED = 100.0
SAMPLES = torch.linspace(0.0, TRAVEL_UM, 91)
NO_FLOOR = ModelConfig(floor=False)


BACKEND = {"name": "auto"}  # the axisymmetric step's backend (--backend), for every curve


def curve(params, mesh, dt=DEFAULT_DT, method=None, config=ModelConfig(), backend=None):
    options = (
        {} if method == "rk4" else {"backend": BACKEND["name"] if backend is None else backend}
    )
    return simulate(params, SPEED, SAMPLES, mesh, config=config, method=method, dt=dt, **options)


def rms_rel(a: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """RMS of ``a − ref`` over the curve divided by the peak |ref|, per individual."""
    return (a - ref).pow(2).mean(1).sqrt() / ref.abs().amax(1)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def rk4_steps_needed(params, mesh) -> torch.Tensor:
    """Steps a stable RK4 curve needs per individual: 4.5 s · max(ω, damping rate) at rest."""
    geo = axisym.axisym_geometry(mesh, NO_FLOOR)
    q = axisym.rest_state(geo, params.shape[0])
    _, jq, jv = axisym.jacobians(q, torch.zeros_like(q), params, geo, NO_FLOOR)
    mass = axisym.coordinate_mass(params, geo)[..., None]
    omega = torch.linalg.eigvals(-jq / mass).abs().amax(-1).sqrt()
    rate = torch.linalg.eigvals(-jv / mass).abs().amax(-1)
    return (TRAVEL_UM / SPEED) * torch.maximum(omega, rate)


class AxisymODE:
    """The axisymmetric equations as a first-order ODE for scipy, floor off, float64."""

    def __init__(self, params_row: torch.Tensor, mesh):
        self.geo = axisym.axisym_geometry(mesh.to(dtype=torch.float64), NO_FLOOR)
        self.p = params_row[None].double()
        self.d = self.geo.n_dof
        self.inv_mass = (1.0 / axisym.coordinate_mass(self.p, self.geo)[0]).numpy()
        self.inv_mass[self.geo.ztop] = 0.0  # the driven top pole does not accelerate

    def _state(self, t, y):
        q = torch.from_numpy(y[: self.d].copy())[None]
        v = torch.from_numpy(y[self.d :].copy())[None]
        q[0, self.geo.ztop] = self.geo.radius - SPEED * float(t)
        v[0, self.geo.ztop] = -SPEED
        return q, v

    def rhs(self, t, y):
        q, v = self._state(t, y)
        f = axisym.generalized_force(q, v, self.p, self.geo, NO_FLOOR)[0].numpy()
        vel = v[0].numpy().copy()
        vel[self.geo.ztop] = 0.0
        return np.concatenate([vel, f * self.inv_mass])

    def jac(self, t, y):
        q, v = self._state(t, y)
        _, jq, jv = axisym.jacobians(q, v, self.p, self.geo, NO_FLOOR)
        d, m = self.d, self.inv_mass[:, None]
        eye = np.eye(d)
        eye[self.geo.ztop, self.geo.ztop] = 0.0
        top = np.concatenate([np.zeros((d, d)), eye], 1)
        return np.concatenate([top, np.concatenate([m * jq[0].numpy(), m * jv[0].numpy()], 1)])

    def y0(self):
        q = axisym.rest_state(self.geo, 1)[0].numpy()
        v = np.zeros(self.d)
        v[self.geo.ztop] = -SPEED
        return np.concatenate([q, v])

    def top_force(self, t, y):
        q, v = self._state(t, y)
        return float(axisym.generalized_force(q, v, self.p, self.geo, NO_FLOOR)[0, self.geo.ztop])

    def solve(self, method: str, rtol: float, atol: float, budget_s: float | None = None):
        """The force curve ``[S]``; ``None`` if ``budget_s`` of wall time ran out first."""
        from scipy.integrate import solve_ivp

        times = (SAMPLES / SPEED).double().numpy()
        deadline = math.inf if budget_s is None else time.perf_counter() + budget_s

        def rhs(t, y):
            if time.perf_counter() > deadline:
                raise TimeoutError
            return self.rhs(t, y)

        try:
            sol = solve_ivp(
                rhs,
                (0.0, times[-1]),
                self.y0(),
                method=method,
                jac=self.jac,
                t_eval=times,
                rtol=rtol,
                atol=atol,
            )
        except TimeoutError:
            return None
        if not sol.success:
            raise RuntimeError(f"scipy {method} failed: {sol.message}")
        return torch.tensor([self.top_force(t, y) for t, y in zip(sol.t, sol.y.T, strict=True)])


def radau(params_row, mesh) -> torch.Tensor:
    """The reference curve ``[S]`` (µN): Radau IIA at rtol = atol = 1e-7, floor off."""
    return AxisymODE(params_row, mesh).solve("Radau", 1e-7, 1e-7)


def accuracy(args, gen, dtype, results):
    mesh64 = build_mesh(12, 24, dtype=torch.float64)
    mesh = build_mesh(12, 24, dtype=dtype, device=args.device)
    n = 4 if args.quick else 8
    draw = log_uniform(3 * n, gen)
    # Keep sets that neither collapse nor blow up over the curve (a fair accuracy test).
    ok = curve(draw, mesh64, config=NO_FLOOR).status == OK
    test_set = draw[ok][:n]
    steps_needed = rk4_steps_needed(test_set, mesh64)
    print(
        f"[accuracy] {len(test_set)} random in-bound sets; converged RK4 would need "
        f"{steps_needed.min():.1e} … {steps_needed.max():.1e} steps per curve"
    )
    ref, sec = timed(lambda: torch.stack([radau(p, mesh64) for p in test_set]))
    print(f"  Radau reference: {sec:.0f} s")
    # The reference method against converged RK4, on sets slow enough for RK4: the heaviest
    # masses in bounds and light damping (~1e4 RK4 steps; random sets need 1e6-1e10).
    slow = torch.stack(
        [
            make_params(m=1e-5, m_c=1e-5, k1=1.0, k2=0.1, b1=1e-4, b2=1e-5, kappa=1.0),
            make_params(m=1e-5, m_c=1e-5, k1=10.0, k2=0.01, b1=1e-3, b2=1e-4, kappa=0.3),
        ]
    )
    slow = slow[:1] if args.quick else slow
    h_rk4 = float((TRAVEL_UM / SPEED) / rk4_steps_needed(slow, mesh64).max()) / 2
    rk4, sec = timed(lambda: curve(slow, mesh64, dt=h_rk4, method="rk4", config=NO_FLOOR).force)
    radau_vs_rk4 = float(rms_rel(torch.stack([radau(p, mesh64) for p in slow]), rk4).max())
    print(
        f"  Radau vs converged RK4 (dt {h_rk4:.1e} s, {sec:.0f} s) on {len(slow)} slow "
        f"set(s): {100 * radau_vs_rk4:.5f} % RMS/peak"
    )
    rows = _error_table(test_set, mesh, ref, NO_FLOOR)
    floor = _floor_on_accuracy(args, gen, mesh64, mesh)
    results.update(
        step_error=rows,
        reference="scipy Radau rtol=atol=1e-7, floor off",
        reference_vs_rk4=radau_vs_rk4,
        rk4_steps_needed_range=[float(steps_needed.min()), float(steps_needed.max())],
        accuracy_sets=len(test_set),
        **floor,
    )
    _plot_step_error(rows, floor["step_error_floor"], Path(args.out) / "step_error.png")


STEPS = [1e-2, 5e-3, DEFAULT_DT, 1.25e-3]
TABLE_METHODS = ["bdf2", "semi_implicit"]


def _error_table(test_set, mesh, ref, config) -> list[dict]:
    """Error of each method and step against ``ref [N, S]``, one row per (method, dt)."""
    rows = []
    for method in TABLE_METHODS:
        for dt in STEPS:
            res = curve(test_set.to(mesh.x0.dtype), mesh, dt=dt, method=method, config=config)
            err = rms_rel(res.force.double().cpu(), ref)
            fin = torch.isfinite(err)
            rows.append(
                {
                    "method": method,
                    "dt_s": dt,
                    "steps": math.ceil(TRAVEL_UM / SPEED / dt),
                    "max_rel_error": float(err[fin].max()) if fin.any() else math.nan,
                    "median_rel_error": float(err[fin].median()) if fin.any() else math.nan,
                    "failed": int((~fin).sum()),
                }
            )
    print("  method         dt (s)   steps   max err   median err   failed")
    for r in rows:
        print(
            f"  {r['method']:13s}  {r['dt_s']:.2e}  {r['steps']:6d}  "
            f"{100 * r['max_rel_error']:7.3f}%  {100 * r['median_rel_error']:8.3f}%  "
            f"{r['failed']:4d}"
        )
    return rows


def _floor_on_accuracy(args, gen, mesh64, mesh) -> dict:
    """The real model (floor on) on more random in-bound sets, none filtered out.

    No smooth ODE reference exists with the floor, so the reference is BDF2 in float64 at
    ``DEFAULT_DT / 16``, itself checked against linearised Euler at ``DEFAULT_DT / 32``
    (an independent method) on the first sets.
    """
    test_set = log_uniform(8 if args.quick else 40, gen)
    ref_res, sec = timed(lambda: curve(test_set, mesh64, dt=DEFAULT_DT / 16, method="bdf2"))
    ok = ref_res.status == OK
    n_check = 2 if args.quick else 4
    check = curve(test_set[:n_check], mesh64, dt=DEFAULT_DT / 32, method="semi_implicit")
    ref_check = float(rms_rel(check.force, ref_res.force[:n_check]).max())
    print(
        f"[accuracy, floor on] {len(test_set)} random in-bound sets ({int((~ok).sum())} fail in "
        f"the reference); reference BDF2 at dt/16 ({sec:.0f} s); Euler at dt/32 against it on "
        f"{n_check} sets: {100 * ref_check:.4f} % RMS/peak"
    )
    rows = _error_table(test_set[ok], mesh, ref_res.force[ok], ModelConfig())
    default = next(r for r in rows if r["method"] == "bdf2" and r["dt_s"] == DEFAULT_DT)
    return {
        "step_error_floor": rows,
        "max_rel_error_vs_reference": default["max_rel_error"],
        "floor_reference": "BDF2 float64 at dt/16, floor on",
        "floor_reference_vs_euler": ref_check,
        "floor_accuracy_sets": int(ok.sum()),
    }


def throughput(args, gen, dtype, results):
    mesh = build_mesh(12, 24, dtype=dtype, device=args.device)
    # The first call compiles the kernel (or loads it from numba's cache): not a curve's cost.
    _, results["first_call_s"] = timed(
        lambda: curve(log_uniform(2, torch.Generator().manual_seed(0)).to(dtype), mesh)
    )
    print(f"[first call] {results['first_call_s']:.1f} s (compiles or loads the step)")
    batched, drawn = {}, {}
    for b in [1, 20, 200] + ([] if args.quick else [1000]):
        p = log_uniform(b, gen).to(dtype)
        drawn[b] = p
        res, sec = timed(lambda p=p: curve(p, mesh))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        batched[b] = {
            "curves_per_s": b / sec,
            "seconds": sec,
            "peak_rss_mib": rss,
            "not_ok": int((res.status != OK).sum()),
        }
        print(
            f"[batched] batch {b:5d}: {b / sec:8.2f} curves/s ({sec:.1f} s), peak RSS "
            f"{rss:.0f} MiB, not ok {batched[b]['not_ok']}"
        )
    results["batched"] = batched
    results["curves_per_s_batch200"] = batched[200]["curves_per_s"]
    if args.device == "cpu" and BACKEND["name"] != "torch":
        # The same step in eager PyTorch (backend torch), side by side on the same sets.
        _, sec = timed(lambda: curve(drawn[200], mesh, backend="torch"))
        results["eager_curves_per_s_batch200"] = 200 / sec
        results["kernel_vs_eager"] = results["curves_per_s_batch200"] / (200 / sec)
        print(
            f"[eager] batch 200, backend torch: {200 / sec:.2f} curves/s; the kernel is "
            f"{results['kernel_vs_eager']:.1f}x faster"
        )

    n_loop = 5 if args.quick else 20
    p = log_uniform(n_loop, gen).to(dtype)
    _, sec = timed(lambda: [curve(p[i : i + 1], mesh) for i in range(n_loop)])
    results["loop_curves_per_s"] = n_loop / sec
    results["ratio_vs_loop"] = results["curves_per_s_batch200"] / results["loop_curves_per_s"]
    print(
        f"[loop] batch-1 runs: {results['loop_curves_per_s']:.3f} curves/s; batch 200 is "
        f"{results['ratio_vs_loop']:.1f}x faster"
    )

    n_scipy = 2 if args.quick else 3
    p = log_uniform(n_scipy, gen)
    mesh64 = build_mesh(12, 24, dtype=torch.float64)
    budget = 60.0  # s per curve; a curve still running then is stopped and counted as done
    sols, sec = timed(
        lambda: [AxisymODE(p[i], mesh64).solve("BDF", 1e-4, 1e-6, budget) for i in range(n_scipy)]
    )
    unfinished = sum(s is None for s in sols)
    results["scipy_curves_per_s"] = n_scipy / sec
    results["scipy_unfinished"] = unfinished
    results["ratio_vs_scipy"] = results["curves_per_s_batch200"] / results["scipy_curves_per_s"]
    bound = "at most " if unfinished else ""
    print(
        f"[scipy] BDF, analytic Jacobian, same equations (floor off): {bound}"
        f"{results['scipy_curves_per_s']:.4f} curves/s ({unfinished} of {n_scipy} curves not "
        f"finished within {budget:.0f} s); batch 200 is {'at least ' if unfinished else ''}"
        f"{results['ratio_vs_scipy']:.0f}x faster"
    )

    b_full, n_steps = (4, 5) if args.quick else (20, 10)
    p = log_uniform(b_full, gen).to(dtype)
    speed = torch.full((b_full,), SPEED, dtype=dtype, device=args.device)
    state = full_initial_state(mesh, speed)
    config = ModelConfig()

    def run_full(state=state):
        for _ in range(n_steps):
            new, _ = full_step(state, p, speed, mesh, config, DEFAULT_DT)
            state = guard(state, new, mesh.x0, mesh.radius)
        return state

    _, sec = timed(run_full)
    steps = math.ceil(TRAVEL_UM / SPEED / DEFAULT_DT)
    results["full3d_curves_per_s"] = b_full / (sec / n_steps * steps)
    print(
        f"[full 3-D] batch {b_full}: {sec / n_steps * 1e3:.0f} ms per step -> "
        f"{results['full3d_curves_per_s']:.4f} curves/s (first {n_steps} steps, extrapolated)"
    )

    mesh_rows = {}
    for spec in ["6x12", "12x24", "12x36", "24x48"]:
        r, n = parse_mesh_spec(spec)
        m = build_mesh(r, n, dtype=dtype, device=args.device)
        b = 40 if args.quick else 200
        p = log_uniform(b, gen).to(dtype)
        _, sec = timed(lambda m=m, p=p: curve(p, m))
        mesh_rows[spec] = {"curves_per_s": b / sec, "batch": b}
        print(f"[mesh] {spec:>6}: {b / sec:8.2f} curves/s at batch {b}")
    results["mesh_cost"] = mesh_rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a smaller run of the same shape")
    ap.add_argument("--out", default="logs/bench", help="output folder (default logs/bench)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--backend",
        default="auto",
        choices=["auto", "kernel", "torch"],
        help="the axisymmetric step: compiled kernel (CPU), eager torch, or auto (default)",
    )
    ap.add_argument("--skip-accuracy", action="store_true", help="throughput only")
    ap.add_argument("--skip-throughput", action="store_true", help="accuracy only")
    args = ap.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available here")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    dtype = getattr(torch, args.dtype)
    gen = torch.Generator().manual_seed(args.seed)
    BACKEND["name"] = args.backend
    results: dict = {
        "device": args.device,
        "dtype": args.dtype,
        "dt_s": DEFAULT_DT,
        "travel_um": TRAVEL_UM,
        "speed_um_s": SPEED,
        "quick": args.quick,
        "threads": torch.get_num_threads(),
        "backend": args.backend,
    }
    if not args.skip_accuracy:
        accuracy(args, gen, dtype, results)
    if not args.skip_throughput:
        throughput(args, gen, dtype, results)
    path = Path(args.out) / "benchmark.json"
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")


def _plot_step_error(rows_off, rows_on, path: Path) -> None:
    """Error against step, per method: floor off (Radau reference), floor on (fine BDF2)."""
    fig, axes = subplots(1, 2, figsize=(10, 4))
    for ax, rows, title in [
        (axes[0], rows_off, "floor off, vs Radau"),
        (axes[1], rows_on, "floor on, vs BDF2 at dt/16"),
    ]:
        for method, colour in zip(TABLE_METHODS, ["C0", "C1"], strict=True):
            own = [r for r in rows if r["method"] == method]
            dts = np.array([r["dt_s"] for r in own])
            ax.loglog(
                dts, [100 * r["max_rel_error"] for r in own], "o-", c=colour, label=f"{method}: max"
            )
            ax.loglog(
                dts,
                [100 * r["median_rel_error"] for r in own],
                "s--",
                c=colour,
                label=f"{method}: median",
            )
        ax.loglog(dts, 0.01 * dts / dts[-1], "k:", lw=0.8, label="slope 1")
        ax.loglog(dts, 0.01 * (dts / dts[-1]) ** 2, "k-.", lw=0.8, label="slope 2")
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set(xlabel="time step (s)", ylabel="RMS error / peak force (%)", title=title)
    axes[0].legend(fontsize=7)
    fig.suptitle("linearly implicit steps on 12x24, random in-bound sets")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
