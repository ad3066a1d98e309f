from __future__ import annotations

import pytest

from swarmloc.errors import SwarmlocError
from viz.paths import METRIC_GROUPS, metric_entity_path, metric_group


@pytest.mark.parametrize(
    ("key", "path"),
    [
        ("rmse_raw_m", "metrics/accuracy/rmse_raw_m"),
        ("RMSE tracked (m)", "metrics/accuracy/rmse_tracked_m"),
        ("crlb_m", "metrics/accuracy/crlb_m"),
        ("range_residual_rms_m", "metrics/residuals/range_residual_rms_m"),
        ("localized_fraction", "metrics/fractions/localized_fraction"),
        ("total_ms", "metrics/latency/total_ms"),
        ("links_received", "metrics/network/links_received"),
        ("packet_loss", "metrics/fractions/packet_loss"),
        ("rejected_packets", "metrics/network/rejected_packets"),
        ("round_timeouts", "metrics/network/round_timeouts"),
        ("t_localize_s", "metrics/latency/t_localize_s"),
        ("stage_cluster", "metrics/latency/stage_cluster"),
        ("latency/Procrustes merge", "metrics/latency/procrustes_merge"),
        ("mine/thing", "metrics/mine/thing"),
        ("context_switches", "metrics/other/context_switches"),
        ("num_clusters", "metrics/other/num_clusters"),
    ],
)
def test_metric_keys_map_to_grouped_entity_paths(key: str, path: str) -> None:
    assert metric_entity_path(key) == path


def test_metric_group_is_always_a_known_group() -> None:
    for key in ["", "x", "rmse", "rx_bytes", "elapsed", "q_ms"]:
        assert metric_group(key) in METRIC_GROUPS


@pytest.mark.parametrize("key", ["", "  ", "///", "(%)", 3])
def test_metric_keys_without_a_name_are_rejected(key: object) -> None:
    with pytest.raises(SwarmlocError, match="metric key"):
        metric_entity_path(key)  # type: ignore[arg-type]
