"""A resumable leave-one-out run: the GA loop with checkpoints, TensorBoard and outputs.

Everything is written under one ``logdir``::

    checkpoint.pt            after every generation and after the polish (atomic: written
                             aside, then renamed)
    tb/speed100/fold03/ …    TensorBoard, one run per fold: fitness/best, fitness/mean per
                             generation; test/rmse_mN, test/baseline_rmse_mN and an image
                             of the prediction at the end
    results.csv, results.json, figures/*.png

A run refuses a ``logdir`` that holds a previous run unless asked to ``resume`` it (the
settings must match the checkpoint's) or ``force`` (which deletes only the files above).
Ctrl-C saves the last complete generation and says how to resume; a resumed run ends
exactly where an uninterrupted one would (the GA's generators are in the checkpoint).

Two settings go beyond the thesis's single GA per fold (both off by default, so the
thesis preset is unchanged):

- ``restarts``: independent GA runs per fold (each its own generator; restart 0 is the
  run the default gives). A GA population collapses into one basin; on synthetic cohorts
  a 12 × 15 GA put about half the folds in a basin whose training MSE is 100× that of the
  best one, and the restarts of a fold land in different basins;
- ``polish``: Levenberg–Marquardt iterations (:mod:`torchcell.polish`) from every
  restart's winner, all in one batch. Each fold keeps the restart whose polished genes fit
  its training target best. Every start comes from the fold's own data, so the held-out
  embryo stays out of its fit.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from torchcell import figures
from torchcell.data import load_indentation_series, preprocess
from torchcell.forces import ModelConfig
from torchcell.ga import GAConfig, Search
from torchcell.loocv import Problem, evaluate_folds, make_folds, summarize_speed
from torchcell.mesh import build_mesh, parse_mesh_spec
from torchcell.params import GENES
from torchcell.polish import levenberg_marquardt

OUTPUTS = ("checkpoint.pt", "results.csv", "results.json", "tb", "figures")


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """Everything that decides a run's result (checked on resume). The device is not in
    it: a run may resume on another device (its floats may then differ slightly)."""

    data: str
    data_sha256: str
    speeds: tuple[float, ...] = (100.0, 120.0)
    mesh: str = "12x24"
    centre: bool = True
    ga: GAConfig = GAConfig()
    seed: int = 0
    n_points: int = 40
    dt: float = 2.5e-3
    dtype: str = "float32"
    restarts: int = 1
    polish: int = 0
    smooth_window: int = 5  # the pre-processing's moving average (samples; 1: raw force)

    def __post_init__(self):
        if self.restarts < 1 or self.polish < 0:
            raise ValueError(
                f"RunSettings: need restarts >= 1 and polish >= 0; got {self.restarts}, "
                f"{self.polish}"
            )
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise ValueError(
                f"RunSettings: smooth_window must be an odd integer >= 1; got {self.smooth_window}"
            )

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["speeds"] = list(self.speeds)
        return d


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _atomic_write(path: Path, write) -> None:
    """``write(file)`` into a temporary file beside ``path``, then rename it over ``path``."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _save_checkpoint(
    path: Path, settings: RunSettings, state: dict, elapsed: float, polish=None
) -> None:
    payload = {"settings": settings.as_dict(), "search": state, "elapsed_s": elapsed}
    if polish is not None:
        payload["polish"] = polish
    _atomic_write(path, lambda f: torch.save(payload, f))


def _prepare_logdir(logdir: Path, settings: RunSettings, resume: bool, force: bool):
    """The checkpoint to resume from (or ``None``), after the overwrite checks."""
    if resume and force:
        raise ValueError("--resume and --force exclude each other")
    existing = [name for name in OUTPUTS if (logdir / name).exists()]
    checkpoint = logdir / "checkpoint.pt"
    if resume:
        if not checkpoint.exists():
            raise ValueError(f"--resume: no checkpoint at {checkpoint}")
        saved = torch.load(checkpoint, weights_only=False)
        # A setting added after the checkpoint was written has its default there.
        theirs = {**RunSettings(data="", data_sha256="").as_dict(), **saved["settings"]}
        ours = settings.as_dict()
        diff = [k for k in ours if theirs.get(k) != ours[k]]
        if diff:
            detail = "; ".join(f"{k}: checkpoint {theirs.get(k)!r}, now {ours[k]!r}" for k in diff)
            raise ValueError(f"--resume: {checkpoint} was made with other settings ({detail})")
        return saved
    if existing and not force:
        raise ValueError(
            f"{logdir} already holds a run ({', '.join(existing)}); pass --resume to continue "
            "it or --force to replace it"
        )
    for name in existing:
        target = logdir / name
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    return None


