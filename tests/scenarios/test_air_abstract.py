"""``[ranging] model = "otfs-abstract"`` in a polling round, next to the full simulation."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.air import LinkQuality, poll_round
from scenarios.model import Scenario, scenario_from_dict
from scenarios.motion import SwarmMotion
from swarmloc.errors import ScenarioError


def _scenario(model: str, size: int, **ranging: object) -> Scenario:
    # a 1.2 km box and 10 dBm: the link budget takes the longer links down the waterfall
    return scenario_from_dict(
        {
            "swarm": {"size": size},
            "volume": {"box_m": [1200.0, 1200.0, 200.0]},
            "ranging": {"model": model, **ranging},
            "otfs": {"link_budget": {"tx_power_dbm": 10.0}},
        }
    )


def _round(s: Scenario, **kw: object):
    m = SwarmMotion.from_scenario(s)
    return poll_round(s, m.positions, m.velocities, s.rng("air"), **kw)


def _summary(r) -> dict[str, float]:
    off = r.attempted
    det = r.detected
    err = r.ranges[det] - r.true_distances_m[det]
    ok = (r.quality[det] & LinkQuality.PAYLOAD_OK) > 0
    return {
        "detected": det[off].mean(),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "payload_ok": ok.mean(),
        "snr": float(np.median(r.snr_db[det])),
    }


def test_a_round_at_l200_matches_the_full_model() -> None:
    full = _round(_scenario("otfs", 200, retention=0.5))
    abstract = _round(_scenario("otfs-abstract", 200, retention=0.5))
    # the same geometry and the same retention draws: only the link model differs
    np.testing.assert_array_equal(full.attempted, abstract.attempted)
    a, f = _summary(abstract), _summary(full)
    assert 0.3 < f["detected"] < 0.95  # the round crosses the waterfall
    assert a["detected"] == pytest.approx(f["detected"], rel=0.05)
    assert a["rmse"] == pytest.approx(f["rmse"], rel=0.10)
    assert a["payload_ok"] == pytest.approx(f["payload_ok"], abs=0.05)
    assert a["snr"] == pytest.approx(f["snr"], abs=0.5)
    assert abstract.ber == pytest.approx(full.ber, rel=0.3)


def test_abstract_round_shapes_and_flags() -> None:
    r = _round(_scenario("otfs-abstract", 40))
    n = r.size
    assert r.ranges.shape == r.quality.shape == (n, n) and np.all(np.diag(r.ranges) == 0)
    det = r.detected
    assert not det[np.eye(n, dtype=bool)].any() and not det[~r.attempted].any()
    assert np.all((r.quality[det] & LinkQuality.DETECTED) > 0)
    assert np.all(np.isfinite(r.doppler_hz[det])) and np.all(np.isfinite(r.snr_db[det]))
    assert np.all(r.quality[~det] == 0) and np.all(np.isinf(r.ranges[~det & ~np.eye(n, dtype=bool)]))
    assert r.bits == det.sum() * 1216 and 0 <= r.bit_errors <= r.bits


def test_nlos_bias_rides_on_the_distance_as_in_the_full_model() -> None:
    s = _scenario("otfs-abstract", 40, nlos_fraction=0.5, nlos_bias_m=[50.0, 60.0], retention=1.0)
    r = _round(s)
    err = r.ranges - r.true_distances_m
    los, nlos = r.detected & ~r.nlos, r.detected & r.nlos
    assert nlos.sum() > 50 and np.abs(err[los]).max() < 10.0
    assert 45.0 < err[nlos].min() and err[nlos].max() < 65.0


def test_clock_offsets_and_frequency_offsets_follow_the_otfs_path() -> None:
    s = _scenario("otfs-abstract", 30, retention=1.0)
    n = s.size
    rng = np.random.default_rng(0)
    offsets = rng.normal(0.0, 50e-9, n)
    skews = np.zeros(n)
    skews[0] = 4e-4  # 120 km/s equivalent: node 0's links leave the Doppler window
    r = _round(s, clock_offsets_s=offsets, clock_skews=skews)
    det = r.detected
    assert not det[0, 1:].any() and not det[1:, 0].any()
    err = r.ranges - r.true_distances_m - r.clock_range_m
    assert np.abs(err[det]).max() < 10.0 and np.abs(r.clock_range_m[det]).max() > 10.0


def test_unknown_models_and_configurations_outside_the_tables_are_one_line_errors() -> None:
    with pytest.raises(ScenarioError, match=r"\[ranging\].model must be one of") as e:
        scenario_from_dict({"ranging": {"model": "otfs-fast"}})
    assert "otfs-abstract" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ScenarioError, match=r"model = 'otfs-abstract'.*OtfsConfig.M = 32; got 64"):
        scenario_from_dict({"ranging": {"model": "otfs-abstract"}, "otfs": {"M": 64}})
    with pytest.raises(ScenarioError, match=r"data_to_pilot_db must be in \[-20, 0\] dB"):
        scenario_from_dict({"ranging": {"model": "otfs-abstract"}, "otfs": {"data_to_pilot_db": 3.0}})
