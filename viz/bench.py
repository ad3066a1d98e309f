"""Cost of recording one polling round (``swarmloc bench viz``).

Each round logs everything :meth:`viz.SwarmRecorder.log_round` takes: estimate
with clusters and public nodes, truth, tracks, per-UAV status (5 % ambiguous)
and 3σ ellipsoids from a covariance per UAV, the measured links at retention
0.5 (capped at 5000 drawn), and the station's metrics, to a real ``.rrd`` in a
temporary directory. Reported: the wall time of ``log_round`` per round (median
and 90th percentile: what the station's round waits for), the links worker's
time per round (measured links, residuals and their drawing, computed off the
caller's thread), the final ``close()`` (which drains the worker) and the file
size per round.

Then the recorder's memory over a long run, per ``rrd_footer`` mode: L = 50
rounds, each flushed (its own chunks, as at a live run's pace), each mode in a
fresh process; the RSS after the first and the last tenth of the rounds, the
``close()`` (with the footer step) and the file size.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TextIO

import numpy as np

from viz.recording import RRD_FOOTERS, SwarmRecorder, measured_links

__all__ = ["run"]

_METRICS = (
    "accuracy/rmse_raw_m",
    "accuracy/rmse_tracked_m",
    "accuracy/crlb_m",
    "network/links_received",
    "network/rejected_packets",
    "fractions/localized_fraction",
    "fractions/ambiguous_fraction",
    "fractions/packet_loss",
    "latency/localize_ms",
    "latency/track_ms",
    "latency/record_ms",
    "latency/total_ms",
    "stages/refine_ms",
    "stages/clustering_ms",
)


def _round_inputs(num_uavs: int, rng: np.random.Generator) -> dict[str, object]:
    truth = rng.uniform(0.0, 1000.0, (num_uavs, 3))
    dist = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    ranges = dist + rng.normal(0.0, 0.4, dist.shape)
    ranges[rng.random(dist.shape) > 0.5] = np.inf
    np.fill_diagonal(ranges, 0.0)
    size = 8
    clusters = [np.arange(s, min(num_uavs, s + size + 2)) for s in range(0, num_uavs, size)]
    public = [np.arange(s, s + 2) for s in range(size, num_uavs - 1, size)]
    status = np.where(rng.random(num_uavs) < 0.05, "ambiguous", "unique")
    a = rng.normal(0.0, 0.3, (num_uavs, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 0.01 * np.eye(3)
    cov[status != "unique"] = np.nan
    return {
        "truth": truth,
        "ranges": ranges,
        "clusters": clusters,
        "public_nodes": public,
        "status": status,
        "position_cov": cov,
    }


def _measure(
    num_uavs: int, rounds: int, rng: np.random.Generator, directory: Path
) -> dict[str, float]:
    base = _round_inputs(num_uavs, rng)
    truth = base["truth"]
    path = directory / f"bench_L{num_uavs}.rrd"
    times = []
    rec = SwarmRecorder(rrd_path=path, num_uavs=num_uavs, error_scale=50.0)
    for k in range(rounds):
        est = truth + rng.normal(0.0, 2.0, truth.shape)
        metrics = {key: float(rng.random()) for key in _METRICS}
        t0 = time.perf_counter()
        rec.log_round(
            k,
            0.1 * k,
            estimate=est,
            clusters=base["clusters"],
            public_nodes=base["public_nodes"],
            truth=truth,
            tracks=est,
            ranges=base["ranges"],
            metrics=metrics,
            status=base["status"],
            position_cov=base["position_cov"],
        )
        times.append(time.perf_counter() - t0)
        # the next round comes after the worker is done (a round period is longer
        # than the worker's time: 2 s rounds at L = 500-1000 in the packaged scenarios)
        rec.flush()
    t0 = time.perf_counter()
    rec.close()
    close_s = time.perf_counter() - t0
    worker = []
    for _ in range(5):  # what the worker does per round, timed alone
        t0 = time.perf_counter()
        measured_links(est, base["ranges"], max_links=5000)
        worker.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "close_ms": 1e3 * close_s,
        "worker_ms": 1e3 * float(np.median(worker)),
        "kib_per_round": path.stat().st_size / 1024 / rounds,
        "links": int(np.triu(np.isfinite(base["ranges"]) | np.isfinite(base["ranges"]).T, 1).sum()),
    }


def _rss_mb() -> float:
    with open("/proc/self/statm", "rb") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


def memory_child(mode: str, rounds: int, path: str) -> None:
    """One long recording in this process; prints its RSS and close cost as one JSON line."""
    rng = np.random.default_rng(0)
    base = _round_inputs(50, rng)
    truth = base["truth"]
    tenth = max(1, rounds // 10)
    rss = []
    rec = SwarmRecorder(rrd_path=path, num_uavs=50, error_scale=50.0, rrd_footer=mode)
    for k in range(rounds):
        est = truth + rng.normal(0.0, 2.0, truth.shape)
        rec.log_round(
            k, 0.35 * k, estimate=est, clusters=base["clusters"], public_nodes=base["public_nodes"],
            truth=truth, tracks=est, ranges=base["ranges"], status=base["status"],
            position_cov=base["position_cov"], metrics={key: float(rng.random()) for key in _METRICS},
        )
        rec.flush()
        if k + 1 in (tenth, rounds):
            rss.append(_rss_mb())
    t0 = time.perf_counter()
    rec.close()
    close_s = time.perf_counter() - t0
    print(json.dumps({"first_mb": rss[0], "last_mb": rss[-1], "close_s": close_s,
                      "file_mb": Path(path).stat().st_size / 1e6}))


def _memory(mode: str, rounds: int, directory: Path) -> dict[str, float]:
    path = directory / f"memory_{mode}.rrd"
    code = f"from viz.bench import memory_child; memory_child({mode!r}, {rounds}, {str(path)!r})"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(*, quick: bool = False, out: TextIO) -> None:
    """Print the per-round recording cost at L = 50, 200 and 1000."""
    rounds = 20 if quick else 100
    rng = np.random.default_rng(0)
    out.write(
        f"viz: SwarmRecorder.log_round to .rrd, {rounds} rounds per size "
        "(links = pairs measured at least one way; at most 5000 drawn)\n"
    )
    out.write(
        f"{'L':>5} {'links':>7} {'median ms':>10} {'p90 ms':>8} {'worker ms':>10} {'close ms':>9} {'KiB/round':>10}\n"
    )
    with tempfile.TemporaryDirectory(prefix="swarmloc-bench-viz-") as tmp:
        for num_uavs in (50, 200, 1000):
            r = _measure(num_uavs, rounds, rng, Path(tmp))
            out.write(
                f"{num_uavs:>5} {r['links']:>7} {r['median_ms']:>10.2f} {r['p90_ms']:>8.2f} "
                f"{r['worker_ms']:>10.2f} {r['close_ms']:>9.1f} {r['kib_per_round']:>10.1f}\n"
            )
        long_rounds = 300 if quick else 2000
        out.write(
            f"\nviz: recorder memory over {long_rounds} rounds at L = 50 (each round flushed), "
            "per rrd_footer mode, a fresh process each\n"
        )
        out.write(f"{'rrd_footer':>10} {'RSS 10% MB':>11} {'RSS end MB':>11} {'growth MB':>10} {'close s':>8} {'file MB':>8}\n")
        for mode in RRD_FOOTERS:
            m = _memory(mode, long_rounds, Path(tmp))
            out.write(
                f"{mode:>10} {m['first_mb']:>11.1f} {m['last_mb']:>11.1f} {m['last_mb'] - m['first_mb']:>10.1f} "
                f"{m['close_s']:>8.2f} {m['file_mb']:>8.1f}\n"
            )
