"""The relay applies [reporting]: the default sends what it always sent; policies send less."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from mavlink_bridge import framing, messages
from mavlink_bridge.assembler import RoundAssembler
from scenarios.model import load_scenario
from scenarios.reporting import graph_stats
from swarmapp.swarm.node import SwarmNode

L = 24


def _scenario(**changes):
    base = {"swarm.size": L, "ranging.model": "gaussian", "ranging.retention": 1.0, "volume.box_m": [600.0, 600.0, 200.0],
            "ranging.max_range_m": 450.0}
    return load_scenario("default").updated({**base, **changes})


def _reports(sent):
    return [p for p in sent.packets if isinstance(p, messages.RangeReport | messages.CompactReport)]


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    return all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=getattr(a, f).dtype.kind == "f")
        if isinstance(getattr(a, f), np.ndarray) else getattr(a, f) == getattr(b, f)
        for f in a.__dataclass_fields__
    )


def test_the_default_policy_sends_every_measured_link_in_full_reports():
    sent = SwarmNode(_scenario()).make_round(0)
    # nearest with k = every other UAV, in full reports: the same packets, field by field
    same = SwarmNode(_scenario(**{"reporting.policy": "nearest", "reporting.k": L, "reporting.message": "full"})).make_round(0)
    assert len(sent.packets) == len(same.packets)
    assert all(_same(a, b) for a, b in zip(sent.packets, same.packets, strict=True))
    reps = _reports(sent)
    assert reps and all(isinstance(r, messages.RangeReport) for r in reps)
    assert sent.links == sum(len(r.tx) for r in reps)


def test_a_budget_round_fits_its_bytes_and_assembles_completely(key):
    budget = 2_500
    scn = _scenario(**{"reporting.policy": "budget", "reporting.budget_bytes": budget})
    sent = SwarmNode(scn).make_round(0)
    reps = _reports(sent)
    assert reps and all(isinstance(r, messages.CompactReport) for r in reps)
    packets = framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(reps)
    assert sum(len(p) for p in packets) <= budget
    full = SwarmNode(_scenario()).make_round(0)
    assert sent.links < full.links
    asm = RoundAssembler(timeout_s=1.0)
    out = []
    for msg in framing.PacketDecoder(key=key).feed_many(
        framing.PacketEncoder(system_id=1, component_id=191, key=key).encode(sent.packets)
    ):
        out += asm.add(msg, 0.0)
    (rnd,) = out
    assert rnd.complete and rnd.links_received == sent.links
    reported = np.isfinite(rnd.ranges) & ~np.eye(L, dtype=bool)
    assert reported.sum() == sent.links
    stats = graph_stats(reported)
    assert stats.components == 1 and stats.min_degree >= 4


def test_a_budgeted_compact_run_end_to_end_localizes_from_what_it_sent(tmp_path):
    """Two real processes over loopback UDP, a key per UAV: compact reports on the wire."""
    scenario = tmp_path / "budget.toml"
    scenario.write_text(
        'seed = 3\n[swarm]\nsize = 40\n[volume]\nbox_m = [800.0, 800.0, 200.0]\n'
        '[ranging]\nmodel = "gaussian"\nretention = 1.0\nmax_range_m = 450.0\n'
        '[reporting]\npolicy = "budget"\nbudget_bytes = 4000\n[rounds]\ncount = 2\nperiod_s = 0.5\n'
        '[localization]\nmethod = "patch-sync"\n'
    )
    summary = tmp_path / "summary.json"
    proc = subprocess.run([sys.executable, "-m", "swarmapp", "run", str(scenario), "--summary", str(summary)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rounds = json.loads(summary.read_text())["rounds"]
    assert [r["round"] for r in rounds] == [0, 1]
    for r in rounds:
        assert r["status"] == "ok" and r["complete"]
        assert 40 * 4 // 2 <= r["links_received"] == r["links_expected"] < 40 * 39 // 2  # fewer than one a pair
        assert 0 < r["rmse_raw_m"] < 3.0
