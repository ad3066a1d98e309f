"""``swarmloc chaos [--quick]``: the fault campaign.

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

import argparse
import contextlib
import csv
import json
import logging
import math
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from mavlink_bridge import codec
from swarmloc.errors import ConfigError

__all__ = [
    "CaseResult",
    "FaultProxy",
    "ProxyFaults",
    "main",
    "print_table",
    "run_campaign",
]

log = logging.getLogger(__name__)

HOSTILE_SYSID = 66
"""MAVLink system id of the campaign's hostile frames (a stream apart from the swarm's)."""
FLOOD_DATAGRAMS = 100_000
FLOOD_RSS_LIMIT_MB = 50.0
LOSS_TARGET = 0.30
"""At this random loss the station must map >= 95 % of rounds at <= 2x the clean RMSE."""
_UDP_PAYLOAD = 1472
_CASE_SLACK_S = 90.0
"""A case that has not finished this long after its last round is due has hung."""


# --------------------------------------------------------------------------- the proxy


@dataclass(frozen=True)
class ProxyFaults:
    """What :class:`FaultProxy` does to the swarm → station datagrams.

    Attributes
    ----------
    loss : float
        Long-run fraction of datagrams dropped, in [0, 1).
    burst_length : float
        1 = independent drops; else the mean run of consecutive drops
        (:class:`scenarios.air.PacketLossModel`, which needs >= 1/(1 − loss)).
    reorder : float
        Fraction of datagrams held back and delivered after the next
        ``reorder_depth`` ones (or after 20 ms of quiet).
    reorder_depth : int
        How many datagrams overtake a held one (>= 1).
    duplicate : float
        Fraction of datagrams delivered twice.
    """

    loss: float = 0.0
    burst_length: float = 1.0
    reorder: float = 0.0
    reorder_depth: int = 3
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "reorder", "duplicate"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ConfigError(f"ProxyFaults.{name} must be in [0, 1); got {value!r}")
        if not (isinstance(self.reorder_depth, int) and self.reorder_depth >= 1):
            raise ConfigError(f"ProxyFaults.reorder_depth must be an int >= 1; got {self.reorder_depth!r}")

    def describe(self) -> str:
        parts = []
        if self.loss:
            kind = "random" if self.burst_length == 1.0 else f"bursts of ~{self.burst_length:g}"
            parts.append(f"{100 * self.loss:g} % datagram loss ({kind})")
        if self.reorder:
            parts.append(f"{100 * self.reorder:g} % reordered (by {self.reorder_depth})")
        if self.duplicate:
            parts.append(f"{100 * self.duplicate:g} % duplicated")
        return ", ".join(parts) or "proxy, no faults"


class FaultProxy:
    """A UDP relay between swarm and station that injects :class:`ProxyFaults`.

    The swarm sends to ``port``; datagrams go on to the station at
    ``127.0.0.1:station_port`` through a second socket, faults applied; the
    station's answers (heartbeats, polls) come back through that socket and are
    passed to the swarm unchanged. Runs in a daemon thread between :meth:`start`
    and :meth:`stop`. Datagrams shorter than ``CONTROL_BYTES`` (the swarm's
    heartbeats) draw their fate from a stream of their own, so the loss pattern of
    a round's data does not depend on how many heartbeats happened to interleave.

    Parameters
    ----------
    station_port : int
    faults : ProxyFaults
    rng : numpy.random.Generator
    capture : int
        Keep a copy of the first this many forwarded datagrams (``captured``),
        for a replay attack.

    Attributes
    ----------
    counts : dict[str, int]
        ``received``, ``forwarded`` (datagrams sent on, copies included),
        ``dropped``, ``duplicated``, ``reordered``, ``replies``.
    """

    CONTROL_BYTES = 64

    def __init__(
        self, station_port: int, faults: ProxyFaults, *, rng: np.random.Generator, capture: int = 0
    ) -> None:
        from scenarios.air import PacketLossModel

        self.faults = faults
        self._rng = rng
        self._loss = PacketLossModel(loss=faults.loss, burst_length=faults.burst_length, rng=rng)
        self._control_loss = PacketLossModel(
            loss=faults.loss, burst_length=faults.burst_length, rng=np.random.default_rng(rng.integers(2**63))
        )
        self._station = ("127.0.0.1", station_port)
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(("127.0.0.1", 0))
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind(("127.0.0.1", 0))
        for s in (self._front, self._back):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.port = self._front.getsockname()[1]
        self._swarm: tuple[str, int] | None = None
        self._held: list[list[Any]] = []  # [datagrams still to overtake it, release time, data]
        self._capture = capture
        self.captured: list[bytes] = []
        self.counts = dict.fromkeys(
            ("received", "forwarded", "dropped", "duplicated", "reordered", "replies"), 0
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)

    def start(self) -> FaultProxy:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._flush_held(force=True)
        self._front.close()
        self._back.close()

    def _send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # the station may be down (restart case)
            self._back.sendto(data, self._station)
        self.counts["forwarded"] += 1
        if len(self.captured) < self._capture:
            self.captured.append(data)

    def _flush_held(self, *, force: bool = False) -> None:
        now = time.monotonic()
        keep = []
        for item in self._held:
            if force or item[0] <= 0 or now >= item[1]:
                self._send(item[2])
            else:
                keep.append(item)
        self._held = keep

    def _forward(self, data: bytes) -> None:
        self.counts["received"] += 1
        loss = self._control_loss if len(data) < self.CONTROL_BYTES else self._loss
        if loss.drops(1)[0]:
            self.counts["dropped"] += 1
            return
        f = self.faults
        copies = 2 if f.duplicate and self._rng.random() < f.duplicate else 1
        self.counts["duplicated"] += copies - 1
        for item in self._held:
            item[0] -= 1
        if f.reorder and self._rng.random() < f.reorder:
            self.counts["reordered"] += 1
            self._held.append([f.reorder_depth, time.monotonic() + 0.02, data])
            copies -= 1
        for _ in range(copies):
            self._send(data)
        self._flush_held()

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self._front, self._back], [], [], 0.01)
            for sock in readable:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self._front:
                    self._swarm = addr
                    self._forward(data)
                elif self._swarm is not None:
                    self.counts["replies"] += 1
                    with contextlib.suppress(OSError):
                        self._front.sendto(data, self._swarm)
            self._flush_held()


# --------------------------------------------------------------------------- hostile input


class Hostile:
    """Builds the campaign's hostile datagrams; each kind is a list of datagrams.

    Parameters
    ----------
    key : bytes
        The run's signing key (for frames that must pass the signature check).
    num_uavs : int
        The swarm's L (for out-of-range ids).
    rng : numpy.random.Generator
    """

    def __init__(self, key: bytes, num_uavs: int, *, rng: np.random.Generator) -> None:
        from mavlink_bridge.framing import PacketEncoder

        self.L = num_uavs
        self.rng = rng
        self.signed = PacketEncoder(system_id=HOSTILE_SYSID, component_id=1, key=key)
        self.unsigned_enc = PacketEncoder(system_id=HOSTILE_SYSID, component_id=2)
        self.forger = PacketEncoder(system_id=HOSTILE_SYSID, component_id=3, key=bytes(32))

    # ---- raw payloads (bypassing the typed messages' own validation)

    @staticmethod
    def _payload(msgid: int, **fields: Any) -> bytes:
        rec = np.zeros(1, dtype=codec.wire_dtype(msgid))
        for name, value in fields.items():
            target = rec[name]
            if target.ndim > 1:
                target[0, : len(value)] = value
            else:
                target[0] = value
        return rec.tobytes()

    def report(self, round_idx: int, rx: int, tx: Sequence[int], range_mm: Sequence[int], *, chunk: int = 50) -> bytes:
        """A raw SWARM_RANGE_REPORT payload (chunk 50: never one the swarm uses at L <= 1200)."""
        n = len(tx)
        return self._payload(
            codec.ID_RANGE_REPORT, round=round_idx, rx=rx, chunk=chunk, count=n, tx=list(tx),
            range=list(range_mm), doppler=[0] * n, snr=[40] * n, quality=[1] * n,
        )

    def _valid_reports(self, round_idx: int, n: int) -> list[bytes]:
        tx = [i for i in range(min(self.L, 24)) if i != 0]
        return [self.report(round_idx, 0, tx, [100_000] * len(tx), chunk=50 + k) for k in range(n)]

    # ---- the kinds

    def random(self, n: int) -> list[bytes]:
        sizes = self.rng.integers(1, _UDP_PAYLOAD + 1, n)
        return [self.rng.integers(0, 256, int(s), dtype=np.uint8).tobytes() for s in sizes]

    def truncated(self, n: int, round_idx: int) -> list[bytes]:
        out = []
        for payload in self._valid_reports(round_idx, n):
            p = self.signed.frame(codec.ID_RANGE_REPORT, payload)
            out.append(p[: int(self.rng.integers(1, len(p)))])
        return out

    def bitflipped(self, n: int, round_idx: int) -> list[bytes]:
        out = []
        for payload in self._valid_reports(round_idx, n):
            p = bytearray(self.signed.frame(codec.ID_RANGE_REPORT, payload))
            for b in self.rng.choice(8 * len(p), size=int(self.rng.integers(1, 4)), replace=False).tolist():
                p[b // 8] ^= 1 << (b % 8)
            out.append(bytes(p))
        return out

    def unsigned(self, n: int, round_idx: int) -> list[bytes]:
        return [self.unsigned_enc.frame(codec.ID_RANGE_REPORT, p) for p in self._valid_reports(round_idx, n)]

    def forged(self, n: int, round_idx: int) -> list[bytes]:
        return [self.forger.frame(codec.ID_RANGE_REPORT, p) for p in self._valid_reports(round_idx, n)]

    def bad_ids(self, round_idx: int) -> list[tuple[str, bytes]]:
        """Signed frames with ids the validation must catch: (what, datagram).

        Ids >= 2L exceed the station's ``max_uavs``; ids in [L, 2L) are a larger
        swarm's, kept in the (lone) round they claim.
        """
        L, f = self.L, self.signed.frame
        rid = codec.ID_RANGE_REPORT
        return [
            ("rx >= 2L", f(rid, self.report(round_idx, 2 * L + 3, [1, 2], [100_000, 100_000]))),
            ("tx >= 2L", f(rid, self.report(round_idx, 1, [2, 2 * L + 7], [100_000, 100_000]))),
            ("rx = L", f(rid, self.report(round_idx, L, [0], [100_000]))),
            ("rx = tx", f(rid, self.report(round_idx, 2, [2, 3], [100_000, 100_000]))),
            ("tx = 65535", f(rid, self.report(round_idx, 3, [65535], [100_000]))),
            ("repeated tx", f(rid, self.report(round_idx, 4, [5, 5], [100_000, 100_000]))),
            ("truth id >= 2L", f(codec.ID_TRUTH, self._payload(
                codec.ID_TRUTH, round=round_idx, chunk=60, count=1, ids=[2 * L + 1],
                position=[1.0, 2.0, 3.0], velocity=[0.0, 0.0, 0.0], sim_time=0,
            ))),
        ]

    def absurd(self, round_idx: int) -> list[tuple[str, bytes]]:
        """Signed frames with absurd values, in a round of their own."""
        f = self.signed.frame
        nan, big = float("nan"), 1e9
        return [
            ("range 4.3e6 m (> 1e6 m limit)", f(codec.ID_RANGE_REPORT, self.report(round_idx, 0, [1], [2**32 - 2]))),
            ("count 0", f(codec.ID_RANGE_REPORT, self._payload(codec.ID_RANGE_REPORT, round=round_idx, rx=1, count=0))),
            ("count 200", f(codec.ID_RANGE_REPORT, self._payload(codec.ID_RANGE_REPORT, round=round_idx, rx=1, count=200))),
            ("truth NaN / 1e9 m", f(codec.ID_TRUTH, self._payload(
                codec.ID_TRUTH, round=round_idx, chunk=0, count=2, ids=[0, 1],
                position=[nan, nan, nan, big, -big, big], velocity=[nan] * 6, sim_time=2**63,
            ))),
            ("round end: 65535 UAVs, sim time 1e13 s", f(codec.ID_ROUND_END, self._payload(
                codec.ID_ROUND_END, round=round_idx, num_uavs=65535, reports_sent=3, links_sent=10**9,
                truth_sent=1, sim_time=10**19,
            ))),
            ("poll: NaN OTFS parameters", f(codec.ID_POLL, self._payload(
                codec.ID_POLL, round=round_idx, num_uavs=self.L, otfs_m=32, otfs_n=32,
                delta_f=nan, carrier=nan, pilot_snr=nan, data_to_pilot=nan,
            ))),
        ]

    def odd_rounds(self, current: int) -> list[tuple[str, bytes]]:
        """Signed, valid reports whose round number is far from the current round."""
        f, rid = self.signed.frame, codec.ID_RANGE_REPORT
        tx = [1, 2, 3]
        return [
            ("round 0 (past)", f(rid, self.report(0, 0, tx, [100_000] * 3))),
            (f"round {current + 500} (500 ahead)", f(rid, self.report(current + 500, 0, tx, [100_000] * 3))),
            (f"round {current + 10**6} (1e6 ahead)", f(rid, self.report(current + 10**6, 0, tx, [100_000] * 3))),
            ("round 2^32-1", f(rid, self.report(2**32 - 1, 0, tx, [100_000] * 3))),
        ]


def expected_link_counts(datagrams: Iterable[bytes], key: bytes) -> dict[str, int]:
    """What a fresh signed decoder counts for these datagrams (the live station must agree)."""
    from mavlink_bridge.framing import PacketDecoder

    dec = PacketDecoder(key=key, require_signing=True)
    dec.feed_many(list(datagrams))
    return _nonzero_rejections(dec.stats.as_dict())


def _nonzero_rejections(link: dict[str, Any]) -> dict[str, int]:
    from mavlink_bridge.framing import LinkStats

    names = (*LinkStats._REJECTIONS, "datagrams_rejected")
    return {k: int(link.get(k, 0)) for k in names if link.get(k, 0)}


# --------------------------------------------------------------------------- one run


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def _udp_drops(port: int) -> int | None:
    """Datagrams the kernel dropped at the socket bound to ``port`` (``/proc/net/udp``)."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        cols = line.split()
        if len(cols) > 12 and int(cols[1].split(":")[1], 16) == port:
            return int(cols[-1])
    return None


