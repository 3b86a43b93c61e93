"""The thesis's figure 3-4: the membrane during an injection, 3-D view and x–z projection.

    python experiments/plot_shapes.py --out logs/shapes [--mesh 12x24] [--depth 400]
        [--model axisymmetric|full] [--device cpu]

Writes OUT/shapes.png. The parameter set is a plausible one (see --help); the shapes are
the simulator's, not fitted.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchcell.mesh import build_mesh, parse_mesh_spec  # noqa: E402
from torchcell.params import make_params  # noqa: E402
from torchcell.simulate import simulate  # noqa: E402

GENES = dict(m=6e-10, m_c=6e-10, k1=1.0, k2=0.1, b1=1e-3, b2=1e-2, kappa=0.1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--mesh", default="12x24", help="RINGSxPER_RING (default 12x24)")
    ap.add_argument("--depth", type=float, default=400.0, help="final deformation, µm")
    ap.add_argument("--speed", type=float, default=100.0, help="pipette speed, µm/s")
    ap.add_argument("--model", default="axisymmetric", choices=["axisymmetric", "full"])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = ap.parse_args(argv)
    rings, per_ring = parse_mesh_spec(args.mesh)
    mesh = build_mesh(rings, per_ring, dtype=torch.float64, device=args.device)
    times = [f * args.depth / args.speed for f in (0.0, 0.25, 0.5, 0.75, 1.0)]
    res = simulate(
        make_params(**GENES)[None],
        args.speed,
        [args.depth],
        mesh,
        model=args.model,
        position_times=times,
    )
    if res.status[0] != 0:
        raise SystemExit(f"the simulation failed (status {int(res.status[0])})")
    x = res.positions[0, :, : mesh.n_membrane].cpu()  # [T, N, 3]

    fig = plt.figure(figsize=(11, 5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    last = x[-1]
    ax3.scatter(last[:, 0], last[:, 1], last[:, 2], s=4, c=last[:, 2], cmap="viridis")
    ax3.set_title(f"3-D view at d = {args.depth:.0f} µm ({args.mesh})")
    ax3.set_xlabel("x (µm)"), ax3.set_ylabel("y (µm)"), ax3.set_zlabel("z (µm)")
    ax = fig.add_subplot(1, 2, 2)
    meridian = torch.cat(
        [torch.tensor([0]), torch.arange(1, mesh.bottom, per_ring), torch.tensor([mesh.bottom])]
    )
    opposite = torch.arange(1 + per_ring // 2, mesh.bottom, per_ring)
    for t, frame in zip(times, x, strict=True):
        line = torch.cat([frame[meridian], frame[opposite].flip(0), frame[:1]])
        ax.plot(
            line[:, 0], line[:, 2], "-o", ms=2, label=f"t = {t:.1f} s, d = {args.speed * t:.0f} µm"
        )
    ax.axhline(-mesh.radius, color="grey", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (µm)"), ax.set_ylabel("z (µm)")
    ax.set_title("x–z projection over the injection")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "shapes.png", dpi=110)
    print(f"wrote {out / 'shapes.png'}")


if __name__ == "__main__":
    main()
