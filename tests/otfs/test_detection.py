"""Direct tests of equalization, decisions and bit counting."""

from __future__ import annotations

import numpy as np
import pytest

from otfs import OtfsConfig
from otfs.channel import tf_response
from otfs.detection import decide, decisions, equalize_ideal
from otfs.estimation import PilotEstimate
from otfs.frame import build_frames, isfft, random_symbols


@pytest.mark.parametrize("modulation", ["qpsk", "16qam"])
@pytest.mark.parametrize("reversed_", [False, True])
def test_decisions_of_the_sent_frame_are_the_sent_symbols(rng, modulation, reversed_):
    cfg = OtfsConfig(modulation=modulation, data_to_pilot_db=-7.0)
    symbols = random_symbols(5, cfg, rng)
    frames = build_frames(symbols, cfg, doppler_reversed=reversed_)
    np.testing.assert_array_equal(decisions(frames, cfg, doppler_reversed=reversed_), symbols)
    assert (decide(frames, symbols, cfg, doppler_reversed=reversed_) == 0).all()


def test_one_wrong_qpsk_symbol_costs_its_gray_distance(rng):
    cfg = OtfsConfig()
    symbols = random_symbols(1, cfg, rng)
    x = build_frames(symbols, cfg)
    # negate one data bin: both Gray bits of that QPSK symbol flip
    data = np.flatnonzero(np.abs(x[0]) > 0)
    k, m = np.unravel_index(data[data != np.ravel_multi_index(cfg.pilot_bin, x[0].shape)][0], x[0].shape)
    x[0, k, m] *= -1
    assert decide(x, symbols, cfg).tolist() == [2]
    # a quarter turn flips exactly one bit
    x[0, k, m] *= -1j
    assert decide(x, symbols, cfg).tolist() == [1]


def test_ideal_equalizer_undoes_a_known_fractional_channel(rng):
    cfg = OtfsConfig()
    symbols = random_symbols(3, cfg, rng)
    x = build_frames(symbols, cfg)
    tau = np.array([[0.3], [1.7], [2.25]])
    nu = np.array([[0.02], [-0.03], [0.0]])
    h = np.array([[5.0 + 1j], [2.0 - 3j], [-4.0]])
    Y = (tf_response(tau, nu, h, cfg.M, cfg.N) * isfft(x)).astype(np.complex64)
    est = PilotEstimate(tau, nu, h, np.full((3, 1), 1e3), np.ones((3, 1), dtype=bool))
    x_hat = equalize_ideal(Y, est, cfg)
    np.testing.assert_allclose(x_hat, x, atol=1e-4)
    assert (decide(x_hat, symbols, cfg) == 0).all()
    # with a wrong delay the data are not recovered
    wrong = PilotEstimate(tau + 0.5, nu, h, est.metric, est.detected)
    assert (decide(equalize_ideal(Y, wrong, cfg), symbols, cfg) > 0).all()
