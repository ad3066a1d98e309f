"""The fault campaign: the proxy on its own, then ``swarmloc chaos --quick`` with its invariants."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from swarmapp.proving.chaos import FLOOD_RSS_LIMIT_MB, FaultProxy, ProxyFaults, run_campaign
from swarmloc.errors import ConfigError


def _through_proxy(faults: ProxyFaults, n: int, seed: int = 0) -> tuple[list[int], dict[str, int]]:
    """Send datagrams 0..n-1 through a proxy; return the order they arrived in and its counts."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sink.settimeout(0.5)
    proxy = FaultProxy(sink.getsockname()[1], faults, rng=np.random.default_rng(seed)).start()
    got: list[int] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as src:
        for i in range(n):
            src.sendto(i.to_bytes(4, "little") * 50, ("127.0.0.1", proxy.port))  # 200 B: data, not control
            if i % 50 == 0:
                time.sleep(0.002)  # let the proxy thread keep up
        try:
            while True:
                got.append(int.from_bytes(sink.recv(65535)[:4], "little"))
        except TimeoutError:
            pass
    proxy.stop()
    sink.close()
    return got, proxy.counts


def test_proxy_loss_is_counted_and_near_its_rate():
    got, c = _through_proxy(ProxyFaults(loss=0.3), 3000)
    assert c["received"] == 3000 and c["dropped"] + c["forwarded"] == 3000
    assert len(got) == c["forwarded"] and got == sorted(got)
    assert c["dropped"] / 3000 == pytest.approx(0.3, abs=0.03)


def test_proxy_bursts_duplicates_and_reordering():
    got, c = _through_proxy(ProxyFaults(loss=0.3, burst_length=5.0), 3000, seed=1)
    lost = sorted(set(range(3000)) - set(got))
    runs = np.diff(np.flatnonzero(np.diff(lost) != 1)).mean()  # mean run of consecutive losses
    assert c["dropped"] == len(lost) and runs > 3.0
    got, c = _through_proxy(ProxyFaults(duplicate=0.2, reorder=0.2), 2000, seed=2)
    assert len(got) == 2000 + c["duplicated"] and set(got) == set(range(2000))
    assert c["duplicated"] == pytest.approx(400, rel=0.2) and got != sorted(got)


def test_proxy_faults_are_validated():
    with pytest.raises(ConfigError, match="loss"):
        ProxyFaults(loss=1.0)
    with pytest.raises(ConfigError, match="reorder_depth"):
        ProxyFaults(reorder=0.1, reorder_depth=0)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> dict:
    results = run_campaign(quick=True, out_dir=tmp_path_factory.mktemp("chaos"), jobs=2)
    return {r.name: r for r in results}


def test_quick_campaign_has_its_cases(campaign: dict) -> None:
    for name in ("clean", "udp-random-30", "uav-silent", "hostile-mix", "hostile-flood", "relay-restart",
                 "station-restart", "bad-toml", "truncated-tlog", "unwritable-rrd",
                 "peer-forge", "peer-replay", "peer-absurd", "peer-flood"):
        assert name in campaign


def test_nothing_crashes_hangs_or_raises(campaign: dict) -> None:
    assert {n: r.crashed for n, r in campaign.items() if r.crashed} == {}


def test_every_case_holds_its_invariants(campaign: dict) -> None:
    assert {n: r.failed for n, r in campaign.items() if r.failed} == {}


def test_hostile_input_is_counted_exactly_once(campaign: dict) -> None:
    mix = campaign["hostile-mix"]
    assert mix.expected["datagrams_rejected"] >= 1000  # 1000 unsigned-kind datagrams + signed invalid
    for kind, want in mix.expected.items():
        assert mix.rejected.get(kind, 0) == want, kind
    # signed frames that pass the signature reach the validation layers and are counted there
    assert mix.rejected["invalid"] >= 7
    assert mix.rejected["asm.uav_id_out_of_range"] >= 4 and mix.rejected["asm.round_too_far_ahead"] >= 2
    # and none of it changed a genuine round (checked against the clean run)
    assert mix.rounds_out == mix.rounds_sent and mix.rmse_ratio == pytest.approx(1.0, abs=1e-9)


def test_flood_is_bounded_and_rounds_go_on(campaign: dict) -> None:
    flood = campaign["hostile-flood"]
    assert flood.measured["flood_sent"] == 100_000
    assert flood.measured["rss_growth_mb"] <= FLOOD_RSS_LIMIT_MB
    received = flood.rejected["datagrams_rejected"]
    assert received >= 100_000 - flood.measured["kernel_drops"]
    assert flood.log_lines <= 20  # no line per bad packet


def test_loss_and_restarts_lose_nothing_heard(campaign: dict) -> None:
    for name in ("udp-random-30", "udp-burst-reorder-dup", "relay-restart", "station-restart"):
        r = campaign[name]
        assert not r.lost, (name, r.lost)
        assert r.rounds_ok >= 1


def test_a_captured_uav_key_forges_nothing_and_its_own_lies_are_named(campaign: dict) -> None:
    forge = campaign["peer-forge"]
    assert forge.measured["attack_sent"] > 0 and forge.measured["attack_accepted"] == 0
    assert forge.rejected.get("wrong_uav_key") == forge.measured["attack_sent"]
    for name in ("peer-replay", "peer-absurd"):
        r = campaign[name]
        assert r.measured["attack_accepted"] == r.measured["attack_sent"] > 0  # its own id: its key is enough
        # its lies are caught by the two-way check: the map stays within 2x
        assert r.measured["attacked_rmse_ratio_max"] <= 2.0, r.notes


def test_a_peer_case_is_compared_with_the_clean_rounds_it_ran() -> None:
    """The full campaign's clean run has 20 rounds, a peer case 16: only the rounds both
    ran are compared, and each of the case's must be there."""
    from swarmapp.proving.chaos.peers import _same_as_clean
    from swarmapp.proving.chaos.scoring import Family

    def outcome(r: int, shift: float = 0.0) -> dict:
        return {"round": r, "status": "ok", "positions": [[r + shift, 0.0, 0.0]], "tracks": None}

    family = Family(scenario=None, silence_s=4.0, hostile_after_round=3, clean={r: outcome(r) for r in range(20)})
    case = {r: outcome(r) for r in range(16)}
    assert _same_as_clean(case, family, 16)
    assert not _same_as_clean({**case, 7: outcome(7, 0.01)}, family, 16)  # the attack moved a map
    assert not _same_as_clean({r: c for r, c in case.items() if r != 12}, family, 16)  # a round lost
    short = Family(scenario=None, silence_s=3.0, hostile_after_round=2, clean={r: outcome(r) for r in range(8)})
    assert _same_as_clean(case, short, 16)  # the quick campaign's clean run is the shorter one