def load_folds(settings: RunSettings):
    """The leave-one-out folds of a run's data file and speeds."""
    series = load_indentation_series(settings.data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the data summary reports what preprocessing removed
        curves = [p.series for p in preprocess(series, smooth_window=settings.smooth_window)]
    return make_folds(curves, settings.speeds, settings.n_points, settings.smooth_window)


def problem_of(settings: RunSettings, device: str = "cpu") -> Problem:
    """The fitness :class:`Problem` of a run's settings: its folds, on its mesh and dtype."""
    rings, per_ring = parse_mesh_spec(settings.mesh)
    mesh = build_mesh(
        rings, per_ring, centre=settings.centre, dtype=getattr(torch, settings.dtype), device=device
    )
    return Problem(load_folds(settings), mesh, ModelConfig(), settings.dt)


def load_run(logdir, device: str = "cpu") -> tuple[dict, Problem]:
    """A finished run's ``results.json`` and the :class:`Problem` of its settings (its folds
    and mesh, on ``device``): what an analysis of the fits needs."""
    path = Path(logdir) / "results.json"
    if not path.exists():
        raise ValueError(f"{path} not found (run experiments/fit_loocv.py first)")
    results = json.loads(path.read_text())
    s = results["settings"]
    settings = RunSettings(**{**s, "speeds": tuple(s["speeds"]), "ga": GAConfig(**s["ga"])})
    return results, problem_of(settings, device)


# Restart r of a fold searches with key fold.key + r · RESTART_KEY (restart 0: the fold's
# own key, as without restarts). Generators are seeded with seed · 1_000_003 + key, so a
# restart's stream can coincide with that of another fold's run at another seed; within
# one run every stream is distinct.
RESTART_KEY = 1_000_000


def _fold_history(search: Search, n_folds: int) -> tuple[list[list[float]], list[list[float]]]:
    """Per fold, the best (over its restarts) and the mean (of its restarts' means) fitness
    per generation; a restart that stopped early keeps its last value."""

    def at(history, g):
        return history[min(g, len(history) - 1)]

    best, mean = [], []
    for k in range(n_folds):
        runs = [i for i in range(k, search.n_folds, n_folds) if search.best[i]]
        length = max((len(search.best[i]) for i in runs), default=0)
        best.append([min(at(search.best[i], g) for i in runs) for g in range(length)])
        mean.append([float(np.mean([at(search.mean[i], g) for i in runs])) for g in range(length)])
    return best, mean


def _progress(search: Search, folds, history, generation_s: float, elapsed: float) -> str:
    best_h, mean_h = history  # _fold_history's
    parts = []
    for speed in sorted({f.speed for f in folds}):
        idx = [k for k, f in enumerate(folds) if f.speed == speed]
        best = [best_h[k][-1] for k in idx if best_h[k]]
        mean = [mean_h[k][-1] for k in idx if mean_h[k]]
        running = sum(
            search.reason[i] is None for i in range(search.n_folds) if i % len(folds) in idx
        )
        parts.append(
            f"{speed:g} µm/s best {np.median(best):.3e} mean {np.median(mean):.3e} "
            f"running {running}/{search.n_folds // len(folds) * len(idx)}"
        )
    gen = max(len(b) for b in search.best)
    return (
        f"gen {gen:3d}/{search.config.max_generations} | "
        + " | ".join(parts)
        + f" | {generation_s:.1f} s/gen, {elapsed / 60:.1f} min (medians over folds)"
    )


def run(
    settings: RunSettings,
    logdir,
    *,
    device: str = "cpu",
    resume: bool = False,
    force: bool = False,
    log=print,
) -> dict:
    """Run (or resume) the leave-one-out fits of ``settings`` into ``logdir``; return the
    results dict that is also written to ``results.json``."""
    from torch.utils.tensorboard import SummaryWriter

    logdir = Path(logdir)
    saved = _prepare_logdir(logdir, settings, resume, force)
    logdir.mkdir(parents=True, exist_ok=True)
    problem = problem_of(settings, device)
    folds = problem.folds
    n_folds = len(folds)
    owner = torch.arange(n_folds).repeat(settings.restarts)  # the fold of each restart
    keys = [f.key + r * RESTART_KEY for r in range(settings.restarts) for f in folds]
    if saved is None:
        search = Search(len(keys), len(GENES), settings.ga, settings.seed, keys)
        elapsed = 0.0
    else:
        search = Search.from_state_dict(saved["search"], settings.ga, settings.seed)
        elapsed = float(saved["elapsed_s"])
        log(f"resuming {logdir} at generation {max(len(b) for b in search.best)}")
    logged = [len(b) for b in _fold_history(search, n_folds)[0]]
    writers = {
        k: SummaryWriter(str(logdir / "tb" / f.name), purge_step=logged[k] + 1 if saved else None)
        for k, f in enumerate(folds)
    }
    checkpoint = logdir / "checkpoint.pt"

    def objective(u, fold):
        return problem(u, owner[fold])

    try:
        while not search.done:
            snapshot = search.state_dict()
            t0 = time.perf_counter()
            try:
                search.generation(objective)
            except KeyboardInterrupt:
                _save_checkpoint(checkpoint, settings, snapshot, elapsed)
                gen = max(len(b) for b in snapshot["best"])
                log(
                    f"\ninterrupted: {checkpoint} holds generation {gen}; continue with the "
                    f"same command and --resume (logdir {logdir})"
                )
                raise SystemExit(130) from None
            took = time.perf_counter() - t0
            elapsed += took
            _save_checkpoint(checkpoint, settings, search.state_dict(), elapsed)
            best, mean = _fold_history(search, n_folds)
            for k in range(n_folds):
                for step in range(logged[k] + 1, len(best[k]) + 1):
                    writers[k].add_scalar("fitness/best", best[k][step - 1], step)
                    writers[k].add_scalar("fitness/mean", mean[k][step - 1], step)
                logged[k] = len(best[k])
            log(_progress(search, folds, (best, mean), took, elapsed))
        polished = saved.get("polish") if saved is not None else None
        if polished is None:
            t0 = time.perf_counter()
            polished = polish_winners(search, problem, owner, settings.polish, log)
            elapsed += time.perf_counter() - t0
            _save_checkpoint(checkpoint, settings, search.state_dict(), elapsed, polished)
        results = _finish(search, polished, problem, folds, settings, logdir, writers, elapsed)
    finally:
        for w in writers.values():
            w.close()
    return results


def polish_winners(search: Search, problem: Problem, owner, iterations: int, log) -> dict:
    """Every restart's GA winner, polished by ``iterations`` of Levenberg–Marquardt (none:
    as the GA left it), then each fold's best restart: ``u [F, 7]``, its training MSE and
    the GA's, which restart, and the polish's cost history and stopping reason."""
    u, fitness = search.winners()
    n_folds = int(owner.max()) + 1
    if iterations > 0:
        log(f"polishing {len(u)} GA winners ({iterations} Levenberg–Marquardt iterations) ...")
        result = levenberg_marquardt(
            lambda x, fold: problem.residual(x, owner[fold]), u, iterations=iterations, log=log
        )
        u, cost, history, reason = result.u, result.cost, result.history, result.reason
    else:
        cost, history, reason = fitness, [[float(c)] for c in fitness], ["off"] * len(u)
    pick = cost.reshape(-1, n_folds).argmin(0)  # the restart that fits each fold best
    rows = pick * n_folds + torch.arange(n_folds)
    ga_best = fitness.reshape(-1, n_folds).min(0).values
    return {
        "u": u[rows],
        "train_mse": cost[rows],
        "train_mse_ga": ga_best,
        "restart": pick,
        "history": [history[i] for i in rows.tolist()],
        "reason": [reason[i] for i in rows.tolist()],
    }


def _finish(search, polished, problem, folds, settings, logdir: Path, writers, elapsed) -> dict:
    params = problem.params(polished["u"])
    tests = evaluate_folds(problem, params)
    best, mean = _fold_history(search, len(folds))
    chosen = [int(r) * len(folds) + k for k, r in enumerate(polished["restart"])]  # its GA run
    rows = []
    for k, (fold, test) in enumerate(zip(folds, tests, strict=True)):
        row = {
            "speed_um_s": fold.speed,
            "left_out": fold.left_out,
            **{g: float(params[k, j]) for j, g in enumerate(GENES)},
            "train_mse_mN2": float(polished["train_mse"][k]),
            "test_rmse_mN": test.test_rmse_mN,
            "baseline_rmse_mN": test.baseline_rmse_mN,
            "test_rmse_full_mN": test.test_rmse_full_mN,
            "generations": len(search.best[chosen[k]]),
            "stopped_by": search.reason[chosen[k]],
            "train_mse_ga_mN2": float(polished["train_mse_ga"][k]),
            "restart": int(polished["restart"][k]),
            "polish_stopped_by": polished["reason"][k],
        }
        rows.append(row)
        w = writers[k]
        for i, c in enumerate(polished["history"][k]):
            w.add_scalar("polish/train_mse", c, i)
        w.add_scalar("test/rmse_mN", test.test_rmse_mN, row["generations"])
        w.add_scalar("test/baseline_rmse_mN", test.baseline_rmse_mN, row["generations"])
        fig, ax = figures.subplots(figsize=(5, 3.5))
        figures.fold_prediction(ax, fold, test)
        ax.set(xlabel="deformation (µm)", ylabel="force (mN)")
        w.add_figure("prediction", fig, row["generations"])
    summary = {
        f"{speed:g}": summarize_speed([r for r in rows if r["speed_um_s"] == speed])
        for speed in settings.speeds
    }
    results = {
        "settings": settings.as_dict(),
        "elapsed_s": elapsed,
        "folds": rows,
        "summary": summary,
    }
    _write_results(logdir, rows, results)
    _write_figures(logdir, best, mean, folds, tests, settings)
    return results


def _write_results(logdir: Path, rows, results) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    _atomic_write(logdir / "results.csv", lambda f: f.write(text.getvalue().encode()))
    body = json.dumps(results, indent=2, default=_json_default, allow_nan=True)
    _atomic_write(logdir / "results.json", lambda f: f.write(body.encode()))


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def _write_figures(logdir: Path, best, mean, folds, tests, settings) -> None:
    out = logdir / "figures"
    out.mkdir(exist_ok=True)
    for speed in settings.speeds:
        idx = [k for k, f in enumerate(folds) if f.speed == speed]
        tag = f"{speed:g}"
        fig = figures.fitness_history(
            [best[k] for k in idx],
            [mean[k] for k in idx],
            [f"embryo {folds[k].left_out} out" for k in idx],
            f"{tag} µm/s",
        )
        fig.savefig(out / f"fitness_{tag}.png", dpi=120)
        fig = figures.predictions(
            [folds[k] for k in idx],
            [tests[k] for k in idx],
            f"Leave-one-out predictions, {tag} µm/s",
        )
        fig.savefig(out / f"predictions_{tag}.png", dpi=120)
        # Mean curves on the grid every embryo covers (5.7–5.8).
        series = [folds[k].test for k in idx]
        hi = min(s.deformation_um[-1] for s in series)
        lo = max(s.deformation_um[0] for s in series)
        grid = np.linspace(lo, hi, 40)
        measured = np.stack([np.interp(grid, s.deformation_um, s.force_mN) for s in series])
        predicted = np.stack(
            [np.interp(grid, folds[k].test.deformation_um, tests[k].prediction_mN) for k in idx]
        )
        fig = figures.mean_curves(
            grid,
            measured.mean(0),
            measured.std(0, ddof=1),
            np.nanmean(predicted, 0),
            f"Mean curves, {tag} µm/s",
        )
        fig.savefig(out / f"mean_curves_{tag}.png", dpi=120)


def format_summary(results: dict) -> str:
    """A plain-text table of the per-speed summary."""
    lines = []
    for speed, s in results["summary"].items():
        t, b, full = s["test_rmse_mN"], s["baseline_rmse_mN"], s["test_rmse_full_mN"]
        failed = s["folds"] - full.get("n", s["folds"])
        short = f" of {full['n']} folds; {failed} fail before the curve's end" if failed else ""
        lines.append(
            f"{speed} µm/s ({s['folds']} folds): test RMSE {t['mean']:.4f} ± {t['sd']:.4f} mN "
            f"(baseline {b['mean']:.4f} ± {b['sd']:.4f}; whole curve {full['mean']:.4f} ± "
            f"{full['sd']:.4f}{short}); model beats baseline in "
            f"{s['model_beats_baseline']}/{s['folds']}"
        )
        for g, gs in s["genes"].items():
            lines.append(f"    {g:6s} {gs['mean']:.3e} ± {gs['sd']:.3e}  (cv {gs['cv']:.2f})")
    lines.append(f"elapsed {results['elapsed_s'] / 60:.1f} min of generations")
    return "\n".join(lines)
