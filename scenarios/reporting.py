"""Which measured links the relay reports each round: the ``[reporting]`` policies.

The relay measures every link in radio range (:class:`scenarios.air.RoundMeasurement`,
``(L, L)`` matrices indexed ``[rx, tx]``) but the data link to the station has a rate, so a
1000-UAV round cannot report them all (999 000 links, 11.5 MB in full reports). Policies:

``all``
    Every measured link (the default; the round is sent exactly as before).
``nearest``
    Each receiver reports its ``k`` best links: smallest measured range (``by = "range"``)
    or highest SNR (``by = "snr"``). Both directions of a pair may be reported.
``budget``
    At most ``budget_bytes`` of report packets per round (framing and signature
    included), chosen to keep the reported graph rigid. Pairs (one direction is enough to
    range; the station averages two) are taken in tiers, each tier best first:

    0. a spanning tree of the measured graph (:func:`scipy.sparse.csgraph.minimum_spanning_tree`
       on the range, or on the SNR's deficit): it bridges clusters, so the reported graph is
       connected if the measured one is (first: a tight budget still connects the swarm);
    1. each UAV's 4 best pairs, so that every UAV has at least 4 distinct neighbours (a
       generic 3-D graph needs 4 to be rigid);
    2. the rest of each UAV's ``k`` best pairs;
    3. every other measured pair;
    4. the second direction of the pairs taken.

    With the nodes' own clocks (``[clocks]`` not ideal) and pseudo-ranges as measured
    (round 0: the relay holds no clock estimate yet), a pair measured both ways is taken
    with both directions or not at all: the clocks show only in the difference of a pair's
    two directions, and the station must solve them from that round alone. Once the relay
    codes residuals of the station's estimate (``SWARM_RANGE_COMPACT_CLOCKED``,
    :data:`CLOCKED_FORMAT`), every pair is taken one way as with ideal clocks, and a link's
    reverse rides in it at no cost (a *pair link*, ``swarmapp.swarm.node``).

    A link is taken if its bytes still fit: one link costs ``per_link`` bytes in a
    receiver's open packet, a new packet's overhead when it opens one. A pair's direction
    is the one that costs less (an open packet), else the receiver with fewer links: never
    the better-looking of the two measurements, which would bias the reported ranges low
    (the shorter of two noisy ranges is short by σ/√π on average).

The reported graph is checked every round: if its minimum degree is below 4 (and the
measured graph's is not) or it has more components than the measured graph, one warning
with the numbers is logged (once per :class:`LinkReporter`); the round is still reported.

Packet sizes (:data:`REPORT_FORMATS`) restate the wire layout of ``SWARM_RANGE_REPORT``
and ``SWARM_RANGE_COMPACT`` (``mavlink_bridge/dialect/swarm_ranging.xml``; scenarios sit
below mavlink_bridge); ``tests/scenarios/test_reporting.py`` checks them against the
encoder's real packets. With the nodes' own clocks (``[clocks]``, issue 15) a one-way
pseudo-range may be negative or long: the encoder then sorts a receiver's links and
splits them by span (compact: ``SWARM_RANGE_COMPACT_BASED``, 48 links and a 13-byte
header, for a message that needs a base), and a full report whose ranges are not all
>= 0 carries its ``range_base`` extension (its whole 253-byte payload). :func:`report_bytes` given
the ranges counts that packing (:func:`packets_of`); the budget policy counts it too,
and drops its last-taken links until the real packets fit.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

__all__ = [
    "BY",
    "CLOCKED_FORMAT",
    "FRAMING_BYTES",
    "MESSAGES",
    "MIN_RIGID_DEGREE",
    "POLICIES",
    "REPORT_FORMATS",
    "SIGNATURE_BYTES",
    "GraphStats",
    "LinkReporter",
    "ReportFormat",
    "graph_stats",
    "report_bytes",
    "select_budget",
    "select_nearest",
]

log = logging.getLogger(__name__)

POLICIES = ("all", "nearest", "budget")
BY = ("range", "snr")
MESSAGES = ("full", "compact")
#: Distinct neighbours a UAV needs in a generically rigid 3-D graph.
MIN_RIGID_DEGREE = 4
#: MAVLink 2 header (10) and CRC (2) of every packet; the signature adds 13.
FRAMING_BYTES = 12
SIGNATURE_BYTES = 13
# The sort key of a link of unknown SNR (by = "snr"): after any known SNR (keys -SNR), by range.
_UNKNOWN_SNR_KEY = 1e6


@dataclass(frozen=True)
class ReportFormat:
    """Bytes of one report message kind: payload ``fixed + per_link × n`` for n links.

    Attributes
    ----------
    links_per_packet : int
        The message's capacity.
    fixed_bytes : int
        Payload bytes up to the first link's last field (the header fields and, for
        ``SWARM_RANGE_REPORT``, the fixed-size arrays before its last one).
    per_link_bytes : int
        Payload bytes each further link adds (MAVLink 2 trims the unused tail).
    """

    links_per_packet: int
    fixed_bytes: int
    per_link_bytes: int
    span_m: float = np.inf
    step_m: float = 1e-3
    based_payload_bytes: int = 0
    based_fixed_bytes: int = 0
    based_links_per_packet: int = 0

    def packet_bytes(self, links: int, *, signed: bool, based: bool = False) -> int:
        """Bytes on the wire of one packet of ``links`` links (at most: a zero last byte is trimmed too);
        ``based``: its ``range_base`` is not 0 (a full report then sends its whole payload, a
        compact one is a ``SWARM_RANGE_COMPACT_BASED``)."""
        if based and self.based_payload_bytes:
            payload = self.based_payload_bytes
        elif based and self.based_fixed_bytes:
            payload = self.based_fixed_bytes + self.per_link_bytes * links
        else:
            payload = self.fixed_bytes + self.per_link_bytes * links
        return FRAMING_BYTES + (SIGNATURE_BYTES if signed else 0) + payload


#: ``SWARM_RANGE_REPORT``: u32 round, u32 range[24], u16 rx, chunk, tx[24], i16 doppler[24],
#: u8 count, i8 snr[24], then u8 quality[24] (the trimmed tail), then the extension i32
#: range_base (sent only when not 0: 253 bytes); ``SWARM_RANGE_COMPACT``: u32 round,
#: u16 rx, chunk, u8 count, then 5 bytes a link (3 cm steps over 0 .. 1966 m);
#: ``SWARM_RANGE_COMPACT_BASED``: the same with an i32 range_base after the round, 48 links.
REPORT_FORMATS = {
    "full": ReportFormat(links_per_packet=24, fixed_bytes=225, per_link_bytes=1, based_payload_bytes=253),
    "compact": ReportFormat(links_per_packet=49, fixed_bytes=9, per_link_bytes=5, span_m=65533.5 * 0.03,
                            step_m=0.03, based_fixed_bytes=13, based_links_per_packet=48),
}


#: ``SWARM_RANGE_COMPACT_CLOCKED``: ``SWARM_RANGE_COMPACT`` and a u8 clock_age and a u8 pairs before
#: the links (48 links from 0): a receiver's residuals after the clocks' predicted term, which
#: the relay keeps within the span; a pair link carries its reverse in its SNR byte, free
#: (docs/clocks.md).
CLOCKED_FORMAT = ReportFormat(links_per_packet=48, fixed_bytes=11, per_link_bytes=5, span_m=65533.5 * 0.03, step_m=0.03)


def _message_links(sorted_m: np.ndarray, fmt: ReportFormat) -> list[tuple[int, bool]]:
    """(links, based) of each message of one receiver's links sorted by range, packed as
    the encoder packs them (``mavlink_bridge.messages.pack_links``): full reports 24 at a
    time, compact ones as many as fit ``span_m`` above the floor (mm) of their first."""
    n, cap = sorted_m.shape[0], fmt.based_links_per_packet or fmt.links_per_packet
    out: list[tuple[int, bool]] = []
    lo = 0
    while lo < n:
        first = float(sorted_m[lo])
        if not np.isfinite(fmt.span_m) or not np.isfinite(first):
            hi = min(lo + cap, n)
        else:
            limit = np.floor(first * 1e3) / 1e3 + fmt.span_m
            hi = max(lo + 1, lo + int(np.searchsorted(sorted_m[lo : lo + cap], limit, side="left")))
        seg = sorted_m[lo:hi]
        fin = seg[np.isfinite(seg)]
        based = bool(fin.size and (fin.min() < 0.0 or fin.max() >= fmt.span_m))
        out.append((hi - lo, based))
        lo = hi
    return out


def packets_of(mask: np.ndarray, ranges: np.ndarray, fmt: ReportFormat) -> list[list[tuple[int, bool]]]:
    """Per receiver, (links, based) of each report message that sends ``mask``'s links of
    ``ranges`` ((L, L), ``[rx, tx]``), as the encoder splits them: in transmitter order and
    ``links_per_packet`` at a time when the receiver's ranges all lie in ``[0, span_m)``,
    else sorted and packed by span (:func:`_message_links`)."""
    out: list[list[tuple[int, bool]]] = []
    cap = fmt.links_per_packet
    for row, sent in zip(ranges, mask, strict=True):
        r = row[sent & np.isfinite(row)]
        if r.size == 0:
            out.append([])
        elif r.min() >= 0.0 and r.max() < fmt.span_m:
            out.append([(min(cap, r.size - lo), False) for lo in range(0, r.size, cap)])
        else:
            out.append(_message_links(np.sort(r), fmt))
    return out


def report_bytes(mask: np.ndarray, fmt: ReportFormat, *, signed: bool, ranges: np.ndarray | None = None) -> int:
    """Bytes of report packets that send the links ``mask`` ((L, L) bool, ``[rx, tx]``).

    Without ``ranges``, as if every range lay in ``[0, span_m)`` (ideal clocks); with
    them, the encoder's real packing of (pseudo-)ranges (:func:`packets_of`).
    """
    if ranges is not None:
        return sum(
            fmt.packet_bytes(n, signed=signed, based=based)
            for msgs in packets_of(mask, ranges, fmt) for n, based in msgs
        )
    n = np.count_nonzero(mask, axis=1)
    cap = fmt.links_per_packet
    packets = -(-n // cap)
    overhead = FRAMING_BYTES + (SIGNATURE_BYTES if signed else 0) + fmt.fixed_bytes
    return int(packets.sum() * overhead + n.sum() * fmt.per_link_bytes)


@dataclass(frozen=True)
class GraphStats:
    """The undirected graph of reported pairs (a pair counts once, whichever direction).

    Attributes
    ----------
    pairs : int
        Distinct pairs reported.
    links : int
        Directed links reported.
    min_degree : int
        Fewest distinct neighbours of any node.
    mean_degree : float
        Mean distinct neighbours per node.
    components : int
        Connected components (isolated nodes count).
    """

    pairs: int
    links: int
    min_degree: int
    mean_degree: float
    components: int


def graph_stats(mask: np.ndarray) -> GraphStats:
    """:class:`GraphStats` of the links ``mask`` ((L, L) bool, ``[rx, tx]``)."""
    pair = mask | mask.T
    np.fill_diagonal(pair, False)
    deg = pair.sum(axis=1)
    n_comp, _ = connected_components(coo_matrix(pair), directed=False)
    return GraphStats(
        pairs=int(np.count_nonzero(np.triu(pair))), links=int(np.count_nonzero(mask)),
        min_degree=int(deg.min()) if deg.size else 0, mean_degree=float(deg.mean()) if deg.size else 0.0,
        components=int(n_comp),
    )


def _keys(ranges: np.ndarray, snr_db: np.ndarray, by: str) -> tuple[np.ndarray, np.ndarray]:
    """The measured links (L, L) bool, and each link's sort key (smaller = better, inf = none)."""
    avail = np.isfinite(ranges)
    np.fill_diagonal(avail, False)
    if by == "range":
        key = np.where(avail, ranges, np.inf)
    else:  # highest SNR first; links of unknown SNR after every known one, shortest first
        key = np.where(np.isnan(snr_db), _UNKNOWN_SNR_KEY + np.where(avail, ranges, 0.0), -snr_db)
        key = np.where(avail, key, np.inf)
    return avail, key


