"""[reporting]: the nearest and budget policies, their byte counts, rigidity warnings, scenario keys."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from mavlink_bridge import codec, framing, messages
from scenarios import reporting
from scenarios.model import scenario_from_dict
from scenarios.reporting import REPORT_FORMATS, LinkReporter, graph_stats, report_bytes
from swarmloc.errors import ScenarioError


def _radio_round(rng: np.random.Generator, L: int = 120, radio_m: float = 300.0, box=(1200.0, 1200.0, 150.0),
                 truth: bool = False):
    """Ranges (inf beyond the radio range, both directions measured with their own noise) and SNR
    (and the true distances, if asked)."""
    p = rng.uniform(0.0, 1.0, (L, 3)) * np.array(box)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    ranges = d + rng.normal(0.0, 0.5, (L, L))
    ranges[d > radio_m] = np.inf
    np.fill_diagonal(ranges, 0.0)
    snr = 40.0 - 20.0 * np.log10(np.maximum(d, 1.0) / 10.0) + rng.normal(0.0, 1.0, (L, L))
    return (ranges, snr, d) if truth else (ranges, snr)


@pytest.mark.parametrize("message", ["full", "compact"])
@pytest.mark.parametrize("signed", [True, False])
def test_report_bytes_are_the_encoders_packet_bytes(message, signed, rng, key):
    L = 40
    ranges = rng.uniform(1.0, 900.0, (L, L))
    ranges[rng.random((L, L)) < 0.4] = np.inf
    ranges[3, :] = np.inf  # a receiver that reports nothing
    ranges[5, :] = rng.uniform(1.0, 900.0, L)  # one that needs two packets of either kind
    np.fill_diagonal(ranges, 0.0)
    snr = np.full((L, L), 20.0)  # nonzero last bytes: nothing is trimmed but the unused slots
    quality = np.full((L, L), 9)
    reps = messages.encode_round(0, ranges, None, snr, quality, message=message)
    packets = framing.PacketEncoder(system_id=1, component_id=1, key=key if signed else None).encode(reps)
    mask = np.isfinite(ranges) & ~np.eye(L, dtype=bool)
    assert report_bytes(mask, REPORT_FORMATS[message], signed=signed) == sum(len(p) for p in packets)
    fmt = REPORT_FORMATS[message]
    assert fmt.links_per_packet == (messages.LINKS_PER_COMPACT if message == "compact" else messages.LINKS_PER_REPORT)
    for n in (1, fmt.links_per_packet):
        assert fmt.packet_bytes(n, signed=False) == reporting.FRAMING_BYTES + codec.report_payload_bytes(message, n)


@pytest.mark.parametrize("by", ["range", "snr"])
def test_nearest_reports_each_receivers_k_best_links(by, rng):
    ranges, snr = _radio_round(rng)
    k = 6
    mask = reporting.select_nearest(ranges, snr, k=k, by=by)
    measured = np.isfinite(ranges) & ~np.eye(len(ranges), dtype=bool)
    assert not np.any(mask & ~measured) and not np.any(np.diag(mask))
    np.testing.assert_array_equal(mask.sum(axis=1), np.minimum(measured.sum(axis=1), k))
    for i in range(len(ranges)):
        sent, rest = mask[i], measured[i] & ~mask[i]
        if rest.any() and sent.any():
            if by == "range":
                assert ranges[i, sent].max() <= ranges[i, rest].min()
            else:
                assert snr[i, sent].min() >= snr[i, rest].max()


def test_budget_fits_its_bytes_and_keeps_the_graph_rigid_and_connected(rng):
    ranges, snr = _radio_round(rng)
    measured = np.isfinite(ranges) & ~np.eye(len(ranges), dtype=bool)
    full = graph_stats(measured)
    assert full.components == 1 and full.min_degree >= 4  # the premise
    fmt = REPORT_FORMATS["compact"]
    everything = report_bytes(measured, fmt, signed=True)
    previous = -1
    assert everything > 12_000
    for budget in (6_000, 9_000, 12_000):
        mask = reporting.select_budget(ranges, snr, budget_bytes=budget, fmt=fmt, signed=True, k=8)
        assert not np.any(mask & ~measured)
        assert report_bytes(mask, fmt, signed=True) <= budget
        stats = graph_stats(mask)
        assert stats.components == 1 and stats.min_degree >= 4, (budget, stats)
        assert stats.links > previous  # more bytes buy more links
        previous = stats.links
    mask = reporting.select_budget(ranges, snr, budget_bytes=everything, fmt=fmt, signed=True, k=8)
    np.testing.assert_array_equal(mask, measured)  # a budget that holds all takes all
    tight = reporting.select_budget(ranges, snr, budget_bytes=3_200, fmt=fmt, signed=True, k=8)
    stats = graph_stats(tight)
    assert stats.components == 1 and stats.min_degree < 4  # the spanning tree comes first


def test_budget_takes_one_direction_of_a_pair_before_the_second(rng):
    ranges, snr = _radio_round(rng)
    fmt = REPORT_FORMATS["compact"]
    mask = reporting.select_budget(ranges, snr, budget_bytes=7_000, fmt=fmt, signed=True, k=8)
    both = mask & mask.T
    measured = np.isfinite(ranges) & ~np.eye(len(ranges), dtype=bool)
    pairs_measured = np.triu(measured | measured.T, 1).sum()
    assert graph_stats(mask).pairs < pairs_measured  # the budget did not reach every pair ...
    assert both.sum() <= 0.1 * mask.sum()  # ... so it spent hardly anything on second directions


@pytest.mark.parametrize("budget", [16_000, 24_000])
def test_budget_reports_unbiased_ranges(budget, rng):
    ranges, snr, d = _radio_round(rng, L=300, radio_m=250.0, box=(2000.0, 2000.0, 150.0), truth=True)
    mask = reporting.select_budget(ranges, snr, budget_bytes=budget, fmt=REPORT_FORMATS["compact"], signed=True, k=8)
    noise = (ranges - d)[mask]
    assert noise.size > 1000
    # choosing the shorter direction of a pair would make this -0.5 / sqrt(pi) = -0.28 m
    assert abs(noise.mean()) < 4 * 0.5 / np.sqrt(noise.size)


def test_budget_bridges_two_clusters_through_their_few_links(rng):
    L = 60
    p = rng.uniform(0.0, 200.0, (L, 3))
    p[L // 2 :, 0] += 700.0  # two clusters; only their facing rims hear each other
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    ranges = np.where(d <= 560.0, d, np.inf)
    np.fill_diagonal(ranges, 0.0)
    cross = np.isfinite(ranges[: L // 2, L // 2 :]).sum()
    assert 0 < cross < 60
    fmt = REPORT_FORMATS["compact"]
    near = reporting.select_nearest(ranges, np.full((L, L), np.nan), k=8)
    assert graph_stats(near).components == 2  # each UAV's 8 nearest stay inside its cluster
    mask = reporting.select_budget(ranges, np.full((L, L), np.nan), budget_bytes=3_000, fmt=fmt, signed=True, k=8)
    assert graph_stats(mask).components == 1 and report_bytes(mask, fmt, signed=True) <= 3_000


def test_a_k_or_budget_that_cannot_hold_a_rigid_graph_warns_once_with_the_numbers(rng, caplog):
    ranges, snr = _radio_round(rng)
    caplog.set_level(logging.WARNING, logger="scenarios.reporting")
    nearest = LinkReporter(policy="nearest", k=2, by="range", budget_bytes=10**5, message="compact", signed=True)
    nearest.select(ranges, snr)
    nearest.select(ranges, snr)
    (rec,) = caplog.records
    assert "'nearest' k=2 cannot hold a rigid graph" in rec.getMessage() and "min degree" in rec.getMessage()
    caplog.clear()
    tight = LinkReporter(policy="budget", k=8, by="range", budget_bytes=400, message="compact", signed=True)
    mask = tight.select(ranges, snr)
    assert report_bytes(mask, tight.fmt, signed=True) <= 400
    (rec,) = caplog.records
    assert "budget_bytes=400" in rec.getMessage()
    caplog.clear()
    fine = LinkReporter(policy="nearest", k=12, by="range", budget_bytes=10**5, message="compact", signed=True)
    fine.select(ranges, snr)
    assert caplog.records == []
    assert LinkReporter(policy="all", k=1, by="snr", budget_bytes=1, message="full", signed=True).select(ranges, snr) is None


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"policy": "some"}, r"\[reporting\]\.policy must be one of 'all', 'nearest', 'budget'; got 'some'"),
        ({"by": "distance"}, r"\[reporting\]\.by must be one of 'range', 'snr'; got 'distance'"),
        ({"message": "short"}, r"\[reporting\]\.message must be one of 'auto', 'full', 'compact'; got 'short'"),
        ({"k": 0}, r"\[reporting\]\.k must be an int >= 1; got 0"),
        ({"policy": "budget", "budget_bytes": 38}, r"\[reporting\]\.budget_bytes must be an int >= 39 \(one signed compact"),
        ({"budget_bytes": 250, "message": "full"}, r"\[reporting\]\.budget_bytes must be an int >= 251 \(one signed full"),
        ({"nearest": 3}, r"unknown key"),
    ],
)
def test_bad_reporting_keys_are_one_line_scenario_errors(table, match):
    with pytest.raises(ScenarioError, match=match) as info:
        scenario_from_dict({"reporting": table})
    assert "\n" not in str(info.value)


def test_the_message_follows_the_policy_unless_given():
    assert scenario_from_dict({}).reporting.report_message == "full"
    assert scenario_from_dict({"reporting": {"policy": "nearest"}}).reporting.report_message == "compact"
    assert scenario_from_dict({"reporting": {"policy": "budget", "message": "full"}}).reporting.report_message == "full"
    assert scenario_from_dict({"reporting": {"message": "compact"}}).reporting.report_message == "compact"


def test_links_of_unknown_snr_rank_after_known_ones_and_by_range(rng):
    ranges, snr = _radio_round(rng)
    unknown = np.full_like(snr, np.nan)
    np.testing.assert_array_equal(
        reporting.select_nearest(ranges, unknown, k=6, by="snr"), reporting.select_nearest(ranges, unknown, k=6)
    )
    some = snr.copy()
    some[:, ::2] = np.nan  # even transmitters' SNR unknown
    mask = reporting.select_nearest(ranges, some, k=3, by="snr")
    measured_known = (np.isfinite(ranges) & ~np.isnan(some) & ~np.eye(len(ranges), dtype=bool)).sum(axis=1)
    rows = measured_known >= 3
    assert not mask[rows][:, ::2].any()  # a known SNR always beats an unknown one


def _pseudo_round(rng: np.random.Generator, L: int = 60):
    """A radio round's ranges plus every link's clock term c·(θ_rx − θ_tx), θ ~ 1 µs: one-way
    pseudo-ranges, negative and long ones among them."""
    ranges, snr = _radio_round(rng, L=L, radio_m=900.0)
    theta = rng.normal(0.0, 1e-6, L)
    pseudo = ranges + 299_792_458.0 * (theta[:, None] - theta[None, :])
    np.fill_diagonal(pseudo, 0.0)
    return pseudo, snr


@pytest.mark.parametrize("message", ["full", "compact"])
def test_report_bytes_count_the_encoders_packets_of_pseudo_ranges(message, rng, key):
    pseudo, _ = _pseudo_round(rng)
    fin = pseudo[np.isfinite(pseudo)]
    assert fin.min() < -100.0 and fin.max() - fin.min() > 2000.0  # the premise: negative, and wider than a span
    reps = messages.encode_round(0, pseudo, None, np.full(pseudo.shape, 20.0), np.full(pseudo.shape, 9),
                                 message=message)
    packets = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reps)
    mask = np.isfinite(pseudo) & ~np.eye(len(pseudo), dtype=bool)
    fmt = REPORT_FORMATS[message]
    real = sum(len(p) for p in packets)
    assert report_bytes(mask, fmt, signed=True, ranges=pseudo) == real
    assert sum(len(m) for m in reporting.packets_of(mask, pseudo, fmt)) == len(reps)
    assert report_bytes(mask, fmt, signed=True) < real  # the ideal-clock count would undercount them


def test_the_budget_fits_the_real_packets_of_pseudo_ranges(rng, key):
    pseudo, snr = _pseudo_round(rng)
    fmt = REPORT_FORMATS["compact"]
    for budget in (3_000, 6_000):
        mask = reporting.select_budget(pseudo, snr, budget_bytes=budget, fmt=fmt, signed=True, k=8)
        reps = messages.encode_round(0, np.where(mask, pseudo, np.inf), None, snr, message="compact")
        packets = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reps)
        assert budget - 60 < sum(len(p) for p in packets) <= budget


def test_with_clocks_and_no_estimate_the_budget_takes_pairs_both_ways(rng):
    pseudo, snr = _pseudo_round(rng, L=120)
    measured = np.isfinite(pseudo) & ~np.eye(len(pseudo), dtype=bool)
    fmt = REPORT_FORMATS["compact"]
    one = reporting.select_budget(pseudo, snr, budget_bytes=7_000, fmt=fmt, signed=True, k=8)
    two = reporting.select_budget(pseudo, snr, budget_bytes=7_000, fmt=fmt, signed=True, k=8, two_way=True)
    both_measured = measured & measured.T
    assert (one & one.T).sum() < 0.1 * one.sum()  # without clocks: one direction first
    assert np.array_equal(two[both_measured], two.T[both_measured])  # with them: both, or neither
    assert (two & two.T).sum() > 0.9 * two.sum()
    assert report_bytes(two, fmt, signed=True, ranges=pseudo) <= 7_000
    assert graph_stats(two).components == 1
    sc = scenario_from_dict({"reporting": {"policy": "budget"}, "clocks": {"model": "tcxo"}})
    assert LinkReporter.from_scenario(sc).two_way and not LinkReporter.from_scenario(scenario_from_dict({})).two_way
    # the relay without an estimate selects exactly this
    rep = LinkReporter.from_scenario(sc)
    assert np.array_equal(rep.select(pseudo, snr), reporting.select_budget(
        pseudo, snr, budget_bytes=rep.budget_bytes, fmt=fmt, signed=True, k=8, two_way=True))


def test_with_an_estimate_every_pair_goes_one_way_in_clocked_packets(rng, key):
    ranges, snr = _radio_round(rng, L=120)  # residuals: about the distances, all in the span
    sc = scenario_from_dict({"reporting": {"policy": "budget", "budget_bytes": 9_000}, "clocks": {"model": "tcxo"}})
    rep = LinkReporter.from_scenario(sc)
    fmt = reporting.CLOCKED_FORMAT
    mask = rep.select(ranges, snr, clocked=True)
    assert np.array_equal(mask, reporting.select_budget(ranges, snr, budget_bytes=9_000, fmt=fmt, signed=True, k=8))
    assert (mask & mask.T).sum() < 0.1 * mask.sum()  # one direction: the reverse rides free as a pair link
    reps = messages.encode_round(3, np.where(mask, ranges, np.inf), None, snr, message="compact", clock_age=1)
    packets = framing.PacketEncoder(system_id=1, component_id=1, key=key).encode(reps)
    assert report_bytes(mask, fmt, signed=True) == sum(len(p) for p in packets) <= 9_000
