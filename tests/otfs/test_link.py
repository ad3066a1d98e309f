"""Link simulation: exact noise-free recovery, ranging and BER near theory, misses, long links."""

from __future__ import annotations

import numpy as np
import pytest

from otfs import LinkBudget, NlosPath, OtfsConfig, simulate_frames, simulate_links, theory
from otfs.config import SPEED_OF_LIGHT
from swarmloc.errors import ConfigError

CFG = OtfsConfig()


@pytest.mark.parametrize("pulse", ["ideal", "rect"])
def test_noise_free_integer_delay_is_exact(rng: np.random.Generator, pulse: str) -> None:
    cfg = CFG.replace(pulse=pulse)
    tau = rng.integers(0, cfg.residual_span_bins + 1, 16).astype(float)
    fr = simulate_frames(tau, np.zeros(16), 25.0, cfg, rng=rng, noiseless=True)
    assert fr.detected.all()
    np.testing.assert_allclose(fr.delay_bins, tau, atol=1e-5)
    np.testing.assert_allclose(fr.doppler_bins, 0.0, atol=1e-5)
    assert fr.bit_errors.sum() == 0
    assert fr.bits == cfg.bits_per_frame


@pytest.mark.parametrize("modulation", ["qpsk", "16qam"])
def test_noise_free_fractional_delay_and_doppler_recovered(
    rng: np.random.Generator, modulation: str
) -> None:
    """Off-grid: without data leakage two Newton rounds converge to < 5e-4 bin (< 1 cm, < 9 Hz)."""
    cfg = CFG.replace(data_to_pilot_db=-120.0, modulation=modulation)
    tau = rng.uniform(0.0, cfg.residual_span_bins, 64)
    nu = rng.uniform(-0.9, 0.9, 64)
    fr = simulate_frames(tau, nu, 25.0, cfg, rng=rng, noiseless=True)
    np.testing.assert_allclose(fr.delay_bins, tau, atol=5e-4)
    np.testing.assert_allclose(fr.doppler_bins, nu, atol=5e-4)
    # with data the pilot estimate carries a small leakage error, which a 16-QAM frame can
    # occasionally feel even without noise; the data-aided re-estimate removes it
    receiver = CFG.replace(modulation=modulation, data_aided=modulation == "16qam")
    with_data = simulate_frames(tau, nu, 25.0, receiver, rng=rng, noiseless=True)
    assert with_data.bit_errors.sum() == 0


def test_ranging_bias_and_rmse_near_crlb(rng: np.random.Generator) -> None:
    """Target: RMSE <= 1.5 CRLB (0.56 m at 25 dB), |bias| < 0.1 m, data/pilot −15 dB, uniform fractions."""
    cfg = CFG.replace(data_to_pilot_db=-15.0)
    n = 8000
    tau = rng.uniform(0.5, 3.5, n)
    nu = rng.uniform(-0.05, 0.05, n)
    fr = simulate_frames(tau, nu, 25.0, cfg, rng=rng)
    assert fr.detected.all()
    err = (fr.delay_bins - tau) * cfg.delay_bin_m
    crlb = theory.range_crlb_m(cfg, 25.0)
    assert crlb == pytest.approx(0.372, abs=0.001)
    rmse = np.sqrt(np.mean(err**2))
    assert crlb < rmse <= 1.5 * crlb
    assert abs(np.mean(err)) < 0.1  # the target
    assert abs(np.mean(err)) < 5 * rmse / np.sqrt(n)  # and no bias the batch can resolve


def test_integer_grid_alone_would_miss_the_target(rng: np.random.Generator) -> None:
    """The peak bin alone has the 16.97/√12 = 4.9 m floor; the refinement is what gets below 1 m."""
    tau = rng.uniform(0.5, 3.5, 4000)
    fr = simulate_frames(tau, np.zeros(4000), 25.0, CFG, rng=rng)
    grid = np.round(fr.delay_bins)
    assert np.sqrt(np.mean(((grid - tau) * CFG.delay_bin_m) ** 2)) == pytest.approx(4.9, rel=0.05)
    assert np.sqrt(np.mean(((fr.delay_bins - tau) * CFG.delay_bin_m) ** 2)) < 1.0


def test_ber_matches_theory_at_minus_20_db(rng: np.random.Generator) -> None:
    """Pilot-only receiver at data/pilot −20 dB: ~90 000 errors, so ±10 % can fail."""
    cfg = CFG.replace(data_to_pilot_db=-20.0)
    n = 2000
    fr = simulate_frames(rng.uniform(0.5, 3.5, n), rng.uniform(-0.05, 0.05, n), 25.0, cfg, rng=rng)
    ber = fr.bit_errors.sum() / (n * fr.bits)
    want = theory.ber(5.0)
    assert fr.bit_errors.sum() > 50_000
    assert ber == pytest.approx(want, rel=0.10)
    assert ber > want  # estimation can only lose


