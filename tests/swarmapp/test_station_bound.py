"""A large swarm's score CRLB, computed in a worker process: the same number as inline."""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest

from localization.crlb import localized_bound
from localization.synthetic import box_swarm, knn_graph, measured_ranges
from swarmapp.station.bound import NICE, BoundWorker


def test_the_worker_computes_the_inline_bound_and_fills_its_round(rng: np.random.Generator) -> None:
    truth = box_swarm(80, size_m=(800.0, 800.0, 200.0), rng=rng)
    ranges = measured_ranges(truth, knn_graph(truth, 10), sigma_m=0.4, rng=rng)
    measured = np.isfinite(ranges)
    positions = truth + rng.normal(0.0, 0.3, truth.shape)
    positions[5] = np.nan  # not placed: the bound is over the placed UAVs' links
    loc = np.isfinite(positions[:, 0])
    loc[[7, 9]] = False
    sigma = np.where(measured, 0.4 / np.sqrt(2), np.inf)
    expected = localized_bound(truth, measured, positions, loc, sigma)
    worker = BoundWorker()
    out = SimpleNamespace(crlb_m=float("nan"))
    try:
        assert worker.submit(out, (3, 80, int(loc.sum())), truth, measured, positions, loc, sigma)
        assert worker.busy
        assert not worker.submit(SimpleNamespace(), (4, 80, 0), truth, measured, positions, loc, sigma)  # one at a time
        key, value = worker.harvest(wait=True)
        if hasattr(os, "nice"):  # the worker yields the cores to the station
            assert worker._pool.submit(os.nice, 0).result(timeout=60) >= os.nice(0) + min(NICE, 19 - os.nice(0))
    finally:
        worker.close()
    assert key == (3, 80, int(loc.sum())) and not worker.busy
    assert value == pytest.approx(expected, rel=1e-9) and out.crlb_m == value
    assert worker.harvest() is None
