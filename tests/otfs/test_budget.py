"""Direct tests of the free-space link budget."""

from __future__ import annotations

import numpy as np
import pytest

from otfs import OtfsConfig
from otfs.budget import free_space_path_loss_db, pilot_snr_db
from otfs.config import LinkBudget


def test_free_space_path_loss_textbook_values():
    # FSPL(dB) = 20 log10(d/km) + 20 log10(f/MHz) + 32.45
    assert free_space_path_loss_db(np.array([1000.0]), 5.1e9)[0] == pytest.approx(20 * np.log10(5100) + 32.45, abs=0.01)
    assert free_space_path_loss_db(np.array([1.0]), 2.4e9)[0] == pytest.approx(40.05, abs=0.01)
    two = free_space_path_loss_db(np.array([100.0, 200.0]), 5.1e9)
    assert two[1] - two[0] == pytest.approx(20 * np.log10(2), abs=1e-9)  # 6.02 dB per doubling
    np.testing.assert_allclose(free_space_path_loss_db(np.array([0.0, 0.5, 1.0]), 5.1e9),
                               free_space_path_loss_db(np.array([1.0, 1.0, 1.0]), 5.1e9))


def test_without_a_budget_every_link_gets_the_configured_pilot_snr():
    cfg = OtfsConfig(pilot_snr_db=21.5)
    np.testing.assert_array_equal(pilot_snr_db(np.array([1.0, 500.0, 1700.0]), cfg), 21.5)


def test_budget_by_hand_and_the_data_share():
    lb = LinkBudget(tx_power_dbm=20.0, noise_figure_db=7.0)
    cfg = OtfsConfig(link_budget=lb)
    d = np.array([300.0])
    bandwidth = cfg.M * cfg.delta_f_hz
    noise = -174.0 + 10 * np.log10(bandwidth) + 7.0
    share = 10 * np.log10(cfg.N * cfg.M / (1 + cfg.data_symbols * cfg.data_to_pilot))
    expected = 20.0 - free_space_path_loss_db(d, cfg.carrier_hz)[0] - noise + share
    assert pilot_snr_db(d, cfg)[0] == pytest.approx(expected, abs=1e-9)
    # more power in the data at fixed total power: less for the pilot (the physical trade-off)
    louder = OtfsConfig(link_budget=lb, data_to_pilot_db=0.0)
    assert pilot_snr_db(d, louder)[0] < pilot_snr_db(d, cfg)[0]
    # 10 dB more transmit power: 10 dB more pilot SNR at every distance
    more = OtfsConfig(link_budget=LinkBudget(tx_power_dbm=30.0, noise_figure_db=7.0))
    np.testing.assert_allclose(pilot_snr_db(np.array([10.0, 900.0]), more) - pilot_snr_db(np.array([10.0, 900.0]), cfg), 10.0)
