"""Indentation data: the thesis's tables, the CSV schema, pre-processing and summaries."""

from torchcell.data.io import (
    COLUMNS,
    format_indentation_csv,
    load_indentation_csv,
    load_indentation_series,
    to_series,
)
from torchcell.data.series import IndentationSeries
from torchcell.data.thesis import assign_row, parse_thesis_appendix

__all__ = [
    "COLUMNS",
    "IndentationSeries",
    "assign_row",
    "format_indentation_csv",
    "load_indentation_csv",
    "load_indentation_series",
    "parse_thesis_appendix",
    "to_series",
]
