"""Direct tests of the coarse timing acquisition model."""

from __future__ import annotations

import numpy as np

from otfs import OtfsConfig
from otfs.timing import acquire


def test_perfect_acquisition_puts_the_residual_at_the_backoff():
    cfg = OtfsConfig(timing_std_samples=0.0, timing_backoff_samples=2)
    delays = np.linspace(0.0, 1800.0, 97) / 299_792_458.0
    t = acquire(delays, cfg, np.random.default_rng(0))
    u = delays / cfg.sample_period_s
    np.testing.assert_array_equal(t.offset_samples, np.round(u).astype(np.int64) - 2)
    assert np.all(np.abs(t.residual_bins - 2.0) <= 0.5 + 1e-12)
    assert t.locked.all()


def test_window_offset_plus_residual_is_the_delay_whatever_the_error(rng):
    # d̂ = c·Ts·(n_c + r): the coarse error moves n_c, never the range
    cfg = OtfsConfig(timing_std_samples=0.8)
    delays = rng.uniform(0.0, 6e-6, 5000)
    t = acquire(delays, cfg, rng)
    np.testing.assert_allclose((t.offset_samples + t.residual_bins) * cfg.sample_period_s, delays, rtol=1e-12, atol=1e-18)


def test_lock_is_exactly_the_residual_inside_the_guard(rng):
    cfg = OtfsConfig(timing_std_samples=3.0)  # a poor acquisition: some frames are lost
    t = acquire(rng.uniform(0.0, 6e-6, 5000), cfg, rng)
    inside = (t.residual_bins >= -0.5) & (t.residual_bins <= cfg.residual_span_bins + 0.5)
    np.testing.assert_array_equal(t.locked, inside)
    assert 0 < t.locked.sum() < t.locked.size


def test_acquisition_is_deterministic_for_a_seed():
    cfg = OtfsConfig(timing_std_samples=0.5)
    d = np.linspace(1e-7, 5e-6, 50)
    a = acquire(d, cfg, np.random.default_rng(3))
    b = acquire(d, cfg, np.random.default_rng(3))
    np.testing.assert_array_equal(a.offset_samples, b.offset_samples)
