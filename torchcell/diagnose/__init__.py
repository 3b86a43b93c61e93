"""Diagnosis of the sim-to-real gap: where the calibrated model misses the data."""

from torchcell.diagnose.residuals import (
    EmbryoResidual,
    ResidualReport,
    analyze_residuals,
    gap_budget,
    held_out_residuals,
)

__all__ = [
    "EmbryoResidual",
    "ResidualReport",
    "analyze_residuals",
    "gap_budget",
    "held_out_residuals",
]
