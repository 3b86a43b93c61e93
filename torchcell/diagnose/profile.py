"""The profile of an effect gene: is a small fitted effect the search's or the data's?

A joint refit (:mod:`torchcell.diagnose.joint`) returns one value of each effect gene per
fold. Where that value is small, two explanations differ in what they predict. If the
search stopped short (a local GA from a blind fit that had absorbed the effect, then a short
polish), a larger value with the baseline genes refitted to it fits the training curve
better than the arm's own fit. If the data do not prefer it (the embryos' scatter, the
noise), no larger value does.

The profile tells them apart: for each value on a grid, held on every fold, the fold's
baseline genes are refitted by Levenberg–Marquardt as criterion (a)'s carried refits are
(:func:`torchcell.diagnose.joint.held_refit`), from three starts, the better end kept: the before arm's genes, the effect arm's, and the
grid's previous point's (so that the profile is traced along the grid, each point starting
where the last one ended). Per value and fold it records the training MSE and the left-out
embryo's held-out RMSE (plain and of the shape, as :func:`torchcell.diagnose.gap.assess`
reads them). An effect with more than one gene has its other genes held at the arm's fit.

The profile is a likelihood profile on the training curve (an identifiability check in
the sense of Raue et al., Bioinformatics 2009), read on a coarse grid and never for an
interval: the residuals are correlated, so a χ² threshold on it would be miscalibrated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchcell import ga
from torchcell.diagnose import gap
from torchcell.diagnose.joint import JointFit, finished_refit, held_refit

# A profile point "beats the arm" on a fold where its training MSE is at least this much
# (%) below the arm's own fit: a search that stopped short, not a tie within the polish's
# tolerance.
BEATS_PCT = 10.0


@dataclass(frozen=True)
class Profile:
    """The profile of gene ``gene`` of effect ``effect`` over ``values [V]`` on the folds at
    ``speeds [F]``: per value and fold the training MSE (mN²) and the held-out RMSE (mN,
    plain and of the shape), each ``[V, F]``; ``genes [V, F, 7]`` the refitted baseline
    genes. ``fit``: the arm's own gene value ``[F]`` and its training MSE and held-out RMSEs
    ``[F]``; ``before``: the before arm's (the effect at its null)."""

    effect: str
    gene: str
    values: np.ndarray
    speeds: list[float]
    train_mse: np.ndarray
    heldout_rmse: np.ndarray
    shape_rmse: np.ndarray
    genes: np.ndarray
    fit: dict
    before: dict
    beats_pct: float = BEATS_PCT

    def folds_at(self, speed: float) -> list[int]:
        """The indices of the folds at ``speed``."""
        return [k for k, v in enumerate(self.speeds) if v == speed]

    def beats_fit(self) -> np.ndarray:
        """``[V, F]``: where the profile's training MSE is ``beats_pct`` % or more below
        the arm's own."""
        return self.train_mse <= (1 - self.beats_pct / 100) * self.fit["train_mse"][None, :]

    def as_dict(self) -> dict:
        out = {
            "effect": self.effect,
            "gene": self.gene,
            "values": self.values.tolist(),
            "speeds": self.speeds,
            "train_mse_mN2": self.train_mse.tolist(),
            "heldout_rmse_mN": self.heldout_rmse.tolist(),
            "shape_rmse_mN": self.shape_rmse.tolist(),
            "baseline_genes": self.genes.tolist(),
            "beats_fit": self.beats_fit().tolist(),
            "beats_pct": self.beats_pct,
        }
        for name, part in (("fit", self.fit), ("before", self.before)):
            out[name] = {k: np.asarray(v).tolist() for k, v in part.items()}
        return out


def arm_of(jf: JointFit, name: str, where: str = "the joint refit"):
    """The effect of ``jf``'s arm ``name``; a clear error, naming ``where``, if it has none."""
    if name not in jf.effects:
        raise ValueError(f"{where} has no arm {name!r}; its arms: {list(jf.effects)}")
    return jf.effects[name]


def gene_index(effect, gene: str) -> int:
    """The index of ``gene`` among ``effect``'s genes; a clear error if it has none such."""
    names = [g.name for g in effect.genes]
    if gene not in names:
        raise ValueError(f"effect {effect.name!r} has no gene {gene!r}; its genes: {names}")
    return names.index(gene)


def check_values(effect, gene: str, values) -> np.ndarray:
    """``values`` as an increasing array inside ``gene``'s bounds; a clear error otherwise."""
    g = effect.genes[gene_index(effect, gene)]
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or len(v) == 0:
        raise ValueError(f"profile of {gene}: give one or more values; got {values!r}")
    if not np.all(np.diff(v) > 0):
        raise ValueError(f"profile of {gene}: the values must increase; got {v.tolist()}")
    outside = v[(v < g.lower) | (v > g.upper)]
    if len(outside):
        raise ValueError(
            f"profile of {gene}: {outside.tolist()} outside its bounds [{g.lower}, {g.upper}]"
        )
    return v


