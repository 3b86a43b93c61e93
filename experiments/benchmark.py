"""Benchmark the simulator side by side in one run (a benchmark, not a test).

    python experiments/benchmark.py [--quick] [--out logs/bench] [--device cpu] [--dtype float32]

Writes OUT/benchmark.json, OUT/step_error.png and prints the tables. Measures, on the
12 × 24 mesh and a full 100 µm/s curve (450 µm of travel):

- accuracy: the semi-implicit step against a converged RK4 reference over a set of parameter
  sets drawn log-uniformly inside the GA bounds (RMS over the curve / peak force), and the
  error against the step size (table and plot);
- the batched semi-implicit step at several batch sizes (curves per second, peak RSS);
- the same step looped over individuals (batch 1 each);
- scipy's stiff solver (``solve_ivp``, BDF, analytic Jacobian) on one individual at a time,
  on the same axisymmetric equations;
- the full 3-D model's semi-implicit step (CG) at a small batch, for scale;
- cost against mesh size at batch 200.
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
from torchcell.forces import ModelConfig
from torchcell.mesh import build_mesh, parse_mesh_spec
from torchcell.params import log_uniform
from torchcell.simulate import DEFAULT_DT, simulate

TRAVEL_UM = 450.0
SPEED = 100.0


def curve(params, mesh, dt=DEFAULT_DT, method="semi_implicit", model="axisymmetric", n=91):
    d = torch.linspace(0.0, TRAVEL_UM, n)
    return simulate(params, SPEED, d, mesh, method=method, dt=dt, model=model)


def rms_rel(a: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """RMS of ``a − ref`` over the curve divided by the peak |ref|, per individual."""
    return (a - ref).pow(2).mean(1).sqrt() / ref.abs().amax(1)


def rk4_step_needed(params, mesh) -> torch.Tensor:
    """A stable RK4 step per individual: 1/ω_max of the rest-state linearisation."""
    config = ModelConfig()
    geo = axisym.axisym_geometry(mesh, config)
    q = axisym.rest_state(geo, params.shape[0])
    _, jq, jv = axisym.jacobians(q, torch.zeros_like(q), params, geo, config)
    mass = axisym.coordinate_mass(params, geo)
    lam_k = torch.linalg.eigvals(-jq / mass[..., None]).abs().amax(-1)
    lam_d = torch.linalg.eigvals(-jv / mass[..., None]).abs().amax(-1)
    return 1.0 / torch.maximum(lam_k.sqrt(), lam_d)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def scipy_curve(params_row, mesh) -> float:
    """Seconds for one curve with scipy's BDF on the axisymmetric ODE (float64)."""
    from scipy.integrate import solve_ivp

    config = ModelConfig(floor=False)
    geo = axisym.axisym_geometry(mesh.to(dtype=torch.float64), config)
    p = params_row[None].double()
    d = geo.n_dof
    mass = axisym.coordinate_mass(p, geo)[0]
    mask = torch.ones(d, dtype=torch.float64)
    mask[geo.ztop] = 0.0

    def split(t, y):
        q = torch.from_numpy(y[:d].copy())[None]
        v = torch.from_numpy(y[d:].copy())[None]
        q[0, geo.ztop] = geo.radius - SPEED * t
        v[0, geo.ztop] = -SPEED
        return q, v

    def rhs(t, y):
        q, v = split(t, y)
        f = axisym.generalized_force(q, v, p, geo, config)[0]
        return np.concatenate([v[0].numpy() * mask.numpy(), (f / mass * mask).numpy()])

    def jac(t, y):
        q, v = split(t, y)
        _, jq, jv = axisym.jacobians(q, v, p, geo, config)
        m = (mask / mass)[:, None]
        top = np.concatenate([np.zeros((d, d)), np.diag(mask.numpy())], 1)
        bottom = np.concatenate([(m * jq[0]).numpy(), (m * jv[0]).numpy()], 1)
        return np.concatenate([top, bottom], 0)

    y0 = np.concatenate([axisym.rest_state(geo, 1)[0].numpy(), np.zeros(d)])
    y0[d + geo.ztop] = -SPEED
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, TRAVEL_UM / SPEED), y0, method="BDF", jac=jac, rtol=1e-4, atol=1e-6)
    if not sol.success:
        raise RuntimeError(f"scipy BDF failed: {sol.message}")
    return time.perf_counter() - start


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a smaller run of the same shape")
    ap.add_argument("--out", default="logs/bench", help="output folder (default logs/bench)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available here")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dtype = getattr(torch, args.dtype)
    mesh = build_mesh(12, 24, dtype=dtype, device=args.device)
    mesh64 = build_mesh(12, 24, dtype=torch.float64)
    gen = torch.Generator().manual_seed(args.seed)
    results: dict = {
        "device": args.device,
        "dtype": args.dtype,
        "dt_s": DEFAULT_DT,
        "travel_um": TRAVEL_UM,
        "speed_um_s": SPEED,
        "quick": args.quick,
    }

    # Accuracy against a converged RK4 reference. RK4 must resolve the stiffest mode, so the
    # test set is the least stiff of a larger random draw inside the bounds (most random sets
    # would need 1e6+ RK4 steps); the README states how far it reaches.
    n_sets = 4 if args.quick else 12
    cand = log_uniform(n_sets * 25, gen)
    h_rk4 = rk4_step_needed(cand, mesh64)
    order = torch.argsort(h_rk4, descending=True)[:n_sets]
    test_set = cand[order]
    h_ref = float(h_rk4[order].min()) * 0.5
    results["rk4_reference_steps"] = math.ceil(TRAVEL_UM / SPEED / h_ref)
    results["rk4_steps_needed_median_of_draw"] = float((TRAVEL_UM / SPEED / h_rk4).median())
    print(
        f"accuracy test set: the {n_sets} least stiff of {len(cand)} random in-bound sets; "
        f"reference RK4 dt = {h_ref:.2e} s ({results['rk4_reference_steps']} steps); the "
        f"median random set would need {results['rk4_steps_needed_median_of_draw']:.2e} steps"
    )
    ref, t_ref = timed(lambda: curve(test_set, mesh64, dt=h_ref, method="rk4").force)
    print(f"  reference took {t_ref:.0f} s")
    rows = []
    for dt in [1e-2, 5e-3, DEFAULT_DT, 1.25e-3, 6.25e-4]:
        got = curve(test_set.to(dtype), mesh, dt=dt).force.double().cpu()
        err = rms_rel(got, ref)
        fin = torch.isfinite(err)
        rows.append(
            {
                "dt_s": dt,
                "steps": math.ceil(TRAVEL_UM / SPEED / dt),
                "max_rel_error": float(err[fin].max()),
                "median_rel_error": float(err[fin].median()),
                "failed": int((~fin).sum()),
            }
        )
    results["step_error"] = rows
    results["max_rel_error_vs_reference"] = next(
        r["max_rel_error"] for r in rows if r["dt_s"] == DEFAULT_DT
    )
    print("dt (s)   steps   max err   median err   failed")
    for r in rows:
        print(
            f"{r['dt_s']:.2e}  {r['steps']:6d}  {100 * r['max_rel_error']:7.3f}%  {100 * r['median_rel_error']:8.3f}%  {r['failed']:4d}"
        )
    _plot_step_error(rows, out / "step_error.png")

    # Throughput of the batched semi-implicit step.
    batches = [1, 20, 200] if args.quick else [1, 20, 200, 1000]
    throughput = {}
    for b in batches:
        p = log_uniform(b, gen).to(dtype)
        res, sec = timed(lambda p=p: curve(p, mesh))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        throughput[b] = {
            "curves_per_s": b / sec,
            "seconds": sec,
            "peak_rss_mib": rss,
            "failed": int((res.status != 0).sum()),
        }
        print(
            f"batch {b:5d}: {b / sec:8.2f} curves/s ({sec:.1f} s), peak RSS {rss:.0f} MiB, "
            f"failed {throughput[b]['failed']}"
        )
    results["batched"] = throughput
    results["curves_per_s_batch200"] = throughput[200]["curves_per_s"]

    n_loop = 5 if args.quick else 20
    p = log_uniform(n_loop, gen).to(dtype)
    _, sec = timed(lambda: [curve(p[i : i + 1], mesh) for i in range(n_loop)])
    results["loop_curves_per_s"] = n_loop / sec
    results["ratio_vs_loop"] = results["curves_per_s_batch200"] / results["loop_curves_per_s"]
    print(
        f"loop of batch-1 runs: {results['loop_curves_per_s']:.2f} curves/s; batch 200 is "
        f"{results['ratio_vs_loop']:.1f}x faster"
    )

    n_scipy = 2 if args.quick else 5
    p = log_uniform(n_scipy, gen)
    secs = [scipy_curve(p[i], mesh64) for i in range(n_scipy)]
    results["scipy_curves_per_s"] = n_scipy / sum(secs)
    results["ratio_vs_scipy"] = results["curves_per_s_batch200"] / results["scipy_curves_per_s"]
    print(
        f"scipy BDF (same axisymmetric ODE, analytic Jacobian): {results['scipy_curves_per_s']:.2f} "
        f"curves/s; batch 200 is {results['ratio_vs_scipy']:.0f}x faster"
    )

    b_full = 4 if args.quick else 20
    p = log_uniform(b_full, gen).to(dtype)
    travel = 45.0 if args.quick else 90.0
    d = torch.linspace(0, travel, 10)
    _, sec = timed(lambda: simulate(p, SPEED, d, mesh, model="full"))
    full_rate = b_full / (sec * TRAVEL_UM / travel)
    results["full3d_curves_per_s"] = full_rate
    print(
        f"full 3-D model (CG), batch {b_full}: {full_rate:.3f} curves/s "
        f"(timed over the first {travel:.0f} µm, scaled to {TRAVEL_UM:.0f} µm)"
    )

    mesh_rows = {}
    for spec in ["6x12", "12x24", "12x36", "24x48"]:
        r, n = parse_mesh_spec(spec)
        m = build_mesh(r, n, dtype=dtype, device=args.device)
        b = 40 if args.quick else 200
        p = log_uniform(b, gen).to(dtype)
        _, sec = timed(lambda m=m, p=p: curve(p, m))
        mesh_rows[spec] = {"curves_per_s": b / sec, "batch": b}
        print(f"mesh {spec:>6}: {b / sec:8.2f} curves/s at batch {b}")
    results["mesh_cost"] = mesh_rows

    path = out / "benchmark.json"
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")


def _plot_step_error(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dts = [r["dt_s"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.loglog(dts, [100 * r["max_rel_error"] for r in rows], "o-", label="max over test set")
    ax.loglog(dts, [100 * r["median_rel_error"] for r in rows], "s-", label="median")
    ax.loglog(
        dts,
        [
            100 * r["median_rel_error"] * dt / dts[-1]
            for dt, r in zip(dts, [rows[-1]] * len(dts), strict=True)
        ],
        "k:",
        label="slope 1",
    )
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("time step (s)")
    ax.set_ylabel("RMS error / peak force (%)")
    ax.set_title("semi-implicit vs converged RK4, 12x24")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
