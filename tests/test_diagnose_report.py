"""The whole diagnosis of a CSV, end to end on a tiny cohort: the report and its resume."""

import json

import pytest

from torchcell.diagnose import report
from torchcell.diagnose.report import diagnose
from torchcell.diagnose.synthetic import make_dataset
from torchcell.mesh import build_mesh
from torchcell.params import make_params
from torchcell.provenance import code_version

BASE = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)
TINY = dict(
    mesh="4x8", population=4, baseline_generations=1, restarts=2, polish=2, generations=2,
    log=lambda *_: None,
)  # fmt: skip


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    frame = make_dataset(
        {100.0: BASE, 120.0: BASE}, build_mesh(4, 8), "offset", {"d0": 10.0, "F0": 0.02},
        seed=5, n_embryos=3, dt=1e-2,
    )  # fmt: skip
    path = tmp_path_factory.mktemp("data") / "cohort.csv"
    frame.to_csv(path, index=False)
    return path


def test_a_joint_diagnosis_writes_its_report_and_a_rerun_resumes_it(cohort, tmp_path):
    out = tmp_path / "diag"
    payload = diagnose(cohort, out, ["offset"], joint_population=3, joint_generations=1, **TINY)
    saved = json.loads((out / "report.json").read_text())
    assert saved["top_effect"] == payload["top_effect"]
    (row,) = saved["ranking"]
    assert row["effect"] == "offset" and row["verdict"] in ("accepted", "rejected", "ambiguous")
    assert set(row["params"]) == {"d0", "F0"}
    refit = saved["refit"]
    assert refit["mode"] == "joint" and set(refit["train_mse_mN2"]) == {"baseline", "offset"}
    assert refit["polish_iterations"] == 2
    assert saved["code"] == code_version()  # which code judged it
    # The refitted baseline starts from the LOOCV fit, so it cannot be worse on training.
    assert refit["train_mse_mN2"]["baseline"] <= refit["train_mse_loocv_fit_mN2"] * (1 + 1e-6)
    assert "joint refits" in (out / "report.md").read_text()
    for v in row["per_speed"].values():  # the shape's error, reported beside (a)
        assert v["shape_rmse_before_mN"] <= v["heldout_rmse_before_mN"] + 1e-12
        assert v["shape_rmse_after_mN"] <= v["heldout_rmse_after_mN"] + 1e-12
    assert "**reported, not judged**" in (out / "report.md").read_text()
    for s, b in saved["gap_budget"].items():  # the room the before model leaves, per speed
        before = row["per_speed"][s]["heldout_rmse_before_mN"]
        assert b["before_model_heldout_rmse_mN"] == before
        assert b["before_model_max_reduction_pct"] == pytest.approx(
            100 * (before - b["baseline_rmse_mN"]) / before
        )
    for line in report._room_lines(saved["gap_budget"], saved["top_effect"]):
        assert line in (out / "report.md").read_text()  # the budget in words, as it was saved
    # Three embryos per speed: the paired test's smallest p is 1/8, and the report says so.
    assert "At 100 µm/s only 3 left-out embryos" in (out / "report.md").read_text()
    assert saved["ranking"][0]["per_speed"]["120"]["embryos"] == [1, 2, 3]
    # What the data could show: the candidate probed, the refit leaving no more than it changed.
    (probe,) = saved["detectability"]
    assert probe["effect"] == "offset" and set(probe["per_speed"]) == {"100", "120"}
    for v in probe["per_speed"].values():
        assert 0.0 <= v["left_mN"] <= v["change_mN"] + 1e-9 and v["needed_mN"] > 0
        assert v["visible"] == (v["left_mN"] >= v["needed_mN"])
    visible_at = [float(s) for s, v in probe["per_speed"].items() if v["visible"]]
    assert probe["visible_at"] == visible_at and probe["visible"] == bool(visible_at)
    assert "What these data can show" in (out / "report.md").read_text()
    # The smoothing the fits saw, and the raw records' ripple, per speed.
    assert saved["smooth_window"] == 5
    assert "the force smoothed by a 5-sample moving average" in (out / "report.md").read_text()
    assert [r["speed_um_s"] for r in saved["raw_ripple"]] == [100.0, 120.0]
    assert all(0 < r["smoothing_gain"] <= 1 for r in saved["raw_ripple"])
    assert "120 µm/s, raw force: strongest ripple at" in (out / "report.md").read_text()
    assert (out / "residuals" / "raw_ripple.png").stat().st_size > 0
    # Every stage timed, in the order it ran; together no longer than the whole.
    stages = saved["stage_s"]
    first = ["baseline_fit", "residuals", "round1_refit", "round1_verdicts"]
    assert list(stages)[:4] == first and list(stages)[-1] == "detectability"
    assert all(v >= 0 for v in stages.values())
    assert sum(stages.values()) <= saved["elapsed_s"]
    lines = []
    again = diagnose(  # re-judged with the shape rule on: the refit is resumed, not redone
        cohort, out, ["offset"], joint_population=3, joint_generations=1, detect=False,
        shape_gain_pct=5.0, **{**TINY, "log": lines.append},
    )  # fmt: skip
    assert again["detectability"] is None
    assert saved["thresholds"]["min_shape_reduction_pct"] is None
    assert (
        json.loads((out / "report.json").read_text())["thresholds"]["min_shape_reduction_pct"]
        == 5.0
    )
    assert "**judged**: criterion (a) counts a speed" in (out / "report.md").read_text()
    assert any("reusing the finished baseline fit" in x for x in lines)
    assert any("resumed at generation 1" in x for x in lines)
    assert again["ranking"][0]["params"] == row["params"]
    with pytest.raises(ValueError, match="joint_checkpoint.pt: a checkpoint of a different"):
        diagnose(cohort, out, ["offset"], joint_population=4, joint_generations=1, **TINY)
    # A baseline fit of other smoothing is not reused: the error names it and the way out.
    with pytest.raises(
        ValueError,
        match=r"loocv: its baseline fit smoothed the force with a "
        r"5-sample moving average, not 1 as asked \(--smooth-window 5",
    ):
        diagnose(cohort, out, ["offset"], smooth_window=1, **TINY)
    with pytest.raises(ValueError, match="not 3 as asked"):
        diagnose(cohort, tmp_path / "other", ["offset"], loocv=out / "loocv", smooth_window=3,
                 **TINY)  # fmt: skip