def _best_k(key: np.ndarray, k: int) -> np.ndarray:
    """(L, L) bool: each row's ``k`` smallest finite keys (exact ties at the k-th: either)."""
    L = key.shape[0]
    out = np.zeros(key.shape, dtype=bool)
    if k >= L - 1:
        return np.isfinite(key)
    order = np.argpartition(key, k - 1, axis=1)[:, :k]
    rows = np.repeat(np.arange(L), k)
    cols = order.ravel()
    keep = np.isfinite(key[rows, cols])
    out[rows[keep], cols[keep]] = True
    return out


def select_nearest(ranges: np.ndarray, snr_db: np.ndarray, *, k: int, by: str = "range") -> np.ndarray:
    """Each receiver's ``k`` best links.

    Parameters
    ----------
    ranges, snr_db : ndarray, shape (L, L)
        The round's measured ranges [m] (``inf`` = not measured) and SNR [dB] (NaN = unknown).
    k : int
        Links per receiver, >= 1 (fewer if it measured fewer).
    by : {"range", "snr"}
        Smallest range or highest SNR first.

    Returns
    -------
    ndarray of bool, shape (L, L)
        The links to report, ``[rx, tx]``.
    """
    _, key = _keys(ranges, snr_db, by)
    return _best_k(key, k)


