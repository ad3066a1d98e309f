"""``localize``: range matrix in, relative map out (DESIGN.md §3).

Methods
-------
``"paper"``
    The paper's clustered pipeline as printed (:mod:`localization.paper`).
``"proposed"`` / ``"proposed-fix"``
    The same pipeline with the errata of DESIGN.md §6 fixed: spectral clustering
    (k by eigengap, or k fixed — default 6 for "-fix"), membership complement, public
    nodes, per-cluster matrix completion and classical MDS, Procrustes merge from the
    largest cluster.
``"mds-map"``, ``"mds-map-p"``
    The baselines (:mod:`localization.baselines`).

Every method runs on each rigid component of the measurement graph separately
(:mod:`localization.rigidity`). With ``refine=True`` (the default) the map is then
refined by weighted least squares on all measured ranges (:mod:`localization.refine`);
``refine=False`` returns the method's own map (the paper's as printed only for "paper").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import ThreadpoolController

from swarmloc.errors import ConfigError, GeometryError, describe

from .alternatives import MAX_WEAK_LINKS, second_positions
from .anchored import Anchors, with_anchors
from .baselines import mds_map, mds_map_p
from .clustering import complement_membership, gaussian_similarity, merge_tree, spectral_clusters
from .coldstart import patch_sync_map
from .completion import complete_many, complete_ranges
from .mds import classical_mds
from .merge import merge_cluster_maps
from .options import METHODS, LocalizeOptions
from .paper import paper_map
from .ranges import as_range_matrix, edge_list, measured_mask, symmetrized_sigma
from .refine import RefineInfo, lm_direct, refine_positions, refine_robust, scaled_residuals
from .rigidity import rigid_components
from .sync import contradicted, place_leftovers
from .tracking import robust_rigid_fit
from .uniqueness import STATUSES
from .verify import DECISIVE_CHI2, MirrorScan, better_mirrors, check_solution, mirror_twins_at

__all__ = ["METHODS", "LocalizationResult", "LocalizeOptions", "localize"]

log = logging.getLogger(__name__)

FIX_K = 6
# A start whose RMS residual is within this many σ is refined first, as is.
GOOD_START_RMS = 10.0
ENOUGH_PLACED = 0.95
COLDSTART_RETRIES = 2
"""A patch cold start that placed fewer than ``ENOUGH_PLACED`` of its component is run
again with other random draws, up to this many times, and the one that placed most
kept. Measured on a station round of `flat-knn` (200 UAVs, the motion-corrected ranges
of round 2): 2 of 6 seeds placed 53 UAVs and stalled, the others all 200 (none of 12
stall since the growth refits the whole map before calling itself stuck; the bench's
flat-knn-200 seed 35 still does with random_state 1)."""
SMALL_SWARM = 100
"""Up to this many UAVs the EDM start is tried before the patch start (it is cheaper)."""
SPARSE_DENSITY = 0.2
"""Above ``SMALL_SWARM`` UAVs, a component with fewer than this fraction of its pairs
measured gets the clustered methods' map ("proposed", "proposed-fix") only if the patch
cold start fails: on such graphs (radio-limited or k-nearest, 0.03–0.17 of the pairs in
``swarmloc bench geometry``) it was never a good start, and its completions and merges
were ~20 % of ``localize``. The clusters are still found and reported; the merge's
public nodes are reported only when the map is built. The compact-cube bench (retention
≥ 0.3) is above it."""


@dataclass(frozen=True)
class LocalizationResult:
    """Output of :func:`localize`.

    Attributes
    ----------
    positions : ndarray, shape (L, 3)
        Relative coordinates in metres; each component in its own arbitrary rigid
        frame; NaN rows for nodes that could not be placed.
    clusters : list of ndarray of int
        Clusters after membership complement (disjoint); one per component for the
        baselines ("mds-map-p": its merged patches, which overlap).
    public_nodes : list of ndarray of int
        Per merged pair, the shared nodes the Procrustes fit used.
    components : list of ndarray of int
        Rigid components of the measurement graph, largest first.
    unplaced : ndarray of int
        Nodes with NaN positions.
    timings : dict of str to float
        Seconds per stage (summed over components), and ``"total"``.
    method : str
    info : dict
        ``k`` per component (clustered methods), ``refine`` outcomes (``start``: the
        initialization the refinement kept), merge counts, ``status_reason`` (L,).
    status : ndarray of str, shape (L,)
        "unique" | "ambiguous" | "flexible" | "unplaced" (:mod:`localization.verify`).
    position_cov : ndarray, shape (L, 3, 3)
        Predicted covariance of each localized UAV's position (Fisher information at the
        estimate, error after the best rigid fit on the localized UAVs); NaN elsewhere.
    localized : ndarray of bool, shape (L,)
        Placed and uniquely determined (status "unique"); only these may be used as
        positions downstream. With ``refine=False`` none is: a method's own map is not
        a least-squares fit, so its error is not bounded by ``position_std_m``.
    position_std_m : ndarray, shape (L,)
        sqrt(trace(position_cov)): each localized UAV's predicted RMS error; NaN elsewhere.
    frame : str
        "relative" (an arbitrary rigid frame per component) or "ned" (anchored: the
        anchors' local NED frame, covariances without any fit; :mod:`localization.anchored`).
    """

    positions: NDArray[np.float64]
    clusters: list[NDArray[np.intp]]
    public_nodes: list[NDArray[np.intp]]
    components: list[NDArray[np.intp]]
    unplaced: NDArray[np.intp]
    timings: dict[str, float]
    method: str
    info: dict[str, object] = field(default_factory=dict)
    status: NDArray[np.str_] | None = None
    position_cov: NDArray[np.float64] | None = None
    frame: str = "relative"

    def __post_init__(self) -> None:
        p = self.positions
        n = p.shape[0] if p.ndim == 2 else 0
        if self.status is None:
            object.__setattr__(self, "status", np.where(np.isnan(p).any(axis=1), "unplaced", "ambiguous"))
        if self.position_cov is None:
            object.__setattr__(self, "position_cov", np.full((n, 3, 3), np.nan))
        bad = sorted(set(np.asarray(self.status).tolist()) - set(STATUSES))
        if np.shape(self.status) != (n,) or bad:
            raise ConfigError(f"LocalizationResult.status must be (L,) of {STATUSES}; got {bad or np.shape(self.status)}")
        if p.ndim != 2 or p.shape[1] != 3:
            raise ConfigError(f"LocalizationResult.positions must be (L, 3); got {p.shape}")
        if self.frame not in ("relative", "ned"):
            raise ConfigError(f"LocalizationResult.frame must be 'relative' or 'ned'; got {self.frame!r}")
        if self.method not in METHODS:
            raise ConfigError(f"LocalizationResult.method must be one of {METHODS}; got {self.method!r}")
        nan_rows = np.flatnonzero(np.isnan(p).any(axis=1))
        if not np.array_equal(nan_rows, np.sort(self.unplaced)):
            raise ConfigError(
                "LocalizationResult.unplaced must list exactly the NaN rows of positions; "
                f"got {self.unplaced.tolist()} for NaN rows {nan_rows.tolist()}"
            )

    @property
    def localized(self) -> NDArray[np.bool_]:
        """(L,) bool: placed and uniquely determined."""
        return np.asarray(self.status) == "unique"

    @property
    def position_std_m(self) -> NDArray[np.float64]:
        """(L,) predicted RMS position error of each localized UAV (NaN elsewhere)."""
        std = np.sqrt(np.trace(self.position_cov, axis1=1, axis2=2))
        return np.where(self.localized, std, np.nan)


_CONTROLLER: dict[int, ThreadpoolController] = {}


def _threadpools() -> ThreadpoolController:
    """The loaded BLAS/OpenMP libraries, scanned again only when modules were imported.

    ``threadpool_limits`` rescans /proc and every library on each call: ~1.5 ms, 5 %
    of an L = 50 call (measured). A new import may load a new library, hence the key.
    """
    import sys

    key = len(sys.modules)
    if key not in _CONTROLLER:
        _CONTROLLER.clear()
        _CONTROLLER[key] = ThreadpoolController()
    return _CONTROLLER[key]


class _Clock:
    """Exclusive seconds per stage: a nested stage's time is not counted twice."""

    def __init__(self) -> None:
        self.t: dict[str, float] = {}
        self._stack: list[list[float]] = []

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        frame = [time.perf_counter(), 0.0]
        self._stack.append(frame)
        try:
            yield
        finally:
            self._stack.pop()
            spent = time.perf_counter() - frame[0]
            self.t[stage] = self.t.get(stage, 0.0) + spent - frame[1]
            if self._stack:
                self._stack[-1][1] += spent


def _fit(
    x0: NDArray[np.float64],
    i: NDArray[np.intp],
    j: NDArray[np.intp],
    r: NDArray[np.float64],
    s: NDArray[np.float64],
    loss: str,
    huber_scale: float,
) -> tuple[NDArray[np.float64], RefineInfo, int]:
    """The refinement of one start: robust (Huber, outliers trimmed) or Gaussian ML;
    returns the positions, the fit's outcome and how many links were trimmed."""
    if loss == "huber":
        x, rinfo, inliers = refine_robust(x0, i, j, r, sigma=s, huber_scale=huber_scale)
        return x, rinfo, int((~inliers).sum())
    x, rinfo = refine_positions(x0, i, j, r, sigma=s, loss=loss)
    return x, rinfo, 0


def _complete(
    x: NDArray[np.float64],
    sub: NDArray[np.float64],
    sigma: NDArray[np.float64],
    loss: str,
    huber_scale: float,
    xs: NDArray[np.float64],
    idx: NDArray[np.intp],
    rinfo: RefineInfo,
    outliers: int,
    rr: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp], RefineInfo, int, NDArray[np.float64]]:
    """Trilaterate the nodes a start left unplaced where the mirror is decisively worse
    (>= 4 links to the refined map; a UAV on only 3 links in all gets its better mirror,
    which the checks call ambiguous) and refit."""
    sig = np.broadcast_to(sigma, sub.shape)
    taken_out = np.zeros(sub.shape[0], dtype=bool)  # each UAV is taken out at most once
    tried: dict[bytes, list[tuple[NDArray[np.float64], float]]] = {}  # trilaterations, by their inputs
    for _ in range(5):  # place, refit, and again while the refit lets more be placed
        out = _complete_once(x, sub, sig, loss, huber_scale, idx, taken_out, tried)
        if out is None:
            break
        x, xs, idx, rinfo, outliers, rr = out
    return x, xs, idx, rinfo, outliers, rr


