"""OtfsConfig: derived numbers (DESIGN §5) and rejection of every invalid value."""

from __future__ import annotations

import pytest

from otfs import LinkBudget, NlosPath, OtfsConfig
from swarmloc.errors import ConfigError


def test_design_numbers() -> None:
    cfg = OtfsConfig()
    assert cfg.delay_bin_m == pytest.approx(16.97, abs=0.01)
    assert cfg.wrap_m == pytest.approx(542.8, abs=0.1)
    assert cfg.doppler_bin_hz == pytest.approx(17.26e3, rel=1e-3)
    assert cfg.frame_s == pytest.approx(57.9e-6, rel=1e-3)
    assert cfg.sample_period_s == pytest.approx(56.6e-9, rel=1e-3)
    assert cfg.guard_columns == 13
    assert cfg.data_symbols == 32 * 19
    assert cfg.bits_per_frame == 1216
    assert OtfsConfig(modulation="16qam").bits_per_frame == 2432


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"M": 2}, r"OtfsConfig\.M must be an int >= 4; got 2"),
        ({"N": 3}, r"OtfsConfig\.N must be an int >= 4; got 3"),
        ({"M": 32.0}, r"OtfsConfig\.M must be an int"),
        ({"N": True}, r"OtfsConfig\.N must be an int"),
        ({"modulation": "8psk"}, r"OtfsConfig\.modulation must be one of .*got '8psk'"),
        ({"pulse": "sinc"}, r"OtfsConfig\.pulse must be one of"),
        ({"M": 8}, r"delay guard .* = 13 bins leaves no data column in M = 8"),
        ({"residual_span_bins": 14}, r"delay guard .* = 33 bins"),
        ({"delta_f_hz": 0.0}, r"OtfsConfig\.delta_f_hz must be > 0"),
        ({"carrier_hz": -1.0}, r"OtfsConfig\.carrier_hz must be > 0"),
        ({"pilot_snr_db": float("nan")}, r"OtfsConfig\.pilot_snr_db must be a finite"),
        ({"data_to_pilot_db": float("inf")}, r"OtfsConfig\.data_to_pilot_db must be a finite"),
        ({"detection_threshold_db": "13"}, r"detection_threshold_db must be a finite"),
        ({"guard_margin_bins": 0}, r"guard_margin_bins must be an int >= 1"),
        ({"doppler_window_bins": 16}, r"doppler_window_bins must satisfy 2·w \+ 1 <= N = 32"),
        ({"estimation_half_width": 7}, r"estimation_half_width must be <= .* = 6"),
        ({"timing": "oracle"}, r"OtfsConfig\.timing must be one of \['waveform', 'fast'\]; got 'oracle'"),
        ({"preamble_length": 64}, r"preamble_length must be odd .*; got 64"),
        ({"preamble_length": 7}, r"preamble_length must be an int >= 15; got 7"),
        ({"acquisition_window_samples": 0}, r"acquisition_window_samples must be an int >= 1"),
        ({"acquisition_false_alarm": 1.0}, r"acquisition_false_alarm must be in \(0, 1\); got 1\.0"),
        ({"preamble_power_db": float("nan")}, r"preamble_power_db must be a finite"),
        (
            {"timing_backoff_samples": 5},
            r"timing_backoff_samples must be <= residual_span_bins \(4\)",
        ),
        ({"newton_iterations": 0}, r"newton_iterations must be an int >= 1"),
        ({"data_aided": 1}, r"data_aided must be a bool"),
        ({"data_aided": True, "pulse": "rect"}, r"data_aided needs pulse='ideal'"),
        ({"link_budget": 20.0}, r"link_budget must be a LinkBudget or None"),
        ({"nlos_paths": [NlosPath(10.0, -6.0)]}, r"nlos_paths must be a tuple of NlosPath"),
        (
            {"nlos_paths": (NlosPath(10.0, -6.0),), "pulse": "rect"},
            r"nlos_paths need pulse='ideal'",
        ),
    ],
)
def test_invalid_config_rejected(changes: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        OtfsConfig(**changes)


def test_replace_validates_and_rejects_unknown_fields() -> None:
    with pytest.raises(ConfigError, match=r"no field\(s\) \['Q'\]"):
        OtfsConfig().replace(Q=3)
    with pytest.raises(ConfigError, match="M must be"):
        OtfsConfig().replace(M=1)
    assert OtfsConfig().replace(data_to_pilot_db=-15.0).data_to_pilot_db == -15.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"noise_figure_db": -1.0}, r"LinkBudget\.noise_figure_db must be >= 0"),
        ({"bandwidth_hz": 0.0}, r"LinkBudget\.bandwidth_hz must be > 0"),
        ({"tx_power_dbm": float("nan")}, r"LinkBudget\.tx_power_dbm must be a finite"),
    ],
)
def test_invalid_link_budget_rejected(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        LinkBudget(**kwargs)


def test_invalid_nlos_path_rejected() -> None:
    with pytest.raises(ConfigError, match=r"NlosPath\.excess_delay_m must be >= 0"):
        NlosPath(-1.0, -3.0)
    with pytest.raises(ConfigError, match=r"NlosPath\.relative_power_db must be a finite"):
        NlosPath(5.0, float("nan"))
