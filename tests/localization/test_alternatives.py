"""Weakly held UAVs' second minima (localization/alternatives.py) and what the
pipeline does with them: a fit that is as good elsewhere makes a UAV ambiguous."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import localization.pipeline as pipeline
from localization.alternatives import SCREEN_CHI2, second_positions
from localization.metrics import localized_errors
from localization.options import LocalizeOptions
from localization.synthetic import random_swarm

DATA = Path(__file__).parent / "data" / "flat8-weak-uav.npz"
WEAK = 22
"""In the fixture (``swarmloc experiment geometry``'s flat swarm, 200 UAVs, 8 links
per UAV, trial 6), UAV 22 is held by five UAVs whose plane is 5 m thick; the map
before this check put it 298 m from its true position, claimed localized."""


def _fixture() -> dict[str, np.ndarray]:
    z = dict(np.load(DATA))
    n = int(z["n"])
    ranges = np.full((n, n), np.inf)
    ranges[z["rx"], z["tx"]] = z["range_m"]
    np.fill_diagonal(ranges, 0.0)
    z["ranges"] = ranges
    return z


def _one_node(nbrs: np.ndarray, truth: np.ndarray, u: int) -> tuple[np.ndarray, ...]:
    pos = np.full_like(truth, np.nan)
    pos[nbrs], pos[u] = truth[nbrs], truth[u]
    i = np.full(nbrs.size, u)
    r = np.linalg.norm(truth[nbrs] - truth[u], axis=1)  # exact ranges
    return pos, i, nbrs, r, np.ones(nbrs.size)


def test_a_uav_on_five_nearly_coplanar_neighbours_has_a_far_second_minimum() -> None:
    z = _fixture()
    truth = z["truth"]
    nbrs = np.array([51, 62, 67, 88, 100])  # its placed neighbours in the folded map
    pos, i, j, r, s = _one_node(nbrs, truth, WEAK)
    found, where, gap = second_positions(pos, i, j, r, s, np.array([WEAK]))
    assert found.tolist() == [WEAK]
    assert np.linalg.norm(where[0] - truth[WEAK]) > 100.0  # not a nearby wobble
    assert 0.0 < gap[0] < SCREEN_CHI2


def test_a_well_surrounded_uav_has_none() -> None:
    rng = np.random.default_rng(3)
    truth = random_swarm(9, side_m=400.0, rng=rng)
    pos, i, j, r, s = _one_node(np.arange(1, 9), truth, 0)
    found, _, _ = second_positions(pos, i, j, r, s, np.array([0]))
    assert found.size == 0


@pytest.mark.parametrize("screen", [True, False])
def test_the_second_minimum_makes_the_uav_dependent(screen: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The check at the solution, on the folded map: with the screen the UAV and the
    neighbours its second placement moves are dependent (not localized); without it
    (the code before) nothing is found — the test's own control."""
    z = _fixture()
    d = z["ranges"]
    sym = np.where(np.isfinite(d) & np.isfinite(d.T), (d + d.T) / 2, np.fmin(d, d.T))
    sigma = np.ones_like(sym)
    positions = z["estimate"].copy()
    if not screen:
        monkeypatch.setattr(pipeline, "second_positions", lambda p, i, j, r, s, nodes: (nodes[:0], np.zeros((0, 3)), np.zeros(0)))
    dependent, _ = pipeline._mirror_alternative(positions, sym, sigma, [z["component"]], LocalizeOptions(), [])
    err = localized_errors(z["estimate"], z["truth"], z["localized"])
    if screen:
        assert dependent is not None and dependent[WEAK]
        assert err[WEAK] > 100.0  # what it saves: the folded UAV was claimed localized
    else:
        assert dependent is None or not dependent[WEAK]