def _complete_once(
    x: NDArray[np.float64],
    sub: NDArray[np.float64],
    sig: NDArray[np.float64],
    loss: str,
    huber_scale: float,
    idx: NDArray[np.intp],
    taken_out: NDArray[np.bool_],
    tried: dict[bytes, list[tuple[NDArray[np.float64], float]]],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp], RefineInfo, int, NDArray[np.float64]] | None:
    grown = x.copy()
    outliers = 0
    degree = np.isfinite(sub).sum(axis=1) - 1
    # Unplaced UAVs whose many links no position fits point at a wrong UAV of the map:
    # the one most of them link to is taken out and placed again with them.
    bad = contradicted(grown, sub, sig, memo=tried)
    adj = np.isfinite(sub) & ~np.eye(sub.shape[0], dtype=bool)
    removed = False
    if bad.size >= 2:
        votes = adj[bad].sum(axis=0) * np.isfinite(grown[:, 0]) * ~taken_out
        if votes.max() >= 2:
            suspects = np.flatnonzero(votes == votes.max())
            grown[suspects] = np.nan
            taken_out[suspects] = True
            removed = True
    for _ in range(sub.shape[0]):
        nxt = place_leftovers(grown, sub, sig, memo=tried)
        if np.isfinite(nxt[:, 0]).sum() == np.isfinite(grown[:, 0]).sum():
            # only UAVs on exactly 3 links in all get a mirror guess; a UAV with more
            # links but 3 placed neighbours waits: a wrong guess would fold around it
            nxt = place_leftovers(
                grown, np.where((degree <= 3)[:, None] | (degree <= 3)[None, :], sub, np.inf), sig,
                min_links=3, decisive=False, memo=tried,
            )
            if np.isfinite(nxt[:, 0]).sum() == np.isfinite(grown[:, 0]).sum():
                break
        grown = nxt
    idx2 = np.flatnonzero(np.isfinite(grown[:, 0]))
    if idx2.size == idx.size and not removed:
        return None
    s2 = sub[np.ix_(idx2, idx2)]
    i2, j2, r2 = edge_list(s2)
    ss = sig[np.ix_(idx2, idx2)][i2, j2]
    xs2, rinfo2, outliers = _fit(grown[idx2], i2, j2, r2, ss, loss, huber_scale)
    out = np.full_like(x, np.nan)
    out[idx2] = xs2
    return out, xs2, idx2, rinfo2, outliers, r2


