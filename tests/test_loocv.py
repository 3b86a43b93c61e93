"""Leave-one-out folds, the batched fitness, and the resumable run with its outputs."""

import importlib.util
import json
import warnings

import numpy as np
import pytest
import torch

from torchcell import ga, runner
from torchcell.data import load_indentation_series, preprocess, resample
from torchcell.loocv import Problem, evaluate_folds, make_folds, summarize_speed
from torchcell.mesh import build_mesh
from torchcell.simulate import simulate

DATA = "data/zebrafish_indentation.csv"


@pytest.fixture(scope="module")
def curves():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [p.series for p in preprocess(load_indentation_series(DATA))]


def test_the_folds_smooth_the_force_as_the_run_says_and_record_it():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        items = preprocess(load_indentation_series(DATA))
    for window, curves_of in ((5, lambda p: p.series), (1, lambda p: p.cut)):
        settings = runner.RunSettings(data=DATA, data_sha256="", smooth_window=window)
        folds = runner.load_folds(settings)
        assert {f.smooth_window for f in folds} == {window}
        for f in folds[::7]:
            (p,) = [p for p in items if (p.raw.speed_um_s, p.raw.embryo) == (f.speed, f.left_out)]
            assert np.array_equal(f.test.force_mN, curves_of(p).force_mN)
    with pytest.raises(ValueError, match="smooth_window must be an odd integer >= 1; got 4"):
        runner.RunSettings(data=DATA, data_sha256="", smooth_window=4)


def test_each_fold_trains_on_the_mean_of_the_other_nine_embryos(curves):
    folds = make_folds(curves, [100.0, 120.0], n_points=20)
    assert [f.left_out for f in folds] == list(range(1, 11)) * 2
    fold = folds[13]  # 120 µm/s, embryo 4 out
    train = [s for s in curves if s.speed_um_s == 120.0 and s.embryo != 4]
    assert fold.train == tuple(s.embryo for s in train) and 4 not in fold.train
    by_hand = np.mean([resample(s.deformation_um, s.force_mN, fold.grid) for s in train], 0)
    assert np.allclose(fold.target, by_hand)
    assert fold.grid[-1] == min(s.deformation_um[-1] for s in train)  # covered by all nine
    assert fold.test.embryo == 4 and len({f.key for f in folds}) == 20


def test_a_speed_without_data_is_refused_with_the_speeds_found(curves):
    with pytest.raises(ValueError, match=r"150 µm/s.*found 0.*\[100\.0, 120\.0\]"):
        make_folds(curves, [150.0])


def test_fitness_is_the_mse_to_the_folds_target_whatever_shares_the_batch(curves):
    folds = make_folds(curves, [100.0, 120.0], n_points=10)
    mesh = build_mesh(4, 8, dtype=torch.float64)
    problem = Problem(folds, mesh, dt=1e-2)
    u = ga.initial_population(ga.fold_generators(0, [0]), 6, 7)[0]
    fold = torch.tensor([0, 3, 12, 12, 19, 5])
    batch = problem(u, fold)
    alone = problem(u[2:3], fold[2:3])
    assert torch.allclose(batch[2:3], alone, rtol=1e-10)
    f = folds[12]
    sim = simulate(problem.params(u[2:3]), f.speed, torch.tensor(f.grid), mesh, dt=1e-2)
    by_hand = float(((sim.force[0].numpy() / 1000.0 - f.target) ** 2).mean())
    assert float(batch[2]) == pytest.approx(by_hand, rel=1e-10)


def test_the_baseline_is_the_training_mean_at_the_left_out_embryos_samples(curves):
    folds = make_folds(curves, [100.0], n_points=25)
    mesh = build_mesh(4, 8, dtype=torch.float64)
    problem = Problem(folds, mesh, dt=1e-2)
    u = torch.full((10, 7), 0.5, dtype=torch.float64)
    tests = evaluate_folds(problem, problem.params(u))
    for fold, t in zip(folds, tests, strict=True):
        d, f = fold.test.deformation_um, fold.test.force_mN
        inside = (d >= fold.grid[0]) & (d <= fold.grid[-1])
        base = np.interp(d[inside], fold.grid, fold.target)
        assert t.baseline_rmse_mN == pytest.approx(np.sqrt(np.mean((base - f[inside]) ** 2)))
        assert t.prediction_mN.shape == d.shape


def _settings(**over):
    cfg = dict(population=4, elite=1, max_generations=3, tolerance=0.0, window=2)
    base = dict(
        data=DATA,
        data_sha256=runner.file_sha256(DATA),
        speeds=(120.0,),
        mesh="4x8",
        ga=ga.GAConfig(**cfg),
        n_points=8,
        dt=1e-2,
    )
    base.update(over)
    return runner.RunSettings(**base)


def _quiet(*_):
    pass