def _write_toml(data: dict[str, Any], path: Path) -> None:
    """A scenario dict (``Scenario.to_dict``) as TOML (flat sections, one nested table)."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "inf" if v == math.inf else repr(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return json.dumps(v) if isinstance(v, str) else str(v)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, table in data.items():
        if isinstance(table, dict):
            lines.append(f"\n[{section}]")
            lines += [f"{k} = {value(v)}" for k, v in table.items() if not isinstance(v, dict)]
            for sub, inner in table.items():
                if isinstance(inner, dict):
                    lines.append(f"\n[{section}.{sub}]")
                    lines += [f"{k} = {value(v)}" for k, v in inner.items()]
    path.write_text("\n".join(lines) + "\n")


class Station:
    """One ground-station process of a case, with its own outputs."""

    def __init__(self, run: Run, tag: str, *, port: int = 0) -> None:
        from mavlink_bridge.runner import start_station

        self.tag = tag
        self.summary_path = run.dir / f"{tag}.json"
        self.tlog = run.dir / f"{tag}.tlog"
        self.stderr_path = run.dir / f"{tag}.err"
        self._err = open(self.stderr_path, "w")
        self.proc, self.port, self.lines = start_station(
            str(run.scenario_path), tlog=self.tlog, summary=self.summary_path, key=run.key_path,
            listen=f"udpin:127.0.0.1:{port}", exit_on_silence_s=run.silence_s,
            stderr=self._err,
        )

    def rounds_printed(self) -> list[int]:
        return [int(s.split()[1]) for s in list(self.lines) if s.startswith("round ")]

    def wait_round(self, k: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.proc.poll() is None:
            if any(r >= k for r in self.rounds_printed()):
                return True
            time.sleep(0.02)
        return any(r >= k for r in self.rounds_printed())

    def wait(self, timeout_s: float) -> bool:
        """Wait for exit; kill on timeout. Returns False if it hung."""
        try:
            self.proc.wait(timeout=max(0.1, timeout_s))
            hung = False
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            hung = True
        self._err.close()
        return not hung

    @property
    def stderr(self) -> str:
        return self.stderr_path.read_text() if self.stderr_path.is_file() else ""

    def summary(self) -> dict[str, Any] | None:
        if not self.summary_path.is_file():
            return None
        return json.loads(self.summary_path.read_text())


class Run:
    """The scenario file, key and processes of one case."""

    def __init__(self, root: Path, name: str, scenario: Any, *, silence_s: float) -> None:
        from mavlink_bridge.signing import write_key_file

        self.dir = root / name
        shutil.rmtree(self.dir, ignore_errors=True)
        self.dir.mkdir(parents=True)
        self.scenario = scenario
        self.scenario_path = self.dir / "scenario.toml"
        _write_toml(scenario.to_dict(), self.scenario_path)
        self.key_path = self.dir / "run.key"
        self.key = write_key_file(self.key_path)
        self.silence_s = silence_s
        self.stations: list[Station] = []
        self.swarms: list[subprocess.Popen[str]] = []
        self._swarm_err: dict[int, Any] = {}
        self.proxy: FaultProxy | None = None

    def station(self, *, port: int = 0) -> Station:
        st = Station(self, f"station{len(self.stations)}", port=port)
        self.stations.append(st)
        return st

    def swarm(self, port: int, *args: str, peer_timeout_s: float | None = None) -> subprocess.Popen[str]:
        from mavlink_bridge.runner import start_swarm

        err = open(self.dir / f"swarm{len(self.swarms)}.err", "w")  # closed in wait_swarm
        proc = start_swarm(
            str(self.scenario_path), port, key=self.key_path, rounds=None,
            peer_timeout_s=peer_timeout_s or self.silence_s + 2.0, extra_args=args, stderr=err,
        )
        self._swarm_err[proc.pid] = err
        self.swarms.append(proc)
        return proc

    def wait_swarm(self, proc: subprocess.Popen[str], timeout_s: float) -> tuple[bool, str]:
        try:
            out, _ = proc.communicate(timeout=max(0.1, timeout_s))
            ok = True
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
            ok = False
        self._swarm_err.pop(proc.pid).close()
        return ok, out or ""

    def swarm_stderr(self, i: int) -> str:
        p = self.dir / f"swarm{i}.err"
        return p.read_text() if p.is_file() else ""

    def kill_all(self) -> None:
        for p in [*(s.proc for s in self.stations), *self.swarms]:
            if p.poll() is None:
                p.kill()
                p.wait()
        if self.proxy is not None:
            self.proxy.stop()


# --------------------------------------------------------------------------- results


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
class _Family:
    """The base scenario of a campaign and its run timing."""

    scenario: Any
    silence_s: float
    hostile_after_round: int
    clean: dict[int, dict[str, Any]] = field(default_factory=dict)  # round → clean outcome


def _rounds_by_number(summary: dict[str, Any] | None) -> dict[int, dict[str, Any]]:
    return {r["round"]: r for r in (summary or {}).get("rounds", [])}


def _median(values: Iterable[float]) -> float:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else math.nan


def _has_map(r: dict[str, Any]) -> bool:
    return r["status"] == "ok" and r.get("placed", 0) >= 4


def _rounds_heard(tlog: Path, key: bytes) -> set[int]:
    """Round numbers of the genuine messages a station accepted, from its ``.tlog``."""
    from mavlink_bridge.tlog import TlogReplay

    heard = set()
    with contextlib.suppress(OSError):
        for _, msg in TlogReplay(tlog, key=key):
            if isinstance(msg, codec.RangeReport | codec.RoundEnd | codec.Truth):
                heard.add(msg.round)
    return heard


def _first_round_after(tlog: Path, key: bytes, unix_s: float) -> int | None:
    """The first genuine round the station received a report of after ``unix_s``."""
    from mavlink_bridge.tlog import TlogReplay

    for ts_us, msg in TlogReplay(tlog, key=key):
        if isinstance(msg, codec.RangeReport) and ts_us / 1e6 > unix_s:
            return msg.round
    return None


def _score(
    res: CaseResult, family: _Family, rounds: dict[int, dict[str, Any]], *, genuine: Iterable[int],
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
    ok = [r for r in got if _has_map(r)]
    res.rounds_ok = len(ok)
    waits = [r.get("latency_s", {}).get("assembly_wait") for r in got]
    res.measured["assembly_wait_median_s"] = _median(w for w in waits if w is not None)
    res.rmse_m = _median(r["rmse_raw_m"] for r in ok)
    clean = [family.clean[r["round"]] for r in ok if r["round"] in family.clean]
    if clean:
        res.rmse_ratio = res.rmse_m / _median(c["rmse_raw_m"] for c in clean)
        res.tracked_ratio = _median(r["rmse_track_m"] for r in ok) / _median(c["rmse_track_m"] for c in clean)
    missing = [r for r in genuine if r not in rounds and (heard is None or r in heard)]
    if missing:
        res.lost = f"{len(missing)} round(s) heard but never reported: {missing[:8]}"
    unheard = [r for r in genuine if r not in rounds and heard is not None and r not in heard]
    if unheard:
        res.notes += f"{len(unheard)} round(s) never reached the station (all their datagrams lost): {unheard[:8]}; "


def _collect_rejections(summaries: Iterable[dict[str, Any] | None]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in summaries:
        if not s:
            continue
        for k, v in _nonzero_rejections(s.get("link", {})).items():
            out[k] = out.get(k, 0) + v
        for k, v in s.get("assembler", {}).get("rejected", {}).items():
            if v:
                out[f"asm.{k}"] = out.get(f"asm.{k}", 0) + int(v)
    return out


def _check_processes(res: CaseResult, run: Run, *, swarm_ok: Sequence[bool], station_ok: Sequence[bool],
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


def _check_order(res: CaseResult, summary: dict[str, Any] | None, count: int) -> None:
    """Genuine rounds leave the station in increasing order (the tracker relies on it)."""
    numbers = [r["round"] for r in (summary or {}).get("rounds", []) if r["round"] < count]
    res.check(numbers == sorted(set(numbers)), "rounds reported in increasing order")


def _check_log_not_spammed(res: CaseResult) -> None:
    # One event line per round at most, a few more for start and stop: any per-packet
    # logging would show as hundreds of lines.
    res.check(res.log_lines <= 4 * max(res.rounds_sent, 1) + 20, f"log not spammed ({res.log_lines} lines)")


# --------------------------------------------------------------------------- cases


@dataclass(frozen=True)
class Case:
    """One case: a name, a description and how to run it."""

    name: str
    injected: str
    run: Callable[[Case, _Family, Path], CaseResult]
    changes: dict[str, Any] = field(default_factory=dict)
    proxy: ProxyFaults | None = None
    swarm_args: tuple[str, ...] = ()
    kind: str = ""  # the hostile input to send, or the bad file's variant
    targets: tuple[str, ...] = ()


def _scenario(case: Case, family: _Family) -> Any:
    return family.scenario.updated(case.changes) if case.changes else family.scenario


def _run_time_s(scenario: Any) -> float:
    return scenario.rounds.count * scenario.rounds.period_s


def _run_plain(case: Case, family: _Family, root: Path) -> CaseResult:
    """Station, optional proxy, swarm; optional hostile input once a few rounds are done."""
    t0 = time.monotonic()
    scenario = _scenario(case, family)
    res = CaseResult(case.name, case.injected)
    run = Run(root, case.name, scenario, silence_s=family.silence_s)
    rng = np.random.default_rng(zlib.crc32(case.name.encode()))
    try:
        st = run.station()
        port = st.port
        if case.proxy is not None:
            run.proxy = FaultProxy(st.port, case.proxy, rng=rng, capture=40).start()
            port = run.proxy.port
        swarm = run.swarm(port, *case.swarm_args)
        injected: dict[str, Any] = {}
        if case.kind:
            if not st.wait_round(family.hostile_after_round, 60 + _run_time_s(scenario)):
                res.notes = "station never reached the injection round; "
            injected = _inject(case.kind, run, st, family)
            res.notes += injected.get("note", "")
            res.expected = dict(injected.get("expect", {}))
            res.measured.update(injected.get("measured", {}))
        deadline = _run_time_s(scenario) + _CASE_SLACK_S
        swarm_ok, _ = run.wait_swarm(swarm, deadline)
        station_ok = st.wait(family.silence_s + 60)
    finally:
        run.kill_all()
    summary = st.summary()
    _check_processes(res, run, swarm_ok=[swarm_ok], station_ok=[station_ok])
    rounds = _rounds_by_number(summary)
    _score(res, family, rounds, genuine=range(scenario.rounds.count), heard=_rounds_heard(st.tlog, run.key))
    res.rejected = _collect_rejections([summary])
    if run.proxy is not None:
        c = run.proxy.counts
        res.notes += f"proxy: {c['received']} datagrams in, {c['dropped']} dropped"
        res.notes += f", {c['reordered']} reordered, {c['duplicated']} duplicated"
    _check_log_not_spammed(res)
    _check_order(res, summary, scenario.rounds.count)
    res.check(summary is not None, "station wrote its summary")
    _case_targets(case, res, rounds, summary, injected, run)
    res.seconds = time.monotonic() - t0
    return res


def _case_targets(
    case: Case, res: CaseResult, rounds: dict[int, dict[str, Any]], summary: dict[str, Any] | None,
    injected: dict[str, Any], run: Run,
) -> None:
    sent = max(res.rounds_sent, 1)
    for target in case.targets:
        if target == "all-rounds":
            res.check(not res.lost, "every round heard is reported")
        elif target == "map-95":
            res.check(res.rounds_ok >= 0.95 * sent, f"map in >= 95 % of rounds ({res.rounds_ok}/{sent})")
        elif target == "rmse-2x":
            res.check(res.rmse_ratio <= 2.0, f"RMSE <= 2x clean ({res.rmse_ratio:.2f})")
        elif target == "identical":
            res.check(_same_as_clean(rounds, run), "genuine rounds identical to the clean run")
        elif target == "counts":
            for kind, want in injected.get("expect", {}).items():
                got = res.rejected.get(kind, 0)
                res.check(got == want, f"{kind}: {got} counted, {want} injected")
            for kind, lo in injected.get("expect_min", {}).items():
                got = res.rejected.get(kind, 0)
                res.check(got >= lo, f"{kind}: {got} counted, >= {lo} expected")
        elif target == "flood":
            res.check(injected.get("rss_growth_mb", math.inf) <= FLOOD_RSS_LIMIT_MB,
                      f"RSS growth <= {FLOOD_RSS_LIMIT_MB:g} MB")
            after = _first_round_after(run.stations[0].tlog, run.key, injected.get("flood_end_unix_s", math.inf))
            res.check(after is not None and after in rounds and _has_map(rounds[after]),
                      f"the first round after the flood (round {after}) is localized")
        elif target == "silent-ok":
            res.check(res.rounds_ok == res.rounds_out == res.rounds_sent, "every round localized")


def _same_as_clean(rounds: dict[int, dict[str, Any]], run: Run) -> bool:
    """Maps and tracks of every genuine round equal the clean run's (the fault changed nothing)."""
    clean_path = run.dir.parent / "clean" / "station0.json"
    if not clean_path.is_file():
        return False
    clean = _rounds_by_number(json.loads(clean_path.read_text()))
    for r in range(run.scenario.rounds.count):
        c, got = clean.get(r), rounds.get(r)
        if c is None or got is None or got["status"] != c["status"]:
            return False
        for key in ("positions", "tracks"):
            if (c.get(key) is None) != (got.get(key) is None):
                return False
            if c.get(key) is not None and not np.allclose(
                np.asarray(got[key], float), np.asarray(c[key], float), atol=1e-9, equal_nan=True
            ):
                return False
    return True


