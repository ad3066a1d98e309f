"""The link abstraction against the full frame simulation it was calibrated on."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest

from otfs import LinkBudget, OtfsConfig, simulate_links
from otfs.abstract import (
    SNR_GRID_DB,
    AbstractTables,
    calibrate,
    default_tables,
    sample_links,
)
from otfs.budget import pilot_snr_db
from otfs.config import SPEED_OF_LIGHT
from swarmloc.errors import ConfigError

CFG = OtfsConfig()


def _links(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Distances across the acquisition window (far beyond the 543 m wrap), UAV speeds."""
    return rng.uniform(20.0, 2100.0, n), rng.uniform(-30.0, 30.0, n)


def _stats(links, d: np.ndarray) -> tuple[float, float]:
    det = links.detected
    return float(det.mean()), float(np.sqrt(np.mean((links.range_m[det] - d[det]) ** 2)))


# Across the waterfall: where detection falls (11–12 dB), the knee (13–14 dB), the
# 18 dB shoulder and two high SNRs where the data's leakage sets the error. The low
# points get more links so the detection rate's noise stays ~3 % there.
@pytest.mark.parametrize(
    ("snr_db", "n_full"),
    [(11.0, 6000), (12.5, 4000), (14.0, 2500), (18.0, 2000), (25.0, 2000), (40.0, 2000)],
)
def test_detection_and_rmse_within_10_percent_of_the_full_simulation(
    snr_db: float, n_full: int
) -> None:
    cfg = CFG.replace(pilot_snr_db=snr_db)
    rng = np.random.default_rng(int(snr_db * 10))
    d, v = _links(n_full, rng)
    full = simulate_links(d, v, cfg, rng=rng)
    da, va = _links(100_000, rng)
    abstract = sample_links(da, va, cfg, rng=rng)
    p_full, rmse_full = _stats(full, d)
    p_abs, rmse_abs = _stats(abstract, da)
    assert abs(p_abs - p_full) <= 0.10 * p_full, (p_abs, p_full)
    assert abs(rmse_abs - rmse_full) <= 0.10 * rmse_full, (rmse_abs, rmse_full)


@pytest.mark.parametrize("band_m", [(20.0, 540.0), (560.0, 1080.0), (1100.0, 2100.0)])
def test_beyond_the_delay_wrap_the_tables_hold_as_near(band_m: tuple[float, float]) -> None:
    # the tables pool all distances: the full simulation must not depend on them, beyond
    # the 543 m wrap included (the timing acquisition places the window). 13 dB: the knee,
    # where a distance effect on acquisition would show first
    cfg = CFG.replace(pilot_snr_db=13.0)
    rng = np.random.default_rng(int(band_m[0]))
    d = rng.uniform(*band_m, 3000)
    v = rng.uniform(-30.0, 30.0, d.size)
    full = simulate_links(d, v, cfg, rng=rng)
    da = rng.uniform(*band_m, 100_000)
    abstract = sample_links(da, rng.uniform(-30.0, 30.0, da.size), cfg, rng=rng)
    (p_full, rmse_full), (p_abs, rmse_abs) = _stats(full, d), _stats(abstract, da)
    assert abs(p_abs - p_full) <= 0.10 * p_full, (p_abs, p_full)
    assert abs(rmse_abs - rmse_full) <= 0.10 * rmse_full, (rmse_abs, rmse_full)


@pytest.mark.parametrize("snr_db", [16.0, 35.0])
def test_an_off_grid_data_to_pilot_ratio_is_interpolated(snr_db: float) -> None:
    # -7 dB lies between the tables' -10 and -5 dB; at 16 dB the BER is ~1e-2, at 35 dB
    # the data's leakage sets the range error
    cfg = CFG.replace(pilot_snr_db=snr_db, data_to_pilot_db=-7.0)
    rng = np.random.default_rng(7)
    d, v = _links(2500, rng)
    full = simulate_links(d, v, cfg, rng=rng)
    da, va = _links(100_000, rng)
    abstract = sample_links(da, va, cfg, rng=rng)
    (p_full, rmse_full), (p_abs, rmse_abs) = _stats(full, d), _stats(abstract, da)
    assert abs(rmse_abs - rmse_full) <= 0.10 * rmse_full, (rmse_abs, rmse_full)
    assert abs(p_abs - p_full) <= 0.01
    if snr_db < 20:
        ber_full = full.bit_errors[full.detected].sum() / full.bits[full.detected].sum()
        ber_abs = abstract.bit_errors[abstract.detected].sum() / abstract.bits[abstract.detected].sum()
        assert ber_abs == pytest.approx(ber_full, rel=0.10)


