"""A per-embryo and per-speed summary of an indentation dataset after pre-processing."""

from __future__ import annotations

import dataclasses
import textwrap
from collections.abc import Sequence

import numpy as np
import pandas as pd

from torchcell.data.io import to_series
from torchcell.data.preprocess import Preprocessed, preprocess, preprocess_settings
from torchcell.data.series import IndentationSeries

KIM_2004_PENETRATION_FORCE_MN = 0.737
"""Mean chorion penetration force of zebrafish embryos at blastula, 737 µN (Kim et al. 2004,
quoted in the thesis, chapter 4)."""

THESIS_POINTS_KEPT = {100.0: 583, 120.0: 418}
"""Points the thesis reports kept after pre-processing, per speed (µm/s), section 5.5.1."""


@dataclasses.dataclass(frozen=True, eq=False)
class DataSummary:
    """Attributes:
    per_embryo: one row per series: ``speed_um_s, embryo, samples, before_touch,
        after_penetration, kept, touch_ms, penetration_force_mN, penetration_depth_um``.
    per_speed: one row per speed: ``speed_um_s, embryos, samples, kept,
        force_mean_mN, force_sd_mN, depth_mean_um, depth_sd_um, found`` (sd over
        embryos, ddof 1; ``found``: series with a penetration).
    source: where the data came from, if known.
    settings: the pre-processing settings used (``None`` if given pre-processed data).
    """

    per_embryo: pd.DataFrame
    per_speed: pd.DataFrame
    source: str | None = None
    settings: dict | None = None

    def __str__(self) -> str:
        return format_summary(self)


def summarize(
    data: pd.DataFrame | Sequence[IndentationSeries] | Sequence[Preprocessed],
    **preprocess_kwargs,
) -> DataSummary:
    """Pre-process ``data`` (unless already done) and tabulate it.

    Args:
        data: a frame in the CSV schema, series, or :func:`preprocess` results.
        **preprocess_kwargs: passed to :func:`preprocess` (its warning is not issued: the
            table reports the same counts).
    """
    source = data.attrs.get("source") if isinstance(data, pd.DataFrame) else None
    items = list(to_series(data) if isinstance(data, pd.DataFrame) else data)
    settings = None
    if items and not isinstance(items[0], Preprocessed):
        settings = preprocess_settings(**preprocess_kwargs)
        items = preprocess(items, warn=False, **preprocess_kwargs)
    rows = []
    for p in items:
        pen = p.penetration
        rows.append(
            {
                "speed_um_s": p.raw.speed_um_s,
                "embryo": p.raw.embryo,
                "samples": p.raw.n_samples,
                "before_touch": p.n_before_touch,
                "after_penetration": p.n_after_penetration,
                "kept": p.n_kept,
                "touch_ms": p.touch_time_ms,
                "penetration_force_mN": np.nan if pen is None else pen.force_mN,
                "penetration_depth_um": np.nan if pen is None else pen.depth_um,
            }
        )
    per_embryo = pd.DataFrame(rows)
    per_speed = (
        per_embryo.groupby("speed_um_s", sort=False)
        .agg(
            embryos=("embryo", "size"),
            samples=("samples", "sum"),
            kept=("kept", "sum"),
            force_mean_mN=("penetration_force_mN", "mean"),
            force_sd_mN=("penetration_force_mN", "std"),
            depth_mean_um=("penetration_depth_um", "mean"),
            depth_sd_um=("penetration_depth_um", "std"),
            found=("penetration_force_mN", "count"),
        )
        .reset_index()
    )
    return DataSummary(per_embryo, per_speed, source=source, settings=settings)


def _fmt(x: float, spec: str) -> str:
    return "—" if np.isnan(x) else format(x, spec)


def format_summary(summary: DataSummary) -> str:
    """The summary as a readable plain-text table."""
    out = []
    if summary.source:
        out.append(f"Indentation data: {summary.source}")
    out.append("Pre-processing: touch point -> cut at penetration -> moving average")
    if summary.settings:
        settings = ", ".join(f"{k}={v}" for k, v in summary.settings.items())
        out.append(textwrap.fill(settings, width=92, initial_indent="  ", subsequent_indent="  "))
    out.append("")
    out.append(
        f"{'speed':>7} {'embryo':>6} {'samples':>7} {'before':>6} {'after':>5} {'kept':>5}"
        f" {'F_pen':>7} {'d_pen':>7}"
    )
    out.append(
        f"{'(µm/s)':>7} {'':>6} {'in file':>7} {'touch':>6} {'pen.':>5} {'':>5}"
        f" {'(mN)':>7} {'(µm)':>7}"
    )
    for r in summary.per_embryo.itertuples(index=False):
        out.append(
            f"{r.speed_um_s:>7g} {r.embryo:>6d} {r.samples:>7d} {r.before_touch:>6d}"
            f" {r.after_penetration:>5d} {r.kept:>5d} {_fmt(r.penetration_force_mN, '7.3f')}"
            f" {_fmt(r.penetration_depth_um, '7.1f')}"
        )
    out.append("")
    out.append("Per speed (mean ± sd over embryos):")
    out.append(
        f"{'speed':>7} {'embryos':>7} {'samples':>7} {'kept':>5} {'(thesis)':>8}"
        f"  {'F_pen (mN)':>13}  {'d_pen (µm)':>11}"
    )
    for r in summary.per_speed.itertuples(index=False):
        thesis = THESIS_POINTS_KEPT.get(float(r.speed_um_s))
        thesis = "" if thesis is None else f"({thesis})"
        force = f"{_fmt(r.force_mean_mN, '.3f')} ± {_fmt(r.force_sd_mN, '.3f')}"
        depth = f"{_fmt(r.depth_mean_um, '.0f')} ± {_fmt(r.depth_sd_um, '.0f')}"
        found = "" if r.found == r.embryos else f"  (penetration found in {r.found})"
        out.append(
            f"{r.speed_um_s:>7g} {r.embryos:>7d} {r.samples:>7d} {r.kept:>5d} {thesis:>8}"
            f"  {force:>13}  {depth:>11}{found}"
        )
    out.append(
        f"Literature: {KIM_2004_PENETRATION_FORCE_MN:.3f} mN mean chorion penetration force "
        "at blastula (Kim et al. 2004)."
    )
    return "\n".join(out)
