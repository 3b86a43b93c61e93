"""The raw records' ripple: its frequency, size and phase locking, on planted ripples."""

import math

import numpy as np
import pytest

from torchcell.data import IndentationSeries, moving_average_gain
from torchcell.diagnose.ripple import (
    phasor,
    rayleigh_p,
    running_linear_detrend,
    scan_ripple,
    summary,
)


def _times(n, rng):
    """Uneven sample times (s) like the thesis's: 80 ms, every fifth interval 70 ms."""
    steps = np.where(np.arange(n - 1) % 5 == 0, 0.070, 0.080) + rng.uniform(-2e-3, 2e-3, n - 1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _series(phases, amp=0.1, freq=2.4, speed=120.0, n=45, noise=0.01, seed=0):
    """One series per phase: a stiffening trend, a ripple ``amp cos(2πft + φ)``, noise."""
    rng = np.random.default_rng(seed)
    out = []
    for k, phase in enumerate(phases, start=1):
        t = _times(n, rng)
        d = speed * t
        force = 2e-6 * d**2 + 1e-3 * d + amp * np.cos(2 * math.pi * freq * t + phase)
        force = force + noise * rng.standard_normal(n)
        out.append(IndentationSeries(speed, k, 1e3 * t, d, force))
    return out


def test_the_phasor_of_a_sinusoid_on_uneven_samples_is_its_amplitude_and_phase():
    rng = np.random.default_rng(1)
    t = _times(60, rng)
    z = phasor(t, 0.07 * np.cos(2 * math.pi * 2.4 * t + 0.9) + 0.3, 2.4)
    assert abs(z) == pytest.approx(0.07, rel=1e-9)
    assert np.angle(z) == pytest.approx(0.9, abs=1e-9)


def test_the_running_detrend_removes_a_line_and_keeps_a_fast_ripple():
    t = np.linspace(0, 4, 60)
    assert np.abs(running_linear_detrend(t, 3.0 * t - 1.0, 1.2)).max() < 1e-12
    ripple = np.cos(2 * math.pi * 2.4 * t)
    kept = phasor(t, running_linear_detrend(t, 0.5 * t + ripple, 1.2), 2.4)
    assert abs(kept) == pytest.approx(1.0, abs=0.1)
    with pytest.raises(ValueError, match="width must be > 0"):
        running_linear_detrend(t, t, 0.0)


def test_the_rayleigh_p_matches_its_monte_carlo_value():
    rng = np.random.default_rng(2)
    n = 10
    draws = rng.uniform(0, 2 * math.pi, (40000, n))
    resultant = np.abs(np.exp(1j * draws).mean(1))
    for r in (0.3, 0.5, 0.7):
        # n phases with resultant length r: ±a, with cos a = r
        a = math.acos(r)
        phases = np.array([a, -a] * (n // 2))
        assert abs(np.exp(1j * phases).mean()) == pytest.approx(r)
        assert rayleigh_p(phases) == pytest.approx((resultant >= r).mean(), abs=0.01)
    assert rayleigh_p(np.zeros(n)) < 1e-4
    assert rayleigh_p(2 * math.pi * np.arange(n) / n) == pytest.approx(1.0)


def test_a_ripple_locked_to_contact_is_found_with_its_frequency_size_and_phase():
    phases = np.full(10, -2.3) + np.random.default_rng(3).normal(0, 0.3, 10)
    (scan,) = scan_ripple(_series(phases))
    assert scan.peak_hz == pytest.approx(2.4, abs=0.03)
    assert np.median(scan.amplitude_mN) == pytest.approx(0.1, rel=0.1)
    assert np.allclose(scan.phase_rad, phases, atol=0.2)
    assert scan.resultant > 0.8 and scan.rayleigh_p < 1e-3  # σ 0.3 rad: E[R] = 0.96
    assert scan.coherent_mN == pytest.approx(0.1 * scan.resultant, rel=0.1)
    interval = np.median(np.diff(_times(45, np.random.default_rng(0))))
    assert scan.smoothing_gain == pytest.approx(
        abs(moving_average_gain(scan.peak_hz, interval, 5)), abs=0.01
    )
    assert "locked to contact" in summary(scan) and "keeps" in summary(scan)
    assert "fit the raw force (--smooth-window 1)" in summary(scan)  # 2.4 Hz: 5 % kept


def test_a_ripple_of_random_phase_is_not_locked_and_averages_away():
    phases = 2 * math.pi * np.arange(10) / 10 + 0.2
    (scan,) = scan_ripple(_series(phases), smooth_window=1)
    assert scan.peak_hz == pytest.approx(2.4, abs=0.03)
    assert np.median(scan.amplitude_mN) == pytest.approx(0.1, rel=0.1)
    assert scan.rayleigh_p > 0.5 and scan.coherent_mN < 0.02
    assert scan.smoothing_gain == 1.0
    assert "not locked" in summary(scan) and "raw force" in summary(scan)
    assert "--smooth-window" not in summary(scan)


def test_speeds_are_scanned_apart_and_a_short_series_is_named():
    both = _series(np.zeros(6)) + _series(np.zeros(6), speed=100.0, freq=1.5, seed=4)
    scans = scan_ripple(both)
    assert [s.speed for s in scans] == [100.0, 120.0]
    assert scans[0].peak_hz == pytest.approx(1.5, abs=0.05)
    short = _series(np.zeros(3))
    short[1] = IndentationSeries(
        120.0, 2, short[1].time_ms[:6], short[1].deformation_um[:6], short[1].force_mN[:6]
    )
    with pytest.raises(ValueError, match=r"120 µm/s embryos \[2\] have < 8 samples"):
        scan_ripple(short)