SECOND_OPINION_HOPS = 2
"""A second cold start asked about a few UAVs the first could not place covers them and
the UAVs within this many links: enough for patches around them to hold them firmly."""


def _neighbourhood(sub: NDArray[np.float64], seeds: NDArray[np.bool_], hops: int) -> NDArray[np.intp]:
    """The nodes within ``hops`` measured links of ``seeds`` (bool, (n,)), sorted."""
    links = np.isfinite(sub)
    np.fill_diagonal(links, False)
    region = np.asarray(seeds, dtype=bool).copy()
    for _ in range(hops):
        region |= links[region].any(axis=0)
    return np.flatnonzero(region)


def _second_opinion(
    sub: NDArray[np.float64],
    sigma: NDArray[np.float64],
    x: NDArray[np.float64],
    nodes: NDArray[np.intp],
    *,
    loss: str,
    huber_cost: Callable[..., float],
) -> NDArray[np.float64]:
    """A second cold start of the subgraph on ``nodes`` (other patches: cover 3, at
    most 16 UAVs), refined on its links and put in the frame of the refined map ``x``
    (n, 3). Returns (n, 3): NaN where it placed nothing, inf where it is plausible but
    shares no frame with ``x``; all NaN when it fits the links both place clearly worse
    than ``x`` (a local minimum of its own, not another realization) or is implausible.
    """
    n = sub.shape[0]
    out = np.full((n, 3), np.nan)
    d2 = sub[np.ix_(nodes, nodes)]
    s_full = np.broadcast_to(sigma, sub.shape)
    x2 = np.full((n, 3), np.nan)
    # the second opinion's growth stays the one it was measured as a check (no refit of
    # a stalled growth: with it, one baro-table graph's second map placed 16 UAVs fewer
    # and doubted 16 right ones; docs/geometry.md, stop 24)
    x2[nodes], _ = patch_sync_map(
        d2, s_full[np.ix_(nodes, nodes)], rng=np.random.default_rng(n + 1), cover=3, max_size=16, refit_stalls=False
    )
    ok2 = np.isfinite(x2[:, 0])
    if ok2.sum() < 4:
        return out
    i, j, r = edge_list(sub)
    link_sigma = s_full[i, j]
    keep = ok2[i] & ok2[j]
    idx2 = np.flatnonzero(ok2)
    remap = np.full(n, -1)
    remap[idx2] = np.arange(idx2.size)
    xs2, rinfo2 = refine_positions(x2[idx2], remap[i[keep]], remap[j[keep]], r[keep], sigma=link_sigma[keep])
    both = np.isfinite(x[:, 0]) & ok2
    y = np.full((n, 3), np.nan)
    y[idx2] = xs2
    kb = both[i] & both[j]

    def chi2_on_both(p: NDArray[np.float64]) -> float:
        args = (p, i[kb], j[kb], r[kb], link_sigma[kb])
        return 2.0 * huber_cost(*args) if loss == "huber" else float((scaled_residuals(*args) ** 2).sum())

    # a second map that fits the same links clearly worse is a local minimum of its own,
    # not another realization: it says nothing about this one
    worse = kb.any() and chi2_on_both(y) > chi2_on_both(x) + DECISIVE_CHI2
    if rinfo2.plausible and both.sum() >= 4 and not worse:
        try:
            tf, _ = robust_rigid_fit(y[both], x[both])
            out[both] = tf.apply(y[both])
        except GeometryError:
            out[both] = np.inf  # no common frame: nothing of it agrees
    return out