def test_the_summary_averages_the_whole_curves_that_exist_and_counts_the_rest():
    # Two of four folds' simulated cells failed before the end of their left-out curves.
    genes = {g: 1.0 for g in ("m", "m_c", "k1", "k2", "b1", "b2", "kappa")}
    rows = [
        {**genes, "speed_um_s": 100.0, "test_rmse_mN": 0.1, "baseline_rmse_mN": 0.2,
         "train_mse_mN2": 1e-4, "test_rmse_full_mN": full}
        for full in (0.1, float("nan"), 0.3, float("nan"))
    ]  # fmt: skip
    s = summarize_speed(rows)
    assert s["test_rmse_full_mN"] == pytest.approx({"mean": 0.2, "sd": 0.1414, "n": 2}, rel=1e-3)
    assert s["test_rmse_mN"]["n"] == 4 and s["model_beats_baseline"] == 4
    text = runner.format_summary({"summary": {"100": s}, "elapsed_s": 60.0})
    assert "whole curve 0.2000 ± 0.1414 of 2 folds; 2 fail before the curve's end)" in text
    s["test_rmse_full_mN"]["n"] = 4
    assert "fail before" not in runner.format_summary({"summary": {"100": s}, "elapsed_s": 0})


def test_a_run_writes_results_tensorboard_and_figures_and_refuses_to_overwrite(tmp_path):
    results = runner.run(_settings(), tmp_path, log=_quiet)
    rows = results["folds"]
    assert len(rows) == 10 and all(r["generations"] == 3 for r in rows)
    assert (tmp_path / "results.csv").read_text().count("\n") == 11
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["summary"]["120"]["folds"] == 10
    assert set(saved["summary"]["120"]["genes"]) == {"m", "m_c", "k1", "k2", "b1", "b2", "kappa"}
    for k in (1, 10):
        events = list((tmp_path / "tb" / "speed120" / f"fold{k:02d}").glob("events.out.tfevents.*"))
        assert events
    names = {p.name for p in (tmp_path / "figures").iterdir()}
    assert names == {"fitness_120.png", "predictions_120.png", "mean_curves_120.png"}
    with pytest.raises(ValueError, match="already holds a run.*--resume.*--force"):
        runner.run(_settings(), tmp_path, log=_quiet)
    # experiments/residuals.py on the finished run: the held-out residuals and the raw
    # records' ripple (the real 120 µm/s one: 2.41 Hz, locked to contact).
    spec = importlib.util.spec_from_file_location("residuals", "experiments/residuals.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "residuals"
    assert script.main(["--loocv", str(tmp_path), "--out", str(out)]) == 0
    text = (out / "residuals.md").read_text()
    assert "120 µm/s, raw force: strongest ripple at 2.41 Hz" in text and "locked" in text
    (raw,) = json.loads((out / "residuals.json").read_text())["raw_ripple"]
    assert raw["speed_um_s"] == 120.0 and raw["rayleigh_p"] < 0.01
    assert (out / "raw_ripple.png").stat().st_size > 0


def test_an_interrupted_run_resumes_to_exactly_the_uninterrupted_result(tmp_path, monkeypatch):
    full = runner.run(_settings(), tmp_path / "full", log=_quiet)

    calls = {"n": 0}
    original = ga.Search.generation

    def interrupt_second(self, objective):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, objective)

    monkeypatch.setattr(ga.Search, "generation", interrupt_second)
    messages = []
    with pytest.raises(SystemExit) as stop:
        runner.run(_settings(), tmp_path / "cut", log=messages.append)
    assert stop.value.code == 130 and "--resume" in messages[-1]
    monkeypatch.setattr(ga.Search, "generation", original)

    with pytest.raises(ValueError, match="other settings.*seed: checkpoint 0, now 1"):
        runner.run(_settings(seed=1), tmp_path / "cut", resume=True, log=_quiet)
    resumed = runner.run(_settings(), tmp_path / "cut", resume=True, log=_quiet)
    assert resumed["folds"] == full["folds"]


def test_restarts_and_polish_never_fit_worse_than_the_single_ga(tmp_path, monkeypatch):
    single = runner.run(_settings(), tmp_path / "single", log=_quiet)["folds"]
    both = runner.run(_settings(restarts=2, polish=2), tmp_path / "both", log=_quiet)["folds"]
    for one, two in zip(single, both, strict=True):
        # Restart 0 is the single run's GA, so the best GA winner can only improve on it,
        # and the polish only lowers the training MSE of the winner it starts from.
        assert two["train_mse_ga_mN2"] <= one["train_mse_mN2"]
        assert two["train_mse_mN2"] <= two["train_mse_ga_mN2"]
        assert two["restart"] in (0, 1)
    assert (
        sum(t["train_mse_mN2"] < o["train_mse_mN2"] for o, t in zip(single, both, strict=True)) >= 5
    )

    # The polish is in the checkpoint: a resumed finished run does not polish again.
    def refuse(*_, **__):
        raise AssertionError("polished again")

    monkeypatch.setattr(runner, "levenberg_marquardt", refuse)
    again = runner.run(_settings(restarts=2, polish=2), tmp_path / "both", resume=True, log=_quiet)
    assert again["folds"] == both


def test_bad_restarts_or_polish_are_refused():
    with pytest.raises(ValueError, match="restarts >= 1 and polish >= 0"):
        _settings(restarts=0)
    with pytest.raises(ValueError, match="restarts >= 1 and polish >= 0"):
        _settings(polish=-1)
