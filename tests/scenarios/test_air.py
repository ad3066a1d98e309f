from __future__ import annotations

import numpy as np
import pytest

from scenarios.air import LinkQuality, PacketLossModel, link_geometry, poll_round
from scenarios.model import Scenario, load_scenario, scenario_from_dict
from scenarios.motion import SwarmMotion
from swarmloc.errors import ScenarioError


def gaussian(**ranging: object) -> Scenario:
    return scenario_from_dict(
        {"swarm": {"size": 60}, "ranging": {"model": "gaussian", "retention": 1.0, **ranging}}
    )


def state(s: Scenario) -> tuple[np.ndarray, np.ndarray]:
    m = SwarmMotion.from_scenario(s)
    return m.positions, m.velocities


def offdiag(n: int) -> np.ndarray:
    return ~np.eye(n, dtype=bool)


def test_link_geometry_signs() -> None:
    p = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 50.0, 0.0]])
    v = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, -5.0, 0.0]])
    d, radial = link_geometry(p, v)
    assert d[0, 1] == d[1, 0] == 100.0
    assert radial[0, 1] == radial[1, 0] == pytest.approx(10.0)  # receding: positive
    assert radial[0, 2] == pytest.approx(-5.0)  # approaching: negative
    assert radial[0, 0] == 0.0


def test_gaussian_ranges_match_truth_within_noise(rng: np.random.Generator) -> None:
    s = gaussian(sigma_m=0.5)
    p, v = state(s)
    r = poll_round(s, p, v, rng)
    off = offdiag(s.size)
    assert np.all(r.detected == off) and np.all(r.attempted == off)
    err = (r.ranges - r.true_distances_m)[off]
    n = err.size
    assert abs(err.mean()) < 4 * 0.5 / np.sqrt(n)
    assert err.std() == pytest.approx(0.5, rel=0.05)
    # each direction is its own measurement
    assert not np.allclose(r.ranges, r.ranges.T)
    np.testing.assert_array_equal(np.diag(r.ranges), 0.0)
    assert np.all(np.isnan(r.doppler_hz)) and np.all(np.isnan(r.snr_db))
    assert np.all(r.quality[off] == LinkQuality.DETECTED) and np.all(np.diag(r.quality) == 0)
    assert r.bits == 0 and np.isnan(r.ber)


def test_noise_free_gaussian_is_exact(rng: np.random.Generator) -> None:
    s = gaussian(sigma_m=0.0)
    p, v = state(s)
    r = poll_round(s, p, v, rng)
    np.testing.assert_allclose(r.ranges, r.true_distances_m, atol=1e-9)


def test_retention_removes_unordered_pairs(rng: np.random.Generator) -> None:
    s = gaussian(retention=0.4)
    p, v = state(s)
    r = poll_round(s, p, v, rng)
    np.testing.assert_array_equal(r.attempted, r.attempted.T)
    np.testing.assert_array_equal(np.isfinite(r.ranges), r.attempted | np.eye(s.size, dtype=bool))
    pairs = s.size * (s.size - 1) // 2
    kept = np.count_nonzero(np.triu(r.attempted, 1))
    assert abs(kept / pairs - 0.4) < 4 * np.sqrt(0.4 * 0.6 / pairs)
    # a fresh draw each round
    again = poll_round(s, p, v, rng)
    assert not np.array_equal(again.attempted, r.attempted)


def test_nlos_fraction_and_bias(rng: np.random.Generator) -> None:
    s = gaussian(sigma_m=0.1, nlos_fraction=0.05, nlos_bias_m=[20.0, 200.0])
    p, v = state(s)
    counts, pairs = 0, 0
    for _ in range(5):
        r = poll_round(s, p, v, rng)
        np.testing.assert_array_equal(r.nlos, r.nlos.T)
        counts += np.count_nonzero(np.triu(r.nlos, 1))
        pairs += s.size * (s.size - 1) // 2
        bias = (r.ranges - r.true_distances_m)[r.nlos]
        assert np.all(bias > 20.0 - 0.6) and np.all(bias < 200.0 + 0.6)
        # the same reflected path both ways
        np.testing.assert_allclose(r.ranges[r.nlos], r.ranges.T[r.nlos], atol=1.0)
        clean = offdiag(s.size) & ~r.nlos
        assert np.max(np.abs(r.ranges - r.true_distances_m)[clean]) < 0.6
    assert abs(counts / pairs - 0.05) < 4 * np.sqrt(0.05 * 0.95 / pairs)