def test_an_unknown_refit_mode_is_refused(cohort, tmp_path):
    with pytest.raises(ValueError, match="refit must be one of"):
        diagnose(cohort, tmp_path, ["offset"], refit="both", **TINY)


def test_the_words_for_an_effect_accepted_at_some_speeds_say_whether_a_later_round_builds_on_it():
    row = {
        "verdict": "accepted",
        "accepted_at_speeds": [120.0],
        "speed_specific_reduction_pct": 25.0,
    }
    output = report._speed_specific_verdict({**row, "kind": "output", "origin": "setup"}, "120")
    assert (
        "accepted at 120 µm/s only" in output
        and "Any later round tries the remaining candidates" in output
    )
    mechanical = report._speed_specific_verdict(
        {**row, "kind": "mechanical", "origin": "setup"}, "120"
    )
    assert "Any later round tries the remaining candidates" in mechanical
    assert "25.0 %" in mechanical


def test_the_report_says_where_the_scatter_leaves_an_effect_little_room():
    # The real data's budget (session 31): nothing to gain at 100 µm/s, 6.5 % at 120.
    budget = {"100": {"max_reduction_pct": -0.2}, "120": {"max_reduction_pct": 6.5}}
    words = " ".join(report._room_lines(budget, top=None))
    assert "**Little room at 100 µm/s**" in words and "remove nothing at 100 µm/s (-0.2 %)" in words
    assert (
        "**Room that no candidate took at 120 µm/s**" in words
        and "remove 6.5 % at 120 µm/s" in words
    )
    # With an effect accepted the room it took is its gain: only the little room is named.
    words = " ".join(report._room_lines(budget, top="stiffening"))
    assert "Little room at 100 µm/s" in words and "Room that no candidate took" not in words
    # At the threshold there is room; everywhere room and an effect accepted: no words.
    at = {"100": {"max_reduction_pct": report.LITTLE_ROOM_PCT}}
    assert report._room_lines(at, top="offset") == []
    assert "Little room" not in " ".join(report._room_lines(at, top=None))


def test_the_report_says_where_the_refitted_baseline_took_the_room():
    # Seed 67's clear relaxation (session 43): 4.9 % at 100 µm/s for the leave-one-out fit,
    # 0.9 % left once the baseline is refitted for the candidates, under (a)'s 1 % floor.
    budget = {
        "100": {"max_reduction_pct": 4.9, "before_model_max_reduction_pct": 0.9},
        "120": {"max_reduction_pct": 0.4, "before_model_max_reduction_pct": 0.1},
    }
    words = " ".join(report._room_lines(budget, top=None))
    assert "**Room the refitted baseline took at 100 µm/s**" in words
    assert "remove 4.9 % at 100 µm/s (0.9 % after the refit)" in words
    assert "**Little room at 120 µm/s**" in words and "Room that no candidate took" not in words
    # Left at the floor or over it, the room is the candidates' to take: none took it.
    budget["100"]["before_model_max_reduction_pct"] = 1.0
    words = " ".join(report._room_lines(budget, top=None))
    assert "refitted baseline took" not in words
    assert "**Room that no candidate took at 100 µm/s**" in words
    # The floor is the report's: at a 2 % floor the same 1 % is taken.
    assert "refitted baseline took" in " ".join(report._room_lines(budget, None, floor=2.0))
    assert "| 100 | 0.0683 | 0.0649 | 0.0130 | 4.9 % | 0.0655 | 0.9 % |" == report._budget_row(
        "100",
        {
            "heldout_rmse_mN": 0.06826,
            "baseline_rmse_mN": 0.06494,
            "model_to_training_mean_rmse_mN": 0.01298,
            "max_reduction_pct": 4.86,
            "before_model_heldout_rmse_mN": 0.06552,
            "before_model_max_reduction_pct": 0.89,
        },
    )
    assert report._budget_row("100", {**budget["120"], "heldout_rmse_mN": 0.1,
        "baseline_rmse_mN": 0.1, "model_to_training_mean_rmse_mN": 0.01}).endswith("| – | – |")  # fmt: skip