def _send_all(datagrams: Iterable[bytes], port: int) -> int:
    n = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datagrams:
            s.sendto(d, ("127.0.0.1", port))
            n += 1
    return n


def _inject(kind: str, run: Run, st: Station, family: _Family) -> dict[str, Any]:
    """Send one kind of hostile input to the station; return what to expect of it."""
    rng = np.random.default_rng(7)
    h = Hostile(run.key, run.scenario.size, rng=rng)
    current = max(st.rounds_printed(), default=0)
    bogus = current + 200  # a round number the swarm never reaches in this run
    n = 200
    # The assembler's share: ids >= max_uavs (3 in bad_ids, the 65535-UAV round end
    # in absurd), round numbers beyond the jump limit (2) or already done (1).
    asm = {
        "ids": {"asm.uav_id_out_of_range": 3},
        "absurd": {"asm.uav_id_out_of_range": 1},
        "rounds": {"asm.round_too_far_ahead": 2, "asm.round_already_done": 1},
    }
    signed = {
        "ids": lambda: [d for _, d in h.bad_ids(bogus)],
        "absurd": lambda: [d for _, d in h.absurd(bogus + 1)],
        "rounds": lambda: [d for _, d in h.odd_rounds(current)],
    }
    unsigned = {
        "random": lambda: h.random(n),
        "truncated": lambda: h.truncated(n, bogus),
        "bitflip": lambda: h.bitflipped(n, bogus),
        "unsigned": lambda: h.unsigned(n, bogus),
        "forged": lambda: h.forged(n, bogus),
    }
    if kind in (*signed, *unsigned, "mix"):
        kinds = [*unsigned, *signed] if kind == "mix" else [kind]
        datagrams = [d for k in kinds for d in (signed.get(k) or unsigned[k])()]
        # A fresh decoder with the key counts them as the station must (the hostile
        # stream's system id is the campaign's own, so the station has no history of it).
        expect = expected_link_counts(datagrams, run.key)
        _send_all(datagrams, st.port)
        expect_min: dict[str, int] = {}
        for k in kinds:
            for name, v in asm.get(k, {}).items():
                expect_min[name] = expect_min.get(name, 0) + v
        return {"expect": expect, "expect_min": expect_min}
    if kind == "absurd-range":
        # Legal on the wire (<= 1000 km) but absurd: one link of a genuine round to come.
        frame = h.signed.frame(codec.ID_RANGE_REPORT, h.report(current + 2, 0, [1], [10**9]))
        _send_all([frame], st.port)
        return {"expect": {}, "note": f"one 1e6-m link in round {current + 2}; "}
    if kind == "replayed":
        assert run.proxy is not None
        captured = list(run.proxy.captured)
        from mavlink_bridge.framing import PacketDecoder

        packets = len(PacketDecoder(key=run.key).feed_many(captured))
        _send_all(captured, st.port)
        return {"expect": {"replayed": packets, "datagrams_rejected": len(captured)}}
    if kind == "flood":
        return _flood(h, st)
    raise ConfigError(f"chaos: unknown hostile kind {kind!r}")


