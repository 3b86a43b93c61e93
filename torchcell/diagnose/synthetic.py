"""Synthetic indentation datasets with one hidden effect, for validating the diagnosis blind.

:func:`make_dataset` simulates a cohort in the data schema (``speed_um_s, embryo, time_ms,
deformation_um, force_mN``) from baseline genes per speed, with

- per-embryo parameter scatter: the stiffness, damping and compressibility genes of each
  embryo are the baseline's times ``exp(σ z)``, ``z ~ N(0, 1)``;
- a penetration depth per embryo drawn like the real ones' (mean ± sd per speed), after
  which the force collapses (so the pre-processing cuts the curve as it cuts real ones).
  Where an embryo's simulated cell fails before that depth (most often the pipette drives
  the top pole through the centre particle, near 500 µm for the real fit's 100 µm/s genes:
  :func:`torchcell.axisym.collapsed`), it penetrates at its last good sample instead: the
  model has no force beyond it;
- correlated noise like the real residuals': AR(1) with lag-1 correlation ``phi`` and
  marginal sd ``noise_mN`` at the samples (~13 Hz, as in the data);
- samples on one of two clocks (:data:`SAMPLINGS`): ``"uniform"``, every 75 ms with
  ±8 ms jitter (every cohort before the real clock was added), or ``"recorded"``, the real
  records' clock: a cycle of four 80 ms intervals and one of 70 ms at a random place in the
  cycle, ±1 ms, the first interval 20-85 ms (``data/zebrafish_indentation.csv``: median
  80 ms, mean 77.1-78.1 ms per embryo). The pre-processing's 5-sample moving average has
  its zero at 2.67 Hz on the first and at 2.56 Hz on the second (five samples span 390 ms);
- one hidden effect: a catalogue effect (:mod:`torchcell.diagnose.effects`) with given
  gene values — an output effect applied to the simulated force, a mechanical one
  simulated (the same values in every embryo) — ``"softening"`` (outside the
  catalogue: the force eased by a fraction ``s`` over the last quarter before
  penetration), or none;
- optionally a second, output effect ``beside`` that every speed's embryos carry, applied
  to the curve before the hidden one's transform (a touch-point error at every speed with
  a ripple of one speed's recordings on top): the precedence of an effect at every speed
  over one at some speeds, and the later rounds that build on either.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from torchcell.diagnose.effects import Curve, compose, get
from torchcell.mesh import Mesh
from torchcell.params import B1, B2, GENES, K1, K2, KAPPA
from torchcell.simulate import simulate

DEPTH_UM = {100.0: (444.0, 67.0), 120.0: (380.0, 26.0)}  # the real data's mean ± sd
SAMPLE_MS = 75.0  # the uniform clock
RECORDED_CYCLE_MS = (80.0, 80.0, 80.0, 80.0, 70.0)  # the real records' sample intervals
SAMPLINGS = ("uniform", "recorded")
OUT_OF_CATALOGUE = ("softening",)

# The validation's hidden effects and their strengths (experiments/validate_diagnosis.py).
# "clear": a strength of LADDER at which the baseline fit leaves enough for criterion (a)
# (experiments/absorption.py): first >= 0.025 mN RMS at both speeds under the fixed 5 % it
# asked (logs/absorption; stiffening's at 100 µm/s only); the two added below at its 1 %
# floor, 0.009 mN.
STRENGTHS = {
    "offset": {"weak": {"d0": 8.0, "F0": 0.015}, "strong": {"d0": 20.0, "F0": 0.04}},
    "sensor_filter": {"weak": {"tau": 0.05}, "strong": {"tau": 0.2}},
    "periodic_disturbance": {
        "weak": {"A": 0.02, "f": 1.5, "phi": 0.5},
        "strong": {"A": 0.05, "f": 1.5, "phi": 0.5},
        "clear": {"A": 0.08, "f": 1.5, "phi": 0.5},
    },
    "softening": {"strong": {"s": 0.3}},
    # Mechanical effects (after the others, so that the earlier cohorts keep their seeds).
    # Strong: the held-out RMS change is about that of the strong offset, 0.04 mN, at the
    # slower speed; p0 = 7e-4 already folds the 6 x 12 truth mesh under the deepest curves.
    "stiffening": {"weak": {"beta": 15.0}, "strong": {"beta": 50.0}, "clear": {"beta": 100.0}},
    "prestress": {"weak": {"p0": 2e-4}, "strong": {"p0": 5e-4}},
    "holder_compliance": {"weak": {"c_h": 0.01}, "strong": {"c_h": 0.03}},
    # k_r 0.1 µN/µm relaxing in 1 s changes the best real fits' curves by 0.040 / 0.044 mN
    # RMS at 100 / 120 µm/s (6 x 12), k_r 0.03 by 0.013 / 0.014.
    "relaxation": {"weak": {"k_r": 0.03, "tau_r": 1.0}, "strong": {"k_r": 0.1, "tau_r": 1.0}},
    # Below the noise at any physical radius: r_tip 30 / 60 µm changes the best real fits'
    # curves by 0.0004-0.0008 / 0.004-0.005 mN RMS on 6 x 12 (0.003 / 0.012 on 12 x 24).
    "tip_contact": {"weak": {"r_tip": 30.0}, "strong": {"r_tip": 60.0}},
}
# Clear under criterion (a)'s 1 % floor (the absorption study's --clear-mN 0.009 mN,
# logs/absorption_floor1): the baseline fit leaves 0.017 mN of a 0.1 mN force offset and
# 0.010-0.016 mN of k_r 0.6 at both speeds. Listed last among the cohorts
# (COHORTS_ADDED_LATER), so that the earlier cohorts keep their seeds.
STRENGTHS["offset"]["clear"] = {"d0": 0.0, "F0": 0.1}
STRENGTHS["relaxation"]["clear"] = {"k_r": 0.6, "tau_r": 1.0}
COHORTS_ADDED_LATER = (("offset", "clear"), ("relaxation", "clear"))
# "masked": a ripple near the zero of the pre-processing's 5-sample moving average, which
# keeps of a 2.4 Hz sine 12 % on the uniform clock and 7 % on the recorded one, as on the
# real records (tests/test_diagnose_synthetic.py). Modelled on the real 120 µm/s records' (the
# diagnosis's raw-ripple scan, torchcell/diagnose/ripple.py: 2.41 Hz, 0.10 mN, the same
# phase at contact in every embryo, cos phase −2.36 rad, i.e. sin phase 5.49 rad). To be
# diagnosed with --smooth-window 1 (the raw force) and 5, to show what the smoothing hides.
STRENGTHS["periodic_disturbance"]["masked"] = {"A": 0.1, "f": 2.4, "phi": 5.49}

# Rising strengths of each hidden effect, inside its fitted bounds, for the absorption
# study (experiments/absorption.py): how much of it the baseline can mimic. Prestress stops
# below 7e-4 MPa, which folds the 6 x 12 truth mesh under the deepest curves.
LADDER = {
    # The offset: the validation's pairs, then the shift and the force offset alone (a shift
    # of the same sign as F0 partly cancels it).
    "offset": [
        {"d0": d0, "F0": f0}
        for d0, f0 in ((8, 0.015), (20, 0.04), (30, 0.08), (30, 0), (-30, 0), (0, 0.05), (0, 0.1))
    ],
    "sensor_filter": [{"tau": tau} for tau in (0.05, 0.2, 0.3, 0.45)],
    "periodic_disturbance": [{"A": a, "f": 1.5, "phi": 0.5} for a in (0.02, 0.035, 0.05, 0.08)],
    "softening": [{"s": s} for s in (0.1, 0.3, 0.5)],
    "stiffening": [{"beta": beta} for beta in (15.0, 50.0, 75.0, 100.0)],
    "prestress": [{"p0": p0} for p0 in (2e-4, 4e-4, 5e-4, 6.5e-4)],
    "holder_compliance": [{"c_h": c} for c in (0.01, 0.03, 0.06, 0.1)],
    "relaxation": [{"k_r": k, "tau_r": 1.0} for k in (0.03, 0.1, 0.3, 0.6)],
    "tip_contact": [{"r_tip": r} for r in (30.0, 60.0)],
}


def generating_genes(loocv: Path) -> dict[float, torch.Tensor]:
    """The genes a validation cohort is made from: per speed, the genes of the fold of the
    finished LOOCV fit in ``loocv`` (its ``results.json``) with the lowest training error."""
    rows = json.loads((Path(loocv) / "results.json").read_text())["folds"]
    base = {}
    for speed in sorted({float(r["speed_um_s"]) for r in rows}):
        best = min(
            (r for r in rows if float(r["speed_um_s"]) == speed), key=lambda r: r["train_mse_mN2"]
        )
        base[speed] = torch.tensor([best[g] for g in GENES], dtype=torch.float64)
    return base


def sample_times(duration_ms: float, rng: np.random.Generator, sampling: str):
    """Sample times (ms from contact) on the clock ``sampling`` (module docstring): every
    sample up to ``duration_ms``, their number ``n_in``, and 6 more after it."""
    if sampling == "uniform":
        n_in = int(duration_ms / SAMPLE_MS) + 1
        times = np.arange(n_in + 6) * SAMPLE_MS
        times[1:] += rng.uniform(-8, 8, len(times) - 1)
        return times, n_in
    if sampling != "recorded":
        raise ValueError(f"sampling: expected one of {SAMPLINGS}, got {sampling!r}")
    n = int(duration_ms / min(RECORDED_CYCLE_MS)) + 8
    cycle = np.roll(RECORDED_CYCLE_MS, -int(rng.integers(len(RECORDED_CYCLE_MS))))
    steps = np.resize(cycle, n - 1) + rng.integers(-1, 2, n - 1)
    steps[0] = rng.uniform(20.0, 85.0)
    times = np.concatenate([[0.0], np.cumsum(steps)])
    n_in = int(np.searchsorted(times, duration_ms, side="right"))
    return times[: n_in + 6], n_in


def _softening(d: np.ndarray, force: np.ndarray, depth: float, s: float) -> np.ndarray:
    ease = 1.0 / (1.0 + np.exp(-(d - 0.75 * depth) / (0.05 * depth)))
    return force * (1.0 - s * ease)


def make_dataset(
    base_genes: dict[float, torch.Tensor],
    mesh: Mesh,
    effect: str | None,
    values: dict[str, float] | None,
    seed: int,
    n_embryos: int = 10,
    scatter: float = 0.15,
    noise_mN: float = 0.02,
    phi: float = 0.7,
    dt: float = 2.5e-3,
    depth_um: dict[float, tuple[float, float]] | None = None,
    effect_speeds: Sequence[float] | None = None,
    sampling: str = "uniform",
    beside: tuple[str, dict[str, float]] | None = None,
) -> pd.DataFrame:
    """A cohort of ``n_embryos`` per speed of ``base_genes`` (``{speed: [7]}``) with the
    hidden ``effect`` at ``values`` (module docstring); penetration depths per speed drawn
    from ``depth_um`` (``{speed: (mean, sd)}`` in µm; default the real data's,
    :data:`DEPTH_UM`). ``effect_speeds``: the speeds whose embryos carry the effect
    (default every speed; the others are made at its null, with the same random draws).
    ``sampling``: the clock of the samples, one of :data:`SAMPLINGS`. ``beside``: ``(name,
    values)`` of an output effect that every speed's embryos carry as well (module
    docstring); it draws nothing, so the cohort's random draws are those without it."""
    if sampling not in SAMPLINGS:
        raise ValueError(f"make_dataset: sampling {sampling!r}; expected one of {SAMPLINGS}")
    second = None if beside is None else get(beside[0])
    if second is not None and second.kind != "output":
        raise ValueError(
            f"make_dataset: beside {second.name!r} is {second.kind}; expected an output effect"
        )
    if second is not None and effect == second.name:
        raise ValueError(f"make_dataset: beside {second.name!r} is the hidden effect itself")
    rng = np.random.default_rng(seed)
    speeds = sorted(base_genes)
    if effect_speeds is not None and not set(effect_speeds) <= set(speeds):
        raise ValueError(
            f"make_dataset: effect_speeds {sorted(effect_speeds)} not among the speeds {speeds}"
        )
    carries = set(speeds if effect_speeds is None else effect_speeds)
    rows, genes, speed_of, depth_of = [], [], [], []
    for speed in speeds:
        mean, sd = (depth_um or DEPTH_UM).get(speed, DEPTH_UM[100.0])
        for _ in range(n_embryos):
            g = base_genes[speed].clone().double()
            for j in (K1, K2, B1, B2, KAPPA):
                g[j] *= math.exp(scatter * rng.standard_normal())
            genes.append(g)
            speed_of.append(speed)
            depth_of.append(float(np.clip(rng.normal(mean, sd), 0.5 * mean, 1.5 * mean)))
    params = torch.stack(genes)
    hidden = get(effect) if effect is not None and effect not in OUT_OF_CATALOGUE else None
    if hidden is not None:
        hidden_values = torch.tensor([[values[g.name] for g in hidden.genes]], dtype=torch.float64)
        if hidden.kind == "mechanical":
            at = torch.tensor([s in carries for s in speed_of])[:, None]
            own = torch.where(at, hidden_values, hidden.null())
            params = torch.cat([params, hidden.mechanics(own)], 1)
    if second is not None:
        beside_values = torch.tensor(
            [[beside[1][g.name] for g in second.genes]], dtype=torch.float64
        )
    t_end = max(d / s for d, s in zip(depth_of, speed_of, strict=True)) * 1.1
    t = torch.arange(0, math.ceil(t_end / dt) + 1, dtype=torch.float64) * dt
    speed_t = torch.tensor(speed_of, dtype=torch.float64)
    result = simulate(params, speed_t, speed_t[:, None] * t[None, :], mesh, dt=dt)
    force_all = result.force.double().cpu() / 1000.0
    for i, (speed, depth) in enumerate(zip(speed_of, depth_of, strict=True)):
        times, n_in = sample_times(depth / speed * 1000, rng, sampling)
        d = speed * times / 1000.0
        noise = np.empty(len(d))  # drawn in full, whatever is cut below
        noise[0] = rng.standard_normal()
        for k in range(1, len(d)):
            noise[k] = phi * noise[k - 1] + math.sqrt(1 - phi**2) * rng.standard_normal()
        curve = Curve(speed, t, force_all[i], torch.tensor(d))  # NaN after a failure
        parts = [] if second is None else [(second, beside_values)]
        if hidden is not None and hidden.kind == "output" and speed in carries:
            parts.append((hidden, hidden_values))
        if parts:  # an output effect, or the beside one and then it
            made = parts[0][0] if len(parts) == 1 else compose(parts[0][0], parts[1][0])
            f = made.apply(curve, torch.cat([v for _, v in parts], 1))[0].numpy()
        else:  # no effect, a mechanical one (already in the simulation) or the softening
            f = np.interp(d, speed * t.numpy(), curve.force_mN.numpy())
        failed = ~np.isfinite(f[:n_in])
        if failed.any():  # the cell failed before the depth: it penetrates at its last sample
            n_in = int(np.argmax(failed))
            if n_in < 2:
                raise ValueError(
                    f"make_dataset: embryo {i % n_embryos + 1} at {speed:g} µm/s: its simulated "
                    f"cell failed (status {int(result.status[i])}) before its second sample"
                )
            depth = float(d[n_in - 1])
            times, d, f, noise = times[: n_in + 6], d[: n_in + 6], f[: n_in + 6], noise[: n_in + 6]
        if effect in OUT_OF_CATALOGUE and speed in carries:
            f = _softening(d, f, depth, values["s"])
        f = f + noise_mN * noise
        f[0] = 0.0
        peak = f[n_in - 1]
        f[n_in:] = peak * np.linspace(0.25, 0.1, len(d) - n_in)  # penetration: the force collapses
        embryo = i % n_embryos + 1
        for tm, dd, ff in zip(times, d, f, strict=True):
            rows.append((speed, embryo, round(float(tm)), float(dd), float(ff)))
    frame = pd.DataFrame(
        rows, columns=["speed_um_s", "embryo", "time_ms", "deformation_um", "force_mN"]
    )
    frame["speed_um_s"] = frame["speed_um_s"].map(lambda s: int(s) if float(s).is_integer() else s)
    return frame
