from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import orthogonal_procrustes
from scipy.spatial.transform import Rotation

from localization.procrustes import RigidTransform
from localization.tracking import SwarmTracker, robust_rigid_fit
from swarmloc.errors import ConfigError, GeometryError


def random_orthogonal(rng: np.random.Generator, *, reflect: bool) -> np.ndarray:
    r = Rotation.random(random_state=rng).as_matrix()
    return r @ np.diag([1.0, 1.0, -1.0]) if reflect else r


def gauge_free_fit(est: np.ndarray, truth: np.ndarray) -> tuple[float, np.ndarray]:
    """RMSE after the best rigid fit (reflection allowed) on the rows present, and the rotation."""
    m = ~np.isnan(est).any(axis=1)
    a = est[m] - est[m].mean(axis=0)
    b = truth[m] - truth[m].mean(axis=0)
    rotation, _ = orthogonal_procrustes(a, b)
    return float(np.sqrt(np.mean(np.sum((a @ rotation - b) ** 2, axis=1)))), rotation


def moving_swarm(
    rng: np.random.Generator, *, size: int = 50, speed: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    p = rng.uniform(0.0, 1000.0, size=(size, 3))
    d = rng.normal(size=(size, 3))
    return p, speed * d / np.linalg.norm(d, axis=1, keepdims=True)


def without_rigid_motion(p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v minus its least-squares rigid field V + ω × (p − c): what relative tracks can see."""
    r = p - p.mean(axis=0)
    common = v.mean(axis=0)
    inertia = np.sum(r * r) * np.eye(3) - r.T @ r
    omega = np.linalg.solve(inertia, np.cross(r, v - common).sum(axis=0))
    return v - common - np.cross(omega, r)


def scramble(rng: np.random.Generator, points: np.ndarray) -> np.ndarray:
    """The same map in a random frame: rotation, maybe a reflection, a translation."""
    q = random_orthogonal(rng, reflect=bool(rng.random() < 0.5))
    return points @ q + rng.normal(scale=300.0, size=3)


def tracker(**kw: object) -> SwarmTracker:
    opts: dict[str, object] = {"accel_std_mps2": 1.0, "meas_std_m": 2.0}
    opts.update(kw)
    return SwarmTracker(**opts)  # type: ignore[arg-type]


# ------------------------------------------------------------------ rigid fit


def test_robust_rigid_fit_exact_with_reflection(rng: np.random.Generator) -> None:
    src = rng.normal(size=(30, 3)) * 100
    q = random_orthogonal(rng, reflect=True)
    t = np.array([5.0, -7.0, 11.0])
    transform, residuals = robust_rigid_fit(src, src @ q + t)
    np.testing.assert_allclose(transform.rotation, q.T, atol=1e-9)  # x ↦ x @ rotation.T + t
    np.testing.assert_allclose(transform.translation, t, atol=1e-9)
    assert transform.reflection
    np.testing.assert_allclose(residuals, 0.0, atol=1e-9)


def test_robust_rigid_fit_ignores_a_few_bad_nodes(rng: np.random.Generator) -> None:
    src = rng.uniform(0, 1000, size=(50, 3))
    q = random_orthogonal(rng, reflect=False)
    dst = src @ q + 1.0 * rng.normal(size=src.shape)
    bad = rng.choice(50, size=8, replace=False)
    dst[bad] += rng.uniform(100, 300, size=(8, 3)) * rng.choice([-1, 1], size=(8, 3))
    robust, res = robust_rigid_fit(src, dst)
    r, t = _plain_fit(src, dst)
    plain = RigidTransform(rotation=r.T, translation=t)
    good = np.setdiff1d(np.arange(50), bad)
    robust_err = np.sqrt(np.mean(np.sum((robust.apply(src[good]) - src[good] @ q) ** 2, axis=1)))
    plain_err = np.sqrt(np.mean(np.sum((plain.apply(src[good]) - src[good] @ q) ** 2, axis=1)))
    assert robust_err < 0.5  # ≈ noise / sqrt(n): the outliers do not pull the frame
    assert plain_err > 3 * robust_err
    assert np.all(res[bad] > 50) and np.median(res[good]) < 3


def _plain_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r, _ = orthogonal_procrustes(src - src.mean(0), dst - dst.mean(0))
    return r, dst.mean(0) - src.mean(0) @ r


def test_robust_rigid_fit_rejects_degenerate_sets(rng: np.random.Generator) -> None:
    flat = np.column_stack([rng.normal(size=(10, 2)), np.zeros(10)])
    with pytest.raises(GeometryError, match="non-coplanar"):
        robust_rigid_fit(flat, flat)
    with pytest.raises(GeometryError, match="got 3 points"):
        robust_rigid_fit(np.eye(3), np.eye(3))
    with pytest.raises(GeometryError, match=r"\(n, 3\)"):
        robust_rigid_fit(np.ones((5, 2)), np.ones((5, 2)))


# ------------------------------------------------------------------ frame / gauge


def test_first_map_defines_a_canonical_frame(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng)
    a = tracker().update(0.0, scramble(rng, truth))
    b = tracker().update(0.0, scramble(rng, truth))
    assert a.status == b.status == "initialized"
    # whatever frame localize returns, the tracks start in the same one
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-6)
    np.testing.assert_allclose(a.positions.mean(axis=0), 0.0, atol=1e-9)
    cov = np.cov(a.positions.T)
    np.testing.assert_allclose(cov - np.diag(np.diag(cov)), 0.0, atol=1e-6)
    assert np.all(np.diff(np.diag(cov)) < 0)  # principal axes, largest first


def test_known_rotation_and_reflection_between_rounds_is_undone(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng)
    trk = tracker(meas_std_m=0.01)
    first = trk.update(0.0, truth)
    for k, reflect in enumerate([True, False, True], start=1):
        q = random_orthogonal(rng, reflect=reflect)
        t = np.array([100.0, -50.0, 30.0]) * k
        u = trk.update(0.5 * k, truth @ q + t)
        assert u.status == "aligned"
        assert u.transform is not None and u.transform.reflection == (
            reflect != first.transform.reflection  # type: ignore[union-attr]
        )
        np.testing.assert_allclose(u.aligned_measurement, first.positions, atol=1e-6)
        np.testing.assert_allclose(u.positions, first.positions, atol=1e-6)
        assert u.inliers.all()


def test_tracks_beat_the_raw_maps_on_a_moving_swarm(rng: np.random.Generator) -> None:
    # The target on a synthetic stand-in for the moving default swarm:
    # L = 50 at 10 m/s, rounds every 0.5 s, per-node map noise σ = 2 m per axis,
    # every map in a random frame (rotation, reflection, translation).
    sigma, dt, rounds = 2.0, 0.5, 20
    p0, v = moving_swarm(rng)
    trk = tracker(accel_std_mps2=0.5, meas_std_m=sigma)
    raw, tracked, angles, dets = [], [], [], set()
    first_fit = None
    for k in range(rounds):
        truth = p0 + v * k * dt
        u = trk.update(k * dt, scramble(rng, truth + sigma * rng.normal(size=truth.shape)))
        raw.append(gauge_free_fit(u.aligned_measurement, truth)[0])
        err, fit = gauge_free_fit(u.positions, truth)
        tracked.append(err)
        # The frame turns only with the swarm's own rigid rotation (the gauge):
        # tracker → truth rotation = first one × the truth's rigid rotation since.
        first_fit = fit if first_fit is None else first_fit
        _, swarm_turn = gauge_free_fit(p0, truth)
        expected = first_fit @ swarm_turn
        angles.append(np.degrees(Rotation.from_matrix(fit.T @ expected).magnitude()))
        dets.add(round(float(np.linalg.det(fit))))
    raw_rmse, tracked_rmse = float(np.mean(raw)), float(np.mean(tracked))
    assert tracked_rmse <= 0.8 * raw_rmse, (tracked_rmse, raw_rmse)
    assert np.mean(tracked[-5:]) <= 0.6 * np.mean(raw[-5:])
    assert len(dets) == 1  # never flips
    assert max(angles) < 0.3, angles  # never turns on its own


def test_frame_does_not_drift_over_a_long_run(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng, size=30)
    # A static swarm and little process noise: the tracks average many maps.
    trk = tracker(meas_std_m=2.0, accel_std_mps2=0.05)
    first = None
    for k in range(200):
        u = trk.update(0.5 * k, scramble(rng, truth + 2.0 * rng.normal(size=truth.shape)))
        if first is None:
            first = u.positions
    assert first is not None
    # static swarm: after 200 noisy maps the tracks sit where the first map put them
    err = np.sqrt(np.mean(np.sum((u.positions - first) ** 2, axis=1)))
    assert err < 4.0  # first map's own error is ~2·√3 = 3.5 m; no drift beyond it
    np.testing.assert_allclose(u.positions.mean(axis=0), first.mean(axis=0), atol=1.0)
    raw = 2.0 * np.sqrt(3.0)
    assert gauge_free_fit(u.positions, truth)[0] < 0.3 * raw


# ------------------------------------------------------------------ bookkeeping


def test_nan_rows_coast_and_vanished_tracks_are_dropped(rng: np.random.Generator) -> None:
    truth, v = moving_swarm(rng, size=20)
    trk = tracker(meas_std_m=0.5, max_coast_rounds=2)
    for k in range(3):
        trk.update(0.5 * k, truth + v * 0.5 * k)
    gone = [3, 7]
    for k in range(3, 6):
        m = truth + v * 0.5 * k
        m[gone] = np.nan
        u = trk.update(0.5 * k, m)
        assert not u.inliers[gone].any() and u.inliers.sum() == 18
        if k < 5:  # coasting: still predicted
            assert np.isfinite(u.positions[gone]).all()
            np.testing.assert_array_equal(trk.track_ids, np.arange(20))
    # missed three rounds > max_coast_rounds = 2: dropped
    assert np.isnan(u.positions[gone]).all()
    assert set(trk.track_ids) == set(range(20)) - set(gone)
    # seen again: re-opened
    u = trk.update(3.0, truth + v * 3.0)
    assert u.opened[gone].all() and not u.opened[[0, 1, 2]].any()
    assert np.isfinite(u.positions).all()


def test_new_uavs_open_tracks(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng, size=22)
    trk = tracker()
    trk.update(0.0, truth[:20])
    u = trk.update(0.5, truth)
    assert u.positions.shape == (22, 3)
    assert u.opened[20:].all() and not u.opened[:20].any()
    assert gauge_free_fit(u.positions, truth)[0] < 0.5


def test_outliers_are_gated_then_reopened(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng, size=40)
    trk = tracker(meas_std_m=1.0, reopen_after_rounds=3)
    for k in range(5):
        u = trk.update(0.5 * k, truth + rng.normal(size=truth.shape))
    before = u.positions.copy()
    bad = [2, 11, 30]
    moved = truth.copy()
    moved[bad] += 150.0
    for k in range(5, 8):
        u = trk.update(0.5 * k, moved + rng.normal(size=truth.shape))
        if k < 7:
            # gated out, the frame not pulled by them; the tracks coast where they were
            assert u.gated[bad].all() and not u.inliers[bad].any() and u.inliers.sum() == 37
            np.testing.assert_allclose(trk.positions[bad], before[bad], atol=5.0)
            # 150 m in 0.5 s is no manoeuvre (max_speed_mps = 20): reported at the track
            assert u.outliers[bad].all()
            np.testing.assert_array_equal(u.positions[bad], trk.positions[bad])
    # third gated round in a row: the tracks are re-opened at the new place
    assert u.opened[bad].all() and u.inliers[bad].all() and not u.gated.any()
    np.testing.assert_allclose(u.positions[bad], u.aligned_measurement[bad])


def test_a_one_round_outlier_keeps_its_track(rng: np.random.Generator) -> None:
    truth, v = moving_swarm(rng, size=30)
    v = without_rigid_motion(truth, v)
    trk = tracker(meas_std_m=0.5)
    for k in range(6):
        trk.update(0.5 * k, truth + v * 0.5 * k + 0.5 * rng.normal(size=truth.shape))
    m = truth + v * 3.0
    m[4] += 80.0
    assert trk.update(3.0, m).gated[4]
    u = trk.update(3.5, truth + v * 3.5 + 0.5 * rng.normal(size=truth.shape))
    assert u.inliers[4] and not u.opened[4] and not u.gated[4]
    _, rotation = gauge_free_fit(u.positions, truth + v * 3.5)
    np.testing.assert_allclose(u.velocities[4] @ rotation, v[4], atol=1.0)


def test_a_turn_reopens_the_track_with_the_new_velocity(rng: np.random.Generator) -> None:
    truth, v = moving_swarm(rng, size=30)
    v = without_rigid_motion(truth, v)
    trk = tracker(meas_std_m=0.1, accel_std_mps2=0.1)
    p = truth.copy()
    for k in range(10):
        trk.update(0.5 * k, p + 0.1 * rng.normal(size=p.shape))
        p = p + v * 0.5
    v = v.copy()
    v[7] = -v[7]  # UAV 7 reverses: 20 m/s change of velocity
    for k in range(10, 14):
        u = trk.update(0.5 * k, p + 0.1 * rng.normal(size=p.shape))
        p = p + v * 0.5
        if k == 11:  # first round after the turn: gated, in doubt, reported as measured
            assert u.gated[7] and not u.opened[7] and not u.outliers[7]
            np.testing.assert_array_equal(u.positions[7], u.aligned_measurement[7])
        if k == 12:  # second gated round: re-opened from the last two measurements
            assert u.opened[7]
    err, rotation = gauge_free_fit(u.positions, p - v * 0.5)
    assert err < 0.2
    # the re-opened track flies the new way (the turn's own rigid part aside)
    turned = without_rigid_motion(p, v)[7]
    np.testing.assert_allclose(u.velocities[7] @ rotation, turned, atol=1.0)
    assert np.dot(u.velocities[7] @ rotation, v[7]) > 0


def test_a_map_too_small_to_align_coasts(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng, size=10)
    trk = tracker()
    assert trk.update(0.0, np.full((10, 3), np.nan)).status == "coasted"
    assert trk.track_ids.size == 0
    trk.update(0.5, truth)
    m = np.full((10, 3), np.nan)
    m[:3] = truth[:3]
    u = trk.update(1.0, m)
    assert u.status == "coasted" and np.isfinite(u.positions).all()


def test_tracker_input_validation() -> None:
    with pytest.raises(ConfigError, match="accel_std_mps2 must be a finite number > 0; got 0"):
        SwarmTracker(accel_std_mps2=0, meas_std_m=1.0)
    with pytest.raises(ConfigError, match="meas_std_m must be a finite number > 0; got nan"):
        SwarmTracker(accel_std_mps2=1.0, meas_std_m=float("nan"))
    with pytest.raises(ConfigError, match="max_coast_rounds must be an int >= 0; got -1"):
        SwarmTracker(accel_std_mps2=1.0, meas_std_m=1.0, max_coast_rounds=-1)
    trk = tracker()
    with pytest.raises(GeometryError, match=r"positions must be \(L, 3\)"):
        trk.update(0.0, np.zeros((5, 2)))
    trk.update(1.0, np.random.default_rng(0).normal(size=(6, 3)))
    with pytest.raises(GeometryError, match="must not go backwards"):
        trk.update(0.5, np.zeros((6, 3)))
    with pytest.raises(GeometryError, match="orthogonal"):
        RigidTransform(rotation=2 * np.eye(3), translation=np.zeros(3))


def test_components_are_aligned_separately(rng: np.random.Generator) -> None:
    truth, _ = moving_swarm(rng, size=40)
    trk = tracker(meas_std_m=0.5)
    first = trk.update(0.0, truth)
    # Next round the map falls into two rigid components, each in its own frame.
    a, b = np.arange(28), np.arange(28, 40)
    m = np.empty_like(truth)
    m[a] = scramble(rng, truth[a])
    m[b] = scramble(rng, truth[b])
    u = trk.update(0.5, m, components=[b, a])
    assert u.inliers.all()
    np.testing.assert_allclose(u.aligned_measurement, first.positions, atol=1e-6)
    # Treated as one frame, the small component cannot fit and is gated out.
    v = tracker(meas_std_m=0.5)
    v.update(0.0, truth)
    assert not v.update(0.5, m).inliers[b].any()
    with pytest.raises(GeometryError, match="disjoint"):
        trk.update(1.0, m, components=[a, a])
    with pytest.raises(GeometryError, match=r"int index arrays in \[0, 40\)"):
        trk.update(1.0, m, components=[np.array([0, 40])])


def test_tracks_in_a_world_frame_take_each_rounds_covariance(rng):
    """Anchored maps (``in_frame``): no alignment, the map's covariance is R, and the
    tracks' covariance is honest (mean NEES ≈ 3)."""
    from localization.metrics import nees

    n, dt = 30, 0.5
    p0 = rng.uniform(-500, 500, (n, 3))
    v = rng.normal(0.0, 5.0, (n, 3))
    a = rng.normal(size=(n, 3, 3))
    cov = 0.05 * (np.einsum("nij,nkj->nik", a, a) + 0.2 * np.eye(3))  # anisotropic, per UAV
    chol = np.linalg.cholesky(cov)
    trk = SwarmTracker(accel_std_mps2=0.05, meas_std_m=5.0)
    values = []
    for k in range(40):
        truth = p0 + v * k * dt
        z = truth + np.einsum("nij,nj->ni", chol, rng.standard_normal((n, 3)))
        up = trk.update(k * dt, z, covariances=cov, in_frame=True)
        assert up.transform is not None and np.allclose(up.transform.rotation, np.eye(3))
        if k >= 10:
            values.append(nees(up.positions - truth, up.position_cov))
    assert trk.fixed_frame
    assert 2.0 <= float(np.mean(values)) <= 4.5
    # R was the map's covariance, not meas_std_m = 5 m: the tracks are far better than 5 m
    assert float(np.sqrt(np.mean(np.trace(up.position_cov, axis1=1, axis2=2)))) < 0.5


def test_a_world_frame_map_is_not_moved():
    trk = SwarmTracker(accel_std_mps2=0.1, meas_std_m=0.5)
    z = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100], [50, 50, 50]]) + 1000.0
    up = trk.update(0.0, z, in_frame=True)
    np.testing.assert_allclose(up.positions, z)
    up = trk.update(0.5, z + 1.0, in_frame=True)
    assert (np.abs(up.positions - z) > 0.1).all()


def test_every_read_of_the_tracks_follows_their_updates(rng: np.random.Generator) -> None:
    # the stacked tracks are shared by the getters between updates: each change must show
    truth, v = moving_swarm(rng, size=20)
    trk = tracker(meas_std_m=0.5)
    for k in range(4):
        before = (trk.positions.copy(), trk.velocity_std_mps.copy()) if k else None
        u = trk.update(0.5 * k, truth + v * 0.5 * k)
        np.testing.assert_array_equal(trk.positions, u.positions)
        np.testing.assert_array_equal(trk.position_std_m, u.position_std_m)
        np.testing.assert_allclose(trk.predicted(0.5 * k + 1.0), u.positions + 1.0 * u.velocities)
        if before is not None:
            assert not np.array_equal(before[0], trk.positions) and not np.array_equal(before[1], trk.velocity_std_mps)
    trk.restart()
    assert trk.track_ids.size == 0 and np.isnan(trk.positions).all()
    with pytest.raises(ValueError, match="read-only"):
        trk._arrays()[1][0, 0] = 1.0  # a reader cannot change the shared stack
