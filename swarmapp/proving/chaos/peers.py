"""Signed-peer attacks: a captured UAV's key in the attacker's hands (issue 16).

The run uses a key per UAV (as ``swarmloc run`` does). The attacker holds UAV
``CAPTURED``'s key, and only that, and sends from its own socket:

- ``peer-forge``: reports naming other UAVs, signed with the captured key, for the
  next rounds (each would displace the genuine report of its (UAV, chunk)). Target:
  every one rejected (``wrong_uav_key``), the map identical to the clean run's;
- ``peer-replay``: a genuine report of UAV ``VICTIM`` (captured off the air, here
  through the proxy) re-sent under the captured UAV's own id and key, ahead of the
  captured UAV's genuine report of the same rounds — cryptographically its own;
- ``peer-absurd``: absurd ranges (5 m to every UAV) for the captured UAV's own links;
  the robust refinement's job;
- ``peer-flood``: 20 000 datagrams as the captured UAV: half its own reports for far-off
  rounds (signed, valid), half reports for other UAVs under its key.

Each row says what was accepted, what was rejected and how good the map was in the
attacked rounds, against the simulation's truth (from the run's own ``.tlog``): the
gauge-free RMSE over every placed UAV there × that of the run's rounds before the attack,
and the UAVs the attack moved (error after the rigid fit more than
``max(AFFECTED_FLOOR_M, AFFECTED_FACTOR × the RMSE before)``, or no longer placed).
Target: within 2 × the RMSE before, or the affected UAVs named.
"""

from __future__ import annotations

import math
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge import codec, messages
from swarmapp.proving.chaos.harness import CASE_SLACK_S, Run, rss_kb, udp_drops
from swarmapp.proving.chaos.hostile import HOSTILE_SYSID, send_all
from swarmapp.proving.chaos.proxy import FaultProxy, ProxyFaults
from swarmapp.proving.chaos.scoring import (
    CaseResult,
    Family,
    check_log_not_spammed,
    check_order,
    check_processes,
    collect_rejections,
    has_map,
    rounds_by_number,
    rounds_heard,
    same_round,
    score_rounds,
)
from swarmloc.errors import ConfigError

__all__ = ["CAPTURED", "PEER_KINDS", "VICTIM", "affected_uavs", "run_peer_case"]

CAPTURED = 3
VICTIM = 5
ATTACKED_ROUNDS = 8
"""Rounds the forge / replay / absurd attacks aim at, from the injection round on. As an
attacker on the air would, it reacts to the traffic it hears (:class:`_OnTheAir`). A
round counts as attacked only if the attack's report reached the station before the
genuine one it aims at (their order in the ``.tlog``)."""
AFFECTED_FLOOR_M = 1.0
AFFECTED_FACTOR = 5.0
PEER_FLOOD = 20_000
_LINK_REJECTIONS = ("bad_signature", "wrong_uav_key", "no_key", "replayed", "stale", "unsigned", "invalid")

PEER_KINDS = {
    "peer-forge": f"UAV {CAPTURED}'s key signs reports naming other UAVs, next {ATTACKED_ROUNDS} rounds",
    "peer-replay": f"UAV {VICTIM}'s genuine report re-sent as UAV {CAPTURED}'s own (its key), next {ATTACKED_ROUNDS} rounds",
    "peer-absurd": f"UAV {CAPTURED} reports 5 m to every UAV (its own key), next {ATTACKED_ROUNDS} rounds",
    "peer-flood": f"{PEER_FLOOD} datagrams as UAV {CAPTURED}: own reports far ahead, others' under its key",
}


def _attacker(run: Run) -> Any:
    from mavlink_bridge.framing import PacketEncoder

    assert run.store is not None
    return PacketEncoder(system_id=HOSTILE_SYSID, component_id=9, key=run.store.uav_key(CAPTURED))


def _report(round_idx: int, rx: int, tx: list[int], range_m: list[float]) -> messages.RangeReport:
    n = len(tx)
    return messages.RangeReport(
        round=round_idx, rx=rx, tx=np.asarray(tx), range_m=np.asarray(range_m, float),
        doppler_hz=np.zeros(n), snr_db=np.full(n, 20.0), quality=np.ones(n, np.uint8),
    )


def _victim_report(run: Run) -> messages.RangeReport | None:
    """A genuine report of ``VICTIM`` out of the datagrams the proxy captured."""
    from mavlink_bridge.framing import PacketDecoder

    assert run.proxy is not None
    dec = PacketDecoder(check_freshness=False, **run.decoder_keys())
    for msg in dec.feed_many(list(run.proxy.captured)):
        if isinstance(msg, messages.RangeReport) and msg.rx == VICTIM:
            return msg
    return None


