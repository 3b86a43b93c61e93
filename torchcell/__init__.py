"""torchcell: batched particle-system mechanics of cell microinjection.

Units inside the library: micrometres (µm), seconds (s), micronewtons (µN); mass then comes
in µN·s²/µm, which is exactly 1 kg (see :mod:`torchcell.params`). Data files keep the
thesis's units (mN, ms) and are converted at the boundary (:mod:`torchcell.data`).
"""

__version__ = "0.1.0"

# The data API (CSV schema, loader, pre-processing, summary): exactly torchcell.data.__all__.
from torchcell import data
from torchcell.data import *  # noqa: F403

# The simulator API.
from torchcell.forces import ModelConfig

# The fitting API: the batched GA, leave-one-out folds and the resumable run.
from torchcell.ga import GAConfig, Search  # noqa: E402
from torchcell.loocv import Fold, Problem, evaluate_folds, make_folds  # noqa: E402
from torchcell.mesh import Mesh, build_mesh, parse_mesh_spec
from torchcell.params import GENES, bounds, log_uniform, make_params
from torchcell.runner import RunSettings, load_run, run  # noqa: E402
from torchcell.simulate import SimResult, simulate

__all__ = [
    *data.__all__,
    "GENES",
    "Fold",
    "GAConfig",
    "Problem",
    "RunSettings",
    "Search",
    "evaluate_folds",
    "load_run",
    "make_folds",
    "run",
    "Mesh",
    "ModelConfig",
    "SimResult",
    "bounds",
    "build_mesh",
    "log_uniform",
    "make_params",
    "parse_mesh_spec",
    "simulate",
]
