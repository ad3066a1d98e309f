"""``swarm-1000`` in a test-sized variant: the same keys at L = 150 start and localize."""

from __future__ import annotations

import numpy as np

from mavlink_bridge import framing, messages
from scenarios.model import load_scenario
from swarmapp.proving.station_bench import StationCase, measure_case
from swarmapp.swarm.node import SwarmNode

SMALL = {
    "swarm.size": 150,
    "volume.box_m": [1200.0, 1200.0, 300.0],  # the same ~95 m spacing as 1000 UAVs over 3 km
    "reporting.budget_bytes": 15000,  # 100 kB x 150 / 1000
}


def test_swarm_1000_is_the_large_scenario_it_says() -> None:
    s = load_scenario("swarm-1000")
    assert s.size == 1000 and s.ranging.model == "otfs-abstract" and s.reporting.policy == "budget"
    assert s.localization.warm and s.rounds.period_s == 1.0
    # the reports fit the link: the budget is under half a period of airtime
    assert s.reporting.budget_bytes * 8 / s.network.link_rate_bps <= 0.5 * s.rounds.period_s


def test_a_test_sized_swarm_1000_reports_within_its_budget_and_localizes(tmp_path) -> None:
    scenario = load_scenario("swarm-1000").updated({**SMALL, "rounds.count": 3})
    node = SwarmNode(scenario)
    sent = node.make_round(0)
    reports = [p for p in sent.packets if isinstance(p, messages.CompactReport)]
    assert reports and not any(isinstance(p, messages.RangeReport) for p in sent.packets)
    wire = framing.PacketEncoder(system_id=1, component_id=191, key=bytes(32)).encode(reports)
    assert sum(len(w) for w in wire) <= SMALL["reporting.budget_bytes"]
    res = measure_case(StationCase("swarm-1000 small", "swarm-1000", {**SMALL}), rounds=3, workdir=tmp_path)
    assert res.paths[0] == "cold" and res.paths[-1] == "warm"  # the third round starts from the tracks
    assert min(res.localized) >= 0.9 * 150
    ratio = np.asarray(res.rmse_m) / np.asarray(res.crlb_m)
    assert np.all(ratio < 1.5), ratio
