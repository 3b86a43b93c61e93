"""Indentation data: the thesis's tables, the CSV schema, pre-processing and summaries."""

from torchcell.data.io import (
    COLUMNS,
    format_indentation_csv,
    load_indentation_csv,
    load_indentation_series,
    to_series,
)
from torchcell.data.preprocess import (
    Penetration,
    Preprocessed,
    PreprocessWarning,
    common_grid,
    detect_penetration,
    detect_touch_point,
    mean_curve,
    median_interval_s,
    moving_average,
    moving_average_gain,
    moving_median,
    preprocess,
    preprocess_settings,
    resample,
    trim_to_touch,
)
from torchcell.data.series import IndentationSeries
from torchcell.data.summary import (
    KIM_2004_PENETRATION_FORCE_MN,
    THESIS_POINTS_KEPT,
    DataSummary,
    format_summary,
    summarize,
)
from torchcell.data.thesis import assign_row, parse_thesis_appendix

__all__ = [
    "COLUMNS",
    "KIM_2004_PENETRATION_FORCE_MN",
    "THESIS_POINTS_KEPT",
    "DataSummary",
    "IndentationSeries",
    "Penetration",
    "PreprocessWarning",
    "Preprocessed",
    "assign_row",
    "common_grid",
    "detect_penetration",
    "detect_touch_point",
    "format_indentation_csv",
    "format_summary",
    "load_indentation_csv",
    "load_indentation_series",
    "mean_curve",
    "moving_average",
    "median_interval_s",
    "moving_average_gain",
    "moving_median",
    "parse_thesis_appendix",
    "preprocess",
    "preprocess_settings",
    "resample",
    "summarize",
    "to_series",
    "trim_to_touch",
]
