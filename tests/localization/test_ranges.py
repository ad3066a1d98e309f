from __future__ import annotations

import numpy as np
import pytest

from localization import localize
from localization.ranges import as_range_matrix, edge_list, measured_mask
from swarmloc.errors import RangeMatrixError


def _square(n: int = 5) -> np.ndarray:
    d = np.full((n, n), 10.0)
    np.fill_diagonal(d, 0.0)
    return d


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros((4, 5)), r"square \(L, L\).*\(4, 5\)"),
        (np.zeros(16), r"square \(L, L\).*\(16,\)"),
        (_square(3), r"L >= 4 nodes; got L=3"),
        ([["a", "b"], ["c", "d"]], r"numeric \(L, L\) array"),
    ],
)
def test_shape_errors_name_parameter_and_value(bad, match):
    with pytest.raises(RangeMatrixError, match=match):
        as_range_matrix(bad)


def test_nan_rejected_with_position():
    d = _square()
    d[1, 3] = np.nan
    with pytest.raises(RangeMatrixError, match=r"NaN.*np\.inf.*\[1, 3\]"):
        as_range_matrix(d)


def test_negative_rejected_with_value():
    d = _square()
    d[2, 0] = -3.5
    with pytest.raises(RangeMatrixError, match=r">= 0 metres; got -3\.5 at \[2, 0\]"):
        as_range_matrix(d)


def test_negative_infinity_rejected():
    d = _square()
    d[0, 4] = -np.inf
    with pytest.raises(RangeMatrixError, match=r"finite metres >= 0 or \+inf.*-inf at \[0, 4\]"):
        as_range_matrix(d)


def test_nonzero_diagonal_rejected():
    d = _square()
    d[2, 2] = 1.0
    with pytest.raises(RangeMatrixError, match=r"zero diagonal.*ranges\[2, 2\]=1\.0"):
        as_range_matrix(d)


def test_infinite_diagonal_rejected():
    d = _square()
    d[0, 0] = np.inf
    with pytest.raises(RangeMatrixError, match=r"zero diagonal"):
        as_range_matrix(d)


def test_localize_raises_the_same_errors():
    d = _square()
    d[1, 1] = 2.0
    with pytest.raises(RangeMatrixError, match="zero diagonal"):
        localize(d)


def test_asymmetric_is_averaged_or_completed_from_one_side():
    d = _square(4)
    d[0, 1], d[1, 0] = 10.0, 12.0  # both heard: mean
    d[0, 2], d[2, 0] = np.inf, 7.0  # only 2 heard 0
    d[1, 3], d[3, 1] = np.inf, np.inf  # nobody heard
    out = as_range_matrix(d)
    assert out[0, 1] == out[1, 0] == 11.0
    assert out[0, 2] == out[2, 0] == 7.0
    assert np.isinf(out[1, 3]) and np.isinf(out[3, 1])
    np.testing.assert_array_equal(out, out.T)
    assert d[0, 1] == 10.0, "input must not be modified"


def test_edge_list_and_mask_count_each_link_once():
    d = _square(4)
    d[0, 3] = d[3, 0] = np.inf
    i, j, r = edge_list(d)
    assert len(i) == 5 and np.all(i < j) and np.all(r == 10.0)
    m = measured_mask(d)
    assert m.sum() == 10 and not m.diagonal().any()


def test_a_lying_receiver_is_found_by_its_two_way_peers(rng: np.random.Generator) -> None:
    from localization.ranges import contradicting_reporters
    from localization.synthetic import random_swarm, true_ranges

    p = random_swarm(12, side_m=300.0, rng=rng)
    d = true_ranges(p) + 0.3 * rng.standard_normal((12, 12))
    np.fill_diagonal(d, 0.0)
    assert contradicting_reporters(d, 0.3).size == 0
    nlos = d.copy()
    nlos[2, 7] += 120.0
    nlos[7, 2] += 120.0  # NLoS biases both directions alike: not a contradiction
    assert contradicting_reporters(nlos, 0.3).size == 0
    lie = d.copy()
    lie[3, :] = 5.0  # UAV 3 reports 5 m to everyone
    lie[3, 3] = 0.0
    lie[5, :] = d[8, :]  # UAV 5's row is UAV 8's report replayed
    lie[5, 5] = 0.0
    assert contradicting_reporters(lie, 0.3).tolist() == [3, 5]
