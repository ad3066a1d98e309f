"""Direct tests of the pilot estimator on windows built from the closed-form DD channel."""

from __future__ import annotations

import numpy as np
import pytest

from otfs import OtfsConfig
from otfs.channel import complex_awgn, dd_spreading
from otfs.estimation import estimate_paths, window_columns
from otfs.theory import delay_crlb_s

CFG = OtfsConfig()


def _window(tau, nu, gain, cfg=CFG):
    """(n, R, C) window of a pilot-only frame through one path (ideal pulses, no noise)."""
    tau, nu, gain = (np.atleast_1d(np.asarray(a)) for a in (tau, nu, gain))
    h = dd_spreading(tau[:, None], nu[:, None], gain[:, None], cfg.M, cfg.N)
    # A unit pilot at the pilot bin: the received frame is the spreading function moved there,
    # and the window is read at Doppler/delay offsets from the pilot bin.
    rows = cfg.window_dopplers % cfg.N
    cols = window_columns(cfg) % cfg.M
    return h[:, rows][:, :, cols]


def test_window_spans_the_guard_plus_the_estimation_margin():
    cols = window_columns(CFG)
    w, span = CFG.estimation_half_width, CFG.residual_span_bins
    np.testing.assert_array_equal(cols, np.arange(-w, span + 2 + w))
    assert cols[0] == -w and cols[-1] == span + 1 + w


@pytest.mark.parametrize("tau, nu", [(0.0, 0.0), (1.37, 0.021), (3.5, -0.04), (0.49, 0.3)])
def test_noiseless_fractional_delay_and_doppler_are_recovered(tau, nu):
    gain = 10 ** (25 / 20) * np.exp(0.7j)
    w = _window(tau, nu, gain)
    est = estimate_paths(w, CFG)
    assert est.detected[0, 0]
    assert est.delay_bins[0, 0] == pytest.approx(tau, abs=1e-4)
    assert est.doppler_bins[0, 0] == pytest.approx(nu, abs=1e-4)
    assert abs(est.gain[0, 0] - gain) / abs(gain) < 1e-3
    # The metric J/σ² is the path energy the matched filter collects (noise variance 1):
    # all of it on the grid, most of it off the grid (the kernels' tails leave the window).
    energy = abs(gain) ** 2
    if tau == 0.0 and nu == 0.0:
        assert est.metric[0, 0] == pytest.approx(energy, rel=1e-9)
    assert 0.85 * energy <= est.metric[0, 0] <= min(energy, float(np.sum(np.abs(w) ** 2))) * (1 + 1e-9)


def test_a_common_phase_rotates_the_gain_and_nothing_else():
    w = _window([1.2, 2.7], [0.01, -0.02], [30.0, 20.0 + 5j])
    a = estimate_paths(w, CFG)
    b = estimate_paths(w * np.exp(1.1j), CFG)
    np.testing.assert_allclose(b.delay_bins, a.delay_bins, atol=1e-9)
    np.testing.assert_allclose(b.doppler_bins, a.doppler_bins, atol=1e-9)
    np.testing.assert_allclose(b.gain, a.gain * np.exp(1.1j), rtol=1e-9)


def test_weak_or_out_of_span_paths_are_missed_not_reported():
    cfg = CFG
    faint = 10 ** ((cfg.detection_threshold_db - 6) / 20)  # 6 dB below the threshold
    est = estimate_paths(_window([1.0, cfg.residual_span_bins + 2.0], [0.0, 0.0], [faint, 100.0]), cfg)
    assert not est.detected[:, 0].any()
    assert not estimate_paths(np.zeros_like(_window(1.0, 0.0, 1.0)), cfg).detected.any()


def test_delay_error_under_noise_is_near_the_crlb():
    rng = np.random.default_rng(11)
    n, snr_db = 2000, 25.0
    tau = rng.uniform(0.5, 3.5, n)
    gain = 10 ** (snr_db / 20) * np.exp(2j * np.pi * rng.random(n))
    w = _window(tau, rng.uniform(-0.04, 0.04, n), gain)
    w = w + complex_awgn(w.shape, rng)
    est = estimate_paths(w, CFG)
    err_s = (est.delay_bins[:, 0] - tau) * CFG.sample_period_s
    ratio = float(np.sqrt(np.mean(err_s**2))) / float(delay_crlb_s(CFG, snr_db))
    assert est.detected.all()
    assert 0.9 <= ratio <= 1.3  # unbiased and efficient (1.04 here; 2000 links: ±3 %)
