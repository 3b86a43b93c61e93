"""The absorption study: how much of an effect's change the baseline alone can fit."""

import math

import pytest
import torch

from torchcell import ga
from torchcell.diagnose import gap
from torchcell.diagnose.absorption import (
    VISIBLE_RATIO,
    Absorption,
    absorption,
    clean_targets,
    visible_ratio,
)
from torchcell.loocv import Problem
from torchcell.mesh import build_mesh
from torchcell.params import make_params

BASE = make_params(m=1e-7, m_c=1e-7, k1=1.0, k2=0.5, b1=1e-3, b2=1e-2, kappa=1.0)
GENES = {100.0: BASE, 120.0: BASE}
DT = 1e-2
TINY = ga.GAConfig(population=4, max_generations=2)


@pytest.fixture(scope="module")
def mesh():
    return build_mesh(4, 8)


@pytest.fixture(scope="module")
def study(mesh):
    cases = [
        (None, None),
        ("offset", {"d0": 0.0, "F0": 0.05}),
        ("periodic_disturbance", {"A": 0.05, "f": 1.5, "phi": 0.5}),
    ]
    return absorption(
        cases, GENES, mesh, TINY, restarts=1, polish=3, seed=0, dt=DT, log=lambda *_: None
    )


def test_a_clean_target_without_an_effect_is_the_generating_genes_own_curve(mesh):
    folds = clean_targets(GENES, mesh, None, None, seed=0, dt=DT)
    assert [f.speed for f in folds] == [100.0, 120.0]
    problem = Problem(folds, mesh, dt=DT)
    u = ga.encode(torch.stack([BASE.double()] * 2), problem.lower, problem.upper)
    residual = problem.residual(u, torch.arange(2))
    # Only the pre-processing's cut at the touch point and the resampling stand between them.
    scale = float(torch.tensor(folds[0].target).abs().max())
    assert float(residual.abs().max()) < 0.02 * scale


def test_a_force_offset_changes_the_target_by_itself(study):
    null, shifted, _ = study
    for n, s in zip(null, shifted, strict=True):
        # F0 shifts every sample but the first (the touch point, forced to zero): the RMS
        # over the 40-point grid is F0 · √(39/40), up to the null's own misfit.
        assert s.change_mN == pytest.approx(0.05 * math.sqrt(39 / 40), abs=n.change_mN + 2e-3)


def test_the_fit_never_leaves_more_than_the_effect_changed(study):
    for per_speed in study:
        for a in per_speed:
            assert 0.0 <= a.left_mN <= a.change_mN + 1e-9


def test_a_ripple_is_mostly_left_by_the_baseline_fit(study):
    _, _, ripple = study
    for a in ripple:
        assert a.change_mN > 0.01
        assert a.absorbed_pct < 30.0


def test_absorbed_share_and_errors(mesh):
    a = Absorption(100.0, 0.04, 0.01, {})
    assert a.absorbed_pct == pytest.approx(75.0)
    assert math.isnan(Absorption(100.0, 0.0, 0.0, {}).absorbed_pct)
    with pytest.raises(ValueError, match="restarts >= 1"):
        absorption([(None, None)], GENES, mesh, TINY, restarts=0)


def test_visible_means_removing_the_bias_would_gain_criterion_a_floor():
    s = 0.06
    b = VISIBLE_RATIO * s
    floor = gap.THRESHOLDS["min_reduction_pct"] / 100
    assert 1.0 - s / math.hypot(s, b) == pytest.approx(floor, abs=1e-12)
    assert visible_ratio(5.0) == pytest.approx(0.3287, abs=1e-4)  # the old fixed 5 %
