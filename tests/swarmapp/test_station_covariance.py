"""The warm covariance of a large swarm recomputed in a worker process while the rounds go on."""

from __future__ import annotations

import os
import time

import numpy as np

from localization import LocalizeOptions, WarmCache, warm_localize
from localization.synthetic import box_swarm, knn_graph, measured_ranges
from localization.warm import COV_BESIDE_AGE
from swarmapp.station.covariance import NICE, CovarianceWorker

SIGMA = 0.4
OPTS = LocalizeOptions(method="patch-sync", loss="huber")


def _wait(worker: CovarianceWorker, timeout_s: float = 120.0) -> None:
    end = time.monotonic() + timeout_s
    while not worker.ready and time.monotonic() < end:
        time.sleep(0.05)
    assert worker.ready, "the worker did not finish"


def test_warm_rounds_go_on_while_the_covariance_is_recomputed_beside(rng: np.random.Generator) -> None:
    n = 270  # above COV_ALWAYS_BELOW: the covariance is cached across rounds
    p = box_swarm(n, size_m=(1600.0, 1600.0, 300.0), rng=rng)
    full = knn_graph(p, 12)
    new = 11  # silent until the last rounds: never in a cached covariance
    graph = full.copy()
    graph[new, :] = graph[:, new] = False
    worker = CovarianceWorker()
    worker.start()
    cache = WarmCache(background=worker)

    rounds: list[tuple[np.ndarray, np.ndarray]] = []

    def round_(links: np.ndarray = graph):  # the same links each round, new noise
        pred = p + 0.4 * rng.normal(size=p.shape)
        pred[new] = np.nan  # no track
        rounds.append((measured_ranges(p, links, sigma_m=SIGMA, rng=rng), pred))
        return warm_localize(*rounds[-1], OPTS, range_sigma=SIGMA, cache=cache)

    try:
        first = round_()
        assert first.info["warm"]["covariance"] == "computed" and cache.computed == 1  # nothing cached: inline
        for _ in range(COV_BESIDE_AGE + 1):
            res = round_()
        # due by age: submitted beside (one at a time), the round reused the cached one
        assert res.info["warm"]["covariance"] == "reused" and cache.pending is not None and cache.computed == 1
        job = cache.pending
        assert worker.busy and not worker.submit(job.positions, np.zeros(0, int), np.zeros(0, int), np.zeros(0), job.gauge)
        # the same round localized with nothing cached: its covariance computed inline
        inline = warm_localize(*rounds[-1], OPTS, range_sigma=SIGMA, cache=WarmCache())
        np.testing.assert_allclose(job.positions, inline.positions, rtol=0, atol=1e-9)
        _wait(worker)
        res = round_(full)  # the silent UAV heard: placed, but no cached block
        assert cache.computed_beside == 1 and cache.computed == 2  # harvested by this round
        assert res.info["warm"]["covariance"] == "reused" and res.info["warm"]["covariance_age"] >= 1
        done = inline.localized
        np.testing.assert_allclose(cache.cov[done], inline.position_cov[done], rtol=1e-9)
        # the UAV's block waits for the worker; every other UAV is localized with its std
        assert res.status[new] == "ambiguous" and "computed beside" in res.info["status_reason"][new]
        assert np.isnan(res.position_std_m[new]) and res.localized.sum() >= n - 5
        both = first.localized & res.localized
        np.testing.assert_allclose(res.position_std_m[both], first.position_std_m[both], rtol=0.05)
        _wait(worker)  # its recompute, submitted by that round
        res = round_(full)
        assert res.localized[new] and np.isfinite(res.position_std_m[new])
        if hasattr(os, "nice"):  # the worker yields the cores to the station
            assert worker._run(os.nice, 0).result(timeout=60) >= os.nice(0) + NICE
    finally:
        worker.close()
