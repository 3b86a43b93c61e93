"""The seven model parameters (genes), their units and the GA's search bounds.

Units (the library's, chosen once): length µm, time s, force µN. Mass then comes in
µN·s²/µm, which is exactly 1 kg; damping in µN·s/µm (= N·s/m); stiffness in µN/µm
(= N/m); the compressibility κ in µm²/µN (1/κ is a bulk modulus in
µN/µm² = MPa).

Bounds, from the data's scale (peak forces ~1 mN = 1000 µN after 300–450 µm of travel at
100–120 µm/s, cell radius R = 350 µm, N = 290 membrane particles on the 12 × 24 mesh):

- ``m``: the embryo (~0.18 mg of water) spread over N particles is ~6e-10 kg each. The search
  spans 1e-10 … 1e-5 kg: from the physical value to masses large enough that inertia would
  show in a 4.5 s curve (the GA must be free to find that it does not).
- ``m_c``: the centre particle, same span.
- ``k1``: the whole cell's apparent stiffness is ~1000 µN / 400 µm ≈ 2.5 µN/µm; a membrane
  link acts in a network of ~N links, so 1e-3 … 1e2 µN/µm brackets it by decades each way.
- ``k2``: N centre links in parallel carry the radial load; 1e-4 … 1e1 µN/µm.
- ``b1``: N particles moving at ~v = 100 µm/s with force below ~1000 µN gives
  b1 ≲ 1000 / (N · 100) ≈ 0.03 µN·s/µm; 1e-6 … 1e-1.
- ``b2``: the interior is "more viscous than elastic"; 1e-5 … 1e0 µN·s/µm.
- ``kappa``: 1/κ from 1e-1 µN/µm² (a soft, leaky interior) up to 1e4 µN/µm² (beyond water's
  bulk modulus 2.2e3): κ in 1e-4 … 1e1 µm²/µN.

All genes are positive and searched in log space.

Mechanical extensions (:data:`MECHANICS`): six more columns a parameter row may carry,
``[batch, 13]``, each at its null (0) the baseline model exactly (``tau_r`` matters only
where ``k_r`` > 0). They are what the
mechanical candidate effects of :mod:`torchcell.diagnose.effects` fit; the simulator
(:mod:`torchcell.axisym`, :mod:`torchcell.axisym_kernel`) implements them:

- ``beta`` (–): strain-stiffening membrane links, tension ``k1 (l − L)(1 + β ε²)`` with the
  link's strain ``ε = (l − L)/L``;
- ``p0`` (µN/µm² = MPa): prestress, an internal pressure at rest carried by a tension in
  every membrane link (a constant pretension on top of its elastic tension, in the pattern
  that keeps the rest sphere exactly in equilibrium, :func:`torchcell.axisym.prestress_pattern`);
- ``c_h`` (µm/µN): holder compliance, a spring of stiffness ``1/c_h`` in series with the cell
  (the holding pipette's give). A series spring passes the same force wherever it sits, so
  it is put between the pipette's path and the top pole, which then moves freely;
- ``k_r`` (µN/µm) and ``tau_r`` (s): relaxation, a Maxwell arm (a spring ``k_r`` in series
  with a dashpot ``k_r tau_r``) beside every membrane link's spring, which makes the link a
  standard linear solid: stiffness ``k1 + k_r`` to a fast stretch, ``k1`` once it has
  relaxed for a few ``tau_r``. The arms' dashpot extensions are the model's internal
  variables (:attr:`torchcell.integrate.State.internal`);
- ``r_tip`` (µm): tip contact, the pipette's radius. The baseline pushes the top pole with
  a point: its neighbours are free to close over the pipette, and on the real fits' genes
  ring 1 comes to 3 µm from the axis, 300 µm above the tip. With ``r_tip`` > 0 the
  pipette's body (a frictionless cylinder of that radius above the tip) keeps every ring
  above the tip at ``ρ ≥ r_tip``: the rings that reach it rest on its wall and are held
  there, as rings on the floor are.
"""

from __future__ import annotations

import torch