def _refine_component(
    sub: NDArray[np.float64],
    local: NDArray[np.float64],
    *,
    sigma: NDArray[np.float64],
    loss: str,
    huber_scale: float,
    clock: _Clock,
    method: str,
    rng: np.random.Generator,
    weak_joins: list[NDArray[np.intp]] = (),  # type: ignore[assignment]
    hard_method: NDArray[np.bool_] | None = None,
    method_later: Callable[[], NDArray[np.float64]] | None = None,
) -> tuple[NDArray[np.float64], dict[str, object]]:
    """Refine one rigid component, restarting from other maps when the fit folds.

    Range-only least squares has local minima (folded maps) when started far from
    the truth. Starting maps, in order: the method's own map when it places every
    node and its residuals are small; the patch-synchronization cold start
    (:mod:`localization.coldstart`, the one that survives flat, wide, sparse graphs);
    then the lower-stress of the method's map and a whole-component rank-5 EDM
    completion + MDS; then MDS-MAP. A start may leave nodes unplaced (NaN): it is then
    refined on the nodes it placed. The first fit that places every node and passes
    :func:`fit_is_plausible` is kept; else the plausible one that places most, else
    the lowest cost per link. ``method_later`` (``local`` is then NaN): the method's map
    is built only when a start after the patch cold start asks for it
    (:data:`SPARSE_DENSITY`).
    """
    n = sub.shape[0]
    i, j, r = edge_list(sub)
    link_sigma = np.broadcast_to(sigma, sub.shape)[i, j]
    weak: dict[str, list[NDArray[np.intp]]] = {"method": list(weak_joins)}
    # the patch-sync starts: the nodes each had not placed when its growth got stuck
    hard: dict[str, NDArray[np.bool_]] = {}
    if method == "patch-sync":
        hard["method"] = np.zeros(n, dtype=bool) if hard_method is None else hard_method
    left_out: dict[str, NDArray[np.bool_]] = {}  # per start, the nodes it did not place

    def rms(x: NDArray[np.float64]) -> float:
        ok = np.isfinite(x[i, 0]) & np.isfinite(x[j, 0])
        if not ok.any():
            return float("inf")
        return float(np.sqrt(np.mean(scaled_residuals(x, i[ok], j[ok], r[ok], link_sigma[ok]) ** 2)))

    def edm_map() -> NDArray[np.float64]:
        with clock("completion"):
            # Full ALS budget: 20 sweeps left a seeded L=50, retention-0.3 case folded, 50 did not.
            full = complete_ranges(sub, method="edm")
        with clock("mds"):
            return classical_mds(full)

    def sp_map() -> NDArray[np.float64]:
        with clock("mds"):
            return mds_map(sub)

    def sync_map() -> NDArray[np.float64]:
        with clock("coldstart"):
            pos, cs = patch_sync_map(sub, np.broadcast_to(sigma, sub.shape), rng=rng)
        weak["sync"] = cs.get("weak_joins", [])
        hard["sync"] = cs.get("late", ~np.isfinite(pos[:, 0]))
        return pos

    def edm_or_method() -> list[tuple[str, NDArray[np.float64]]]:
        nonlocal local
        if method_later is not None:
            local = method_later()
        cands = [("edm", edm_map())]
        if np.isfinite(local).all() and method != "patch-sync":
            cands.append(("method", local))
        return sorted(cands, key=lambda s: rms(s[1]))

    good = np.isfinite(local).all() and rms(local) <= GOOD_START_RMS
    plan: list[tuple[str, Callable[[], list[tuple[str, NDArray[np.float64]]]]]] = []
    if good:
        plan.append(("method", lambda: [("method", local)]))
    if method == "patch-sync" and not good:
        plan.append(("method", lambda: [("method", local)]))
    sync = [] if method == "patch-sync" else [("sync", lambda: [("sync", sync_map())])]
    # cheapest first: on a small swarm the whole-swarm EDM start costs a few ms and is
    # right for a compact one; on a large one it is slow and folds a flat one
    if n <= SMALL_SWARM:
        plan += [("edm", edm_or_method), *sync]
    else:
        plan += [*sync, ("edm", edm_or_method)]
    if method != "mds-map":
        plan.append(("mds-map", lambda: [("mds-map", sp_map())]))

    def huber_cost(x: NDArray[np.float64], ii: NDArray, jj: NDArray, rr: NDArray, ss: NDArray) -> float:
        # Robust fits drop different links per start, so their own costs do not
        # compare; score every start's map on all links alike.
        z = np.abs(scaled_residuals(x, ii, jj, rr, ss))
        c = huber_scale
        return float(np.where(z <= c, 0.5 * z**2, c * z - 0.5 * c**2).sum())

    tried: list[tuple[tuple[bool, int, float], str, NDArray[np.float64], RefineInfo, int]] = []
    seen: set[str] = set()
    done = False
    for _, make in plan:
        for name, x0 in make():
            if name in seen:
                continue
            seen.add(name)
            ok = np.isfinite(x0[:, 0])
            if ok.sum() < 4:
                continue
            left_out[name] = ~ok
            keep = ok[i] & ok[j]
            idx = np.flatnonzero(ok)
            remap = np.full(n, -1)
            remap[idx] = np.arange(idx.size)
            ii, jj, rr, ss = remap[i[keep]], remap[j[keep]], r[keep], link_sigma[keep]
            xs, rinfo, outliers = _fit(x0[idx], ii, jj, rr, ss, loss, huber_scale)
            cost = huber_cost(xs, ii, jj, rr, ss) if loss == "huber" else rinfo.cost
            x = np.full((n, 3), np.nan)
            x[idx] = xs
            if idx.size < n and rinfo.plausible:  # what the start left out, placed from the refined map
                x, xs, idx, rinfo, outliers, rr = _complete(x, sub, sigma, loss, huber_scale, xs, idx, rinfo, outliers, rr)
                cost = rinfo.cost
            tried.append(((rinfo.plausible, idx.size, -cost / max(rr.size, 1)), name, x, rinfo, outliers))
            # a plausible fit of (nearly) every node ends the search: later starts are
            # slower and, on the graphs where this one fails, fold
            if rinfo.plausible and idx.size >= ENOUGH_PLACED * n:
                done = True
                break
        if done:
            break
    score, name, x, rinfo, outliers = max(tried, key=lambda t: t[0])
    log.debug("refinement from %s start (score %s, %d starts tried)", name, score, len(tried))
    second_map = np.full((n, 3), np.nan)
    asked = 0  # how many nodes the second cold start was asked about
    if rinfo.plausible and (score[1] < n or name in hard):
        # The start grew with difficulty: a map that fits every range can still be
        # folded where the graph is weak, so a second cold start from other patches,
        # refined the same way, must agree (returned in this map's frame; the checks at
        # the solution compare it with each UAV's predicted error). It is asked about
        # where the patch start had difficulty: the UAVs it had not placed when its
        # growth first got stuck (placed by bridges, stuck-region maps and what grew
        # from them, or afterwards from the refined map), and their neighbourhood; about
        # the whole component when the refinement could not place everyone.
        # The outermost ring is context: its UAVs have links only inwards in the
        # subgraph, so a second map may fold them where the full graph would not;
        # only the UAVs within SECOND_OPINION_HOPS - 1 links are compared.
        if score[1] < n:
            nodes = compared = np.arange(n)
        else:
            core = hard[name] | left_out[name]
            nodes = _neighbourhood(sub, core, SECOND_OPINION_HOPS)
            compared = _neighbourhood(sub, core, SECOND_OPINION_HOPS - 1)
        if nodes.size >= 4:
            asked = int(nodes.size)
            with clock("coldstart"):
                second_map = _second_opinion(sub, sigma, x, nodes, loss=loss, huber_cost=huber_cost)
            outside = np.ones(n, dtype=bool)
            outside[compared] = False
            second_map[outside] = np.nan
    return x, {
        "start": name,
        "starts_tried": [t[1] for t in tried],
        "result": rinfo,
        "outlier_links": outliers,
        "placed": int(score[1]),
        "weak_joins": weak.get(name, []),
        "second_map": second_map,
        "second_opinion_nodes": asked,
    }


