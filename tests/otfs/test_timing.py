"""Coarse acquisition from the waveform: lock, integer errors, false alarms, the fast model."""

from __future__ import annotations

import numpy as np
import pytest

from otfs import OtfsConfig, simulate_links
from otfs.config import SPEED_OF_LIGHT
from otfs.timing import acquire, lock_threshold, preamble, preamble_sample_snr_db

CFG = OtfsConfig()


def _integer_error(cfg: OtfsConfig, d: np.ndarray, timing) -> np.ndarray:
    u = d / SPEED_OF_LIGHT / cfg.sample_period_s
    return timing.offset_samples + cfg.timing_backoff_samples - np.round(u)


def test_preamble_is_a_unit_modulus_zadoff_chu_sequence() -> None:
    s = preamble(127).astype(np.complex128)
    np.testing.assert_allclose(np.abs(s), 1.0, atol=1e-6)
    # ideal periodic autocorrelation: zero at every non-zero lag
    auto = np.fft.ifft(np.abs(np.fft.fft(s)) ** 2)
    assert np.abs(auto[1:]).max() < 1e-3 * np.abs(auto[0])


def test_threshold_bounds_the_false_alarm_rate_of_noise_alone(rng: np.random.Generator) -> None:
    # a preamble 100 dB below the noise: every lock is a noise-only false alarm
    cfg = CFG.replace(acquisition_false_alarm=0.05, preamble_power_db=-100.0)
    n = 4000
    timing = acquire(rng.uniform(0, 5e-6, n), cfg, rng)
    rate = timing.locked.mean()
    assert rate <= 0.05 * 1.3  # the union bound over the W lags
    assert rate >= 0.05 * 0.2  # and not far below it: the threshold is not wasted
    assert lock_threshold(cfg) < lock_threshold(CFG)


def test_waveform_acquisition_locks_at_high_snr(rng: np.random.Generator) -> None:
    n = 3000
    d = rng.uniform(10.0, 2000.0, n)
    timing = acquire(d / SPEED_OF_LIGHT, CFG, rng, snr_db=25.0, doppler_hz=rng.uniform(-600, 600, n))
    assert timing.locked.all()
    e = _integer_error(CFG, d, timing)
    assert np.abs(e).max() <= 1 and np.mean(e != 0) < 0.05
    # the pilot's guard holds every residual
    assert np.all((timing.residual_bins >= 0) & (timing.residual_bins <= CFG.residual_span_bins))
    u = d / SPEED_OF_LIGHT / CFG.sample_period_s
    assert np.abs(timing.arrival_samples - u).max() < 0.5


def test_low_snr_misses_and_never_aliases(rng: np.random.Generator) -> None:
    n = 6000
    d = rng.uniform(10.0, 2000.0, n)
    for snr in (-10.0, 0.0, 5.0, 8.0):
        links = simulate_links(d, np.zeros(n), CFG.replace(pilot_snr_db=snr), rng=rng)
        assert np.all(np.isinf(links.range_m[~links.detected]))
        err = links.range_m[links.detected] - d[links.detected]
        assert np.all(np.abs(err) < CFG.delay_bin_m)  # no whole-sample slip, no alias
    timing = acquire(d / SPEED_OF_LIGHT, CFG, rng, snr_db=-10.0)
    assert timing.locked.mean() < 0.001


@pytest.mark.parametrize("snr", [6.0, 8.0, 10.0, 14.0])
def test_fast_model_agrees_with_the_waveform(snr: float) -> None:
    n = 5000
    out = {}
    for timing in ("waveform", "fast"):
        cfg = CFG.replace(timing=timing)
        rng = np.random.default_rng(int(snr))
        d = rng.uniform(10.0, 2000.0, n)
        t = acquire(d / SPEED_OF_LIGHT, cfg, rng, snr_db=snr)
        e = _integer_error(cfg, d, t)[t.locked]
        out[timing] = (t.locked.mean(), np.mean(e != 0), np.abs(e).max())
    (pw, ew, mw), (pf, ef, mf) = out["waveform"], out["fast"]
    assert pf == pytest.approx(pw, abs=0.04)
    assert ef == pytest.approx(ew, abs=0.01)
    assert mw <= 1 and mf <= 1


def test_preamble_snr_follows_the_frame_power() -> None:
    # pilot 1 + 608 data symbols of 0.1 over 1024 samples: −12.2 dB below the pilot SNR
    assert float(preamble_sample_snr_db(CFG, 25.0)) == pytest.approx(25.0 - 12.19, abs=0.01)
    assert float(preamble_sample_snr_db(CFG.replace(preamble_power_db=3.0), 25.0)) == pytest.approx(
        25.0 - 12.19 + 3.0, abs=0.01
    )