def test_link_budget_kills_long_links(rng: np.random.Generator) -> None:
    s = gaussian(max_range_m=400.0)
    p, v = state(s)
    r = poll_round(s, p, v, rng)
    off = offdiag(s.size)
    short = (r.true_distances_m <= 400.0) & off
    np.testing.assert_array_equal(r.detected, short)
    assert np.all(np.isinf(r.ranges[~short & off]))
    assert 0 < short.sum() < off.sum()


def test_rounds_are_reproducible_from_the_seed() -> None:
    s = gaussian(retention=0.5, nlos_fraction=0.1)
    p, v = state(s)
    a = poll_round(s, p, v, s.rng("air"))
    b = poll_round(s, p, v, s.rng("air"))
    np.testing.assert_array_equal(a.ranges, b.ranges)


def test_bad_state_rejected(rng: np.random.Generator) -> None:
    s = gaussian()
    p, v = state(s)
    with pytest.raises(ScenarioError, match=r"positions must be a finite \(L, 3\) array"):
        poll_round(s, p[:, :2], v, rng)
    bad = p.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ScenarioError, match="positions must be a finite"):
        poll_round(s, bad, v, rng)
    with pytest.raises(ScenarioError, match="velocities must be a finite array of shape"):
        poll_round(s, p, v[:3], rng)


def test_otfs_round_on_the_tiny_swarm() -> None:
    # Runs the real otfs.simulate_links (DESIGN §3 contract): no skip if otfs is missing.
    s = load_scenario("tiny")
    motion = SwarmMotion.from_scenario(s)
    r = poll_round(s, motion.positions, motion.velocities, s.rng("air"))
    off = offdiag(s.size)
    assert r.detected.sum() >= 0.95 * off.sum()
    err = (r.ranges - r.true_distances_m)[r.detected]
    assert np.sqrt(np.mean(err**2)) < 2.0  # ~0.4 m expected at 25 dB pilot SNR
    assert np.all(np.isfinite(r.ranges[r.detected]))
    assert np.all(np.isinf(r.ranges[off & ~r.detected]))
    assert np.all(r.quality[r.detected] & LinkQuality.DETECTED)
    assert r.bits > 0 and 0 <= r.ber < 0.05


def test_otfs_doppler_follows_the_radial_speed() -> None:
    # A fast swarm, because the otfs Doppler estimate is coarse (std ~0.5 kHz ≈ 28 m/s
    # at the defaults): receding pairs (positive radial speed) shift down.
    s = load_scenario("tiny").updated({"motion.speed_mps": 150.0})
    motion = SwarmMotion.from_scenario(s)
    r = poll_round(s, motion.positions, motion.velocities, s.rng("air"))
    _, radial = link_geometry(motion.positions, motion.velocities)
    has = r.detected & np.isfinite(r.doppler_hz)
    assert np.all(r.quality[has] & LinkQuality.DOPPLER)
    expected = -radial[has] * s.otfs.carrier_hz / 299_792_458.0
    slope = np.polyfit(expected, r.doppler_hz[has], 1)[0]
    assert slope == pytest.approx(1.0, abs=0.2)
    fast = np.abs(radial[has]) > 100.0
    assert fast.sum() > 10
    assert np.mean(np.sign(r.doppler_hz[has][fast]) == np.sign(expected[fast])) > 0.9


# ------------------------------------------------------------------ packet loss