def test_the_error_follows_the_fractional_delay() -> None:
    # data/pilot 0 dB, 40 dB: no leakage at a whole-sample delay, the most at half a sample
    cfg = CFG.replace(pilot_snr_db=40.0, data_to_pilot_db=0.0)
    rng = np.random.default_rng(3)
    whole = rng.integers(2, 120, 20_000).astype(float)
    near = sample_links(whole * cfg.delay_bin_m + 0.01, np.zeros(whole.size), cfg, rng=rng)
    half = sample_links((whole + 0.5) * cfg.delay_bin_m, np.zeros(whole.size), cfg, rng=rng)
    err_near = np.std(near.range_m - whole * cfg.delay_bin_m - 0.01)
    err_half = np.std(half.range_m - (whole + 0.5) * cfg.delay_bin_m)
    assert err_half > 8.0 * err_near


def test_results_follow_simulate_links_conventions() -> None:
    rng = np.random.default_rng(1)
    cfg = CFG.replace(link_budget=LinkBudget(tx_power_dbm=10.0))  # the waterfall near 700 m
    d, v = _links(50_000, rng)
    links = sample_links(d, v, cfg, rng=rng)
    det = links.detected
    assert len(links) == d.size and 0.2 < det.mean() < 0.8
    np.testing.assert_array_equal(links.snr_db, pilot_snr_db(d, cfg))
    assert np.all(np.isinf(links.range_m[~det])) and np.all(np.isnan(links.doppler_hz[~det]))
    assert np.all(np.isfinite(links.range_m[det])) and np.all(np.isfinite(links.doppler_hz[det]))
    assert np.all(links.bit_errors[~det] == cfg.bits_per_frame)
    assert np.all((links.bit_errors >= 0) & (links.bit_errors <= links.bits))
    assert np.all(links.bits == cfg.bits_per_frame) and np.all(np.isfinite(links.metric_db))
    # detection falls with distance through the link budget
    assert det[d < 400].mean() > 0.95 and det[d > 1200].mean() < 0.1
    nu = -v * cfg.carrier_hz / SPEED_OF_LIGHT
    assert np.abs(links.doppler_hz[det] - nu[det]).mean() < 0.2 * cfg.doppler_bin_hz


def test_snr_matches_the_simulation_and_the_metric_is_the_receivers_estimate() -> None:
    rng = np.random.default_rng(2)
    cfg = CFG.replace(link_budget=LinkBudget())
    d, v = _links(3000, rng)
    full = simulate_links(d, v, cfg, rng=rng)
    abstract = sample_links(d, v, cfg, rng=rng)
    np.testing.assert_array_equal(abstract.snr_db, full.snr_db)
    gap_full = np.median(full.metric_db[full.detected] - full.snr_db[full.detected])
    gap_abs = np.median(abstract.metric_db[abstract.detected] - abstract.snr_db[abstract.detected])
    assert gap_abs == pytest.approx(gap_full, abs=0.1)


def test_acquisition_window_and_doppler_window_edges() -> None:
    rng = np.random.default_rng(4)
    n = 20_000
    # beyond the correlator's last lag (127.5 samples, 2163 m) nothing is found
    far = sample_links(np.full(n, 2170.0), np.zeros(n), CFG, rng=rng)
    near = sample_links(np.full(n, 2150.0), np.zeros(n), CFG, rng=rng)
    assert not far.detected.any() and near.detected.mean() > 0.99
    # near the Doppler window's edge the receiver loses frames, as the simulation does
    vmax = CFG.max_speed_mps
    edge = sample_links(np.full(n, 500.0), np.full(n, 0.99 * vmax), CFG, rng=rng)
    assert edge.detected.mean() < 0.99 * near.detected.mean()


