"""torchcell: batched particle-system mechanics of cell microinjection.

Units inside the library: micrometres (µm), seconds (s), micronewtons (µN); mass then comes
in µN·s²/µm, which is exactly 1 kg (see :mod:`torchcell.params`). Data files keep the thesis's units (mN, ms) and
are converted at the boundary (:mod:`torchcell.data`).
"""

__version__ = "0.1.0"

# The data API (CSV schema, loader, pre-processing, summary); see torchcell.data.
from torchcell.data import (  # noqa: E402, F401
    COLUMNS,
    DataSummary,
    IndentationSeries,
    Penetration,
    Preprocessed,
    PreprocessWarning,
    common_grid,
    detect_penetration,
    detect_touch_point,
    load_indentation_csv,
    load_indentation_series,
    mean_curve,
    moving_average,
    parse_thesis_appendix,
    preprocess,
    resample,
    summarize,
    to_series,
    trim_to_touch,
)
