"""The profile of an effect gene: held on every fold, the baseline genes refitted to it;
its lowest training error lies at the truth, and a search that stopped short is seen."""

import dataclasses
import re

import numpy as np
import pytest
import torch
from standin import PowerLaw, best_on_grid, folds_of

from torchcell import ga
from torchcell.diagnose import effects, joint
from torchcell.diagnose import profile as prof

TRUE_A, TRUE_P, TRUE_BETA = 0.3, 1.5, 60.0


def _truth(d):
    return TRUE_A * (d / 100.0) ** TRUE_P * (1 + TRUE_BETA / 100 * (d / 300.0) ** 2)


def _quiet(*_):
    pass


def _joint(n=3):
    folds = folds_of(_truth, n)
    base = best_on_grid(
        PowerLaw(folds), folds, np.linspace(0.1, 0.8, 141), np.linspace(1.0, 3.0, 201)
    )
    outer = ga.GAConfig(population=6, max_generations=3, tolerance=0.0)
    inner = ga.GAConfig(population=4, max_generations=2, tolerance=0.0)
    stiff = effects.get("stiffening")
    return joint.joint_refit(base, [stiff], outer, inner, seed=0, spread=0.1, polish=10, log=_quiet)


def _stopped_short(jf):
    """``jf`` as if its stiffening arm's search had stopped at the blind fit with β at 5."""
    arm = "stiffening"
    beta = torch.full_like(jf.values[arm], 5.0)
    after = {arm: jf.before}
    mse = {**jf.mse, arm: jf.mse[None].clone()}
    return dataclasses.replace(jf, after=after, values={arm: beta}, mse=mse)


def test_the_profiles_lowest_training_error_is_at_the_true_gene():
    jf = _joint()
    p = prof.profile(jf, "stiffening", "beta", [0.0, 20.0, 60.0, 100.0], 15, log=_quiet)
    assert p.values.tolist() == [0.0, 20.0, 60.0, 100.0]
    assert (p.train_mse.argmin(0) == 2).all()  # every fold: β 60, the truth
    assert (p.train_mse[2] < 1e-6 * p.train_mse[0]).all()
    assert (p.heldout_rmse.argmin(0) == 2).all()
    # At the null the model is the baseline, and the before arm is one start: no worse.
    assert (p.train_mse[0] <= p.before["train_mse"] * (1 + 1e-9)).all()
    # The baseline genes followed β: the truth's exponent where β is the truth's.
    assert np.allclose(p.genes[2, :, 1], TRUE_P, rtol=0.01)


def test_a_search_that_stopped_short_is_beaten_by_the_profile():
    short = _stopped_short(_joint())
    lines = []
    p = prof.profile(short, "stiffening", "beta", [1.0, 60.0], 15, log=lines.append)
    won = [x for x in lines if "polished best from" in x]
    assert won and all(  # each start named alone
        re.search(r"polished best from (the arm's genes|the previous value) on folds", x)
        for x in won
    )
    beats = p.beats_fit()
    assert beats[1].all()  # β 60 fits far better than the arm's own (β 5 on the blind fit)
    assert np.allclose(p.fit["value"], 5.0)
    record = p.as_dict()
    assert record["beats_fit"] == beats.tolist() and record["beats_pct"] == prof.BEATS_PCT


def test_an_interrupted_profile_resumes_its_points_as_they_were():
    jf = _joint(2)
    saved = []
    whole = prof.profile(jf, "stiffening", "beta", [0.0, 60.0], 6, log=_quiet, save=saved.append)
    first = [saved[0][0]]
    resumed = prof.profile(jf, "stiffening", "beta", [0.0, 60.0], 6, log=_quiet, done=first)
    assert np.array_equal(resumed.train_mse, whole.train_mse)
    assert np.array_equal(resumed.heldout_rmse, whole.heldout_rmse)


def test_a_profile_names_what_was_wrong_with_its_request():
    jf = _joint(2)
    with pytest.raises(ValueError, match="no arm 'offset'"):
        prof.profile(jf, "offset", "d0", [0.0], 2, log=_quiet)
    with pytest.raises(ValueError, match="no gene 'k1'.*beta"):
        prof.profile(jf, "stiffening", "k1", [0.0], 2, log=_quiet)
    with pytest.raises(ValueError, match=r"\[150.0\] outside its bounds \[0.0, 100.0\]"):
        prof.profile(jf, "stiffening", "beta", [0.0, 150.0], 2, log=_quiet)
    with pytest.raises(ValueError, match="must increase"):
        prof.profile(jf, "stiffening", "beta", [10.0, 5.0], 2, log=_quiet)


def test_the_script_profiles_a_finished_diagnosis_without_touching_it(tmp_path, capsys):
    import hashlib
    import importlib.util
    import json
    from pathlib import Path

    from torchcell.diagnose import gap
    from torchcell.diagnose.synthetic import make_dataset
    from torchcell.mesh import build_mesh
    from torchcell.params import make_params
    from torchcell.runner import RunSettings, file_sha256, load_run, run

    genes = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)
    frame = make_dataset({100.0: genes, 120.0: genes}, build_mesh(4, 8), "stiffening",
                         {"beta": 50.0}, seed=2, n_embryos=3, dt=1e-2)  # fmt: skip
    data = tmp_path / "cohort.csv"
    frame.to_csv(data, index=False)
    diag = tmp_path / "diag"  # what experiments/diagnose.py leaves: its fit and joint refit
    settings = RunSettings(data=str(data), data_sha256=file_sha256(data), mesh="4x8",
                           ga=ga.GAConfig(population=4, max_generations=1), dt=1e-2)  # fmt: skip
    run(settings, diag / "loocv", log=_quiet)
    results, problem = load_run(diag / "loocv")
    small = ga.GAConfig(population=3, max_generations=1, tolerance=0.0)
    joint.joint_refit(gap.baseline(problem, results["folds"]), [effects.get("stiffening")],
                      small, small, seed=0, checkpoint=diag / "joint_checkpoint.pt", log=_quiet,
                      polish=2)  # fmt: skip
    path = Path(__file__).parents[1] / "experiments" / "profile_effect.py"
    spec = importlib.util.spec_from_file_location("profile_effect", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    digest = hashlib.sha256((diag / "joint_checkpoint.pt").read_bytes()).hexdigest()
    out = tmp_path / "prof"
    argv = ["--diag", str(diag), "--values", "0,50", "--iterations", "2", "--out", str(out)]
    assert script.main(argv) == 0
    saved = json.loads((out / "profile.json").read_text())
    assert saved["values"] == [0.0, 50.0] and saved["iterations"] == 2
    assert len(saved["train_mse_mN2"]) == 2 and len(saved["train_mse_mN2"][0]) == 6  # folds
    assert "## 100 µm/s (3 folds)" in (out / "profile.md").read_text()
    assert (out / "profile.png").stat().st_size > 0
    assert hashlib.sha256((diag / "joint_checkpoint.pt").read_bytes()).hexdigest() == digest
    capsys.readouterr()
    assert script.main(argv) == 0  # a rerun resumes every point
    assert "resumed after 2 of 2 values" in capsys.readouterr().out
    assert script.main([*argv[:2], "--values", "0,20", "--out", str(out)]) == 2
    assert "a checkpoint of another profile" in capsys.readouterr().err
    assert script.main(["--diag", str(tmp_path / "none"), "--out", str(tmp_path / "x")]) == 2
    with pytest.raises(SystemExit):
        script.parse_args(["--diag", str(diag), "--gene", "k1"])
    assert "stiffening has no gene 'k1'" in capsys.readouterr().err