def _repair_mirrors(
    positions: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    comps: list[NDArray[np.intp]],
    opts: LocalizeOptions,
    passes: int = 3,
) -> tuple[int, MirrorScan | None]:
    """Take the mirror of every UAV whose mirror fits its links clearly better, and refit
    the components it belongs to; repeat while that finds any. Returns how many, and the
    mirror scan of the positions left (None when the last pass still moved some)."""
    total = 0
    scans: list[MirrorScan] = []
    for _ in range(passes):
        moved = better_mirrors(positions, d, sigma, scans=scans)
        if not moved.size:
            return total, scans[-1]
        total += int(moved.size)
        for comp in comps:
            if not np.isin(moved, comp).any():
                continue
            ok = comp[np.isfinite(positions[comp, 0])]
            x, _ = _refit(positions, d, sigma, ok, opts)
            positions[ok] = x
    return total, None


def _refit(
    positions: NDArray[np.float64], d: NDArray[np.float64], sigma: NDArray[np.float64], ok: NDArray[np.intp],
    opts: LocalizeOptions,
) -> tuple[NDArray[np.float64], float]:
    """The maximum-likelihood fit of nodes ``ok`` from their positions; and its χ² (the
    Huber cost for the robust loss, on all their links alike)."""
    i, j, r = edge_list(d[np.ix_(ok, ok)])
    s = sigma[np.ix_(ok, ok)][i, j]
    x, _, _ = _fit(positions[ok], i, j, r, s, opts.loss, opts.huber_scale)
    z = np.abs(scaled_residuals(x, i, j, r, s))
    c = opts.huber_scale
    cost = np.where(z <= c, z**2, 2 * c * z - c**2).sum() if opts.loss == "huber" else (z**2).sum()
    return x, float(cost)


@dataclass(frozen=True)
class _LocalProblem:
    """The neighbourhood fit of :func:`_local_refit`: the UAVs in it (``idx``, L-indices),
    which of them move (``free``), and the links touching those (indices into ``idx``)."""

    idx: NDArray[np.intp]
    free: NDArray[np.bool_]
    i: NDArray[np.intp]
    j: NDArray[np.intp]
    r: NDArray[np.float64]
    s: NDArray[np.float64]

    def chi2(self, x: NDArray[np.float64], opts: LocalizeOptions) -> float:
        """χ² of its links at ``x`` (positions of ``idx``; the Huber cost for the robust loss)."""
        z = np.abs(scaled_residuals(x, self.i, self.j, self.r, self.s))
        c = opts.huber_scale
        return float(np.where(z <= c, z**2, 2 * c * z - c**2).sum() if opts.loss == "huber" else (z**2).sum())


def _local_problem(
    d: NDArray[np.float64], sigma: NDArray[np.float64], ok: NDArray[np.intp], nodes: NDArray[np.intp], hops: int = 2
) -> _LocalProblem:
    """The neighbourhood of ``nodes`` (within ``hops`` links, inside ``ok``) freed, the
    ring of UAVs around it held fixed, and the links touching the freed UAVs."""
    links = np.isfinite(d[np.ix_(ok, ok)])
    np.fill_diagonal(links, False)
    region = np.isin(ok, nodes)
    for _ in range(hops):
        region |= links[region].any(axis=0)
    ring = links[region].any(axis=0) & ~region
    sub = region | ring
    idx = ok[sub]
    free = region[sub]
    i, j, r = edge_list(d[np.ix_(idx, idx)])
    touch = free[i] | free[j]
    i, j, r = i[touch], j[touch], r[touch]
    return _LocalProblem(idx, free, i, j, r, sigma[np.ix_(idx, idx)][i, j])


