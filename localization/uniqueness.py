"""Which UAVs a range graph determines uniquely: generic global rigidity in 3-D.

A rigid graph can still have several realizations with the same edge lengths: a UAV
on three links has a mirror twin (reflected through the plane of its neighbours), two
bodies hinged on three UAVs can fold about them. A framework is *globally rigid* when
its edge lengths fix it up to a rigid motion. For generic positions this is a property
of the graph, decided by an equilibrium stress (Connelly 2005; Gortler, Healy &
Thurston 2010): a stress ω (Σ_j ω_ij (p_i − p_j) = 0 at every node) gives the stress
matrix Ω (Ω_ij = −ω_ij, Ω_ii = Σ_j ω_ij), and a generic framework on n >= 5 nodes
in R³ is globally rigid iff some stress has rank Ω = n − 4. Every framework
equivalent to a generic one satisfies all of its stresses, so its coordinates lie in
the kernel K of Ω (for a generic stress, the smallest such kernel).

Per node: a set S of nodes is determined up to one rigid motion when every kernel
configuration restricted to S is an affine image of the generic placement q — that
is, K_S = [q_S 1] C for one 4 × k matrix C — because an affine map that keeps the
lengths of a body's (generic) edges is a congruence. A *body* is grown from a seed
of >= 5 nodes with that property by adding every node whose kernel row is the same
affine function of its position; the largest body is the uniquely localized part,
the others are determined only up to a discrete choice (ambiguous).

The test runs on a random placement, so it says what the graph can determine, not
how well the noisy data condition it (that is the Fisher information's job).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray

from swarmloc.errors import ConfigError

__all__ = [
    "STATUSES",
    "Uniqueness",
    "generically_globally_rigid",
    "globally_rigid_bodies",
    "stress_kernel",
    "trilaterable",
    "uniqueness",
]

STATUSES = ("unique", "ambiguous", "flexible", "unplaced")
MIN_BODY = 5
"""A seed body needs more nodes than an affine map of R³ has parameters per axis (4)."""
DENSE_MAX_NODES = 2500
"""Above this the kernel's dense eigendecomposition (n × n) is not attempted."""
_KERNEL_TOL = 1e-9
_AFFINE_TOL = 1e-6
_SEEDS_TRIED = 40


def _incidence(
    i: NDArray[np.intp], j: NDArray[np.intp], q: NDArray[np.float64], n: int
) -> scipy.sparse.csr_matrix:
    """Rigidity matrix R (E × 3n) of the placement q: row e = (q_i − q_j) at i, −(q_i − q_j) at j."""
    u = q[i] - q[j]
    e = i.size
    rows = np.repeat(np.arange(e), 6)
    cols = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1).ravel()
    vals = np.concatenate([u, -u], axis=1).ravel()
    return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(e, 3 * n))


def _random_stress(
    i: NDArray[np.intp], j: NDArray[np.intp], q: NDArray[np.float64], rng: np.random.Generator
) -> NDArray[np.float64] | None:
    """A random element of the stress space {ω : Rᵀω = 0}; None when the graph is flexible.

    ω = y − R x with x the least-squares solution of R x ≈ y: y projected onto the left
    null space of R. The gauge (rigid motions, R's null space) is fixed by pinning six
    coordinates of three nodes, which leaves R's column space unchanged for generic q.
    """
    n = q.shape[0]
    y = rng.standard_normal(i.size)
    if 3 * n - _PINNED.size <= DENSE_STRESS_COLUMNS:
        return _random_stress_dense(i, j, q, y)
    r = _incidence(i, j, q, n)
    keep = np.setdiff1d(np.arange(3 * n), _PINNED)
    rr = r[:, keep].tocsc()
    try:
        lu = scipy.sparse.linalg.splu((rr.T @ rr).tocsc())
        x = lu.solve(rr.T @ y)
    except (RuntimeError, np.linalg.LinAlgError):
        return None
    w = y - rr @ x
    if np.abs(r.T @ w).max() > 1e-6 * max(np.abs(w).max(), 1e-300):
        return None  # not an equilibrium: R was singular after pinning (flexible)
    return w