def _flood(h: Hostile, st: Station) -> dict[str, Any]:
    """100 000 garbage datagrams as fast as one socket sends them; RSS sampled meanwhile."""
    pid = st.proc.pid
    before = _rss_kb(pid) or 0
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            rss = _rss_kb(pid)
            if rss:
                peak[0] = max(peak[0], rss)
            time.sleep(0.02)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    drops0 = _udp_drops(st.port) or 0
    pool = [*h.random(900), *h.truncated(50, 10**5), *h.bitflipped(50, 10**5)]
    t0 = time.monotonic()
    sent = _send_all((pool[i % len(pool)] for i in range(FLOOD_DATAGRAMS)), st.port)
    send_s = time.monotonic() - t0
    flood_end = time.time()
    drops = (_udp_drops(st.port) or 0) - drops0
    last = max(st.rounds_printed(), default=-1)
    st.wait_round(last + 3, 30)  # processing resumes: rounds after the flood
    done.set()
    sampler.join()
    drops = max(drops, (_udp_drops(st.port) or 0) - drops0)
    growth_mb = (peak[0] - before) / 1024
    return {
        "rss_growth_mb": growth_mb,
        "flood_end_unix_s": flood_end,
        "measured": {"rss_before_mb": before / 1024, "rss_peak_mb": peak[0] / 1024, "rss_growth_mb": growth_mb,
                     "flood_sent": sent, "kernel_drops": drops, "send_s": send_s},
        "note": f"flood {sent} datagrams in {send_s:.1f} s; kernel dropped {drops}; "
                f"RSS {before / 1024:.0f} MB → peak {peak[0] / 1024:.0f} MB (+{growth_mb:.1f} MB)",
        # Every flood datagram the kernel delivered was rejected and counted once; the
        # kernel's drops (genuine ones included) bound how many did not arrive.
        "expect_min": {"datagrams_rejected": max(0, sent - drops)},
    }


