"""What each ``[reporting]`` policy costs and buys on a 1000-UAV round (issue 18, item 2).

One round of a flat swarm (``flat-wide.toml`` scaled: L UAVs in a ``box_m`` band, Gaussian
ranging within ``radio_m``) is measured once; each policy then chooses its links, and for
each the study reports the report bytes per round (signed packets, as
:func:`scenarios.reporting.report_bytes` counts them), links per UAV, the reported graph's
minimum degree and components, the fraction of UAVs in its globally rigid main body
(:func:`localization.uniqueness.uniqueness`), and what the cold
:func:`localization.localize` makes of it: the fraction localized, the RMSE over them and
its ratio to their CRLB (:func:`localization.crlb.localized_bound`).

``python -m scenarios.reporting_study [SIZE [SEED ...]]`` prints the table (markdown).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from localization import localize
from localization.crlb import localized_bound
from localization.metrics import localized_errors
from localization.ranges import symmetrized_sigma
from localization.rigidity import rigid_components
from localization.uniqueness import uniqueness
from scenarios.air import poll_round, world_state
from scenarios.model import Scenario, load_scenario
from scenarios.motion import SwarmMotion
from scenarios.reporting import REPORT_FORMATS, LinkReporter, graph_stats, report_bytes

__all__ = ["POLICIES", "PolicyRow", "main", "study_round", "study_scenario"]

#: (label, policy, k, budget_bytes, message) of the table's rows.
POLICIES: tuple[tuple[str, str, int, int, str], ...] = (
    ("all / full", "all", 8, 100_000, "full"),
    ("all / compact", "all", 8, 100_000, "compact"),
    ("nearest k=8", "nearest", 8, 100_000, "compact"),
    ("nearest k=10", "nearest", 10, 100_000, "compact"),
    ("nearest k=12", "nearest", 12, 100_000, "compact"),
    ("nearest k=16", "nearest", 16, 100_000, "compact"),
    ("budget 60 kB", "budget", 8, 60_000, "compact"),
    ("budget 80 kB", "budget", 8, 80_000, "compact"),
    ("budget 100 kB", "budget", 8, 100_000, "compact"),
    ("budget 100 kB k=12", "budget", 12, 100_000, "compact"),
    ("budget 120 kB", "budget", 8, 120_000, "compact"),
    ("budget 150 kB", "budget", 8, 150_000, "compact"),
)


@dataclass(frozen=True)
class PolicyRow:
    """One policy on one round (see the module docstring)."""

    label: str
    seed: int
    bytes: int
    links_per_uav: float
    pairs_per_uav: float
    min_degree: int
    components: int
    unique: float
    localized: float
    rmse_m: float
    crlb_m: float
    localize_s: float


def study_scenario(size: int = 1000, seed: int = 0, *, box_m: Sequence[float] = (3000.0, 3000.0, 300.0),
                   radio_m: float = 450.0, sigma_m: float = 0.5) -> Scenario:
    """``flat-wide`` scaled to ``size`` UAVs in ``box_m`` with Gaussian ranging within ``radio_m``."""
    return load_scenario("flat-wide").updated({
        "seed": seed, "swarm.size": size, "volume.box_m": list(box_m), "ranging.model": "gaussian",
        "ranging.sigma_m": sigma_m, "ranging.max_range_m": radio_m, "ranging.timing": "snapshot",
        "localization.range_sigma_m": sigma_m,
    })


def study_round(scenario: Scenario, policies: Sequence[tuple[str, str, int, int, str]] = POLICIES) -> list[PolicyRow]:
    """Measure one round of ``scenario`` (the same round for the same scenario) and score every policy on it."""
    motion = SwarmMotion.from_scenario(scenario)
    pos, vel = world_state(scenario, motion.positions, motion.velocities)
    meas = poll_round(scenario, pos, vel, scenario.rng("air"))
    sigma = scenario.localization.range_sigma_m
    options = scenario.localization.options()
    rows = []
    for label, policy, k, budget, message in policies:
        rep = LinkReporter(policy=policy, k=k, by="range", budget_bytes=budget, message=message, signed=True)
        chosen = rep.select(meas.ranges, meas.snr_db)
        mask = np.isfinite(meas.ranges) & ~np.eye(scenario.nodes, dtype=bool) if chosen is None else chosen
        ranges = np.where(mask, meas.ranges, np.inf)
        np.fill_diagonal(ranges, 0.0)
        g = graph_stats(mask)
        adj = mask | mask.T
        comps, _ = rigid_components(adj)
        uniq = uniqueness(adj, comps)
        t0 = time.perf_counter()
        res = localize(ranges, options, range_sigma=sigma, random_state=scenario.seed)
        dt = time.perf_counter() - t0
        loc = res.localized
        rmse = crlb = float("nan")
        if loc.sum() >= 4:
            err = localized_errors(res.positions, pos, loc)
            rmse = float(np.sqrt(np.nanmean(err[loc] ** 2)))
            crlb = localized_bound(pos, np.isfinite(ranges), res.positions, loc, symmetrized_sigma(ranges, sigma))
        n = scenario.nodes
        rows.append(PolicyRow(
            label=label, seed=scenario.seed, bytes=report_bytes(mask, REPORT_FORMATS[message], signed=True),
            links_per_uav=g.links / n, pairs_per_uav=2 * g.pairs / n, min_degree=g.min_degree, components=g.components,
            unique=float(np.mean(uniq.status == "unique")), localized=float(loc.mean()), rmse_m=rmse, crlb_m=crlb,
            localize_s=dt,
        ))
    return rows


def _table(rows: Sequence[PolicyRow]) -> str:
    head = ("policy", "seed", "bytes/round", "links/UAV", "nbrs/UAV", "min deg", "comps", "unique", "localized",
            "RMSE m", "CRLB m", "RMSE/CRLB", "localize s")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            f"| {r.label} | {r.seed} | {r.bytes} | {r.links_per_uav:.1f} | {r.pairs_per_uav:.1f} | {r.min_degree} | "
            f"{r.components} | {r.unique:.3f} | {r.localized:.3f} | {r.rmse_m:.3f} | {r.crlb_m:.3f} | "
            f"{r.rmse_m / r.crlb_m:.2f} | {r.localize_s:.2f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str]) -> int:
    """``[SIZE [SEED ...]]`` (default 1000, seed 0): print the table (each row to stderr as it comes)."""
    from swarmloc.entry import limit_blas_threads

    limit_blas_threads(1)
    size = int(argv[0]) if argv else 1000
    seeds = [int(a) for a in argv[1:]] or [0]
    rows: list[PolicyRow] = []
    for seed in seeds:
        for policy in POLICIES:  # one at a time, so that the table grows as it goes
            rows += study_round(study_scenario(size, seed), [policy])
            print(_table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    print(_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
