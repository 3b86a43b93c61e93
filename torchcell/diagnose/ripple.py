"""A periodic ripple in the raw records: its frequency, size, and whether it is locked to contact.

The fits compare the model with the *smoothed* force (the pre-processing's moving average,
:func:`torchcell.data.preprocess`), so a ripple near a zero of that average is gone before
any residual is taken: a 5-sample average of samples 77.5 ms apart keeps 7 % of a 2.4 Hz
ripple and none of a 2.58 Hz one. :func:`scan_ripple` looks at the raw force instead.

For each embryo the raw force, minus its running linear fit over ``detrend_s`` (a high-pass
that keeps what is faster than about ``1 / detrend_s``), is fitted by least squares with
``a cos 2πft + b sin 2πft + c`` at each frequency of a grid (the samples are unevenly
spaced, so no FFT), ``t`` the time since contact. Per speed:

- the pooled power (the fitted ``a² + b²`` summed over embryos) and its peak frequency;
- at the peak, each embryo's amplitude and phase (``r ≈ |z| cos(2πft + arg z)``);
- whether the phases agree across embryos: the mean resultant length ``R`` of the unit
  phasors and the Rayleigh test's p (small ``p``: the ripple starts at the same phase
  relative to contact in every embryo, so a model with one phase per speed, such as the
  catalogue's ``periodic_disturbance``, can predict it for a left-out embryo; random phases
  cannot be predicted, only averaged away);
- the moving average's gain at the peak: how much of the ripple the smoothed curves keep.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from torchcell.data import (
    IndentationSeries,
    load_indentation_series,
    median_interval_s,
    moving_average_gain,
    preprocess,
)


@dataclass(frozen=True)
class RippleScan:
    """One speed's ripple (module docstring). ``freq_hz``, ``power [F]``: the pooled
    spectrum; ``embryos``, ``amplitude_mN``, ``phase_rad [E]``: each embryo at the peak."""

    speed: float
    freq_hz: np.ndarray
    power: np.ndarray
    peak_hz: float
    embryos: tuple[int, ...]
    amplitude_mN: np.ndarray
    phase_rad: np.ndarray
    resultant: float
    rayleigh_p: float
    smoothing_gain: float
    smooth_window: int
    interval_s: float  # the median sample interval

    @property
    def coherent_mN(self) -> float:
        """The amplitude of the embryos' mean ripple (their phasors averaged): what one
        phase per speed can predict."""
        return float(abs(np.mean(self.amplitude_mN * np.exp(1j * self.phase_rad))))

    def as_dict(self) -> dict:
        return {
            "speed_um_s": self.speed,
            "peak_hz": self.peak_hz,
            "embryos": list(self.embryos),
            "amplitude_mN": self.amplitude_mN.tolist(),
            "phase_rad": self.phase_rad.tolist(),
            "median_amplitude_mN": float(np.median(self.amplitude_mN)),
            "coherent_amplitude_mN": self.coherent_mN,
            "resultant_length": self.resultant,
            "rayleigh_p": self.rayleigh_p,
            "smoothing_gain": self.smoothing_gain,
            "smooth_window": self.smooth_window,
            "interval_s": self.interval_s,
        }


def running_linear_detrend(t: np.ndarray, y: np.ndarray, width: float) -> np.ndarray:
    """``y`` minus, at each sample, the value of the straight line fitted by least squares
    to the samples within ``width / 2`` of it (in ``t``)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if width <= 0:
        raise ValueError(f"running_linear_detrend: width must be > 0, got {width}")
    out = np.empty_like(y)
    for i, ti in enumerate(t):
        near = np.abs(t - ti) <= width / 2
        dt = t[near] - ti
        if near.sum() < 2 or np.ptp(dt) == 0:
            out[i] = y[i] - y[near].mean()
            continue
        slope, level = np.polyfit(dt, y[near], 1)
        out[i] = y[i] - level
    return out


def phasor(t: np.ndarray, r: np.ndarray, freq_hz: float) -> complex:
    """``z`` of the least-squares fit ``r ≈ Re(z e^{i2πft}) + c`` (``t`` in s)."""
    w = 2 * math.pi * freq_hz * np.asarray(t, float)
    design = np.stack([np.cos(w), np.sin(w), np.ones_like(w)], 1)
    (a, b, _), *_ = np.linalg.lstsq(design, np.asarray(r, float), rcond=None)
    return complex(a, -b)