def _local_refit(
    positions: NDArray[np.float64], d: NDArray[np.float64], sigma: NDArray[np.float64], ok: NDArray[np.intp],
    nodes: NDArray[np.intp], opts: LocalizeOptions, hops: int = 2, reject_above: float | None = None,
    problem: _LocalProblem | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.float64], float]:
    """Refit the neighbourhood of ``nodes`` (within ``hops`` links, inside ``ok``) with
    the ring of UAVs around it held fixed: what an alternative placement of ``nodes``
    changes, at the cost of a small fit instead of the whole component's.

    Returns the freed UAVs, their refitted positions and the χ² of every link touching
    them (the Huber cost, for the robust loss). With ``reject_above`` (a χ², Gaussian
    loss only) the caller asks only whether the χ² ends below it: a fit that cannot get
    there in its remaining iterations stops early (its χ² is then still above it).
    ``problem``: :func:`_local_problem` of the same arguments, when the caller has it.
    """
    pb = _local_problem(d, sigma, ok, nodes, hops) if problem is None else problem
    give_up = None if reject_above is None or opts.loss == "huber" else 0.5 * reject_above
    x, _, _, _ = lm_direct(positions[pb.idx], pb.i, pb.j, pb.r, 1.0 / pb.s, free=pb.free, ftol=1e-6, give_up_above=give_up)
    return pb.idx[pb.free], x[pb.free], pb.chi2(x, opts)


def _mirror_alternative(
    positions: NDArray[np.float64],
    d: NDArray[np.float64],
    sigma: NDArray[np.float64],
    comps: list[NDArray[np.intp]],
    opts: LocalizeOptions,
    weak_groups: list[NDArray[np.intp]],
    scan: MirrorScan | None = None,
) -> tuple[NDArray[np.bool_] | None, int]:
    """The other realization, when UAVs or groups have a second placement that fits.

    All mirror twins take their other position at once, and each group the cold start
    joined mostly by cross links (``weak_groups``) is mirrored through its interface,
    one alternative at a time. Both placements are refitted over the alternative's
    neighbourhood (:func:`_local_refit`; the rest of the component held fixed, which
    pins the frame). If the alternative fits decisively better, it is kept (and
    counted); if about as well, the UAVs that moved more than twice their links' σ
    between the two fits depend on a choice the ranges cannot make: returned as
    ``dependent``. A weakly held UAV's second minimum (:mod:`localization.alternatives`)
    is only ever a doubt: as good or better, the UAVs it moves are dependent.
    """
    twins, mirror = mirror_twins_at(positions, d, sigma, scan=scan)  # ``scan``: of these positions
    alternatives: list[tuple[NDArray[np.intp], NDArray[np.float64]]] = []
    doubts: list[tuple[NDArray[np.intp], NDArray[np.float64]]] = []
    if twins.size:
        alternatives.append((twins, mirror))
    for group in weak_groups:  # a weakly joined group mirrored through its interface
        flipped = _group_mirror(positions, d, group)
        if flipped is not None:
            alternatives.append((group, flipped))
    for comp in comps:  # weakly held UAVs' second minima (not mirrors: alternatives.py)
        ok = comp[np.isfinite(positions[comp, 0])]
        if ok.size < 5:
            continue
        i, j, r = edge_list(d[np.ix_(ok, ok)])
        links = np.bincount(i, minlength=ok.size) + np.bincount(j, minlength=ok.size)
        weakly = np.flatnonzero((links >= 3) & (links <= MAX_WEAK_LINKS))
        found, where, _ = second_positions(positions[ok], i, j, r, sigma[np.ix_(ok, ok)][i, j], weakly)
        # only ever a doubt: taking a better second minimum (as for mirrors) let folded
        # maps of 8-links graphs pass the checks (20 false localizations in a trial)
        doubts.extend((ok[[u]], x[None]) for u, x in zip(found, where, strict=True))
    if not alternatives and not doubts:
        return None, 0
    dependent = np.zeros(len(positions), dtype=bool)
    kept = 0
    for k, (nodes, other) in enumerate(alternatives + doubts):
        doubt = k >= len(alternatives)
        alt = positions.copy()
        alt[nodes] = other
        for comp in comps:
            if not np.isin(nodes, comp).any():
                continue
            ok = comp[np.isfinite(positions[comp, 0])]
            pb = _local_problem(d, sigma, ok, nodes)
            if opts.loss != "huber":
                # the refit of the map as it is can only lower its χ² (LM takes only steps
                # that do): an alternative that ends above the χ² now + 25 is rejected
                # without it — the same decision, the same fit of the alternative up to
                # where that one would have given up (the margin covers rounding)
                now = pb.chi2(positions[pb.idx], opts) * (1.0 + 1e-9) + 1e-9
                _, _, cost_b = _local_refit(alt, d, sigma, ok, nodes, opts, reject_above=now + DECISIVE_CHI2, problem=pb)
                if cost_b > now + DECISIVE_CHI2:
                    continue  # the ranges reject the alternative
            freed, xa, cost_a = _local_refit(positions, d, sigma, ok, nodes, opts, problem=pb)
            _, xb, cost_b = _local_refit(
                alt, d, sigma, ok, nodes, opts, reject_above=cost_a + DECISIVE_CHI2, problem=pb
            )
            if cost_b < cost_a - DECISIVE_CHI2 and not doubt:
                positions[freed] = xb
                kept += int(np.isin(nodes, ok).sum())
                continue
            if cost_b > cost_a + DECISIVE_CHI2:
                continue  # the ranges reject the alternative
            # two equally good fits, in one frame (the fixed ring), or a doubt's better
            # one (the map is not at its best there, so it is not claimed): who moved
            moved = np.linalg.norm(xb - xa, axis=1)
            typical = float(np.median(sigma[np.ix_(ok, ok)][np.isfinite(d[np.ix_(ok, ok)])]))
            dependent[freed] |= moved > 2.0 * typical
    return (dependent if dependent.any() else None), kept


