"""Pre-processing of indentation curves (thesis 4.5 and 5.5.1), one pure function per step.

The pipeline (:func:`preprocess`): find the touch point and start the series there
(:func:`detect_touch_point`, :func:`trim_to_touch`), cut it at penetration
(:func:`detect_penetration`), smooth the force (:func:`moving_average`). A training set's
curves are then put on a common deformation grid and averaged (:func:`common_grid`,
:func:`resample`, :func:`mean_curve`).

Filters here are centred and keep the ends in place: at sample ``i`` of ``n`` the window's
half-width is ``min(window // 2, i, n - 1 - i)``, so it shrinks symmetrically towards the
ends, the first and last samples are kept as they are, and nothing is shifted in time.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import warnings
from collections.abc import Sequence

import numpy as np

from torchcell.data.series import IndentationSeries


class PreprocessWarning(UserWarning):
    """Issued by :func:`preprocess` to list what it removed from each series."""


def _check_window(window: int, name: str) -> int:
    if int(window) != window or window < 1 or window % 2 == 0:
        raise ValueError(f"{name}: window must be an odd integer >= 1, got {window!r}")
    return int(window)


def _vector(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d [sample] array, got shape {x.shape}")
    return x


def _half_widths(n: int, window: int) -> np.ndarray:
    i = np.arange(n)
    return np.minimum(window // 2, np.minimum(i, n - 1 - i))


def moving_average(x, window: int) -> np.ndarray:
    """Centred moving average of ``x`` (``[sample]``) over ``window`` samples (odd, >= 1).

    Edges: the window shrinks symmetrically near the ends (half-width
    ``min(window // 2, i, n - 1 - i)``), so ``x[0]`` and ``x[-1]`` are returned unchanged
    and a linear ``x`` is reproduced exactly. ``window=1`` is the identity.
    """
    window = _check_window(window, "moving_average")
    x = _vector(x, "moving_average")
    if x.size == 0 or window == 1:  # exactly: the running sums below would round
        return x.copy()
    h = _half_widths(x.size, window)
    csum = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(x.size)
    return (csum[i + h + 1] - csum[i - h]) / (2 * h + 1)


def moving_average_gain(freq_hz: float, interval_s: float, window: int) -> float:
    """The factor by which :func:`moving_average` over ``window`` samples ``interval_s``
    apart scales a sine of ``freq_hz`` (away from the edges):
    ``sin(π f w Δt) / (w sin(π f Δt))``. At the data's 75 ms and the pre-processing's
    window of 5, a 1.5 Hz ripple keeps 0.57 of its amplitude."""
    window = _check_window(window, "moving_average_gain")
    if not (interval_s > 0 and freq_hz >= 0):
        raise ValueError(
            f"moving_average_gain: need interval_s > 0 and freq_hz >= 0; got {interval_s}, "
            f"{freq_hz}"
        )
    x = math.pi * freq_hz * interval_s
    if math.sin(x) == 0.0:  # the samples all see one phase (the limit for an odd window)
        return 1.0
    return math.sin(window * x) / (window * math.sin(x))


def median_interval_s(series: Sequence[IndentationSeries]) -> float:
    """The median sample interval (s) of ``series`` pooled: the interval the moving
    average's gain (:func:`moving_average_gain`) is taken at for unevenly sampled data."""
    return float(np.median(np.concatenate([np.diff(s.time_ms) for s in series]))) / 1e3


def moving_median(x, window: int) -> np.ndarray:
    """Centred running median of ``x`` over ``window`` samples, with :func:`moving_average`'s
    edges. Removes single-sample spikes (``window=3``) without rounding off a ramp's kink."""
    window = _check_window(window, "moving_median")
    x = _vector(x, "moving_median")
    h = _half_widths(x.size, window)
    out = np.empty_like(x)
    full = h == window // 2
    if x.size >= window:
        out[full] = np.median(np.lib.stride_tricks.sliding_window_view(x, window), axis=1)
    for i in np.flatnonzero(~full):  # the shrinking ends
        out[i] = np.median(x[i - h[i] : i + h[i] + 1])
    return out


def _hinge_sse(t: np.ndarray, r: np.ndarray, t0: np.ndarray) -> np.ndarray:
    """``[candidate]`` least-squares misfit of ``r ≈ a max(0, t - t0)`` (best ``a``), up to a
    constant."""
    u = np.maximum(0.0, t[None, :] - t0[:, None])  # [candidate, sample]
    uu = (u * u).sum(axis=1)
    ru = (u * r[None, :]).sum(axis=1)
    return np.where(uu > 0, -(ru**2) / np.where(uu > 0, uu, 1.0), 0.0)


def _hinge_fit(t: np.ndarray, r: np.ndarray, n_fine: int = 201) -> float:
    """The hinge point ``t0`` of ``r ≈ a max(0, t - t0)``: best sample time, then refined on
    a fine grid over the two intervals beside it."""

    # At the sample times, from suffix sums (O(n)): for t0 = t[i] the hinge covers m > i.
    def suffix(x):
        return np.concatenate([np.cumsum(x[::-1])[::-1][1:], [0.0]])

    x = t - t[0]  # the hinge is shift-invariant; small numbers keep the sums exact
    s1, sx, sxx, sr, srx = (suffix(v) for v in (np.ones_like(x), x, x * x, r, r * x))
    uu = sxx - 2 * x * sx + x * x * s1
    ru = srx - x * sr
    coarse = np.where(uu > 0, -(ru**2) / np.where(uu > 0, uu, 1.0), 0.0)
    i = int(np.argmin(coarse[:-1]))
    fine = np.linspace(t[max(i - 1, 0)], t[min(i + 1, t.size - 1)], n_fine)
    return float(fine[int(np.argmin(_hinge_sse(t, r, fine)))])


def detect_touch_point(
    time, force, *, level: float = 0.0, window: int = 5, fit_fraction: float = 0.3
) -> float:
    """The time the micropipette touches the membrane (thesis 4.5).

    The thesis finds "the zero point by linear interpolation at the beginning of the area
    that the slope of the force-time chart remains positive". Here:

    1. ``fs``, the running median of ``force`` over ``window`` samples, ignores noise and
       single spikes but keeps a ramp's kink in place. The stretch over which the force
       rises to its maximum starts after the last sample before the maximum with
       ``fs <= level``.
    2. If there is no such sample, or it is the first sample and reads ``level`` exactly,
       the series starts at its touch point (the appendix tables do): ``time[0]``.
    3. Otherwise the touch time is where a line through the start of the ramp reaches
       ``level``: a hinge ``level + a max(0, t - t0)`` is fitted by least squares to the
       samples from ``j - (k - j)`` to ``k``, where ``j`` is that last sample at the level
       and ``k`` the first where ``fs`` reaches ``fit_fraction`` of the way from ``level``
       to its maximum; ``t0`` is returned (the best sample time, refined to 1/100 of the
       sample interval around it).

    Args:
        time: ``[sample]`` time (ms), increasing.
        force: ``[sample]`` force (mN).
        level: the contact force level (mN); 0 for a sensor with its DC offset removed.
        window: running-median window (odd).
        fit_fraction: how far up the ramp the hinge fit reaches (0 < fit_fraction <= 1).

    Returns:
        The touch time (ms).

    Raises:
        ValueError: the force never rises above ``level``.
    """
    time = _vector(time, "detect_touch_point")
    force = _vector(force, "detect_touch_point")
    if time.shape != force.shape or time.size < 2:
        raise ValueError(
            f"detect_touch_point: time and force must be [sample] arrays of one length >= 2; "
            f"got {time.shape} and {force.shape}"
        )
    if not 0 < fit_fraction <= 1:
        raise ValueError(f"detect_touch_point: need 0 < fit_fraction <= 1, got {fit_fraction}")
    fs = moving_median(force, window)
    peak = int(np.argmax(fs))
    if fs[peak] <= level:
        raise ValueError(f"detect_touch_point: force never rises above level={level} mN")
    below = np.flatnonzero(fs[: peak + 1] <= level)
    if below.size == 0 or (below[-1] == 0 and force[0] == level):
        return float(time[0])
    j = int(below[-1])
    target = level + fit_fraction * (fs[peak] - level)
    k = j + 1 + int(np.argmax(fs[j + 1 : peak + 1] >= target))
    k = min(max(k, j + 2), time.size - 1)  # at least two samples past the last one below
    lo = max(0, j - (k - j))  # as far back as the fit reaches forward
    return _hinge_fit(time[lo : k + 1], force[lo : k + 1] - level)


def trim_to_touch(series: IndentationSeries, touch_time_ms: float) -> IndentationSeries:
    """The series from its touch point on, with time and deformation measured from it.

    Samples before ``touch_time_ms`` are removed (none is added); time is shifted by
    ``touch_time_ms`` and deformation by its value there (linearly interpolated), so a
    series that starts at its touch point is returned unchanged.
    """
    t, d = series.time_ms, series.deformation_um
    keep = t >= touch_time_ms
    d0 = float(np.interp(touch_time_ms, t, d))
    out = series.take(keep)
    return dataclasses.replace(
        out, time_ms=out.time_ms - touch_time_ms, deformation_um=out.deformation_um - d0
    )


@dataclasses.dataclass(frozen=True)
class Penetration:
    """Where the micropipette pierced the chorion.

    Attributes:
        index: the last loaded sample (the series is cut after it).
        collapse_index: the first sample of the sustained force drop.
        peak_index: the sample of the smoothed force maximum before the collapse.
        force_mN: penetration force, the smoothed force maximum before the collapse (mN).
        depth_um: deformation at ``index`` (µm).
    """

    index: int
    collapse_index: int
    peak_index: int
    force_mN: float
    depth_um: float


def detect_penetration(
    deformation,
    force,
    *,
    median_window: int = 3,
    drop_fraction: float = 0.5,
    hold: int = 3,
    plateau_fraction: float = 0.8,
    min_peak_fraction: float = 0.5,
) -> Penetration | None:
    """The penetration point: where the force collapses after its maximum.

    With ``fs`` the running median of ``force`` over ``median_window`` samples (a single spike, up
    or down, does not move it), the collapse is the first sample ``c`` from which the raw
    force stays below ``(1 - drop_fraction)`` times the running maximum of ``fs`` for
    ``hold`` samples, that maximum being at least ``min_peak_fraction`` of the largest
    ``fs`` (so an early dip in a noisy toe region is not a collapse). The force before the
    collapse is smoothed again on its own (so the falling samples do not pull the last
    loaded ones down); its maximum is the penetration force, and the last sample within
    ``plateau_fraction`` of it is the penetration point.

    Args:
        deformation: ``[sample]`` deformation (µm).
        force: ``[sample]`` force (mN).
        median_window: running-median window (odd; 1 = no smoothing).
        drop_fraction: the fraction of the peak the force must lose at the collapse.
        hold: for how many samples the drop must last.
        plateau_fraction: samples before the collapse with smoothed force at least this
            fraction of the peak still count as loaded.
        min_peak_fraction: the running peak at the collapse must be at least this fraction
            of the largest smoothed force.

    Returns:
        A :class:`Penetration`, or ``None`` when the force never collapses.
    """
    d = _vector(deformation, "detect_penetration")
    f = _vector(force, "detect_penetration")
    if d.shape != f.shape:
        raise ValueError(
            f"detect_penetration: deformation {d.shape} and force {f.shape} differ in shape"
        )
    if not 0 < drop_fraction < 1 or not 0 < plateau_fraction <= 1 or hold < 1:
        raise ValueError(
            "detect_penetration: need 0 < drop_fraction < 1, 0 < plateau_fraction <= 1, "
            f"hold >= 1; got {drop_fraction}, {plateau_fraction}, {hold}"
        )
    fs = moving_median(f, median_window)
    run_max = np.maximum.accumulate(fs)
    gate = min_peak_fraction * fs.max()
    collapse = None
    for i in range(1, f.size - hold + 1):
        peak = run_max[i - 1]
        if peak > 0 and peak >= gate and np.all(f[i : i + hold] < (1 - drop_fraction) * peak):
            collapse = i
            break
    if collapse is None:
        return None
    g = moving_median(f[:collapse], median_window)
    peak_index = int(np.argmax(g))
    loaded = np.flatnonzero(g >= plateau_fraction * g[peak_index])
    index = int(loaded[-1])
    return Penetration(
        index=index,
        collapse_index=collapse,
        peak_index=peak_index,
        force_mN=float(g[peak_index]),
        depth_um=float(d[index]),
    )


def resample(deformation, force, grid) -> np.ndarray:
    """``[grid]`` force linearly interpolated at the deformations ``grid`` (µm).

    ``deformation`` must increase strictly and cover ``grid`` (no extrapolation).
    """
    d = _vector(deformation, "resample")
    f = _vector(force, "resample")
    grid = _vector(grid, "resample")
    if d.shape != f.shape or d.size < 2:
        raise ValueError(
            f"resample: deformation {d.shape} and force {f.shape} need one length >= 2"
        )
    if np.any(np.diff(d) <= 0):
        raise ValueError("resample: deformation must increase strictly")
    if grid.size and (grid.min() < d[0] or grid.max() > d[-1]):
        raise ValueError(
            f"resample: grid [{grid.min():g}, {grid.max():g}] µm is outside the series' "
            f"deformation range [{d[0]:g}, {d[-1]:g}] µm"
        )
    return np.interp(grid, d, f)


def _deformation(s) -> np.ndarray:
    return _vector(getattr(s, "deformation_um", s), "common_grid")


def common_grid(
    series: Sequence[IndentationSeries | np.ndarray],
    *,
    n_points: int | None = None,
    step: float | None = None,
) -> np.ndarray:
    """A deformation grid (µm) over the range every series covers.

    From the largest first deformation to the smallest last one (for cut series: up to
    the smallest penetration depth). Give exactly one of ``n_points`` (evenly spaced, both
    ends included) or ``step`` (µm, from the start; the end is included when it falls on
    the step).

    Args:
        series: series (or ``[sample]`` deformation arrays).
    """
    if (n_points is None) == (step is None):
        raise ValueError("common_grid: give exactly one of n_points and step")
    if not series:
        raise ValueError("common_grid: no series")
    ds = [_deformation(s) for s in series]
    lo = max(float(d[0]) for d in ds)
    hi = min(float(d[-1]) for d in ds)
    if not hi > lo:
        raise ValueError(
            f"common_grid: the series share no deformation range ({lo:g} >= {hi:g} µm)"
        )
    if n_points is not None:
        if n_points < 2:
            raise ValueError(f"common_grid: n_points must be >= 2, got {n_points}")
        return np.linspace(lo, hi, int(n_points))
    if not step > 0:
        raise ValueError(f"common_grid: step must be positive, got {step}")
    return lo + step * np.arange(int(np.floor((hi - lo) / step + 1e-9)) + 1)


def mean_curve(
    series: Sequence[IndentationSeries], grid, *, ddof: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """The mean force curve of a set of embryos on ``grid``, and its spread.

    Each series' force is resampled onto ``grid`` (:func:`resample`); the result is the
    per-grid-point mean and standard deviation (``ddof``) across series, each ``[grid]``
    (mN). This is the curve a GA fits in one leave-one-out fold: the mean of the nine
    training embryos.
    """
    if len(series) <= ddof:
        raise ValueError(f"mean_curve: need more than ddof={ddof} series, got {len(series)}")
    forces = np.stack([resample(s.deformation_um, s.force_mN, grid) for s in series])
    return forces.mean(axis=0), forces.std(axis=0, ddof=ddof)


@dataclasses.dataclass(frozen=True, eq=False)
class Preprocessed:
    """One series through :func:`preprocess`.

    Attributes:
        raw: the series as loaded.
        cut: from the touch point to penetration, force not smoothed.
        series: ``cut`` with its force smoothed: the curve to fit.
        touch_time_ms: the touch point, in ``raw``'s time (ms).
        n_before_touch: samples removed before the touch point.
        penetration: in ``cut``'s (and the trimmed series') indices; ``None`` if not found.
        n_after_penetration: samples removed after penetration.
    """

    raw: IndentationSeries
    cut: IndentationSeries
    series: IndentationSeries
    touch_time_ms: float
    n_before_touch: int
    penetration: Penetration | None
    n_after_penetration: int

    @property
    def n_kept(self) -> int:
        return self.series.n_samples


def preprocess_settings(**kwargs) -> dict[str, object]:
    """The settings :func:`preprocess` would use given ``kwargs``: its defaults (and
    :func:`detect_penetration`'s), updated with ``kwargs``. Unknown names raise."""
    settings = {}
    for fn in (preprocess, detect_penetration):
        for name, param in inspect.signature(fn).parameters.items():
            if param.default is not inspect.Parameter.empty and param.kind is param.KEYWORD_ONLY:
                settings[name] = param.default
    settings.pop("warn")
    unknown = sorted(set(kwargs) - set(settings))
    if unknown:
        raise TypeError(f"preprocess: unknown setting(s) {unknown}; known: {sorted(settings)}")
    return settings | kwargs


def preprocess(
    series: Sequence[IndentationSeries],
    *,
    touch_level: float = 0.0,
    touch_window: int = 5,
    touch_fit_fraction: float = 0.3,
    smooth_window: int = 5,
    warn: bool = True,
    **penetration_kwargs,
) -> list[Preprocessed]:
    """Touch point, then cut at penetration, then smoothing, for each series.

    Args:
        series: the series to process.
        touch_level, touch_window, touch_fit_fraction: :func:`detect_touch_point`'s
            ``level``, ``window`` and ``fit_fraction``.
        smooth_window: :func:`moving_average` window for the cut force.
        warn: issue a :class:`PreprocessWarning` listing, per series, what was removed.
        **penetration_kwargs: passed to :func:`detect_penetration`.

    Returns:
        One :class:`Preprocessed` per series, in order. A series whose force never
        collapses is kept whole (and the warning says so).
    """
    out, notes = [], []
    for s in series:
        touch = detect_touch_point(
            s.time_ms,
            s.force_mN,
            level=touch_level,
            window=touch_window,
            fit_fraction=touch_fit_fraction,
        )
        trimmed = trim_to_touch(s, touch)
        pen = detect_penetration(trimmed.deformation_um, trimmed.force_mN, **penetration_kwargs)
        cut = trimmed if pen is None else trimmed.take(slice(0, pen.index + 1))
        smoothed = dataclasses.replace(cut, force_mN=moving_average(cut.force_mN, smooth_window))
        item = Preprocessed(
            raw=s,
            cut=cut,
            series=smoothed,
            touch_time_ms=touch,
            n_before_touch=s.n_samples - trimmed.n_samples,
            penetration=pen,
            n_after_penetration=trimmed.n_samples - cut.n_samples,
        )
        out.append(item)
        where = (
            "no penetration found, all kept"
            if pen is None
            else f"{item.n_after_penetration} after penetration at {pen.depth_um:.1f} µm"
        )
        notes.append(
            f"  {s.speed_um_s:g} µm/s embryo {s.embryo}: {item.n_before_touch} before the touch "
            f"point, {where}; {item.n_kept} of {s.n_samples} kept"
        )
    if warn and notes:
        warnings.warn(
            "preprocess removed samples (force then smoothed, moving average window "
            f"{smooth_window}):\n" + "\n".join(notes),
            PreprocessWarning,
            stacklevel=2,
        )
    return out