def rayleigh_p(phases: np.ndarray) -> float:
    """The Rayleigh test's p for ``phases`` (rad) drawn uniformly, against a common
    direction: Zar's approximation ``exp(√(1 + 4n + 4(n² − Rₙ²)) − (1 + 2n))``,
    ``Rₙ = |Σ e^{iφ}|``."""
    n = len(phases)
    if n == 0:
        return math.nan
    rn = float(abs(np.sum(np.exp(1j * np.asarray(phases, float)))))
    return float(min(1.0, math.exp(math.sqrt(1 + 4 * n + 4 * (n * n - rn * rn)) - (1 + 2 * n))))


def scan_ripple(
    series: Sequence[IndentationSeries],
    *,
    smooth_window: int = 5,
    detrend_s: float = 1.2,
    freq_hz: np.ndarray | None = None,
) -> list[RippleScan]:
    """The ripple of the raw ``series`` (touch-trimmed and cut at penetration, *not*
    smoothed: :class:`torchcell.data.Preprocessed`'s ``cut``), one :class:`RippleScan` per
    speed (module docstring). ``smooth_window``: the moving average the fits' curves were
    smoothed with (for its gain at the peak); ``freq_hz``: the grid (default 0.5 Hz to the
    Nyquist frequency of the median sample interval, in steps of 0.01 Hz)."""
    out = []
    for speed in sorted({s.speed_um_s for s in series}):
        group = sorted((s for s in series if s.speed_um_s == speed), key=lambda s: s.embryo)
        if any(s.n_samples < 8 for s in group):
            short = [s.embryo for s in group if s.n_samples < 8]
            raise ValueError(f"scan_ripple: {speed:g} µm/s embryos {short} have < 8 samples")
        interval = median_interval_s(group)
        grid = np.arange(0.5, 0.5 / interval, 0.01) if freq_hz is None else np.asarray(freq_hz)
        detrended = [
            (s.time_ms / 1e3, running_linear_detrend(s.time_ms / 1e3, s.force_mN, detrend_s))
            for s in group
        ]
        power = np.array([sum(abs(phasor(t, r, f)) ** 2 for t, r in detrended) for f in grid])
        peak = float(grid[int(np.argmax(power))])
        z = np.array([phasor(t, r, peak) for t, r in detrended])
        phases = np.angle(z)
        out.append(
            RippleScan(
                speed=float(speed),
                freq_hz=grid,
                power=power,
                peak_hz=peak,
                embryos=tuple(s.embryo for s in group),
                amplitude_mN=np.abs(z),
                phase_rad=phases,
                resultant=float(abs(np.mean(np.exp(1j * phases)))),
                rayleigh_p=rayleigh_p(phases),
                smoothing_gain=abs(moving_average_gain(peak, interval, smooth_window)),
                smooth_window=smooth_window,
                interval_s=interval,
            )
        )
    return out


def scan_file(
    path: str | os.PathLike, smooth_window: int = 5, speeds: Sequence[float] | None = None
) -> list[RippleScan]:
    """:func:`scan_ripple` of the raw records of the CSV ``path`` (at ``speeds``, default
    all), touch-trimmed and cut at penetration as the fits' curves are, but not smoothed."""
    series = load_indentation_series(path)
    if speeds is not None:
        series = [s for s in series if s.speed_um_s in set(speeds)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the data summary reports what preprocessing removed
        items = preprocess(series, smooth_window=smooth_window)
    return scan_ripple([p.cut for p in items], smooth_window=smooth_window)


def summary(scan: RippleScan) -> str:
    """One line in words for a report."""
    locked = (
        "locked to contact (the same phase in every embryo"
        if scan.rayleigh_p <= 0.05
        else "not locked to contact (its phase differs between embryos"
    )
    kept = (
        "the fits see the raw force"
        if scan.smooth_window == 1
        else f"the {scan.smooth_window}-sample moving average the fits see keeps "
        f"{100 * scan.smoothing_gain:.0f} % of it"
    )
    hidden = scan.rayleigh_p <= 0.05 and scan.smooth_window > 1 and scan.smoothing_gain < 0.5
    hint = " To diagnose it, fit the raw force (--smooth-window 1)." if hidden else ""
    return (
        f"{scan.speed:g} µm/s, raw force: strongest ripple at {scan.peak_hz:.2f} Hz, amplitude "
        f"{np.median(scan.amplitude_mN):.3f} mN (median over {len(scan.embryos)} embryos; "
        f"{scan.coherent_mN:.3f} mN in their mean), {locked}: resultant length "
        f"{scan.resultant:.2f}, Rayleigh p {scan.rayleigh_p:.2g}); {kept}.{hint}"
    )