def test_snr_outside_the_grid_is_clamped_to_its_ends() -> None:
    rng = np.random.default_rng(5)
    d, v = _links(50_000, rng)
    lo, hi = SNR_GRID_DB[0], SNR_GRID_DB[-1]
    below = sample_links(d, v, CFG.replace(pilot_snr_db=lo - 20.0), rng=rng)
    at_lo = sample_links(d, v, CFG.replace(pilot_snr_db=lo), rng=rng)
    assert below.detected.mean() == pytest.approx(at_lo.detected.mean(), abs=3e-3)
    assert below.detected.mean() < 0.01
    above = sample_links(d, v, CFG.replace(pilot_snr_db=hi + 30.0), rng=rng)
    at_hi = sample_links(d, v, CFG.replace(pilot_snr_db=hi), rng=rng)
    assert _stats(above, d)[1] == pytest.approx(_stats(at_hi, d)[1], rel=0.05)
    # the reported SNR is the link's own, not the clamped one
    assert np.all(above.snr_db == hi + 30.0)


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        (CFG.replace(M=64), r"OtfsConfig.M = 32; got 64"),
        (CFG.replace(data_aided=True), r"OtfsConfig.data_aided = False; got True"),
        (CFG.replace(timing="fast"), r"OtfsConfig.timing = 'waveform'; got 'fast'"),
        (CFG.replace(data_to_pilot_db=-25.0), r"data_to_pilot_db must be in \[-20, 0\] dB"),
    ],
)
def test_configurations_the_tables_do_not_hold_for_are_refused(cfg, match) -> None:
    with pytest.raises(ConfigError, match=match):
        sample_links(np.array([100.0]), np.array([0.0]), cfg, rng=np.random.default_rng(0))


def test_bad_arrays_are_refused() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError, match="distances_m must be >= 0"):
        sample_links(np.array([-1.0]), np.array([0.0]), CFG, rng=rng)
    with pytest.raises(ConfigError, match="radial_speeds_mps must be a 1-D array of length 2"):
        sample_links(np.array([1.0, 2.0]), np.array([0.0]), CFG, rng=rng)
    with pytest.raises(ConfigError, match=r"\|radial_speeds_mps\| must be <= 1522 m/s"):
        sample_links(np.array([1.0]), np.array([2000.0]), CFG, rng=rng)
    with pytest.raises(ConfigError, match=r"rng must be a numpy\.random\.Generator"):
        sample_links(np.array([1.0]), np.array([0.0]), CFG, rng=0)  # type: ignore[arg-type]


def test_calibration_regenerates_tables_that_round_trip(tmp_path) -> None:
    tables = calibrate(
        links_per_node=48, seed=1, snr_db=np.array([20.0, 30.0]), ratio_db=np.array([-10.0, 0.0])
    )
    path = tmp_path / "t.npz"
    tables.save(path)
    again = AbstractTables.load(path)
    np.testing.assert_array_equal(again.range_q, tables.range_q)
    assert again.config == default_tables().config and again.meta["links_per_node"] == 48
    links = sample_links(*_links(1000, np.random.default_rng(0)), CFG, rng=np.random.default_rng(1),
                         tables=again)
    assert links.detected.mean() > 0.99  # 25 dB, between the two SNR nodes
    # seeded: the same tables again
    np.testing.assert_array_equal(
        calibrate(links_per_node=48, seed=1, snr_db=np.array([20.0, 30.0]),
                  ratio_db=np.array([-10.0, 0.0])).range_q,
        tables.range_q,
    )


def test_the_tables_ship_inside_the_package() -> None:
    ref = resources.files("otfs") / "data" / "abstract.npz"
    assert ref.is_file()
    t = default_tables()
    assert t.p_det.shape == (t.ratio_db.size, t.snr_db.size, t.psi.size)
    assert t.meta["links_per_node"] >= 1000


def test_calibrate_command_rejects_a_bad_link_count_in_one_line(capsys) -> None:
    from swarmapp.cli import main

    assert main(["calibrate", "--links-per-node", "3", "--out", "/nonexistent/t.npz"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "swarmloc calibrate: error: links_per_node must be an int >= 16; got 3"