def _prepare(kind: str, run: Run, first: int) -> dict[str, Any]:
    """The attack's datagrams (built before it is sent), aimed at rounds ``first`` on."""
    enc = _attacker(run)
    L = run.scenario.size
    others = [u for u in range(L) if u != CAPTURED]
    targets = list(range(first, first + ATTACKED_ROUNDS))
    if kind == "peer-forge":
        # Each named UAV's chunk 0, as its genuine report of the round would be.
        return {"by_round": {r: enc.encode([_report(r, u, [t for t in range(L) if t != u][:24],
                                                     [50.0] * min(L - 1, 24)) for u in others])
                             for r in targets}}
    if kind == "peer-replay":
        victim = _victim_report(run)
        if victim is None:
            return {"by_round": {}, "note": f"no report of UAV {VICTIM} captured; "}
        keep = victim.tx != CAPTURED
        return {"by_round": {r: enc.encode([_report(r, CAPTURED, victim.tx[keep].tolist(),
                                                    victim.range_m[keep].tolist())]) for r in targets}}
    if kind == "peer-absurd":
        return {"by_round": {r: enc.encode([_report(r, CAPTURED, others[:24], [5.0] * min(len(others), 24))])
                             for r in targets}}
    if kind == "peer-flood":
        # Rounds more than the assembler's jump limit ahead: valid, signed, and refused there.
        far = first + 5000
        half = PEER_FLOOD // 2
        own = [_report(far + k % 500, CAPTURED, others[:3], [100.0] * 3) for k in range(half)]
        forged = [_report(far + k % 500, others[k % len(others)], [CAPTURED], [100.0]) for k in range(half)]
        return {"flood": enc.encode([p for pair in zip(own, forged, strict=True) for p in pair])}
    raise ConfigError(f"chaos: unknown peer attack {kind!r}")


def round_errors(summary_round: dict[str, Any], truth: np.ndarray | None) -> np.ndarray | None:
    """Per-UAV error (m) of a round's map after the best rigid fit on the truth; NaN = not placed."""
    from localization.metrics import align

    if truth is None or summary_round.get("positions") is None:
        return None
    est = np.asarray(summary_round["positions"], float)
    if est.shape != truth.shape or np.isfinite(est).all(axis=1).sum() < 4:
        return None
    try:
        return np.linalg.norm(align(est, truth) - truth, axis=1)
    except Exception:  # degenerate map: no error to speak of
        return None


def affected_uavs(errors: np.ndarray | None, before: np.ndarray | None, rmse_before: float) -> list[int]:
    """UAVs an attack moved in one round (module docstring)."""
    if errors is None:
        return [] if before is None else [int(i) for i in np.flatnonzero(np.isfinite(before))]
    limit = max(AFFECTED_FLOOR_M, AFFECTED_FACTOR * rmse_before)
    lost = np.isnan(errors) & (np.isfinite(before) if before is not None else False)
    return [int(i) for i in np.flatnonzero((errors > limit) | lost)]


def _truth(tlog: Path, keys: Any, L: int) -> dict[int, np.ndarray]:
    """The simulation's truth of every round, ``(L, 3)``, from the station's ``.tlog`` (scoring only)."""
    from mavlink_bridge.tlog import TlogReplay

    out: dict[int, np.ndarray] = {}
    for _, msg in TlogReplay(tlog, keys=keys):
        if isinstance(msg, messages.Truth):
            keep = msg.ids < L
            out.setdefault(msg.round, np.full((L, 3), np.nan))[msg.ids[keep]] = msg.positions[keep]
    return out


class _OnTheAir:
    """The attacker listening on the air (the proxy's ``on_forward``): as soon as round
    ``q``'s ``SWARM_ROUND_END`` passes, round ``q + 1``'s attack leaves — after round
    ``q``, a period ahead of the genuine report of round ``q + 1`` it aims to displace."""

    def __init__(self, by_round: dict[int, list[bytes]], station_port: int) -> None:
        from mavlink_bridge.framing import PacketDecoder

        self.by_round = dict(by_round)
        self.port = station_port
        self.sent = 0
        self.rounds: list[int] = []
        self._listen = PacketDecoder(require_signing=False, check_freshness=False)  # reads, verifies nothing
        self._lock = threading.Lock()

    def __call__(self, datagram: bytes) -> None:
        if not self.by_round:
            return
        for msg in self._listen.feed(datagram):
            if isinstance(msg, messages.RoundEnd) and msg.round + 1 in self.by_round:
                with self._lock:
                    packets = self.by_round.pop(msg.round + 1)
                    self.sent += send_all(packets, self.port)
                    self.rounds.append(msg.round + 1)