def _group_mirror(
    positions: NDArray[np.float64], d: NDArray[np.float64], group: NDArray[np.intp]
) -> NDArray[np.float64] | None:
    """The group's positions reflected through the best plane of its interface: the
    group's UAVs linked to the rest and the UAVs of the rest they link to."""
    placed = np.isfinite(positions[:, 0])
    inside = np.zeros(len(positions), dtype=bool)
    inside[group] = True
    inside &= placed
    links = np.isfinite(d) & ~np.eye(len(d), dtype=bool)
    cross = links & inside[:, None] & (~inside & placed)[None, :]
    face = np.flatnonzero(cross.any(axis=1) | cross.any(axis=0))
    if face.size < 3 or not inside.any():
        return None
    q = positions[face]
    c = q.mean(axis=0)
    normal = np.linalg.svd(q - c, full_matrices=False)[2][2]
    g = np.flatnonzero(inside)
    x = positions[g]
    out = positions[group].copy()
    out[np.isin(group, g)] = x - 2.0 * ((x - c) @ normal)[:, None] * normal
    return out


def localize(
    ranges: ArrayLike,
    options: LocalizeOptions | None = None,
    *,
    range_sigma: float | ArrayLike = 1.0,
    random_state: int | np.random.Generator | None = 0,
    anchors: Anchors | None = None,
    altitudes: ArrayLike | None = None,
    altitude_sigma: float | ArrayLike = 1.0,
    **overrides: object,
) -> LocalizationResult:
    """Relative 3-D map of a swarm from its (partial, noisy) range matrix.

    Parameters
    ----------
    ranges : array_like, shape (L, L)
        Metres; ``ranges[i, j]`` = range receiver i measured of transmitter j;
        ``np.inf`` = not measured; zero diagonal; may be asymmetric (averaged).
    options : LocalizeOptions, optional
        The algorithm's choices (:class:`~localization.options.LocalizeOptions`);
        default ``LocalizeOptions()``.
    range_sigma : float or array_like
        Std of one directed range measurement in metres (scalar or (L, L)): the
        refinement's weights 1/σ².
    random_state : int, Generator or None
        Seeds k-means, MDS-MAP(P)'s start node and the rigidity test.
    anchors : Anchors, optional
        Nodes with known NED positions (:class:`localization.anchored.Anchors`): when
        enough of them are placed the result is in NED (``frame = "ned"``), solved with
        their coordinates fixed.
    altitudes : array_like, shape (L,), optional
        Baro altitudes (metres, up; a common unknown offset; NaN = none), measurements
        beside the ranges.
    altitude_sigma : float or array_like (L,)
        Std of one baro altitude, metres.
    **overrides
        Fields of :class:`LocalizeOptions` to change for this call, e.g.
        ``localize(d, method="mds-map", refine=False)``.

    Returns
    -------
    LocalizationResult

    Raises
    ------
    RangeMatrixError
        Malformed ``ranges``.
    ConfigError
        An option out of range.
    """
    t_start = time.perf_counter()
    clock = _Clock()
    with clock("check"):
        if options is not None and not isinstance(options, LocalizeOptions):
            raise ConfigError(f"options must be a LocalizeOptions; got {describe(options)}")
        opts = (options or LocalizeOptions()).updated(**overrides)
        method = opts.method
        d = as_range_matrix(ranges)
        if isinstance(random_state, np.random.Generator):
            seed = int(random_state.integers(2**31 - 1))
        elif random_state is None or isinstance(random_state, int | np.integer):
            seed = 0 if random_state is None else int(random_state)
        else:
            raise ConfigError(f"random_state must be an int, a Generator or None; got {random_state!r}")
        rng = np.random.default_rng(seed)
        sig = np.asarray(range_sigma, dtype=np.float64)
        if sig.ndim == 2 and sig.shape != d.shape:
            raise ConfigError(f"range_sigma must be a float or an {d.shape} array; got shape {sig.shape}")
        if sig.ndim not in (0, 2) or not np.all(np.isfinite(sig) & (sig > 0)):
            raise ConfigError(f"range_sigma must be finite metres > 0; got {describe(range_sigma)}")
        # range_sigma is per directed measurement; a pair ranged both ways is averaged
        sig = symmetrized_sigma(ranges, sig)
    n = d.shape[0]
    positions = np.full((n, 3), np.nan)
    out_clusters: list[NDArray[np.intp]] = []
    out_public: list[NDArray[np.intp]] = []
    info: dict[str, object] = {"k": [], "refine": [], "degenerate_merges": 0, "completion": opts.completion}

    def cluster_maps(sub: NDArray[np.float64], sets: list[NDArray[np.intp]]) -> list[NDArray[np.float64]]:
        with clock("completion"):
            full = complete_many(
                [sub[np.ix_(nodes, nodes)] for nodes in sets],
                method=opts.completion,
                rank=opts.completion_rank,
                lam=opts.completion_lam,
                max_iter=opts.completion_max_iter,
            )
        with clock("mds"):
            return [classical_mds(f) for f in full]

    def method_map(
        sub: NDArray[np.float64], comp: NDArray[np.intp], *, lazy: bool = False
    ) -> NDArray[np.float64] | Callable[[], NDArray[np.float64]]:
        """The method's map of one component; ``lazy`` (clustered methods only): the
        clusters now, the map as a callable that builds it."""
        if method == "mds-map":
            with clock("mds"):
                local = mds_map(sub)
            out_clusters.append(comp)
            return local
        if method == "patch-sync":
            sub_sigma = np.broadcast_to(sig, d.shape)[np.ix_(comp, comp)]
            with clock("coldstart"):
                local, cs = patch_sync_map(sub, sub_sigma, rng=rng)
                for retry in range(1, COLDSTART_RETRIES + 1):
                    if cs.get("placed", len(comp)) >= ENOUGH_PLACED * len(comp):
                        break
                    # stuck: the patches' random rigidity draws decide which weak patch is
                    # kept, and one kept can stall the growth — other draws, the best kept
                    again, cs2 = patch_sync_map(sub, sub_sigma, rng=np.random.default_rng([seed, retry]))
                    if cs2.get("placed", 0) > cs.get("placed", 0):
                        local, cs = again, {**cs2, "retries": retry}
            info.setdefault("coldstart", []).append({k: v for k, v in cs.items() if k not in ("weak_joins", "late")})
            method_weak[:] = cs.get("weak_joins", [])
            method_hard[0] = cs.get("late")
            out_clusters.append(comp)
            return local
        if method == "mds-map-p":
            with clock("patches"):
                local, patches, common = mds_map_p(sub, rng=rng, sigma=float(np.mean(sig)))
            out_clusters.extend(comp[p] for p in patches)
            out_public.extend(comp[c] for c in common)
            return local
        if method == "paper":
            with clock("paper"):
                pm = paper_map(sub, opts, random_state=seed)
            info["k"].append(pm.info["k"])
            info.setdefault("paper", []).append(pm.info)
            out_clusters.extend(comp[pm.labels == c] for c in range(int(pm.labels.max()) + 1))
            out_public.extend(comp[s] for s in pm.public_nodes)
            return pm.positions.copy()
        k = FIX_K if (method == "proposed-fix" and opts.clusters == "auto") else opts.clusters
        with clock("clustering"):
            w = gaussian_similarity(sub, sigma=opts.kernel_sigma)
            labels, cinfo = spectral_clusters(
                sub, similarity=w, k=k, min_cluster_size=opts.min_cluster_size, random_state=seed
            )
            labels = complement_membership(labels, sub, min_cluster_size=opts.min_cluster_size)
            tree = merge_tree(labels, w)
        info["k"].append(int(cinfo["k"]))
        out_clusters.extend(comp[labels == c] for c in range(int(labels.max()) + 1))

        def merged() -> NDArray[np.float64]:
            with clock("merge"):
                outcome = merge_cluster_maps(
                    sub,
                    labels,
                    tree,
                    lambda sets: cluster_maps(sub, sets),
                    per_side=opts.public_per_side,
                    planarity_tol=opts.planarity_tol,
                    reflection=opts.allow_reflection,
                )
            info["degenerate_merges"] = int(info["degenerate_merges"]) + outcome.degenerate
            out_public.extend(comp[s] for s in outcome.public_nodes)
            return outcome.positions.copy()

        return merged if lazy else merged()

    method_weak: list[NDArray[np.intp]] = []  # groups the patch-sync method joined weakly
    method_hard: list[NDArray[np.bool_] | None] = [None]  # the nodes its growth placed late
    second = np.full((n, 3), np.nan)  # a second cold start's refined map, in the map's frame
    weak_groups: list[NDArray[np.intp]] = []  # the same, of the kept starts, in L-indices
    threads = nullcontext() if opts.blas_threads is None else _threadpools().limit(limits=opts.blas_threads)
    with threads:
        with clock("components"):
            comps, _ = rigid_components(measured_mask(d), rng=rng)
        for comp in comps:
            sub = d[np.ix_(comp, comp)]
            method_weak.clear()
            method_hard[0] = None
            n_comp = comp.size
            lazy = (
                opts.refine
                and method in ("proposed", "proposed-fix")
                and n_comp > SMALL_SWARM
                and np.isfinite(sub).sum() - n_comp < SPARSE_DENSITY * n_comp * (n_comp - 1)
            )
            made = method_map(sub, comp, lazy=lazy)
            later = made if callable(made) else None
            local = np.full((n_comp, 3), np.nan) if later is not None else made
            if opts.refine:
                with clock("refine"):
                    local, rinfo = _refine_component(
                        sub,
                        local,
                        sigma=sig if sig.ndim == 0 else sig[np.ix_(comp, comp)],
                        loss=opts.loss,
                        huber_scale=opts.huber_scale,
                        clock=clock,
                        method=method,
                        rng=rng,
                        weak_joins=list(method_weak),
                        hard_method=method_hard[0],
                        method_later=later,
                    )
                    weak_groups.extend(comp[g] for g in rinfo.pop("weak_joins", []))
                    second[comp] = rinfo.pop("second_map")
                    info["refine"].append(rinfo)
            positions[comp] = local
        sig_full = np.broadcast_to(sig, d.shape)
        dependent = None
        if opts.refine:
            with clock("checks"):
                repaired, scan = _repair_mirrors(positions, d, sig_full, comps, opts)
                dependent, flips = _mirror_alternative(positions, d, sig_full, comps, opts, weak_groups, scan)
            info["mirror_repairs"] = repaired + flips
        verdict = check_solution(
            d, sig_full, positions, robust=opts.loss == "huber", rng=rng, refined=opts.refine,
            dependent=dependent, alternative=None if np.isnan(second).all() else second,
        )
        for stage, spent in verdict.timings.items():
            clock.t[stage] = clock.t.get(stage, 0.0) + spent
    unplaced = np.flatnonzero(np.isnan(positions).any(axis=1))
    result = LocalizationResult(
        positions=positions,
        clusters=out_clusters,
        public_nodes=out_public,
        components=comps,
        unplaced=unplaced,
        timings=dict(clock.t),
        method=method,
        info={**info, "status_reason": verdict.reason, "mirror_ambiguous": verdict.mirror_ambiguous,
              "misfit_nodes": verdict.misfit},
        status=verdict.status,
        position_cov=verdict.position_cov,
    )
    if opts.refine and (anchors is not None or altitudes is not None):
        blas = nullcontext() if opts.blas_threads is None else _threadpools().limit(limits=opts.blas_threads)
        with clock("anchored"), blas:
            result = with_anchors(result, d, sig_full, anchors=anchors, altitudes=altitudes,
                                  altitude_sigma=altitude_sigma, loss=opts.loss, huber_scale=opts.huber_scale,
                                  grow=opts.baro_growth)
    clock.t["total"] = time.perf_counter() - t_start
    result.timings.update(clock.t)
    return result
