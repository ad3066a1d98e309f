from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from localization.procrustes import RigidTransform, planarity, rigid_fit
from swarmloc.errors import GeometryError


def _cloud(rng, n=8):
    return rng.uniform(-50, 50, size=(n, 3))


def test_recovers_rotation_and_translation(rng):
    src = _cloud(rng)
    rot = Rotation.random(random_state=1).as_matrix()
    dst = src @ rot.T + np.array([3.0, -4.0, 5.0])
    tf = rigid_fit(src, dst)
    np.testing.assert_allclose(tf.apply(src), dst, atol=1e-9)
    np.testing.assert_allclose(tf.rotation, rot, atol=1e-9)


def test_erratum_reflection_allowed_by_default(rng):
    # §6.5: MDS maps come up to a reflection; an SO(3)-only fit cannot undo it.
    src = _cloud(rng)
    mirror = np.diag([1.0, 1.0, -1.0])
    dst = src @ (Rotation.random(random_state=2).as_matrix() @ mirror).T + 7.0
    tf = rigid_fit(src, dst)
    assert np.linalg.det(tf.rotation) < 0
    np.testing.assert_allclose(tf.apply(src), dst, atol=1e-9)
    paper = rigid_fit(src, dst, reflection=False)
    assert np.linalg.det(paper.rotation) > 0
    assert np.abs(paper.apply(src) - dst).max() > 1.0


def test_scale_fit(rng):
    src = _cloud(rng)
    tf = rigid_fit(src, 2.5 * src + 1.0, scale=True)
    assert tf.scale == pytest.approx(2.5)
    assert rigid_fit(src, 2.5 * src).scale == 1.0


def test_erratum_coplanar_points_detected(rng):
    src = _cloud(rng, 6)
    src[:, 2] = 0.3 * src[:, 0] - 0.2 * src[:, 1] + 4.0  # all on one plane
    assert planarity(src) < 1e-12
    with pytest.raises(GeometryError, match="coplanar or collinear"):
        rigid_fit(src, src + 1.0)


def test_collinear_and_too_few_points_rejected(rng):
    t = rng.uniform(size=(5, 1))
    line = t * np.array([[1.0, 2.0, 3.0]])
    with pytest.raises(GeometryError, match="coplanar or collinear"):
        rigid_fit(line, line)
    with pytest.raises(GeometryError, match="n >= 4"):
        rigid_fit(_cloud(rng, 3), _cloud(rng, 3))
    with pytest.raises(GeometryError, match="equal shape"):
        rigid_fit(_cloud(rng, 5), _cloud(rng, 6))


def test_transform_validation():
    with pytest.raises(GeometryError, match="rotation"):
        RigidTransform(rotation=np.eye(2), translation=np.zeros(3))
    with pytest.raises(GeometryError, match="scale"):
        RigidTransform(rotation=np.eye(3), translation=np.zeros(3), scale=0.0)


def test_weighted_fit_matches_the_unweighted_one_on_exact_data_and_follows_weights(rng):
    src = _cloud(rng, 12)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    dst = src @ q.T + np.array([3.0, -2.0, 7.0])
    w = rng.uniform(0.1, 5.0, 12)
    exact = rigid_fit(src, dst, weights=w)
    np.testing.assert_allclose(exact.apply(src), dst, atol=1e-9)
    # one corrupted pair: weighting it down takes it out of the fit
    bad = dst.copy()
    bad[0] += 50.0
    w = np.ones(12)
    w[0] = 1e-9
    down = rigid_fit(src, bad, weights=w)
    np.testing.assert_allclose(down.apply(src[1:]), dst[1:], atol=1e-5)
    assert np.abs(rigid_fit(src, bad).apply(src[1:]) - dst[1:]).max() > 1.0
    # integer weights are repeated points
    twice = rigid_fit(np.vstack([src, src[:3]]), np.vstack([bad, bad[:3]]))
    w = np.ones(12)
    w[:3] = 2.0
    np.testing.assert_allclose(rigid_fit(src, bad, weights=w).rotation, twice.rotation, atol=1e-12)


def test_weights_must_be_positive_and_one_per_point(rng):
    src = _cloud(rng, 6)
    with pytest.raises(GeometryError, match="weights must be 6 finite values > 0"):
        rigid_fit(src, src, weights=np.ones(5))
    with pytest.raises(GeometryError, match="weights must be 6 finite values > 0"):
        rigid_fit(src, src, weights=-np.ones(6))
