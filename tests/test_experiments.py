"""The experiment scripts' flags: bad values are refused with the flag named."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--mesh", "12by24"], "--mesh"),
        (["--population", "1"], "--population"),
        (["--max-generations", "0"], "--max-generations"),
        (["--tolerance", "-1"], "--tolerance"),
        (["--dt", "0"], "--dt"),
        (["--elite", "20"], "--elite"),
        (["--speed", "110"], "--speed"),
        (["--restarts", "0"], "--restarts"),
        (["--polish", "-1"], "--polish"),
        (["--smooth-window", "2"], "--smooth-window"),
        (["--device", "cuda:7"], "--device"),
    ],
)
def test_fit_loocv_refuses_bad_flags_naming_them(argv, message, capsys):
    fit = _script("fit_loocv")
    if message == "--device":
        pytest.importorskip("torch")
        import torch

        if torch.cuda.is_available():
            pytest.skip("CUDA is available here")
    with pytest.raises(SystemExit) as stop:
        fit.parse_args(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_fit_loocv_quick_profile_and_missing_data_file(tmp_path, capsys):
    fit = _script("fit_loocv")
    args = fit.parse_args(["--quick"])
    assert (args.population, args.max_generations, args.mesh) == (8, 3, "6x12")
    code = fit.main(["--data", str(tmp_path / "none.csv"), "--logdir", str(tmp_path / "run")])
    assert code == 2 and "none.csv" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing written for a failed start


def test_mesh_study_refuses_bad_meshes(capsys):
    study = _script("mesh_study")
    with pytest.raises(SystemExit):
        study.parse_args(["--meshes", "12x24,abc"])
    assert "--meshes" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--refit", "both"], "--refit"),
        (["--joint-population", "2"], "--joint-population"),
        (["--joint-generations", "0"], "--joint-generations"),
        (["--restarts", "0"], "--restarts"),
        (["--polish", "-2"], "--polish"),
        (["--effects", "offset,wobble"], "--effects"),
        (["--smooth-window", "4"], "--smooth-window"),
        (["--smooth-window", "0"], "--smooth-window"),
        (["--shape-gain", "0"], "--shape-gain: the shape gain must be a finite percentage"),
        (["--shape-gain", "inf"], "--shape-gain"),
        (["--shape-gain", "five"], "--shape-gain"),
        (["--continuation", "-1"], "--continuation must be >= 0; got -1"),
    ],
)
def test_diagnose_refuses_bad_flags_naming_them(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        _script("diagnose").parse_args(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


SIZES = (
    "population",
    "baseline_generations",
    "restarts",
    "polish",
    "generations",
    "joint_population",
    "joint_generations",
)


def diagnose_defaults() -> dict:
    import inspect

    from torchcell.diagnose.report import diagnose as library

    return {k: v.default for k, v in inspect.signature(library).parameters.items()}


def test_diagnose_flags_default_to_the_library_and_quick_shrinks_them():
    defaults = diagnose_defaults()
    diagnose = _script("diagnose")
    args = diagnose.parse_args([])
    assert args.refit == defaults["refit"] == "joint"
    for name in (*SIZES, "mesh", "seed", "smooth_window", "continuation"):
        assert getattr(args, name) == defaults[name], name
    assert args.shape_gain is defaults["shape_gain_pct"] is None  # the shape rule: off
    assert diagnose.parse_args(["--shape-gain", "5"]).shape_gain == 5.0
    quick = diagnose.parse_args(["--quick"])
    assert all(getattr(quick, n) <= getattr(args, n) for n in SIZES)
    assert quick.polish > 0 and quick.mesh == "6x12"


def test_validate_cohorts_keep_their_seeds_whichever_subset_is_injected(capsys):
    validate = _script("validate_diagnosis")
    every = {d[1]: d[0] for d in validate._datasets(validate.parse_args([]))}
    some = validate._datasets(validate.parse_args(["--inject", "periodic_disturbance"]))
    assert [d[1] for d in some] == [
        "null0", "null1", "periodic_disturbance_weak", "periodic_disturbance_strong"
    ]  # fmt: skip
    assert all(every[name] == k for k, name, *_ in some)
    # The clear strengths added for the 1 % floor come after the cohorts made before them.
    clear = validate._datasets(validate.parse_args(["--strengths", "clear"]))
    assert [(k, name) for k, name, *_ in clear] == [
        (0, "null0"), (1, "null1"), (2, "periodic_disturbance_clear"), (3, "stiffening_clear"),
        (4, "offset_clear"), (5, "relaxation_clear"),
    ]  # fmt: skip
    # The masked ripple exists for the disturbance only, and does not move the others.
    masked = validate._datasets(validate.parse_args(["--strengths", "clear,masked"]))
    assert [(k, name) for k, name, *_ in masked] == [
        *[(k, name) for k, name, *_ in clear[:3]], (3, "periodic_disturbance_masked"),
        (4, "stiffening_clear"), (5, "offset_clear"), (6, "relaxation_clear"),
    ]  # fmt: skip
    assert validate.parse_args(["--smooth-window", "1"]).smooth_window == 1
    # An effect at some speeds only: its cohorts are named apart, keeping their seeds.
    at120 = validate._datasets(
        validate.parse_args(["--strengths", "clear", "--inject-speeds", "120"])
    )
    assert [(k, name) for k, name, *_ in at120][:3] == [
        (0, "null0"), (1, "null1"), (2, "periodic_disturbance_clear_at120"),
    ]  # fmt: skip
    # The recorded clock: the same cohorts and seeds, named apart.
    recorded = validate._datasets(
        validate.parse_args(["--strengths", "clear", "--sampling", "recorded"])
    )
    assert [(k, name) for k, name, *_ in recorded] == [
        (k, name + "_recorded") for k, name, *_ in clear
    ]
    # A second effect at every speed beside the hidden one: the same seeds, named apart.
    beside = validate._datasets(
        validate.parse_args(
            [
                "--strengths",
                "masked",
                "--inject",
                "periodic_disturbance",
                "--beside",
                "offset:clear",
            ]
        )
    )
    assert [(k, name) for k, name, *_ in beside] == [
        (0, "null0"), (1, "null1"), (2, "periodic_disturbance_masked_beside_offset_clear"),
    ]  # fmt: skip
    every_beside = validate.parse_args(["--beside", "offset:clear"]).inject_list
    assert "offset" not in every_beside and "periodic_disturbance" in every_beside
    assert "softening" not in every_beside
    for bad, says in (
        (["--beside", "stiffening:strong"], "EFFECT one of offset"),
        (["--beside", "offset"], "STRENGTH one of weak, strong, clear"),
        (["--beside", "offset:masked"], "STRENGTH one of weak, strong, clear"),
    ):
        with pytest.raises(SystemExit):
            validate.parse_args(bad)
        assert says in capsys.readouterr().err
    with pytest.raises(SystemExit):
        validate.parse_args(["--sampling", "hourly"])
    assert "--sampling" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        validate.parse_args(["--inject-speeds", "fast"])
    assert "--inject-speeds" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        validate.parse_args(["--smooth-window", "2"])
    assert "--smooth-window" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        validate.parse_args(["--inject", "offset,wobble"])
    assert "--inject" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        validate.parse_args(["--shape-gain", "-1"])
    assert "--shape-gain" in capsys.readouterr().err
    assert validate.parse_args(["--shape-gain", "5"]).shape_gain == 5.0
    with pytest.raises(SystemExit):
        validate.parse_args(["--continuation", "-2"])
    assert "--continuation must be >= 0" in capsys.readouterr().err
    assert validate.parse_args([]).continuation == diagnose_defaults()["continuation"] == 2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--effects", "stiffening,wobble"], "--effects: 'wobble'"),
        (["--effects", "stiffening+prestress+relaxation"], "two joined by '+'"),
        (["--effects", "offset"], "no mechanical genes"),
        (["--points", "0"], "--points"),
        (["--nodes", "1"], "--nodes"),
    ],
)
def test_table_error_refuses_bad_flags_naming_them(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        _script("table_error").parse_args(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_table_error_composes_two_effects_joined_by_a_plus():
    args = _script("table_error").parse_args(["--effects", "relaxation,stiffening+relaxation"])
    assert [a.name for a in args.arms] == ["relaxation", "stiffening+relaxation"]
    assert [len(a.genes) for a in args.arms] == [2, 3]


def test_table_error_measures_a_finished_fits_tables_and_writes_where_the_error_lies(tmp_path):
    import json

    from torchcell import ga
    from torchcell.diagnose.synthetic import make_dataset
    from torchcell.mesh import build_mesh
    from torchcell.params import make_params
    from torchcell.runner import RunSettings, file_sha256, run

    genes = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)
    frame = make_dataset({100.0: genes, 120.0: genes}, build_mesh(4, 8), None, None, seed=1,
                         n_embryos=3, dt=1e-2)  # fmt: skip
    data = tmp_path / "cohort.csv"
    frame.to_csv(data, index=False)
    settings = RunSettings(data=str(data), data_sha256=file_sha256(data), mesh="4x8",
                           ga=ga.GAConfig(population=4, max_generations=1), dt=1e-2)  # fmt: skip
    run(settings, tmp_path / "loocv", log=lambda *_: None)
    out = tmp_path / "table"
    argv = ["--loocv", str(tmp_path / "loocv"), "--out", str(out), "--points", "3"]
    assert _script("table_error").main([*argv, "--effects", "stiffening", "--nodes", "3"]) == 0
    saved = json.loads((out / "table_error.json").read_text())
    assert [(r["effect"], r["speed"], r["nodes_per_gene"]) for r in saved["rows"]] == [
        ("stiffening", 100.0, 3),
        ("stiffening", 120.0, 3),
    ]
    for r in saved["rows"]:  # every figure a measurement: the table errs between its nodes
        assert r["points"] == 3 * 3 and r["failed"] == 0
        assert 0 < r["error_median_mN"] <= r["error_max_mN"] < r["change_median_mN"]
    where = saved["points"]["stiffening"]
    assert where["genes"] == ["beta"] and len(where["error_mN"]) == 6  # folds × points
    assert all(len(e) == 3 for e in where["error_mN"])
    assert "| stiffening | 100 | 3 |" in (out / "table_error.md").read_text()
    missing = [*argv[2:], "--loocv", str(tmp_path / "none"), "--out", str(tmp_path / "no")]
    assert _script("table_error").main(missing) == 2
    assert not (tmp_path / "no").exists()  # nothing written for a failed start


def test_a_resumed_validation_refuses_reports_judged_by_another_rule_or_refit(tmp_path):
    validate = _script("validate_diagnosis")
    path = tmp_path / "diag" / "null0" / "report.json"
    from torchcell.diagnose.joint import CONTINUATION_STARTS, carried_refit_starts

    two = {
        "continuation": [0.316, 1.0],
        "continuation_starts": CONTINUATION_STARTS,
        "carried_refit_starts": carried_refit_starts(2),
    }
    off = {"thresholds": {"min_shape_reduction_pct": None}, "refit": two}
    validate._check_kept(path, off, None, 2)  # the same rule and refit: kept
    validate._check_kept(path, {"thresholds": {}, "refit": {}}, None, 0)  # older reports
    with pytest.raises(SystemExit, match=r"null0/report.json was made with --shape-gain None"):
        validate._check_kept(path, off, 5.0, 2)
    with pytest.raises(SystemExit, match="not None as asked"):
        shape = {"thresholds": {"min_shape_reduction_pct": 5.0}, "refit": two}
        validate._check_kept(path, shape, None, 2)
    with pytest.raises(SystemExit, match="--continuation 0 .*not 2 as asked.*same --continuation"):
        validate._check_kept(path, {"thresholds": {}, "refit": {}}, None, 2)
    # Made before session 36: continued from the GA winner alone.
    older = {**off, "refit": {"continuation": [0.316, 1.0]}}
    with pytest.raises(SystemExit, match=r"null0/report.json was continued from its GA winner "
                       r"alone, by older code .* joint_checkpoint_round\*.pt"):  # fmt: skip
        validate._check_kept(path, older, None, 2)
    # Made before session 38: its carried refits from two starts, without the trace.
    untraced = {**off, "refit": {k: v for k, v in two.items() if k != "carried_refit_starts"}}
    with pytest.raises(SystemExit, match=r"null0/report.json's carried refits started from two "
                       r"starts, by older code .*remove that report"):  # fmt: skip
        validate._check_kept(path, untraced, None, 2)
    profile = {**untraced, "refit": {**untraced["refit"], "mode": "profile"}}
    validate._check_kept(path, profile, None, 2)  # a profile fit has no carried refit


def test_progress_lines_are_stamped_with_minutes_and_quiet_prints_none(capsys, monkeypatch):
    from torchcell import cli

    now = iter([100.0, 190.0, 0.0])
    monkeypatch.setattr(cli.time, "perf_counter", lambda: next(now))
    log = cli.progress()  # started at 100 s
    log("[2]", "joint refit:", "generation 1/4")  # 90 s later
    assert capsys.readouterr().out == "[  1.5 min] [2] joint refit: generation 1/4\n"
    cli.progress(quiet=True)("anything")
    assert capsys.readouterr().out == ""
    validate = _script("validate_diagnosis")
    assert validate.parse_args(["--quiet"]).quiet and not validate.parse_args([]).quiet


def test_binomial_interval_is_the_exact_clopper_pearson_one():
    from scipy.stats import beta

    interval = _script("validate_diagnosis").binomial_interval
    for k, n in [(18, 27), (3, 10), (1, 2), (500, 1000)]:
        lo, hi = interval(k, n)
        assert lo == pytest.approx(beta.ppf(0.025, k, n - k + 1), abs=1e-9)
        assert hi == pytest.approx(beta.ppf(0.975, k + 1, n - k), abs=1e-9)
    # Nothing seen in n: the rate whose n misses have probability 2.5 % bounds it; all seen,
    # the same from below.
    assert interval(0, 30) == (0.0, pytest.approx(1 - 0.025 ** (1 / 30), abs=1e-12))
    assert interval(6, 6) == (pytest.approx(0.025 ** (1 / 6), abs=1e-12), 1.0)
    assert interval(5, 10, level=0.5)[1] - interval(5, 10, level=0.5)[0] < (
        interval(5, 10)[1] - interval(5, 10)[0]
    )
    for k, n in [(3, 2), (-1, 4), (0, 0)]:
        with pytest.raises(ValueError, match=f"got {k} of {n}"):
            interval(k, n)


def _validation(tmp_path, name, cases, shape_gain=None):
    """A finished validation's directory holding ``cases`` (the fields its report reads)."""
    d = tmp_path / name
    d.mkdir()
    full = [
        {"dataset": f"{c[0]}_clear", "injected": c[0], "strength": None if c[0] == "none"
         else "clear", "diagnosed": c[1], "true": None, "recovered": None,
         "speed_specific": False, "smooth_window": 5, "train_mse_blind_fit_mN2": 1.0,
         "train_mse_generating_genes_mN2": 1.0}
        for c in cases
    ]  # fmt: skip
    payload = {"cases": full, "shape_gain_pct": shape_gain, "continuation": [0.316, 1.0],
               "code": {"commit": "abcdef0123", "dirty": False}}  # fmt: skip
    (d / "validation.json").write_text(json.dumps(payload))
    return d