_PINNED = np.array([0, 1, 2, 4, 5, 8])
"""The gauge's pinned coordinates: node 0: x y z, node 1: y z, node 2: z."""
DENSE_STRESS_COLUMNS = 120
"""Up to this many free coordinates the stress is solved densely (SVD least squares)."""


def _random_stress_dense(
    i: NDArray[np.intp], j: NDArray[np.intp], q: NDArray[np.float64], y: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """:func:`_random_stress` of a small graph, without building R as a sparse matrix.

    The same numbers as the sparse formulation: R without the pinned columns as a
    dense array (its entries ±(q_i − q_j)), the same SVD least squares, and the two
    products accumulated as scipy's CSC products accumulate them — R x per row over
    the row's stored entries in column order, Rᵀω per coordinate over the links in
    order, each sum from +0 (bincount), one product per term.
    """
    n, e = q.shape[0], i.size
    u = q[i] - q[j]
    cols = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1)  # (e, 6)
    vals = np.concatenate([u, -u], axis=1)
    free = np.ones(3 * n, dtype=bool)
    free[_PINNED] = False
    col_of = np.cumsum(free) - 1  # a free coordinate's column in the pinned matrix
    dense = np.zeros((e, 3 * n))
    dense[np.arange(e)[:, None], cols] = vals
    dense = dense[:, free]
    try:
        x, _, rank, _ = scipy.linalg.lstsq(dense, y, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    if rank < dense.shape[1]:
        return None
    # R x: i < j, so a row's stored entries in column order are (i's three, j's three)
    stored = free[cols]
    acc = np.zeros(e)
    for k in range(6):
        term = vals[:, k] * x[np.where(stored[:, k], col_of[cols[:, k]], 0)]
        acc = np.where(stored[:, k], acc + term, acc)
    w = y - acc
    rtw = np.bincount(cols.ravel(), weights=(vals * w[:, None]).ravel(), minlength=3 * n)
    if np.abs(rtw).max() > 1e-6 * max(np.abs(w).max(), 1e-300):
        return None  # not an equilibrium: R was singular after pinning (flexible)
    return w


def stress_kernel(
    adjacency: NDArray[np.bool_], *, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Kernel of a generic stress matrix of the graph, and the generic placement used.

    Parameters
    ----------
    adjacency : ndarray of bool, shape (n, n)
        Symmetric link mask of a connected, rigid graph (diagonal ignored).
    rng : numpy.random.Generator

    Returns
    -------
    (kernel, q) or None
        ``kernel`` (n, k) orthonormal, k >= 4 (k == 4: globally rigid); ``q`` (n, 3)
        the random placement. None when the graph is not infinitesimally rigid at q or
        too large for the dense test (``DENSE_MAX_NODES``).
    """
    adj = np.asarray(adjacency, dtype=bool)
    n = adj.shape[0]
    if n > DENSE_MAX_NODES or n < 4:
        return None
    i, j = np.nonzero(np.triu(adj | adj.T, k=1))
    q = rng.standard_normal((n, 3))
    w = _random_stress(i, j, q, rng)
    if w is None:
        return None
    om = np.zeros((n, n))
    om[i, j] = -w
    om[j, i] = -w
    om[np.arange(n), np.arange(n)] = -om.sum(axis=1)
    lam, vec = np.linalg.eigh(om)
    scale = max(float(np.abs(lam).max()), 1e-300)
    kernel = vec[:, np.abs(lam) <= _KERNEL_TOL * scale]
    if kernel.shape[1] < 4:  # numerically lost an affine direction: take them explicitly
        aff = np.hstack([q, np.ones((n, 1))])
        kernel = np.linalg.qr(np.hstack([aff, kernel]))[0]
    return kernel, q


def generically_globally_rigid(adjacency: NDArray[np.bool_], *, rng: np.random.Generator | None = None) -> bool:
    """Whether a graph is generically globally rigid in 3-D (stress-kernel rank test).

    Complete graphs on <= 4 nodes are; any other graph on fewer than 5 nodes is not.
    """
    adj = np.asarray(adjacency, dtype=bool)
    adj = (adj | adj.T) & ~np.eye(adj.shape[0], dtype=bool)
    n = adj.shape[0]
    if n <= 4:
        return bool(adj.sum() == n * (n - 1))
    if (adj.sum(axis=1) < 4).any():  # a node on <= 3 links has a mirror twin
        return False
    out = stress_kernel(adj, rng=np.random.default_rng(0) if rng is None else rng)
    return out is not None and out[0].shape[1] == 4


def _k4_with(adj: NDArray[np.bool_], v: int) -> list[int] | None:
    nv = np.flatnonzero(adj[v])
    for a in nv:
        nva = nv[adj[a, nv]]
        for b in nva:
            nvab = nva[adj[b, nva]]
            if nvab.size:
                return [v, int(a), int(b), int(nvab[0])]
    return None


def trilaterable(adjacency: NDArray[np.bool_], seeds: int = 3) -> bool:
    """Sufficient test of generic global rigidity: a 4-clique grown by nodes with >= 4
    links into it covers the graph (a 4-clique is globally rigid, and a node on 4 links
    into a globally rigid body has one position: 4 generic spheres meet once)."""
    adj = np.asarray(adjacency, dtype=bool)
    deg = adj.sum(axis=1)
    for v in np.argsort(-deg, kind="stable")[:seeds]:
        k4 = _k4_with(adj, int(v))
        if k4 is None:
            continue
        body = np.zeros(adj.shape[0], dtype=bool)
        body[k4] = True
        links = adj[:, body].sum(axis=1)  # links into the body, raised as it grows
        while True:
            add = ~body & (links >= 4)
            if not add.any():
                break
            body |= add
            links += adj[:, add].sum(axis=1)
        if body.all():
            return True
    return False


def _affine_fit(
    kernel: NDArray[np.float64], aff: NDArray[np.float64], s: NDArray[np.intp]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least-squares affine map C with K_S ≈ aff_S C, and every node's relative misfit."""
    c, *_ = np.linalg.lstsq(aff[s], kernel[s], rcond=None)
    miss = np.linalg.norm(kernel - aff @ c, axis=1)
    return c, miss / max(float(np.abs(kernel).max()), 1e-300)


def _seed(
    kernel: NDArray[np.float64], aff: NDArray[np.float64], adj: NDArray[np.bool_], free: NDArray[np.bool_]
) -> NDArray[np.intp] | None:
    """A set of >= MIN_BODY free nodes whose kernel rows are one affine function of q."""
    deg = (adj & free[None, :]).sum(axis=1)
    deg[~free] = -1
    for v in np.argsort(-deg, kind="stable")[:_SEEDS_TRIED]:
        if deg[v] < MIN_BODY - 1:
            break
        s = np.flatnonzero((adj[v] | (np.arange(len(free)) == v)) & free)
        while s.size >= MIN_BODY:
            _, miss = _affine_fit(kernel, aff, s)
            worst = int(np.argmax(miss[s]))
            if miss[s[worst]] <= _AFFINE_TOL:
                return s
            s = np.delete(s, worst)
    return None


def globally_rigid_bodies(
    adjacency: NDArray[np.bool_], *, rng: np.random.Generator | None = None
) -> list[NDArray[np.intp]] | None:
    """Maximal sets of nodes determined up to one rigid motion, largest first.

    Parameters
    ----------
    adjacency : ndarray of bool, shape (n, n)
        A rigid, connected graph (one rigid component of the measurement graph).
    rng : numpy.random.Generator, optional

    Returns
    -------
    list of ndarray of int, or None
        Disjoint bodies of >= 5 nodes (ties: lowest index first); nodes in none are
        ambiguous. None when the test could not run (flexible at the random placement,
        or larger than ``DENSE_MAX_NODES``).
    """
    adj = np.asarray(adjacency, dtype=bool)
    adj = (adj | adj.T) & ~np.eye(adj.shape[0], dtype=bool)
    n = adj.shape[0]
    if n <= 4:
        return [np.arange(n)] if adj.sum() == n * (n - 1) else []
    out = stress_kernel(adj, rng=np.random.default_rng(0) if rng is None else rng)
    if out is None:
        return None
    kernel, q = out
    if kernel.shape[1] == 4:
        return [np.arange(n)]
    aff = np.hstack([q, np.ones((n, 1))])
    free = np.ones(n, dtype=bool)
    bodies: list[NDArray[np.intp]] = []
    while free.sum() >= MIN_BODY:
        seed = _seed(kernel, aff, adj, free)
        if seed is None:
            break
        _, miss = _affine_fit(kernel, aff, seed)
        body = np.flatnonzero(free & (miss <= _AFFINE_TOL))
        free[body] = False
        bodies.append(body)
    bodies.sort(key=lambda b: (-b.size, int(b[0])))
    return bodies


@dataclass(frozen=True)
class Uniqueness:
    """Per-node verdict of :func:`uniqueness` on one measurement graph.

    Attributes
    ----------
    status : ndarray of str, shape (L,)
        "unique" (in the main globally rigid body), "ambiguous" (rigidly attached to
        it but with a discrete alternative: a mirror twin, a fold about a hinge),
        "flexible" (in a rigid part that moves continuously against the main body, or
        in another connected part), "unplaced" (on < 3 links: no rigid part at all).
    reason : ndarray of str, shape (L,)
        One short phrase per node saying why.
    main : ndarray of int
        The main body (the largest globally rigid body of the largest rigid component).
    """

    status: NDArray[np.str_]
    reason: NDArray[np.str_]
    main: NDArray[np.intp]


def uniqueness(
    adjacency: NDArray[np.bool_],
    components: list[NDArray[np.intp]],
    *,
    rng: np.random.Generator | None = None,
) -> Uniqueness:
    """Classify every node of a measurement graph (see :class:`Uniqueness`).

    Parameters
    ----------
    adjacency : ndarray of bool, shape (L, L)
        Measured links.
    components : list of ndarray of int
        Rigid components, largest first (:func:`localization.rigidity.rigid_components`).
    rng : numpy.random.Generator, optional
    """
    adj = np.asarray(adjacency, dtype=bool)
    if adj.ndim != 2 or adj.shape[0] != adj.shape[1]:
        raise ConfigError(f"adjacency must be a square (L, L) bool array; got shape {adj.shape}")
    n = adj.shape[0]
    rng = np.random.default_rng(0) if rng is None else rng
    status = np.full(n, "unplaced", dtype="<U9")
    reason = np.full(n, "fewer than 3 links into any rigid part", dtype="<U64")
    main = np.arange(0)
    for c, comp in enumerate(components):
        status[comp] = "flexible"
        reason[comp] = "in a rigid part that can move against the main one"
        if c > 0:
            continue
        sub = adj[np.ix_(comp, comp)]
        # a 4-clique grown by UAVs with >= 4 links into it is globally rigid: the dense
        # graphs of compact swarms pass this at once and need no stress matrix
        bodies = [np.arange(comp.size)] if trilaterable(sub) else globally_rigid_bodies(sub, rng=rng)
        if bodies is None:
            # The test could not run (too large): only trilateration-grown certainty is
            # claimed — nodes on >= 4 links into the rest are not mirror-free in general,
            # so say so rather than guess.
            status[comp] = "ambiguous"
            reason[comp] = "global rigidity not tested (component too large)"
            continue
        status[comp] = "ambiguous"
        deg = sub.sum(axis=1)
        reason[comp] = np.where(
            deg <= 3,
            "on 3 links: a mirror twin fits them equally well",
            "rigid, but another realization fits its links (e.g. a fold about 3 UAVs)",
        )
        if bodies:
            main = comp[bodies[0]]
            status[main] = "unique"
            reason[main] = "globally rigid"
    return Uniqueness(status=status, reason=reason, main=main)