def default_values(effect, gene: str, n: int = 5) -> np.ndarray:
    """The grid a profile of ``gene`` takes by default: for a gene whose null is its lower
    bound (a size), the null and ``n`` values spaced evenly on a log scale from a hundredth
    of the range to the upper bound (β: 0, 1, 3.16, 10, 31.6, 100); otherwise ``n + 1``
    values evenly over the bounds (log-spaced for a log gene)."""
    g = effect.genes[gene_index(effect, gene)]
    if g.log:
        return np.geomspace(g.lower, g.upper, n + 1)
    if g.null == g.lower:
        span = g.upper - g.lower
        return np.concatenate([[g.lower], g.lower + np.geomspace(span / 100, span, n)])
    return np.linspace(g.lower, g.upper, n + 1)


def profile_diagnosis(
    diag, out, effect: str, gene: str, values=None, iterations=None, device="cpu", log=print
) -> Profile:
    """The profile of ``gene`` of ``effect`` on the joint refit of a finished diagnosis
    (``diag``: an ``experiments/diagnose.py --out`` folder; its baseline fit and
    ``joint_checkpoint.pt`` are read, not written) into folder ``out``: ``profile.json``,
    ``profile.md`` and ``profile.png``, and ``profile_checkpoint.pt`` after each value
    (resumed on a rerun with the same settings). ``values``: the grid (default
    :func:`default_values`); ``iterations``: Levenberg–Marquardt per value (default: the
    joint refit's polish)."""
    from torchcell import figures
    from torchcell.runner import load_run

    diag, out = Path(diag), Path(out)
    report = diag / "report.json"
    loocv = json.loads(report.read_text())["baseline_fit"] if report.exists() else diag / "loocv"
    results, problem = load_run(loocv, device)
    base = gap.baseline(problem, results["folds"])
    jf, refit = finished_refit(base, diag / "joint_checkpoint.pt", log=lambda *_: None)
    arm = arm_of(jf, effect, f"{diag}: its joint refit")
    values = default_values(arm, gene) if values is None else check_values(arm, gene, values)
    if iterations is None:
        iterations = refit["polish"]
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        "diagnosis": str(diag.resolve()),
        "effect": effect,
        "gene": gene,
        "values": values.tolist(),
        "iterations": iterations,
    }
    checkpoint = out / "profile_checkpoint.pt"
    done = None
    if checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        if state["settings"] != settings:
            raise ValueError(
                f"{checkpoint}: a checkpoint of another profile ({state['settings']}); "
                "remove it or use another --out"
            )
        done = state["points"]
        log(f"profile: resumed after {len(done)} of {len(values)} values")

    def save(points):
        tmp = checkpoint.with_suffix(".tmp")
        torch.save({"settings": settings, "points": points}, tmp)
        tmp.replace(checkpoint)

    p = profile(jf, effect, gene, values, iterations, log, done=done, save=save)
    (out / "profile.json").write_text(json.dumps({**settings, **p.as_dict()}, indent=2))
    (out / "profile.md").write_text(markdown(p, str(diag / "joint_checkpoint.pt")))
    figures.profile_figure(p, out / "profile.png")
    return p