def test_pooled_validations_add_their_cases_and_refuse_mixed_rules_or_overwriting(tmp_path, capsys):
    validate = _script("validate_diagnosis")
    a = _validation(tmp_path, "a", [("stiffening", "stiffening"), ("none", "none")])
    b = _validation(tmp_path, "b", [("stiffening", "none"), ("none", "offset")])
    out = tmp_path / "pooled"
    assert validate.main(["--pool", str(a), str(b), "--out", str(out)]) == 0
    pooled = json.loads((out / "validation.json").read_text())
    assert [c["run"] for c in pooled["cases"]] == [str(a), str(a), str(b), str(b)]
    assert pooled["confusion"]["stiffening"]["stiffening"] == 1
    assert pooled["confusion"]["stiffening"]["none"] == 1
    top1 = pooled["top1_counts"]["clear"]
    assert (top1["found"], top1["of"]) == (1, 2) and pooled["top1_accuracy"]["clear"] == 0.5
    assert top1["interval_95"] == pytest.approx(list(validate.binomial_interval(1, 2)))
    assert (
        pooled["false_positives_nulls"]["found"] == 1 and pooled["false_positive_rate_nulls"] == 0.5
    )
    assert pooled["forced_attributions_out_of_catalogue"] is None
    assert [r["dir"] for r in pooled["pooled_from"]] == [str(a), str(b)]
    words = (out / "validation.md").read_text()
    assert "Pooled from 2 validations:" in words and f"- {a}: 2 cases, code abcdef0" in words
    assert "clear: 1 of 2 (50 %; 95 % interval 1–99 %)" in words
    assert f"| stiffening_clear ({b}) |" in words  # each case named with where it came from
    # Pooled again into the same place: its own earlier pool is replaced.
    assert validate.main(["--pool", str(a), "--out", str(out)]) == 0
    assert len(json.loads((out / "validation.json").read_text())["cases"]) == 2
    capsys.readouterr()
    shaped = _validation(tmp_path, "c", [("none", "none")], shape_gain=5.0)
    refusals = [
        ([str(a), str(shaped)], out, r"different --shape-gain \(null in .*a; 5.0 in .*c\)"),
        ([str(a), str(tmp_path / "gone")], out, r"--pool .*gone: no .*gone/validation.json"),
        ([str(a), str(b)], a, r"--out .*a is one of the pooled validations"),
        ([str(b)], shaped, r"c/validation.json holds a validation's own results"),
    ]
    kept = (shaped / "validation.json").read_text()
    for dirs, where, message in refusals:
        with pytest.raises(SystemExit, match=message):
            validate.main(["--pool", *dirs, "--out", str(where)])
    assert (shaped / "validation.json").read_text() == kept  # nothing overwritten
    (b / "validation.json").write_text("{not json")
    with pytest.raises(SystemExit, match=r"b/validation.json: not JSON"):
        validate.main(["--pool", str(b), "--out", str(tmp_path / "x")])
