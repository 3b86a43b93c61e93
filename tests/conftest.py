"""Shared fixtures for the simulator's physics tests: small float64 meshes and seeded RNGs."""

from __future__ import annotations

import pytest
import torch

from torchcell.mesh import build_mesh


@pytest.fixture(scope="session")
def mesh48():
    """The 4 × 8 latitude/longitude mesh of the 350 µm embryo, in float64 (35 particles)."""
    return build_mesh(4, 8, radius=350.0, dtype=torch.float64)


@pytest.fixture(scope="session")
def unit_mesh():
    """A 4 × 8 mesh of radius 1 µm, float64: order-one numbers for the integrator tests."""
    return build_mesh(4, 8, radius=1.0, dtype=torch.float64)


@pytest.fixture
def gen():
    """A freshly seeded CPU generator, so every test draws the same numbers on every run."""
    return torch.Generator().manual_seed(1234)