@pytest.mark.parametrize(("loss", "burst"), [(0.3, 1.0), (0.3, 5.0), (0.1, 3.0)])
def test_packet_loss_rate_and_bursts(loss: float, burst: float, rng: np.random.Generator) -> None:
    model = PacketLossModel(loss=loss, burst_length=burst, rng=rng)
    drops = np.concatenate([model.drops(1000) for _ in range(100)])
    n = drops.size
    expected_run = 1.0 / (1.0 - loss) if burst == 1.0 else burst
    # runs of consecutive losses
    edges = np.diff(np.concatenate([[0], drops.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert runs.mean() == pytest.approx(expected_run, rel=0.05)
    # bursts make the loss fraction noisier: allow for the correlation
    assert abs(drops.mean() - loss) < 6 * np.sqrt(loss * (1 - loss) * expected_run / n)


def test_no_loss_drops_nothing(rng: np.random.Generator) -> None:
    model = PacketLossModel.from_scenario(load_scenario("tiny"))
    assert not model.drops(10_000).any()
    lossy = PacketLossModel.from_scenario(load_scenario("lossy"))
    assert lossy.drops(10_000).mean() == pytest.approx(0.3, abs=0.03)


def test_packet_loss_validation(rng: np.random.Generator) -> None:
    with pytest.raises(ScenarioError, match=r"loss must be a number in \[0, 1\); got 1\.0"):
        PacketLossModel(loss=1.0, rng=rng)
    with pytest.raises(
        ScenarioError, match=r"burst_length must be 1 \(independent\) or >= 1/\(1 - loss\) = 2"
    ):
        PacketLossModel(loss=0.5, burst_length=1.5, rng=rng)


def test_otfs_link_budget_fades_long_links() -> None:
    # 10 dBm: the pilot SNR falls below otfs's 13 dB detection threshold near 700 m.
    s = scenario_from_dict(
        {
            "swarm": {"size": 30},
            "ranging": {"retention": 1.0},
            "otfs": {"link_budget": {"tx_power_dbm": 10.0}},
        }
    )
    motion = SwarmMotion.from_scenario(s)
    r = poll_round(s, motion.positions, motion.velocities, s.rng("air"))
    off = offdiag(s.size)
    d = r.true_distances_m
    # detection is thresholded on the receiver's noisy estimate: a soft edge
    assert r.detected[off & (d < 400.0)].mean() > 0.95
    assert r.detected[off & (d > 1000.0)].mean() < 0.2
    assert np.all(np.isinf(r.ranges[off & ~r.detected]))


def test_world_state_is_ned_with_the_beacons_last_and_the_same_distances(tmp_path):
    from scenarios.air import link_geometry, world_state
    from scenarios.model import scenario_from_dict

    s = scenario_from_dict({
        "swarm": {"size": 6}, "frame": {"floor_alt_m": 50.0},
        "anchors": {"beacons_ned_m": [[0, 0, 0], [500, 0, 1], [0, 500, 2], [500, 500, 0]]},
    })
    rng = np.random.default_rng(3)
    box = rng.uniform(0, 1000, (6, 3))
    vel = rng.normal(0, 5, (6, 3))
    p, v = world_state(s, box, vel)
    assert p.shape == (10, 3) and (p[:6, 2] <= -50).all()
    np.testing.assert_array_equal(p[6:], s.anchors.beacons_ned_m)
    np.testing.assert_array_equal(v[6:], 0.0)
    d_box, r_box = link_geometry(box, vel)
    d_ned, r_ned = link_geometry(p, v)
    np.testing.assert_allclose(d_ned[:6, :6], d_box, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r_ned[:6, :6], r_box, rtol=0, atol=1e-9)


def test_baro_is_altitude_plus_a_common_drifting_offset_plus_own_noise():
    from scenarios.air import BaroModel

    baro = BaroModel(noise_m=0.7, offset_m=5.0, drift_m_per_sqrt_s=0.1, rng=np.random.default_rng(0))
    p = np.zeros((4000, 3))
    p[:, 2] = -np.linspace(100, 400, 4000)
    h0 = baro.read(0.0, p)
    err = h0 + p[:, 2]
    assert abs(err.mean() - 5.0) < 0.05 and abs(err.std() - 0.7) < 0.03
    h1 = baro.read(100.0, p)
    drift = (h1 + p[:, 2]).mean() - 5.0
    assert abs(drift) < 4 * 0.1 * 10 and abs(drift) > 1e-3  # it moved, by about 0.1 √100 m
    with pytest.raises(ScenarioError, match="must not go backwards"):
        baro.read(50.0, p)