def _landed(tlog: Path, kind: str) -> list[int]:
    """Rounds whose attack report reached the station before the genuine report it aims at.

    ``peer-replay`` / ``peer-absurd`` aim at the captured UAV's own report of the round
    (the attack's copy taken first displaces it); ``peer-forge`` at any genuine report of
    the round (all of them would be displaced, were the forgeries accepted).
    """
    from mavlink_bridge.tlog import iter_tlog
    from mavlink_bridge.wire import parse_header

    first_genuine: dict[int, int] = {}
    first_attack: dict[int, int] = {}
    for i, (_, packet) in enumerate(iter_tlog(tlog)):
        h = parse_header(packet)
        if h is None or h.msgid != codec.ID_RANGE_REPORT:
            continue
        m = codec.decode_payloads(h.msgid, [h.payload(packet)])[0]
        if not isinstance(m, messages.RangeReport):
            continue
        if h.system_id == HOSTILE_SYSID:
            first_attack.setdefault(m.round, i)
        elif kind == "peer-forge" or m.rx == CAPTURED:
            first_genuine.setdefault(m.round, i)
    return sorted(r for r, i in first_attack.items() if i < first_genuine.get(r, math.inf))


def _first_genuine_after(tlog: Path, keys: Any, unix_s: float, count: int) -> int | None:
    from mavlink_bridge.tlog import TlogReplay

    for ts_us, msg in TlogReplay(tlog, keys=keys):
        if isinstance(msg, messages.RangeReport) and ts_us / 1e6 > unix_s and msg.round < count:
            return msg.round
    return None


def _same_as_clean(rounds: dict[int, dict[str, Any]], family: Family, count: int) -> bool:
    """Maps and tracks of the case's ``count`` rounds that the clean run also has equal its
    (the attack changed nothing); each of them must have reached the station. The full
    campaign's clean run has more rounds (20 against the peer cases' 16): comparing all of
    its rounds failed on the four the case never ran."""
    both = [r for r in range(count) if r in family.clean]
    return bool(both) and all(same_round(rounds.get(r), family.clean[r]) for r in both)