def heldout(base: gap.Baseline, effect, genes: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Per fold the left-out embryo's held-out RMSE ``[F]`` (mN) of ``base`` with ``effect``'s
    genes ``genes [F, g]``, plain and of the shape (as :func:`gap.assess` reads them)."""
    folds = base.problem.folds
    predicted = [p for (p,) in gap._heldout_predictions(effect, [(base, genes)])]
    plain = [gap._heldout_rmse(f, p) for f, p in zip(folds, predicted, strict=True)]
    shape = [gap._heldout_rmse(f, p, scaled=True) for f, p in zip(folds, predicted, strict=True)]
    return np.array(plain), np.array(shape)


def profile(
    jf: JointFit, name: str, gene: str, values, iterations: int, log=print, done=None, save=None
) -> Profile:
    """The profile of gene ``gene`` of the arm ``name`` of ``jf`` over ``values`` (module
    docstring), ``iterations`` of Levenberg–Marquardt per point.

    ``done``: the points of an interrupted profile of the same settings (a list of dicts as
    ``save`` receives them), taken as they are; ``save(points)`` is called after each point."""
    arm = arm_of(jf, name)
    i = gene_index(arm, gene)
    values = check_values(arm, gene, values)
    problem = jf.before.problem
    points = list(done or [])
    for v in values[len(points) :]:
        held = jf.values[name].clone()
        held[:, i] = float(v)
        starts = [ga.encode(torch.as_tensor(p["genes"]), problem.lower, problem.upper)
                  .clamp(0.0, 1.0) for p in points[-1:]]  # fmt: skip
        later = ["the arm's genes", "the previous value"][: 1 + len(starts)]
        base, _, mse = held_refit(jf, name, held, iterations, log, starts=starts, later=later)
        plain, shape = heldout(base, arm, held)
        points.append(
            {
                "value": float(v),
                "train_mse": mse.numpy(),
                "heldout": plain,
                "shape": shape,
                "genes": base.params.numpy(),
            }
        )
        log(
            f"profile: {gene} = {v:g}: mean training MSE {mse.mean():.3g} mN², "
            f"held-out RMSE {plain.mean():.4f} mN"
        )
        if save is not None:
            save(points)
    null = arm.null(len(problem.folds)).to(jf.values[name])
    fit_plain, fit_shape = heldout(jf.after[name], arm, jf.values[name])
    before_plain, before_shape = heldout(jf.before, arm, null)
    return Profile(
        effect=name,
        gene=gene,
        values=values,
        speeds=[f.speed for f in problem.folds],
        train_mse=np.stack([p["train_mse"] for p in points]),
        heldout_rmse=np.stack([p["heldout"] for p in points]),
        shape_rmse=np.stack([p["shape"] for p in points]),
        genes=np.stack([p["genes"] for p in points]),
        fit={
            "value": jf.values[name][:, i].numpy(),
            "train_mse": jf.mse[name].numpy(),
            "heldout": fit_plain,
            "shape": fit_shape,
        },
        before={"train_mse": jf.mse[None].numpy(), "heldout": before_plain, "shape": before_shape},
    )


def markdown(p: Profile, source: str) -> str:
    """``p`` in words and tables: per speed, where the profile beats the arm's own fit and
    what each held value does to the left-out embryos."""
    lines = [
        f"# Profile of {p.effect}'s {p.gene}",
        "",
        f"Joint refit: `{source}`. At each value, held on every fold, the fold's baseline genes "
        "were refitted by Levenberg–Marquardt from the before arm, the effect arm and the "
        "previous value, the better end kept (torchcell/diagnose/profile.py). A value *beats "
        f"the arm* on a fold where its training MSE is at least {p.beats_pct:g} % below the "
        "arm's own fit: the search stopped short of it.",
        "",
    ]
    beats = p.beats_fit()
    for s in sorted(set(p.speeds)):
        idx = p.folds_at(s)
        n = len(idx)
        fit, before = p.fit, p.before
        best = p.values[p.train_mse[:, idx].argmin(0)]
        won = beats[:, idx].any(0)
        lines += [
            f"## {s:g} µm/s ({n} folds)",
            "",
            f"- The arm's own {p.gene}: median {np.median(fit['value'][idx]):.3g} "
            f"(range {fit['value'][idx].min():.3g}–{fit['value'][idx].max():.3g}).",
            f"- The profile's lowest training MSE lies at {p.gene} "
            + ", ".join(f"{v:g} on {int((best == v).sum())}" for v in p.values if (best == v).any())
            + f" of the {n} folds.",
            f"- Some value beats the arm on **{int(won.sum())} of {n}** folds"
            + (f" ({_fold_values(p, beats, idx)})." if won.any() else "."),
            "",
            f"| {p.gene} | folds beating the arm | training MSE / the arm's own, median | "
            "held-out RMSE, mean (mN) | held-out gain over before (paired p) | "
            "shape gain over before (paired p) |",
            "|---|---|---|---|---|---|",
            _row("before (null)", None, before["train_mse"][idx] / fit["train_mse"][idx],
                 before["heldout"][idx], before, idx),
            _row(f"the arm's own (median {np.median(fit['value'][idx]):.3g})", None,
                 np.ones(n), fit["heldout"][idx], before, idx, fit["shape"][idx]),
        ]  # fmt: skip
        for v in range(len(p.values)):
            lines.append(
                _row(f"{p.values[v]:g}", int(beats[v, idx].sum()),
                     p.train_mse[v, idx] / fit["train_mse"][idx], p.heldout_rmse[v, idx],
                     before, idx, p.shape_rmse[v, idx])
            )  # fmt: skip
        lines.append("")
    lines.append("Figure: `profile.png`.")
    return "\n".join(lines) + "\n"


def _fold_values(p: Profile, beats: np.ndarray, idx) -> str:
    """Per fold that some value beats the arm on, the values that do."""
    out = []
    for k in idx:
        vals = p.values[beats[:, k]]
        if len(vals):
            out.append(f"fold {k}: {', '.join(f'{v:g}' for v in vals)}")
    return "; ".join(out)


def _row(label, n_beat, ratio, heldout_rmse, before, idx, shape=None) -> str:
    """A table row; ``shape`` ``None`` for the before arm itself (no gain over itself)."""

    def gain(key, after):
        g, p = gap._gain(before[key][idx], after)
        return f"{g:.2f} % ({p:.2g})"

    cells = [
        label,
        "–" if n_beat is None else str(n_beat),
        f"{np.median(ratio):.3g}",
        f"{heldout_rmse.mean():.4f}",
        "–" if shape is None else gain("heldout", heldout_rmse),
        "–" if shape is None else gain("shape", shape),
    ]
    return "| " + " | ".join(cells) + " |"