def _run_relay_restart(case: Case, family: _Family, root: Path) -> CaseResult:
    """The relay dies half-way through a round; a new relay resumes at the next round."""
    t0 = time.monotonic()
    scenario = _scenario(case, family)
    res = CaseResult(case.name, case.injected)
    # The station must outlast the gap while the new relay starts.
    run = Run(root, case.name, scenario, silence_s=30.0)
    die = family.hostile_after_round + 1
    try:
        st = run.station()
        first = run.swarm(st.port, "--die-mid-round", str(die))
        ok0, _ = run.wait_swarm(first, _run_time_s(scenario) + _CASE_SLACK_S)
        second = run.swarm(st.port, "--start-round", str(die + 1))
        ok1, _ = run.wait_swarm(second, _run_time_s(scenario) + _CASE_SLACK_S)
        station_ok = st.wait(60)
    finally:
        run.kill_all()
    _check_processes(res, run, swarm_ok=[ok0, ok1], station_ok=[station_ok],
                     expect_swarm_rc=[-signal.SIGKILL, 0])
    summary = st.summary()
    rounds = _rounds_by_number(summary)
    _score(res, family, rounds, genuine=range(scenario.rounds.count))
    res.rejected = _collect_rejections([summary])
    half = rounds.get(die, {})
    res.notes = (
        f"round {die}: {half.get('links_received', 0)}/{half.get('links_expected') or '?'} links, "
        f"{half.get('status', 'missing')}"
    )
    res.check(res.rounds_out == res.rounds_sent, "every round reported (the cut one incomplete)")
    _check_order(res, summary, scenario.rounds.count)
    after = [_has_map(rounds[r]) for r in range(die + 1, scenario.rounds.count) if r in rounds]
    res.check(bool(after) and all(after), "every round after the restart localized")
    _check_log_not_spammed(res)
    res.seconds = time.monotonic() - t0
    return res


