"""Scoring a case: its row of the table and the invariants every case checks."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_bridge import messages
from swarmapp.proving.chaos.harness import Run
from swarmapp.proving.chaos.hostile import nonzero_rejections
from swarmapp.report import median

log = logging.getLogger(__name__)


@dataclass
class CaseResult:
    """One row of the campaign table.

    Attributes
    ----------
    name, injected : str
        The case and what it injected.
    rounds_sent : int
        Rounds the swarm ran.
    rounds_out, rounds_ok : int
        Genuine rounds in the station's output, and those localized.
    rmse_m : float
        Median gauge-free RMSE of the raw maps (ok rounds).
    rmse_ratio, tracked_ratio : float
        Median raw / tracked RMSE over the clean run's on the same rounds.
    rejected : dict[str, int]
        The link layer's rejection counters, ``datagrams_rejected`` and the
        assembler's rejections (``asm.*``) that are not zero.
    crashed : str
        Empty, or what crashed / hung / raised.
    lost : str
        Empty, or what was lost (rounds sent but never reported, rounds a
        killed station printed but its ``.tlog`` cannot reproduce, ...).
    log_lines : int
        Lines the station(s) wrote to stderr (the log; must not scale with the
        number of bad packets).
    notes : str
        Case-specific measurements (proxy counts, RSS, ...), as text.
    expected : dict[str, int]
        Rejection counts the injected input must produce exactly (hostile cases).
    measured : dict[str, float]
        Case-specific numbers (e.g. ``rss_growth_mb``, ``kernel_drops``).
    failed : list of str
        Invariants that did not hold (empty = pass).
    seconds : float
        Wall time of the case.
    """

    name: str
    injected: str
    rounds_sent: int = 0
    rounds_out: int = 0
    rounds_ok: int = 0
    rmse_m: float = math.nan
    rmse_ratio: float = math.nan
    tracked_ratio: float = math.nan
    rejected: dict[str, int] = field(default_factory=dict)
    crashed: str = ""
    lost: str = ""
    log_lines: int = 0
    notes: str = ""
    expected: dict[str, int] = field(default_factory=dict)
    measured: dict[str, float] = field(default_factory=dict)
    failed: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        return not self.failed

    def check(self, ok: bool, what: str) -> None:
        if not ok:
            self.failed.append(what)


@dataclass(frozen=True)
class Family:
    """The base scenario of a campaign and its run timing."""

    scenario: Any
    silence_s: float
    hostile_after_round: int
    clean: dict[int, dict[str, Any]] = field(default_factory=dict)  # round → clean outcome


def rounds_by_number(summary: dict[str, Any] | None) -> dict[int, dict[str, Any]]:
    return {r["round"]: r for r in (summary or {}).get("rounds", [])}


def has_map(r: dict[str, Any]) -> bool:
    return r["status"] == "ok" and r.get("placed", 0) >= 4


def rounds_heard(tlog: Path, key: bytes | None, *, keys: Any = None) -> set[int]:
    """Round numbers of the genuine messages a station accepted, from its ``.tlog``."""
    from mavlink_bridge.tlog import TlogReplay

    heard = set()
    with contextlib.suppress(OSError):
        for _, msg in TlogReplay(tlog, key=key, keys=keys):
            if isinstance(msg, messages.RangeReport | messages.RoundEnd | messages.Truth):
                heard.add(msg.round)
    return heard


def first_round_after(tlog: Path, key: bytes | None, unix_s: float, *, keys: Any = None) -> int | None:
    """The first genuine round the station received a report of after ``unix_s``."""
    from mavlink_bridge.tlog import TlogReplay

    for ts_us, msg in TlogReplay(tlog, key=key, keys=keys):
        if isinstance(msg, messages.RangeReport) and ts_us / 1e6 > unix_s:
            return msg.round
    return None


def score_rounds(
    res: CaseResult, family: Family, rounds: dict[int, dict[str, Any]], *, genuine: Iterable[int],
    heard: set[int] | None = None,
) -> None:
    """Fill the round counts and RMSE ratios from the station's rounds (genuine numbers only).

    ``heard``: the rounds of which the station received anything; a round it heard
    of and never reported is lost (one it never heard of was lost by the network).
    """
    genuine = sorted(set(genuine))
    res.rounds_sent = len(genuine)
    got = [rounds[r] for r in genuine if r in rounds]
    res.rounds_out = len(got)
    ok = [r for r in got if has_map(r)]
    res.rounds_ok = len(ok)
    waits = [r.get("latency_s", {}).get("assembly_wait") for r in got]
    res.measured["assembly_wait_median_s"] = median(w for w in waits if w is not None)
    res.rmse_m = median(r["rmse_raw_m"] for r in ok)
    clean = [family.clean[r["round"]] for r in ok if r["round"] in family.clean]
    if clean:
        res.rmse_ratio = res.rmse_m / median(c["rmse_raw_m"] for c in clean)
        res.tracked_ratio = median(r["rmse_track_m"] for r in ok) / median(c["rmse_track_m"] for c in clean)
    missing = [r for r in genuine if r not in rounds and (heard is None or r in heard)]
    if missing:
        res.lost = f"{len(missing)} round(s) heard but never reported: {missing[:8]}"
    unheard = [r for r in genuine if r not in rounds and heard is not None and r not in heard]
    if unheard:
        res.notes += f"{len(unheard)} round(s) never reached the station (all their datagrams lost): {unheard[:8]}; "


def collect_rejections(summaries: Iterable[dict[str, Any] | None]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in summaries:
        if not s:
            continue
        for k, v in nonzero_rejections(s.get("link", {})).items():
            out[k] = out.get(k, 0) + v
        for k, v in s.get("assembler", {}).get("rejected", {}).items():
            if v:
                out[f"asm.{k}"] = out.get(f"asm.{k}", 0) + int(v)
    return out


def check_processes(res: CaseResult, run: Run, *, swarm_ok: Sequence[bool], station_ok: Sequence[bool],
                     expect_swarm_rc: Sequence[int | None] | None = None,
                     expect_station_rc: Sequence[int | None] | None = None) -> None:
    """Crashes, hangs and tracebacks of every process of the run."""
    problems = []
    for i, (st, ok) in enumerate(zip(run.stations, station_ok, strict=True)):
        want = expect_station_rc[i] if expect_station_rc else 0
        if not ok:
            problems.append(f"{st.tag} hung")
        elif want is not None and st.proc.returncode != want:
            problems.append(f"{st.tag} exit {st.proc.returncode}")
        if "Traceback" in st.stderr:
            problems.append(f"{st.tag} traceback: {st.stderr.strip().splitlines()[-1][:80]}")
    for i, (p, ok) in enumerate(zip(run.swarms, swarm_ok, strict=True)):
        want = expect_swarm_rc[i] if expect_swarm_rc else 0
        err = run.swarm_stderr(i)
        if not ok:
            problems.append(f"swarm{i} hung")
        elif want is not None and p.returncode != want:
            problems.append(f"swarm{i} exit {p.returncode}")
        if "Traceback" in err:
            problems.append(f"swarm{i} traceback: {err.strip().splitlines()[-1][:80]}")
    res.crashed = "; ".join(problems)
    res.check(not problems, "no crash, hang or traceback")
    res.log_lines = sum(len(st.stderr.splitlines()) for st in run.stations)


def check_order(res: CaseResult, summary: dict[str, Any] | None, count: int) -> None:
    """Genuine rounds leave the station in increasing order (the tracker relies on it)."""
    numbers = [r["round"] for r in (summary or {}).get("rounds", []) if r["round"] < count]
    res.check(numbers == sorted(set(numbers)), "rounds reported in increasing order")


def check_log_not_spammed(res: CaseResult) -> None:
    # One event line per round at most, a few more for start and stop: any per-packet
    # logging would show as hundreds of lines.
    res.check(res.log_lines <= 4 * max(res.rounds_sent, 1) + 20, f"log not spammed ({res.log_lines} lines)")


def same_round(got: dict[str, Any] | None, clean: dict[str, Any] | None) -> bool:
    """One round's summary equals the clean run's: status, map and tracks (to 1e-9)."""
    if clean is None or got is None or got["status"] != clean["status"]:
        return False
    for key in ("positions", "tracks"):
        if (clean.get(key) is None) != (got.get(key) is None):
            return False
        if clean.get(key) is not None and not np.allclose(
            np.asarray(got[key], float), np.asarray(clean[key], float), atol=1e-9, equal_nan=True
        ):
            return False
    return True


def same_as_clean(rounds: dict[int, dict[str, Any]], run: Run) -> bool:
    """Maps and tracks of every genuine round equal the clean run's (the fault changed nothing)."""
    clean_path = run.dir.parent / "clean" / "station0.json"
    if not clean_path.is_file():
        return False
    clean = rounds_by_number(json.loads(clean_path.read_text()))
    return all(same_round(rounds.get(r), clean.get(r)) for r in range(run.scenario.rounds.count))


def expect_one_line_error(res: CaseResult, proc: subprocess.CompletedProcess[str], what: str, needle: str) -> None:
    err = proc.stderr.strip().splitlines()
    if "Traceback" in proc.stderr:
        res.crashed = (res.crashed + "; " if res.crashed else "") + f"{what}: traceback"
    res.check(proc.returncode == 1, f"{what}: exit 1 (got {proc.returncode})")
    res.check(len(err) == 1 and needle in err[0], f"{what}: one error line naming {needle!r}")
    res.log_lines += len(err)
