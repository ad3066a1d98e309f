"""Direct tests of the MDS-MAP and MDS-MAP(P) baselines."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from localization.baselines import mds_map, mds_map_p
from localization.metrics import gauge_free_rmse
from localization.synthetic import noisy_ranges, random_swarm
from swarmloc.errors import GeometryError


def _exact(truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(truth[:, None] - truth[None, :], axis=2)


def test_mds_map_recovers_complete_noiseless_ranges_exactly(rng):
    truth = random_swarm(30, rng=rng)
    assert gauge_free_rmse(mds_map(_exact(truth)), truth) < 1e-6


def test_mds_map_is_invariant_to_the_frame_of_the_truth(rng):
    truth = random_swarm(25, rng=rng)
    moved = truth @ Rotation.random(random_state=1).as_matrix().T + np.array([300.0, -50.0, 7.0])
    d = noisy_ranges(truth, sigma_m=1.0, retention=0.7, rng=np.random.default_rng(4))
    d_moved = noisy_ranges(moved, sigma_m=1.0, retention=0.7, rng=np.random.default_rng(4))
    np.testing.assert_allclose(d, d_moved, atol=1e-6)  # same ranges, so the same map
    a, b = mds_map(d), mds_map(d_moved)
    assert gauge_free_rmse(a, truth) == pytest.approx(gauge_free_rmse(b, moved), rel=1e-6)


def test_mds_map_p_places_every_node_of_noiseless_partial_ranges(rng):
    truth = random_swarm(40, rng=rng)
    d = _exact(truth)
    far = rng.random(d.shape) < 0.4  # drop 40 % of the pairs, symmetrically
    far = np.triu(far, 1)
    d[far | far.T] = np.inf
    pos, patches, common = mds_map_p(d, rng=np.random.default_rng(0))
    assert np.isfinite(pos).all()
    assert gauge_free_rmse(pos, truth) < 1e-3
    assert len(common) == len(patches) - 1 and all(len(c) >= 4 for c in common)
    # shortest paths bend at 40 % missing: plain MDS-MAP is much worse on the same ranges
    assert gauge_free_rmse(mds_map(d), truth) > 100 * gauge_free_rmse(pos, truth)


def test_a_disconnected_graph_is_an_error_not_a_map(rng):
    truth = random_swarm(10, rng=rng)
    d = _exact(truth)
    d[:5, 5:] = d[5:, :5] = np.inf
    with pytest.raises(GeometryError, match="connected range graph"):
        mds_map(d)