def _replayed_rounds(tlog: Path, run: Run, tag: str) -> dict[int, dict[str, Any]]:
    out = run.dir / f"{tag}-replay.json"
    subprocess.run(
        [sys.executable, "-m", "mavlink_bridge.cli", "replay", str(tlog), "--key-file", str(run.key_path),
         "--scenario", str(run.scenario_path), "--summary", str(out)],
        capture_output=True, text=True, timeout=300,
    )
    return _rounds_by_number(json.loads(out.read_text())) if out.is_file() else {}


def _run_station_restart(case: Case, family: _Family, root: Path) -> CaseResult:
    """The station is killed (SIGKILL) mid-run and restarted on the same port.

    The swarm runs until the new station has reported a few rounds (however long it
    took to start), then is stopped with SIGTERM.
    """
    t0 = time.monotonic()
    scenario = _scenario(case, family).updated({"rounds.count": 10_000})
    res = CaseResult(case.name, case.injected)
    run = Run(root, case.name, scenario, silence_s=family.silence_s)
    kill_after = family.hostile_after_round
    try:
        st0 = run.station()
        swarm = run.swarm(st0.port, peer_timeout_s=60.0)
        st0.wait_round(kill_after, 120)
        st0.proc.send_signal(signal.SIGKILL)
        ok0 = st0.wait(10)
        printed0 = st0.rounds_printed()
        st1 = run.station(port=st0.port)
        deadline = time.monotonic() + 120
        while len(st1.rounds_printed()) < 6 and time.monotonic() < deadline and st1.proc.poll() is None:
            time.sleep(0.05)
        swarm.send_signal(signal.SIGTERM)
        swarm_ok, _ = run.wait_swarm(swarm, 60)
        ok1 = st1.wait(family.silence_s + 60)
    finally:
        run.kill_all()
    _check_processes(res, run, swarm_ok=[swarm_ok], station_ok=[ok0, ok1],
                     expect_station_rc=[-signal.SIGKILL, 0])
    summary = st1.summary()
    rounds1 = _rounds_by_number(summary)
    # What the killed station received is in its .tlog: every round it printed must
    # replay from there (and those it was still assembling when killed are there too).
    replay0 = _replayed_rounds(st0.tlog, run, st0.tag)
    missing0 = [r for r in printed0 if r not in replay0]
    heard = _rounds_heard(st0.tlog, run.key) | _rounds_heard(st1.tlog, run.key)
    last = max(heard, default=-1)
    gap = [r for r in range(last + 1) if r not in heard]
    rounds = {**replay0, **rounds1}
    _score(res, family, rounds, genuine=sorted(heard), heard=heard)
    res.rejected = _collect_rejections([summary])
    first1 = min(rounds1, default=None)
    res.notes = (
        f"killed after round {max(printed0, default=-1)}; restarted station's first round {first1}; "
        f"{len(gap)} round(s) sent while no station listened"
    )
    if missing0:
        res.lost = f"killed station's .tlog misses rounds {missing0}"
    res.check(not missing0, "the killed station's .tlog reproduces every round it printed")
    res.check(not res.lost, "every round heard by a station reported")
    _check_order(res, summary, scenario.rounds.count)
    later = [_has_map(rounds1[r]) for r in rounds1 if first1 is not None and r > first1]
    res.check(len(later) >= 4 and all(later), "the restarted station localizes every later round")
    _check_log_not_spammed(res)
    res.seconds = time.monotonic() - t0
    return res


# --------------------------------------------------------------------------- bad files


def _cli_once(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mavlink_bridge.cli", *args], capture_output=True, text=True, timeout=timeout_s,
    )


def _expect_one_line_error(res: CaseResult, proc: subprocess.CompletedProcess[str], what: str, needle: str) -> None:
    err = proc.stderr.strip().splitlines()
    if "Traceback" in proc.stderr:
        res.crashed = (res.crashed + "; " if res.crashed else "") + f"{what}: traceback"
    res.check(proc.returncode == 1, f"{what}: exit 1 (got {proc.returncode})")
    res.check(len(err) == 1 and needle in err[0], f"{what}: one error line naming {needle!r}")
    res.log_lines += len(err)


def _run_bad_scenario(case: Case, family: _Family, root: Path) -> CaseResult:
    """A malformed / truncated scenario file through run, ground-station and swarm."""
    t0 = time.monotonic()
    res = CaseResult(case.name, case.injected)
    d = root / case.name
    d.mkdir(parents=True, exist_ok=True)
    bad = d / "bad.toml"
    if case.kind == "truncated":
        src = Path(__file__).resolve().parents[1] / "scenarios" / "default.toml"
        text = src.read_text()
        cut = text.index("box_m = [") + len("box_m = [1000.0")
        bad.write_text(text[:cut])
    else:
        bad.write_text('name = "bad"\n[swarm\nsize = 12\n[motion]\nspeed_mps = "fast"\n')
    for what, args in (
        ("run", ("run", str(bad))),
        ("ground-station", ("ground-station", "--scenario", str(bad), "--listen", "udpin:127.0.0.1:0")),
        ("swarm", ("swarm", str(bad))),
    ):
        _expect_one_line_error(res, _cli_once(*args), what, "bad.toml")
    res.seconds = time.monotonic() - t0
    return res


def _run_unwritable_rrd(case: Case, family: _Family, root: Path) -> CaseResult:
    t0 = time.monotonic()
    res = CaseResult(case.name, case.injected)
    bad_rrd = "/proc/swarmloc-chaos/x.rrd"  # not creatable, even for root
    clean = root / "clean"
    for what, args in (
        ("run", ("run", str(clean / "scenario.toml"), "--rrd", bad_rrd)),
        ("ground-station", ("ground-station", "--scenario", str(clean / "scenario.toml"), "--rrd", bad_rrd,
                            "--listen", "udpin:127.0.0.1:0")),
        ("replay", ("replay", str(clean / "station0.tlog"), "--key-file", str(clean / "run.key"),
                    "--scenario", str(clean / "scenario.toml"), "--rrd", bad_rrd)),
    ):
        _expect_one_line_error(res, _cli_once(*args), what, "--rrd")
    res.check(not (Path("swarmloc-out") / "x.rrd").exists(), "no stray output")
    res.seconds = time.monotonic() - t0
    return res