def test_data_aided_ber_within_25_percent_where_pilot_only_is_not(rng: np.random.Generator) -> None:
    """At −15 dB the pilot-only CSI costs ~+40 % BER; the data-aided re-estimate is within ±25 %."""
    n = 6000
    tau, nu = rng.uniform(0.5, 3.5, n), rng.uniform(-0.05, 0.05, n)
    want = theory.ber(10.0)
    pilot = simulate_frames(tau, nu, 25.0, CFG.replace(data_to_pilot_db=-15.0), rng=rng)
    aided = simulate_frames(
        tau, nu, 25.0, CFG.replace(data_to_pilot_db=-15.0, data_aided=True), rng=rng
    )
    ber_p = pilot.bit_errors.sum() / (n * pilot.bits)
    ber_a = aided.bit_errors.sum() / (n * aided.bits)
    assert aided.bit_errors.sum() > 3000
    assert ber_a == pytest.approx(want, rel=0.25)
    assert ber_p > 1.25 * want
    err_a = (aided.delay_bins - tau) * CFG.delay_bin_m
    assert np.sqrt(np.mean(err_a**2)) < 0.5 * theory.range_crlb_m(CFG, 25.0)  # uses the data energy


def test_16qam_ber_matches_theory(rng: np.random.Generator) -> None:
    cfg = CFG.replace(modulation="16qam", data_to_pilot_db=-12.0, data_aided=True)
    n = 1000
    fr = simulate_frames(rng.uniform(0.5, 3.5, n), np.zeros(n), 25.0, cfg, rng=rng)
    ber = fr.bit_errors.sum() / (n * fr.bits)
    assert fr.bit_errors.sum() > 10_000
    assert ber == pytest.approx(theory.ber(13.0, "16qam"), rel=0.10)


def test_threshold_misses_rise_at_low_snr_and_no_false_ranges(rng: np.random.Generator) -> None:
    n = 3000
    rates = []
    for snr in (6.0, 10.0, 13.0, 16.0, 20.0):
        tau = rng.uniform(0.5, 3.5, n)
        fr = simulate_frames(tau, np.zeros(n), snr, CFG, rng=rng)
        rates.append(fr.detected.mean())
        err = np.abs(fr.delay_bins[fr.detected] - tau[fr.detected])
        assert np.all(err < 0.5), (
            f"false range at {snr} dB: {err.max():.2f} bins"
        )  # never a wrong bin
        assert np.all(np.isnan(fr.delay_bins[~fr.detected]))
        assert np.all(fr.bit_errors[~fr.detected] == fr.bits)
    assert rates[0] < 0.01 and rates[-1] == 1.0
    assert np.all(np.diff(rates) >= 0)
    assert 0.2 < rates[2] < 0.8  # the threshold (13 dB) sits on the matched-filter SNR


def test_long_links_ranged_through_coarse_timing(rng: np.random.Generator) -> None:
    """Links of 543–1800 m (beyond the DD wrap) are ranged to CRLB-level accuracy."""
    n = 4000
    d = rng.uniform(CFG.wrap_m, 1800.0, n)
    v = rng.uniform(-30, 30, n)
    links = simulate_links(d, v, CFG, rng=rng)
    assert links.detected.all()
    err = links.range_m - d
    assert np.sqrt(np.mean(err**2)) <= 1.5 * theory.range_crlb_m(CFG, 25.0)
    assert np.max(np.abs(err)) < CFG.delay_bin_m / 2
    nu = -v * CFG.carrier_hz / SPEED_OF_LIGHT
    assert np.sqrt(np.mean((links.doppler_hz - nu) ** 2)) < 2 * theory.doppler_crlb_hz(CFG, 25.0)
    assert links.bits.tolist() == [CFG.bits_per_frame] * n
    np.testing.assert_array_equal(links.snr_db, 25.0)


def test_doppler_sign_receding_is_negative(rng: np.random.Generator) -> None:
    v = np.full(500, 400.0)  # fast enough to beat the Doppler noise
    links = simulate_links(np.full(500, 700.0), v, CFG, rng=rng)
    want = -400.0 * CFG.carrier_hz / SPEED_OF_LIGHT
    assert np.mean(links.doppler_hz) == pytest.approx(want, rel=0.05)


def test_lost_acquisition_is_a_miss_never_an_aliased_range(rng: np.random.Generator) -> None:
    """Near the lock threshold some frames lock and some do not: a miss is ∞, never short."""
    cfg = CFG.replace(pilot_snr_db=14.0)
    n = 4000
    d = rng.uniform(10.0, 2000.0, n)
    links = simulate_links(d, np.zeros(n), cfg, rng=rng)
    assert 0.3 < links.detected.mean() < 0.98
    err = links.range_m[links.detected] - d[links.detected]
    assert np.max(np.abs(err)) < cfg.delay_bin_m
    assert np.all(np.isinf(links.range_m[~links.detected]))
    assert np.all(np.isnan(links.doppler_hz[~links.detected]))


