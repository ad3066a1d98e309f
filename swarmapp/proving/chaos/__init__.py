"""``swarmloc chaos [--quick]``: the fault campaign.

Modules: :mod:`.proxy` (network faults), :mod:`.hostile` (hostile datagrams),
:mod:`.harness` (the processes of a case), :mod:`.scoring` (rows and invariants),
:mod:`.cases` (the cases), :mod:`.report` (table and files).

Every case runs the real processes — ``swarmloc ground-station`` and ``swarmloc
swarm``, signed MAVLink over loopback UDP — with one fault injected, and compares
the station's summary with a clean run of the same scenario (same seed, so the
same motion and, with faults only on the network, the same measurements):

- **network** faults go through :class:`FaultProxy`, a UDP relay (a thread here)
  between swarm and station that drops datagrams at random or in Gilbert–Elliott
  bursts, reorders and duplicates them. The swarm coalesces packets into datagrams
  of at most 1472 bytes, so one lost datagram loses several packets. One case
  uses the scenario's own per-packet loss model instead (``[network]``);
- **air-side** faults: a UAV silent for some rounds (``--silent-uav``), NLoS
  outliers (``[ranging] nlos_fraction``), with the refinement's robust loss on or off;
- **process** faults: the relay killed half-way through a round and restarted at
  the next round (``--die-mid-round``, ``--start-round``); the station killed
  (SIGKILL) and restarted on the same port;
- **hostile input** sent to the station's port by this process: random datagrams,
  truncated and bit-flipped frames, unsigned, forged and replayed frames, and —
  signed with the run's key, so that they pass the signature check and reach the
  validation layer — frames with out-of-range ids, absurd values and round numbers
  far in the past or future; a flood of 100 000 garbage datagrams with the
  station's RSS (``/proc/PID/status``) sampled;
- **bad files**: malformed and truncated scenario TOML, a truncated ``.tlog``, an
  unwritable ``.rrd`` path, each through the CLI.

Every case checks its invariants (no crash, hang or traceback; counts right; the
targets of the issue) and the table says which failed. ``--quick`` runs a few
representative cases on a 12-UAV swarm (CI); the full campaign runs on
``default.toml`` (50 UAVs). Results also go to ``chaos.json`` and ``chaos.csv``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from swarmapp.proving.chaos.cases import FLOOD_RSS_LIMIT_MB, Case, campaign_cases, campaign_family
from swarmapp.proving.chaos.proxy import FaultProxy, ProxyFaults
from swarmapp.proving.chaos.report import print_table, write_results
from swarmapp.proving.chaos.scoring import CaseResult, rounds_by_number, score_rounds
from swarmloc.errors import ConfigError
from swarmloc.validate import check_int

__all__ = ["FLOOD_RSS_LIMIT_MB", "CaseResult", "FaultProxy", "ProxyFaults", "print_table", "run_campaign", "run_chaos"]

log = logging.getLogger(__name__)


def run_campaign(
    *,
    quick: bool,
    out_dir: str | Path,
    only: Sequence[str] | None = None,
    jobs: int = 1,
    on_result: Callable[[CaseResult], None] | None = None,
) -> list[CaseResult]:
    """Run the campaign; return one :class:`CaseResult` per case, in order.

    Parameters
    ----------
    quick : bool
        The CI-sized campaign (12 UAVs, a few cases) or the full one (``default.toml``).
    out_dir : path-like
        Working directory (one sub-directory per case, kept for inspection).
    only : sequence of str, optional
        Case names to run (``clean`` always runs: it is the reference).
    jobs : int
        Cases run at once after the clean one (each case is a few processes; with
        2 the quick campaign takes about half the time, but timings are shared).
    on_result : callable, optional
        Called with each result as it is ready.
    """
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    family = campaign_family(quick)
    cases = campaign_cases(quick, family)
    names = [c.name for c in cases]
    for name in only or ():
        if name not in names:
            raise ConfigError(f"chaos: --case must be one of {', '.join(names)}; got {name!r}")
    todo = [c for c in cases if not only or c.name in only or c.name == "clean"]
    clean = todo.pop(0)
    first = clean.run(clean, family, root)
    clean_json = root / "clean" / "station0.json"
    family.clean.update(rounds_by_number(json.loads(clean_json.read_text())) if clean_json.is_file() else {})
    score_rounds(first, family, family.clean, genuine=range(family.scenario.rounds.count))
    if on_result is not None:
        on_result(first)

    def one(case: Case) -> CaseResult:
        try:
            res = case.run(case, family, root)
        except Exception as exc:  # a case that cannot even run is a failed row, not a lost campaign
            log.exception("chaos: case %s could not run", case.name)
            res = CaseResult(case.name, case.injected, crashed=f"harness: {type(exc).__name__}: {exc}")
            res.check(False, "the case ran")
        if on_result is not None:
            on_result(res)
        return res

    # Every case has its own ports, files and processes; the clean run is their reference.
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return [first, *pool.map(one, todo)]


def run_chaos(
    *, quick: bool = False, out: str | Path | None = None, cases: Sequence[str] | None = None, jobs: int = 1
) -> int:
    """``swarmloc chaos [--quick]``: exit 0 when every case passes its checks, else 1."""
    out_dir = Path(out or "swarmloc-out/chaos")
    check_int("chaos: --jobs", jobs, lo=1)
    t0 = time.monotonic()
    print(f"swarmloc chaos: {'quick' if quick else 'full'} campaign, working in {out_dir}", flush=True)

    def progress(r: CaseResult) -> None:
        verdict = "PASS" if r.passed else "FAIL (" + "; ".join(r.failed) + ")"
        print(f"  {r.name:<24} {r.seconds:6.1f} s  {verdict}", flush=True)

    results = run_campaign(quick=quick, out_dir=out_dir, only=cases, jobs=jobs, on_result=progress)
    print_table(results, out=sys.stdout)
    jpath, cpath = write_results(results, out_dir)
    failed = [r.name for r in results if not r.passed]
    print(f"results: {jpath}, {cpath}; wall time {time.monotonic() - t0:.0f} s", flush=True)
    if failed:
        print(f"{len(failed)} case(s) failed their checks: {', '.join(failed)}", flush=True)
        return 1
    print(f"all {len(results)} cases passed their checks", flush=True)
    return 0