def run_peer_case(case: Any, family: Family, root: Path) -> CaseResult:
    t0 = time.monotonic()
    scenario = family.scenario.updated(case.changes) if case.changes else family.scenario
    L = scenario.size
    res = CaseResult(case.name, case.injected)
    run = Run(root, case.name, scenario, silence_s=family.silence_s, per_uav=True)
    keys = run.decoder_keys()["keys"]
    rng = np.random.default_rng(zlib.crc32(case.name.encode()))
    first = family.hostile_after_round
    flood = case.name == "peer-flood"
    injected: dict[str, Any] = {} if case.name == "peer-replay" else _prepare(case.name, run, first)
    rss = [0, 0]
    air: _OnTheAir | None = None
    sent, drops, send_s, flood_end = 0, 0, math.nan, math.inf
    try:
        st = run.station()
        port = st.port
        if not flood:
            air = _OnTheAir(injected.get("by_round", {}), st.port)
            run.proxy = FaultProxy(st.port, ProxyFaults(), rng=rng, capture=40, on_forward=air).start()
            port = run.proxy.port
        swarm = run.swarm(port)
        if not st.wait_round(0, 60):
            res.notes = "no round reached the station; "
        if case.name == "peer-replay":  # a genuine report of the victim is on the air by now
            injected = _prepare(case.name, run, first)
            assert air is not None
            air.by_round = dict(injected.get("by_round", {}))
        drops0 = udp_drops(st.port) or 0
        rss[0] = rss[1] = rss_kb(st.proc.pid) or 0
        if flood:
            st.wait_round(first, 60)
            stop = threading.Event()

            def sample() -> None:
                while not stop.is_set():
                    rss[1] = max(rss[1], rss_kb(st.proc.pid) or 0)
                    time.sleep(0.02)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            t_send = time.monotonic()
            sent = send_all(injected["flood"], st.port)
            send_s, flood_end = time.monotonic() - t_send, time.time()
            st.wait_round(max(st.rounds_printed(), default=0) + 3, 30)
            stop.set()
            sampler.join()
            drops = max(0, (udp_drops(st.port) or drops0) - drops0)  # while the socket is still there
        swarm_ok, _ = run.wait_swarm(swarm, scenario.rounds.count * scenario.rounds.period_s + CASE_SLACK_S)
        if not flood:
            drops = max(0, (udp_drops(st.port) or drops0) - drops0)
        station_ok = st.wait(family.silence_s + 60)
    finally:
        run.kill_all()
    if air is not None:
        sent = air.sent
    summary = st.summary()
    check_processes(res, run, swarm_ok=[swarm_ok], station_ok=[station_ok])
    rounds = rounds_by_number(summary)
    score_rounds(res, family, rounds, genuine=range(scenario.rounds.count), heard=rounds_heard(st.tlog, None, keys=keys))
    res.rejected = collect_rejections([summary])
    check_log_not_spammed(res)
    check_order(res, summary, scenario.rounds.count)
    res.check(summary is not None, "station wrote its summary")
    res.notes += injected.get("note", "")

    link_rejected = sum(res.rejected.get(k, 0) for k in _LINK_REJECTIONS)
    asm_rejected = {k: v for k, v in res.rejected.items() if k.startswith("asm.")}
    # The genuine traffic of these runs has no rejection of its own; what the kernel
    # dropped under a flood (genuine datagrams among them) never reached the decoder.
    accepted = max(0, sent - link_rejected - drops)
    aimed = sorted(air.rounds) if air is not None else []
    landed = _landed(st.tlog, case.name) if aimed else []
    attacked = [r for r in aimed if r in rounds and r in landed]
    late = [r for r in aimed if r not in landed]

    # Accuracy against the truth in the run's own log: attacked rounds vs the rounds before.
    truth = _truth(st.tlog, keys, L)
    errors = {r: round_errors(rounds[r], truth.get(r)) for r in rounds}
    before = [r for r in rounds if r < first and errors[r] is not None and has_map(rounds[r])]
    rmse = {r: float(np.sqrt(np.nanmean(e**2))) for r, e in errors.items() if e is not None}
    rmse_before = float(np.median([rmse[r] for r in before])) if before else math.nan
    placed_before = errors[before[-1]] if before else None
    ratios = [rmse.get(r, math.inf) / rmse_before for r in attacked]
    attacked_ratio = max(ratios) if ratios else math.nan
    affected = sorted({u for r in attacked for u in affected_uavs(errors[r], placed_before, rmse_before)})
    unmapped = [r for r in attacked if not has_map(rounds[r])]
    res.measured.update({
        "kernel_drops": drops, "attack_sent": sent, "attack_accepted": accepted, "attack_rejected": link_rejected,
        "attacked_rmse_ratio_max": attacked_ratio, "rmse_before_attack_m": rmse_before,
    })
    res.notes += (
        f"sent {sent} as UAV {CAPTURED}: accepted {accepted}, rejected {link_rejected} at the link "
        f"(wrong_uav_key {res.rejected.get('wrong_uav_key', 0)}, bad_signature {res.rejected.get('bad_signature', 0)})"
        + (f", {drops} datagrams dropped by the kernel" if drops else "")
        + (f"; assembler refused {sum(asm_rejected.values())}" if asm_rejected else "")
        + (f"; attacked rounds {attacked or '-'}: RMSE of placed UAVs ×before {attacked_ratio:.2f} "
           f"({rmse_before:.3f} m before), localized (min) "
           + (f"{min(rounds[r].get('localized', 0) for r in attacked)}/{L}" if attacked else "-")
           + f", affected UAVs {affected or 'none'}" if not flood else "")
        + (f", unmapped rounds {unmapped}" if unmapped else "")
        + (f"; arrived after the genuine report (no effect): rounds {late}" if late else "") + "; "
    )
    if case.name == "peer-forge":
        res.check(sent > 0 and accepted == 0 and res.rejected.get("wrong_uav_key", 0) == sent,
                  f"0 forged reports accepted ({accepted} of {sent}), each counted wrong_uav_key")
        res.check(_same_as_clean(rounds, family, scenario.rounds.count), "genuine rounds identical to the clean run")
    elif case.name in ("peer-replay", "peer-absurd"):
        res.check(sent > 0 and accepted == sent, "the captured UAV's own reports pass the link (its key)")
        res.check(bool(attacked), "the attack reached the station ahead of the reports it aims at")
        res.check(attacked_ratio <= 2.0 or bool(affected),
                  f"attacked rounds within 2x the RMSE before ({attacked_ratio:.2f}) or the affected UAVs named")
    elif flood:
        growth = (rss[1] - rss[0]) / 1024
        res.measured.update({"rss_growth_mb": growth, "send_s": send_s})
        res.notes += f"RSS +{growth:.1f} MB; sent in {send_s:.1f} s; "
        after = _first_genuine_after(st.tlog, keys, flood_end, scenario.rounds.count)
        res.check(after is not None and after in rounds and has_map(rounds[after]),
                  f"the first round after the flood (round {after}) is localized")
        forged_rejected = res.rejected.get("wrong_uav_key", 0) + res.rejected.get("bad_signature", 0)
        res.check(forged_rejected >= sent // 2 - drops,
                  f"every report under the captured key naming another UAV rejected ({forged_rejected})")
        res.check(growth <= 50.0, f"RSS growth <= 50 MB ({growth:.1f})")
    res.seconds = time.monotonic() - t0
    return res