def test_links_beyond_the_acquisition_window_are_misses(rng: np.random.Generator) -> None:
    d = rng.uniform(CFG.acquisition_range_m + 30.0, 3000.0, 1000)
    links = simulate_links(d, np.zeros(d.size), CFG, rng=rng)
    assert not links.detected.any() and np.all(np.isinf(links.range_m))


def test_link_budget_makes_far_links_fail(rng: np.random.Generator) -> None:
    cfg = CFG.replace(link_budget=LinkBudget(tx_power_dbm=10.0))
    d = np.repeat([100.0, 1000.0, 3000.0, 10000.0], 300)
    links = simulate_links(d, np.zeros(d.size), cfg, rng=rng)
    snr = links.snr_db.reshape(4, -1)[:, 0]
    assert np.all(np.diff(snr) < 0)
    assert snr[0] - snr[1] == pytest.approx(20.0, abs=1e-9)  # free space: 20 dB per decade
    det = links.detected.reshape(4, -1).mean(axis=1)
    assert det[0] == 1.0 and det[-1] == 0.0
    assert np.all(np.diff(det) <= 0)


def test_results_do_not_depend_on_worker_count() -> None:
    d = np.linspace(10, 1700, 700)
    v = np.linspace(-20, 20, 700)
    a = simulate_links(d, v, CFG, rng=np.random.default_rng(5), chunk_size=128, workers=1)
    b = simulate_links(d, v, CFG, rng=np.random.default_rng(5), chunk_size=128, workers=2)
    np.testing.assert_array_equal(a.range_m, b.range_m)
    np.testing.assert_array_equal(a.bit_errors, b.bit_errors)


def test_nlos_path_keeps_los_range(rng: np.random.Generator) -> None:
    """A −6 dB echo 40 m behind the LoS: first-path ranging stays unbiased within a metre."""
    cfg = CFG.replace(nlos_paths=(NlosPath(excess_delay_m=40.0, relative_power_db=-6.0),))
    n = 2000
    d = rng.uniform(10.0, 1800.0, n)
    links = simulate_links(d, np.zeros(n), cfg, rng=rng)
    assert links.detected.mean() > 0.99
    err = links.range_m[links.detected] - d[links.detected]
    assert abs(np.median(err)) < 0.3
    assert np.sqrt(np.mean(err**2)) < 1.5


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.ones((2, 2)), np.ones(4)), r"distances_m must be a 1-D array"),
        ((np.ones(3), np.ones(4)), r"radial_speeds_mps must be a 1-D array of length 3"),
        ((np.array([1.0, np.nan]), np.ones(2)), r"distances_m must be finite"),
        ((np.array([-1.0]), np.ones(1)), r"distances_m must be >= 0"),
        ((np.ones(1), np.array([5000.0])), r"\|radial_speeds_mps\| must be <= 152[23] m/s"),
    ],
)
def test_simulate_links_rejects_bad_input(args: tuple, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        simulate_links(*args, CFG, rng=np.random.default_rng(0))


def test_simulate_links_rejects_bad_options() -> None:
    with pytest.raises(ConfigError, match=r"rng must be a numpy\.random\.Generator"):
        simulate_links(np.ones(2), np.ones(2), CFG, rng=0)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="chunk_size must be an int >= 1"):
        simulate_links(np.ones(2), np.ones(2), CFG, rng=np.random.default_rng(0), chunk_size=0)
    with pytest.raises(ConfigError, match="cfg must be an OtfsConfig"):
        simulate_links(np.ones(2), np.ones(2), {"M": 32}, rng=np.random.default_rng(0))  # type: ignore[arg-type]


def test_empty_input_gives_empty_results() -> None:
    links = simulate_links(np.zeros(0), np.zeros(0), CFG, rng=np.random.default_rng(0))
    assert len(links) == 0 and links.range_m.shape == (0,)
    frames = simulate_frames(np.zeros(0), np.zeros(0), 25.0, CFG, rng=np.random.default_rng(0))
    assert frames.detected.shape == (0,) and frames.bits == CFG.bits_per_frame


def test_chunking_keeps_results_per_frame(rng: np.random.Generator) -> None:
    """Chunks of 7 frames and one batch see the same channel, so both are ranged alike."""
    tau = rng.uniform(0.5, 3.5, 50)
    a = simulate_frames(tau, np.zeros(50), 25.0, CFG, rng=np.random.default_rng(1), chunk_size=7)
    b = simulate_frames(tau, np.zeros(50), 25.0, CFG, rng=np.random.default_rng(1))
    assert a.detected.all() and b.detected.all()
    np.testing.assert_allclose(a.delay_bins, tau, atol=0.15)
    np.testing.assert_allclose(b.delay_bins, tau, atol=0.15)
