"""Direct tests of the default viewer layout and its camera."""

from __future__ import annotations

import numpy as np
import pytest
import rerun.blueprint as rrb

from swarmloc.errors import ConfigError
from viz import paths
from viz.blueprint import default_blueprint, eye_for_bounds


def _views(container) -> list:
    out = []
    for c in getattr(container, "contents", None) or []:
        if isinstance(c, rrb.containers.Horizontal | rrb.containers.Vertical | rrb.containers.Tabs):
            out += _views(c)
        elif hasattr(c, "origin"):
            out.append(c)
    return out


def test_eye_looks_at_the_centre_from_1_2_diagonals_above_a_corner():
    lo, hi = np.zeros(3), np.array([1000.0, 1000.0, 300.0])
    position, target = eye_for_bounds(lo, hi)
    np.testing.assert_allclose(target, [500.0, 500.0, 150.0])
    diagonal = np.linalg.norm(hi - lo)
    assert np.linalg.norm(position - target) == pytest.approx(1.2 * diagonal)
    assert position[2] > hi[2]  # above the box, so its vertical spread shows


def test_the_eye_moves_with_the_box():
    lo, hi = np.array([-10.0, 5.0, 0.0]), np.array([30.0, 25.0, 8.0])
    p0, t0 = eye_for_bounds(lo, hi)
    p1, t1 = eye_for_bounds(lo + 100.0, hi + 100.0)
    np.testing.assert_allclose(p1 - p0, 100.0)
    np.testing.assert_allclose(t1 - t0, 100.0)


@pytest.mark.parametrize(
    "lo, hi, match",
    [
        (np.zeros(2), np.ones(3), "two finite 3-vectors"),
        (np.zeros(3), np.array([1.0, np.nan, 1.0]), "two finite 3-vectors"),
        (np.zeros(3), np.array([1.0, 0.0, 1.0]), "upper corner must exceed lower corner"),
    ],
)
def test_bad_bounds_say_what_is_wrong(lo, hi, match):
    with pytest.raises(ConfigError, match=match):
        eye_for_bounds(lo, hi)


def test_layout_has_the_swarm_beside_one_plot_per_unit_and_the_events():
    bp = default_blueprint(error_scale=50.0)
    views = {v.origin: v.name for v in _views(bp.root_container)}
    assert set(views) == {
        paths.WORLD,
        *(f"{paths.METRICS}/{g}" for g in ("accuracy", "latency", "residuals", "network", "fractions")),
        paths.EVENTS,
    }
    assert "×50" in views[paths.WORLD]  # the magnification is named where it is drawn
    assert views[f"{paths.METRICS}/accuracy"].startswith("Gauge-free RMSE, m")
    assert views[f"{paths.METRICS}/latency"].startswith("Latency, ms")
    left, right = bp.root_container.contents
    assert left.origin == paths.WORLD and isinstance(right, rrb.containers.Vertical)


def test_scene_bounds_give_the_3d_view_a_camera():
    def swarm(bp):
        return next(v for v in _views(bp.root_container) if v.origin == paths.WORLD)

    assert "EyeControls3D" in swarm(default_blueprint(scene_bounds_m=(np.zeros(3), np.full(3, 1000.0)))).properties
    assert "EyeControls3D" not in swarm(default_blueprint()).properties  # the viewer fits the data
    with pytest.raises(ConfigError, match="upper corner"):
        default_blueprint(scene_bounds_m=(np.ones(3), np.zeros(3)))