def _run_truncated_tlog(case: Case, family: _Family, root: Path) -> CaseResult:
    """Replay the clean run's .tlog cut in the middle of a record."""
    from mavlink_bridge.tlog import iter_tlog
    from mavlink_bridge.wire import parse_header

    t0 = time.monotonic()
    res = CaseResult(case.name, case.injected)
    clean = root / "clean"
    data = (clean / "station0.tlog").read_bytes()
    cut = int(0.6 * len(data))
    d = root / case.name
    d.mkdir(parents=True, exist_ok=True)
    path = d / "cut.tlog"
    path.write_bytes(data[:cut] + b"\x00\x05\x9f")  # and 3 bytes of a record that never ended
    # Rounds whose SWARM_ROUND_END lies wholly before the cut must replay exactly.
    whole: list[int] = []
    offset = 0
    for _, packet in iter_tlog(clean / "station0.tlog"):
        offset += 8 + len(packet)
        if offset > cut:
            break
        header = parse_header(packet)
        if header is not None and header.msgid == codec.ID_ROUND_END:
            end = codec.decode_payloads(codec.ID_ROUND_END, [header.payload(packet)])[0]
            if isinstance(end, codec.RoundEnd):
                whole.append(end.round)
    summary = d / "replay.json"
    proc = _cli_once("replay", str(path), "--key-file", str(clean / "run.key"), "--scenario",
                     str(clean / "scenario.toml"), "--summary", str(summary))
    if "Traceback" in proc.stderr:
        res.crashed = "replay: traceback"
    res.check(proc.returncode == 0, f"replay of a truncated .tlog exits 0 (got {proc.returncode})")
    rounds = _rounds_by_number(json.loads(summary.read_text())) if summary.is_file() else {}
    clean_rounds = _rounds_by_number(json.loads((clean / "station0.json").read_text()))
    res.rounds_sent = len(whole)
    res.rounds_out = sum(r in rounds for r in whole)
    res.rounds_ok = sum(_has_map(rounds[r]) for r in whole if r in rounds)
    same = all(
        r in rounds and np.allclose(np.asarray(rounds[r]["positions"], float),
                                    np.asarray(clean_rounds[r]["positions"], float), atol=1e-9)
        for r in whole if clean_rounds.get(r, {}).get("positions") is not None
    )
    res.check(same, "every round wholly before the cut replays exactly")
    missing = [r for r in whole if r not in rounds]
    if missing:
        res.lost = f"rounds {missing} not replayed"
    told = "truncated" in (proc.stdout + proc.stderr).lower() or "damaged" in (proc.stdout + proc.stderr).lower()
    res.check(told, "the damage is reported")
    res.log_lines = len(proc.stderr.splitlines())
    res.notes = f"cut at {cut} of {len(data)} bytes; {len(whole)} whole rounds before the cut"
    res.seconds = time.monotonic() - t0
    return res


# --------------------------------------------------------------------------- the campaign


def _family(quick: bool) -> _Family:
    from scenarios.model import load_scenario

    if quick:
        base = load_scenario("tiny").updated({"rounds.count": 8, "rounds.period_s": 0.25})
        return _Family(base, silence_s=3.0, hostile_after_round=2)
    return _Family(load_scenario("default"), silence_s=4.0, hostile_after_round=3)


def _cases(quick: bool, family: _Family) -> list[Case]:
    L = family.scenario.size
    n = family.scenario.rounds.count
    short = {} if quick else {"rounds.count": 10}
    loss = ("all-rounds", "map-95", "rmse-2x")
    hostile = ("all-rounds", "identical", "counts")

    def udp(p: float, burst: float = 1.0, targets: tuple[str, ...] = loss) -> Case:
        faults = ProxyFaults(loss=p, burst_length=burst)
        kind = "random" if burst == 1.0 else "burst"
        return Case(f"udp-{kind}-{round(100 * p)}", faults.describe(), _run_plain, proxy=faults, targets=targets)

    def hostile_case(kind: str, what: str, targets: tuple[str, ...] = hostile, **kw: Any) -> Case:
        return Case(f"hostile-{kind}", what, _run_plain, changes=short, kind=kind, targets=targets, **kw)

    silent = Case(
        "uav-silent", f"UAV 3 silent from round 2 on; UAV {L - 5} silent in rounds 2-4, then back",
        _run_plain, swarm_args=("--silent-uav", f"3:2:{n}", "--silent-uav", f"{L - 5}:2:4"),
        targets=("all-rounds", "silent-ok", "rmse-2x"),
    )
    nlos = [
        Case(f"nlos-{p}-{loss_name}", f"{p} % NLoS links, +20…200 m, refine loss {loss_name}", _run_plain,
             changes={"ranging.nlos_fraction": p / 100, "localization.loss": loss_name},
             targets=("all-rounds", "rmse-2x") if (p == 5 and loss_name == "huber") else ("all-rounds",))
        for p in (5, 15) for loss_name in (("huber",) if quick else ("linear", "huber"))
    ]
    restart = [
        Case("relay-restart", "relay killed mid-round, new relay resumes at the next round", _run_relay_restart),
        Case("station-restart", "station SIGKILLed mid-run, restarted on the same port", _run_station_restart),
    ]
    files = [
        Case("bad-toml", "malformed scenario TOML (run, ground-station, swarm)", _run_bad_scenario),
        Case("truncated-toml", "scenario TOML cut mid-value", _run_bad_scenario, kind="truncated"),
        Case("truncated-tlog", ".tlog cut at 60 % mid-record, replayed", _run_truncated_tlog),
        Case("unwritable-rrd", "--rrd under /proc (run, ground-station, replay)", _run_unwritable_rrd),
    ]
    flood = hostile_case(
        "flood", f"{FLOOD_DATAGRAMS} garbage datagrams on loopback, as fast as possible",
        targets=("all-rounds", "flood", "counts"),
    )
    if quick:
        # 12 UAVs fill 3 datagrams a round: one lost datagram is a third of the round,
        # so the loss and NLoS targets (stated for default.toml) are the full campaign's;
        # here the invariants are checked and the numbers reported.
        nlos[0] = Case(nlos[0].name, nlos[0].injected, _run_plain, changes=nlos[0].changes,
                       targets=("all-rounds",))
        return [
            Case("clean", "nothing", _run_plain, targets=("all-rounds",)),
            udp(LOSS_TARGET, targets=("all-rounds",)),
            Case("udp-burst-reorder-dup", "30 % loss in bursts of ~4, 10 % reordered, 10 % duplicated",
                 _run_plain, proxy=ProxyFaults(loss=0.3, burst_length=4.0, reorder=0.1, duplicate=0.1),
                 targets=("all-rounds",)),
            silent,
            nlos[0],
            hostile_case("mix", "random, truncated, bit-flipped, unsigned, forged; signed bad ids, "
                         "absurd values, odd round numbers"),
            flood,
            *restart,
            *files,
        ]
    hostile_cases = [
        hostile_case("random", "200 random datagrams (1…1472 bytes)"),
        hostile_case("truncated", "200 signed frames cut short"),
        hostile_case("bitflip", "200 signed frames with 1-3 bits flipped"),
        hostile_case("unsigned", "200 valid but unsigned frames"),
        hostile_case("forged", "200 frames signed with a wrong key"),
        hostile_case("replayed", "40 captured genuine datagrams sent again", proxy=ProxyFaults()),
        hostile_case("ids", "signed: rx/tx >= L, rx = L, rx = tx, tx = 65535, repeated tx, truth id >= L"),
        hostile_case("absurd", "signed: range 4.3e6 m, count 0/200, truth NaN/1e9 m, "
                     "round end 65535 UAVs/1e13 s, poll NaN"),
        hostile_case("rounds", "signed: round 0, +500, +1e6, 2^32-1"),
        hostile_case("absurd-range", "signed: one extra link of 1e6 m (legal) in a genuine round",
                     targets=("all-rounds",)),
    ]
    return [
        Case("clean", "nothing", _run_plain, targets=("all-rounds",)),
        udp(0.0, targets=("all-rounds", "identical")),
        udp(0.10), udp(LOSS_TARGET), udp(0.50, targets=("all-rounds",)),
        udp(0.10, 4.0, ("all-rounds",)), udp(0.30, 4.0, ("all-rounds",)), udp(0.50, 4.0, ("all-rounds",)),
        Case("udp-reorder-20", "20 % reordered (by 3)", _run_plain, proxy=ProxyFaults(reorder=0.2),
             targets=("all-rounds", "map-95", "rmse-2x")),
        Case("udp-duplicate-20", "20 % duplicated", _run_plain, proxy=ProxyFaults(duplicate=0.2),
             targets=("all-rounds", "identical")),
        Case("packet-loss-30", "scenario [network] packet_loss 0.3 (per MAVLink packet)", _run_plain,
             changes={"network.packet_loss": 0.3}, targets=loss),
        silent,
        *nlos,
        *restart,
        *hostile_cases,
        flood,
        *files,
    ]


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
    family = _family(quick)
    cases = _cases(quick, family)
    names = [c.name for c in cases]
    for name in only or ():
        if name not in names:
            raise ConfigError(f"chaos: --case must be one of {', '.join(names)}; got {name!r}")
    todo = [c for c in cases if not only or c.name in only or c.name == "clean"]
    clean = todo.pop(0)
    first = clean.run(clean, family, root)
    clean_json = root / "clean" / "station0.json"
    family.clean.update(_rounds_by_number(json.loads(clean_json.read_text())) if clean_json.is_file() else {})
    _score(first, family, family.clean, genuine=range(family.scenario.rounds.count))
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