GENES = ("m", "m_c", "k1", "k2", "b1", "b2", "kappa")
UNITS = {
    "m": "kg (= µN·s²/µm)",
    "m_c": "kg (= µN·s²/µm)",
    "k1": "µN/µm",
    "k2": "µN/µm",
    "b1": "µN·s/µm",
    "b2": "µN·s/µm",
    "kappa": "µm²/µN",
}
LOWER = {"m": 1e-10, "m_c": 1e-10, "k1": 1e-3, "k2": 1e-4, "b1": 1e-6, "b2": 1e-5, "kappa": 1e-4}
UPPER = {"m": 1e-5, "m_c": 1e-5, "k1": 1e2, "k2": 1e1, "b1": 1e-1, "b2": 1e0, "kappa": 1e1}

M, M_C, K1, K2, B1, B2, KAPPA = range(7)

MECHANICS = ("beta", "p0", "c_h", "k_r", "tau_r", "r_tip")
BETA, P0, C_H, K_R, TAU_R, R_TIP = range(7, 13)
N_EXTENDED = len(GENES) + len(MECHANICS)


def bounds(dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower [7], upper [7])`` in gene order."""
    lo = torch.tensor([LOWER[g] for g in GENES], dtype=dtype, device=device)
    hi = torch.tensor([UPPER[g] for g in GENES], dtype=dtype, device=device)
    return lo, hi


def make_params(dtype=torch.float64, device=None, **genes: float) -> torch.Tensor:
    """One parameter row ``[7]`` from keyword genes, e.g. ``make_params(m=1e-9, ..., kappa=1)``."""
    missing = [g for g in GENES if g not in genes]
    extra = [g for g in genes if g not in GENES]
    if missing or extra:
        raise ValueError(
            f"make_params needs exactly the genes {GENES}; missing {missing}, extra {extra}"
        )
    return torch.tensor([float(genes[g]) for g in GENES], dtype=dtype, device=device)


def log_uniform(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """``[n, 7]`` parameter sets drawn log-uniformly inside the bounds (on the CPU)."""
    lo, hi = bounds(dtype=dtype)
    u = torch.rand(n, len(GENES), generator=generator, dtype=dtype)
    return torch.exp(lo.log() + u * (hi.log() - lo.log()))


def check_params(params: torch.Tensor) -> None:
    """Raise ``ValueError`` unless ``params`` is ``[batch, 7]`` finite and positive, or
    ``[batch, 13]`` with the :data:`MECHANICS` columns finite and ≥ 0."""
    names = GENES + MECHANICS
    if params.ndim != 2 or params.shape[1] not in (len(GENES), N_EXTENDED):
        raise ValueError(
            f"params must be [batch, {len(GENES)}] ({', '.join(GENES)}) or [batch, "
            f"{N_EXTENDED}] (then {', '.join(MECHANICS)}); got {tuple(params.shape)}"
        )
    genes, extra = params[:, : len(GENES)], params[:, len(GENES) :]
    bad = ~torch.isfinite(params)
    bad[:, : len(GENES)] |= genes <= 0
    bad[:, len(GENES) :] |= extra < 0
    if bad.any():
        row, col = (int(i) for i in bad.nonzero()[0])
        want = "finite and positive" if col < len(GENES) else "finite and >= 0"
        raise ValueError(
            f"params must be {want}; row {row} gene {names[col]} is {params[row, col].item()}"
        )


def extend(params: torch.Tensor) -> torch.Tensor:
    """``[batch, 13]``: ``params`` with the :data:`MECHANICS` columns at their null (0) if
    it has none (``[batch, 7]``); an extended row as it is."""
    if params.shape[-1] == N_EXTENDED:
        return params
    return torch.cat([params, params.new_zeros(params.shape[0], len(MECHANICS))], 1)


def is_baseline(params: torch.Tensor) -> bool:
    """Whether every row's mechanical extensions are at their null (or absent); ``tau_r``
    is free there (it matters only where ``k_r`` > 0)."""
    active = [BETA, P0, C_H, K_R, R_TIP]
    return params.shape[-1] == len(GENES) or not bool(params[:, active].any())