def _pair_order(avail: np.ndarray, key: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i < j) of the measured graph in budget order (module docstring, tiers 0-3)."""
    pair_avail = avail | avail.T
    # A pair's key is the mean of its measured directions: the better of two noisy ranges
    # would prefer, at every tier's margin, the pairs whose noise happens to be negative.
    both = avail & avail.T
    pkey = np.where(both, 0.5 * (np.where(both, key, 0.0) + np.where(both, key.T, 0.0)), np.minimum(key, key.T))
    tree_w = pkey - np.nanmin(np.where(pair_avail, pkey, np.inf)) + 1.0  # > 0 for csgraph
    tree = minimum_spanning_tree(coo_matrix(np.where(pair_avail, tree_w, 0.0))).tocoo()
    tier = np.full(key.shape, 4, dtype=np.int8)
    tier[pair_avail] = 3
    best_k = _best_k(np.where(pair_avail, pkey, np.inf), k)
    tier[best_k | best_k.T] = 2
    best_4 = _best_k(np.where(pair_avail, pkey, np.inf), MIN_RIGID_DEGREE)
    tier[best_4 | best_4.T] = 1
    tier[tree.row, tree.col] = 0
    tier[tree.col, tree.row] = 0
    i, j = np.nonzero(np.triu(pair_avail, 1))
    order = np.lexsort((pkey[i, j], tier[i, j]))
    return i[order], j[order]


def select_budget(
    ranges: np.ndarray,
    snr_db: np.ndarray,
    *,
    budget_bytes: int,
    fmt: ReportFormat,
    signed: bool,
    k: int,
    by: str = "range",
    two_way: bool = False,
) -> np.ndarray:
    """The links that fit ``budget_bytes`` of report packets, rigid first (module docstring).

    Parameters
    ----------
    ranges, snr_db : ndarray, shape (L, L)
        The round's measured ranges [m] (``inf`` = not measured) and SNR [dB].
    budget_bytes : int
        Bytes of report packets per round, framing (and signature) included.
    fmt : ReportFormat
        The report message used.
    signed : bool
        Whether packets carry a signature.
    k : int
        Each UAV's best pairs taken before the rest (tier 2).
    by : {"range", "snr"}
        What "best" means.
    two_way : bool
        Take both directions of a pair measured both ways together (tiers 0-3), never one
        alone: the nodes' own clocks (``[clocks]`` not ideal) with pseudo-ranges as
        measured, seen only in the difference of a pair's two directions (docs/clocks.md).
        Pairs measured one way only are still taken.

    Returns
    -------
    ndarray of bool, shape (L, L)
        The links to report, ``[rx, tx]``; their :func:`report_bytes` (of ``ranges``, the
        encoder's real packets) <= ``budget_bytes``.
    """
    avail, key = _keys(ranges, snr_db, by)
    L = avail.shape[0]
    chosen = np.zeros((L, L), dtype=bool)
    if not avail.any():
        return chosen
    pi, pj = _pair_order(avail, key, k)
    cap, per, fixed = fmt.links_per_packet, fmt.per_link_bytes, fmt.fixed_bytes
    if two_way and fmt.based_fixed_bytes:  # clocks: pseudo-ranges travel in based compact reports
        cap, fixed = fmt.based_links_per_packet, fmt.based_fixed_bytes
    opening = FRAMING_BYTES + (SIGNATURE_BYTES if signed else 0) + fixed + per
    count = [0] * L
    taken: list[tuple[tuple[int, int], ...]] = []  # links in the order taken (a two-way pair as one): dropped last first
    left = int(budget_bytes)
    avail_l = avail.tolist()

    def cost(rx: int) -> int:
        return per if count[rx] % cap else opening

    for i, j in zip(pi.tolist(), pj.tolist(), strict=True):
        if left < per:
            break
        ij, ji = avail_l[i][j], avail_l[j][i]  # (rx = i, tx = j) and (rx = j, tx = i)
        if two_way and ij and ji:  # both directions or neither
            both = cost(i) + cost(j)  # two receivers: each its own packet
            if both <= left:
                chosen[i, j] = chosen[j, i] = True
                taken.append(((i, j), (j, i)))
                count[i] += 1
                count[j] += 1
                left -= both
            continue
        if ij and ji:
            # the cheaper direction, else the receiver with fewer links; never the shorter
            # range of the two (that would report min(r_ij, r_ji), biased by -σ/√π)
            rx = i if (cost(i), count[i]) <= (cost(j), count[j]) else j
        else:
            rx = i if ij else j
        c = cost(rx)
        if c <= left:
            tx = j if rx == i else i
            chosen[rx, tx] = True
            taken.append(((rx, tx),))
            count[rx] += 1
            left -= c
    for i, j in zip(pi.tolist(), pj.tolist(), strict=True):  # tier 4: the other directions
        if left < per:
            break
        for rx, tx in ((i, j), (j, i)):
            if avail_l[rx][tx] and not chosen[rx, tx] and chosen[tx, rx] and cost(rx) <= left:
                left -= cost(rx)
                chosen[rx, tx] = True
                taken.append(((rx, tx),))
                count[rx] += 1
    return _fit_real_packets(chosen, taken, ranges, budget_bytes, fmt, signed)


def _fit_real_packets(
    chosen: np.ndarray, taken: list[tuple[tuple[int, int], ...]], ranges: np.ndarray, budget_bytes: int,
    fmt: ReportFormat, signed: bool,
) -> np.ndarray:
    """``chosen`` without its last-taken links until the encoder's real packets fit the budget.

    The greedy counts a packet per ``links_per_packet`` links of a receiver, exact when
    every range lies in ``[0, span_m)``; pseudo-ranges (clock offsets) may need more
    packets (split by span) or bigger ones (a full report's ``range_base``).
    """
    fin = ranges[chosen]
    if not fin.size or (fin.min() >= 0.0 and fin.max() < fmt.span_m):
        return chosen
    excess = report_bytes(chosen, fmt, signed=signed, ranges=ranges) - budget_bytes
    while excess > 0 and taken:
        drop, freed = 0, 0  # entries from the end (a link, or a pair's two) worth the excess
        while drop < len(taken) and freed < excess:
            drop += 1
            freed += max(fmt.per_link_bytes, 1) * len(taken[-drop])
        for links in taken[-drop:]:
            for rx, tx in links:
                chosen[rx, tx] = False
        del taken[-drop:]
        excess = report_bytes(chosen, fmt, signed=signed, ranges=ranges) - budget_bytes
    return chosen


class LinkReporter:
    """A ``[reporting]`` policy applied round after round (warns once, see the module docstring).

    Parameters
    ----------
    policy : {"all", "nearest", "budget"}
    k : int
        ``nearest``: links per receiver; ``budget``: each UAV's best pairs of tier 1.
    by : {"range", "snr"}
    budget_bytes : int
        ``budget`` only: bytes of report packets per round.
    message : {"full", "compact"}
        The report message the relay sends (the budget is counted in its packets).
    signed : bool
        Whether the packets are signed (13 bytes each, counted in the budget).
    two_way : bool
        ``budget`` only: both directions of a pair together in a round of pseudo-ranges as
        measured (:meth:`select`, :func:`select_budget`); the scenario's reporter sets it
        when its clocks are not ideal.
    """

    def __init__(
        self, *, policy: str, k: int, by: str, budget_bytes: int, message: str, signed: bool, two_way: bool = False,
    ) -> None:
        self.policy, self.k, self.by = policy, int(k), by
        self.budget_bytes, self.message, self.signed = int(budget_bytes), message, bool(signed)
        self.two_way = bool(two_way)
        self.fmt = REPORT_FORMATS[message]
        self.warned = False

    @classmethod
    def from_scenario(cls, scenario: object) -> LinkReporter:
        """The reporter of ``scenario.reporting``, signed as ``scenario.network.signing``, both
        directions of a pair together when ``scenario.clocks`` are not ideal (and the round's
        pseudo-ranges are as measured)."""
        spec = scenario.reporting  # type: ignore[attr-defined]
        return cls(
            policy=spec.policy, k=spec.k, by=spec.by, budget_bytes=spec.budget_bytes,
            message=spec.report_message, signed=scenario.network.signing,  # type: ignore[attr-defined]
            two_way=scenario.clocks.model != "ideal",  # type: ignore[attr-defined]
        )

    def select(self, ranges: np.ndarray, snr_db: np.ndarray, *, clocked: bool = False) -> np.ndarray | None:
        """The links to report this round ((L, L) bool, ``[rx, tx]``); ``None`` = all measured.

        ``clocked``: compact ``ranges`` are residuals after the clocks' predicted term (all
        in the span), sent as ``SWARM_RANGE_COMPACT_CLOCKED`` (:data:`CLOCKED_FORMAT`): every
        pair is taken one way, as with ideal clocks, and the relay adds each one's reverse
        as a pair link at no cost (``swarmapp.swarm.node``). A round of pseudo-ranges as
        measured (the relay holds no usable estimate: round 0) sends every pair both ways,
        since the station must solve its clocks from it alone."""
        if self.policy == "all":
            return None
        if self.policy == "nearest":
            mask = select_nearest(ranges, snr_db, k=self.k, by=self.by)
        else:
            clocked = clocked and self.message == "compact"
            fmt = CLOCKED_FORMAT if clocked else self.fmt
            mask = select_budget(
                ranges, snr_db, budget_bytes=self.budget_bytes, fmt=fmt, signed=self.signed,
                # clocked: a pair's reverse rides free in its link (a pair link), so every pair one way
                k=self.k, by=self.by, two_way=self.two_way and not clocked,
            )
        if not self.warned:
            self._check_rigid(ranges, mask)
        return mask

    def _check_rigid(self, ranges: np.ndarray, mask: np.ndarray) -> None:
        measured = np.isfinite(ranges)
        np.fill_diagonal(measured, False)
        have, could = graph_stats(mask), graph_stats(measured)
        short_degree = have.min_degree < min(MIN_RIGID_DEGREE, could.min_degree)
        split = have.components > could.components
        if short_degree or split:
            what = f"k={self.k}" if self.policy == "nearest" else f"budget_bytes={self.budget_bytes} (k={self.k})"
            log.warning(
                "[reporting] policy %r %s cannot hold a rigid graph: the reported graph has min degree %d "
                "(needs >= %d) and %d component(s), %d pairs in %d bytes; the measured graph has min degree %d "
                "and %d component(s), %d pairs",
                self.policy, what, have.min_degree, MIN_RIGID_DEGREE, have.components, have.pairs,
                report_bytes(mask, self.fmt, signed=self.signed), could.min_degree, could.components, could.pairs,
            )
            self.warned = True