def _fmt(x: float, digits: int = 2) -> str:
    return "—" if not math.isfinite(x) else f"{x:.{digits}f}"


def _fmt_rejected(rej: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(rej.items(), key=lambda kv: -kv[1])) or "0"


def print_table(results: Sequence[CaseResult], *, out: TextIO, title: str = "swarmloc chaos") -> None:
    """The campaign table (rich)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_lines=True)
    for col, kw in (
        ("case", {}), ("injected", {"max_width": 34}), ("rounds ok/out/sent", {"justify": "right"}),
        ("RMSE m", {"justify": "right"}), ("×clean", {"justify": "right"}), ("tracked ×clean", {"justify": "right"}),
        ("close wait ms", {"justify": "right"}),
        ("rejected (by kind)", {"max_width": 40}), ("crashed?", {"max_width": 24}), ("lost?", {"max_width": 24}),
        ("log lines", {"justify": "right"}), ("verdict", {"max_width": 36}),
    ):
        table.add_column(col, **kw)
    for r in results:
        table.add_row(
            r.name, r.injected, f"{r.rounds_ok}/{r.rounds_out}/{r.rounds_sent}", _fmt(r.rmse_m, 3),
            _fmt(r.rmse_ratio), _fmt(r.tracked_ratio), _fmt(1e3 * r.measured.get("assembly_wait_median_s", math.nan), 0),
            _fmt_rejected(r.rejected), r.crashed or "no",
            r.lost or "no", str(r.log_lines), "PASS" if r.passed else "FAIL: " + "; ".join(r.failed),
        )
    console = Console(file=out, width=220)
    console.print(table)
    for r in results:
        if r.notes:
            console.print(f"[bold]{r.name}[/bold]: {r.notes}", highlight=False)


def write_results(results: Sequence[CaseResult], out_dir: Path) -> tuple[Path, Path]:
    """``chaos.json`` (everything) and ``chaos.csv`` (one row per case)."""
    rows = [asdict(r) | {"passed": r.passed} for r in results]
    jpath, cpath = out_dir / "chaos.json", out_dir / "chaos.csv"
    jpath.write_text(json.dumps(rows, indent=1))
    with open(cpath, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["case", "injected", "rounds_ok", "rounds_out", "rounds_sent", "rmse_m", "rmse_ratio",
                    "tracked_ratio", "assembly_wait_median_s", "rejected", "crashed", "lost", "log_lines",
                    "passed", "failed", "seconds"])
        for r in results:
            w.writerow([r.name, r.injected, r.rounds_ok, r.rounds_out, r.rounds_sent, r.rmse_m, r.rmse_ratio,
                        r.tracked_ratio, r.measured.get("assembly_wait_median_s", math.nan),
                        _fmt_rejected(r.rejected), r.crashed, r.lost, r.log_lines, r.passed,
                        "; ".join(r.failed), round(r.seconds, 1)])
    return jpath, cpath


def main(args: argparse.Namespace) -> int:
    """``swarmloc chaos [--quick]``: exit 0 when every case passes its checks, else 1."""
    out_dir = Path(getattr(args, "out", None) or "swarmloc-out/chaos")
    t0 = time.monotonic()
    print(f"swarmloc chaos: {'quick' if args.quick else 'full'} campaign, working in {out_dir}", flush=True)

    def progress(r: CaseResult) -> None:
        verdict = "PASS" if r.passed else "FAIL (" + "; ".join(r.failed) + ")"
        print(f"  {r.name:<24} {r.seconds:6.1f} s  {verdict}", flush=True)

    jobs = getattr(args, "jobs", None) or 1
    if jobs < 1:
        raise ConfigError(f"chaos: --jobs must be an int >= 1; got {jobs}")
    results = run_campaign(
        quick=args.quick, out_dir=out_dir, only=getattr(args, "case", None), jobs=jobs, on_result=progress
    )
    print_table(results, out=sys.stdout)
    jpath, cpath = write_results(results, out_dir)
    failed = [r.name for r in results if not r.passed]
    print(f"results: {jpath}, {cpath}; wall time {time.monotonic() - t0:.0f} s", flush=True)
    if failed:
        print(f"{len(failed)} case(s) failed their checks: {', '.join(failed)}", flush=True)
        return 1
    print(f"all {len(results)} cases passed their checks", flush=True)
    return 0
