"""Spectral clustering of the range graph, membership complement and public nodes.

The paper's §III-A: a Gaussian-kernel similarity on the measured ranges, the
normalized Laplacian, k chosen by the eigengap (or fixed), k-means on the spectral
embedding, then clusters smaller than b merged into a neighbour ("membership
complement"), and for every pair of clusters that will be merged two "public" nodes
from each side shared by both, so the two cluster maps can be aligned.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

from swarmloc.errors import ConfigError

from .mds import fix_signs

__all__ = [
    "cluster_gaps",
    "complement_membership",
    "gaussian_similarity",
    "greedy_merge_order",
    "merge_tree",
    "normalized_laplacian",
    "public_nodes",
    "spectral_clusters",
]


K_MAX_DEFAULT = 20


def gaussian_similarity(
    d: NDArray[np.float64], *, sigma: float | None = None, zero_diagonal: bool = True
) -> NDArray[np.float64]:
    """W_ij = exp(-d_ij² / (2σ²)) on measured links, 0 elsewhere and on the diagonal.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = missing.
    sigma : float, optional
        Kernel width in metres; default the median measured range.
    zero_diagonal : bool
        W_ii = 0 (ours, the usual affinity); False keeps the printed formula's
        W_ii = exp(0) = 1 (``method="paper"``).

    Returns
    -------
    ndarray, shape (n, n)
    """
    if sigma is None:
        vals = d[np.triu(np.isfinite(d), k=1)]
        sigma = float(np.median(vals)) if vals.size else 1.0
    if not np.isfinite(sigma) or sigma <= 0:
        raise ConfigError(f"sigma (kernel width) must be a finite float > 0 metres; got {sigma!r}")
    w = np.exp(d**2 / (-2.0 * sigma**2))  # exp(-inf) = 0 on unmeasured links
    if zero_diagonal:
        np.fill_diagonal(w, 0.0)
    return w


def normalized_laplacian(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """L_sym = Γ^{-1/2}(Γ - W)Γ^{-1/2} = I - Γ^{-1/2} W Γ^{-1/2}, Γ = diag(W 1).

    The paper prints Γ^{-1/2}(D - W)Γ^{-1/2} with D the range matrix (erratum DESIGN.md
    §6.1); the Laplacian's Γ is the degree matrix. Isolated nodes get a zero row/column
    of W Γ^{-1/2} (their L_sym diagonal is 1).
    """
    deg = w.sum(axis=1)
    inv_sqrt = np.zeros_like(deg)
    pos = deg > 0
    inv_sqrt[pos] = 1.0 / np.sqrt(deg[pos])
    return np.eye(w.shape[0]) - inv_sqrt[:, None] * w * inv_sqrt[None, :]


def spectral_clusters(
    d: NDArray[np.float64],
    *,
    similarity: NDArray[np.float64] | None = None,
    k: int | str = "auto",
    sigma: float | None = None,
    min_cluster_size: int = 4,
    k_max: int | None = None,
    random_state: int = 0,
    normalize_rows: bool = True,
    n_init: int = 1,
) -> tuple[NDArray[np.intp], dict[str, object]]:
    """Spectral clustering (Ng–Jordan–Weiss on L_sym) of a range graph.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = missing.
    similarity : ndarray, shape (n, n), optional
        Precomputed :func:`gaussian_similarity` (then ``sigma`` is not used).
    k : int or "auto"
        Number of clusters; "auto" takes the largest eigengap λ_{k+1} - λ_k over
        2 <= k <= k_max (the paper's rule; k = 1 is excluded, it would be no clustering).
    sigma : float, optional
        Kernel width, default the median measured range.
    min_cluster_size : int
        b; caps k at n // b.
    k_max : int, optional
        Upper end of the eigengap search, default min(n // b, 20) (the paper gives
        none; 20 keeps the partial eigendecomposition cheap at L = 1000).
    random_state : int
        Seed of scikit-learn's KMeans.
    normalize_rows : bool
        Scale each row of U_k to unit length before k-means (Ng–Jordan–Weiss, ours);
        False clusters the rows as they are, as the paper prints it.
    n_init : int
        k-means restarts (the best inertia is kept).

    Returns
    -------
    labels : ndarray of int, shape (n,)
        Cluster index per node, 0..k-1.
    info : dict
        ``k`` and the ``eigenvalues`` looked at.
    """
    n = d.shape[0]
    cap = max(1, n // min_cluster_size)
    k_hi = min(cap, k_max if k_max is not None else K_MAX_DEFAULT)
    w = gaussian_similarity(d, sigma=sigma) if similarity is None else similarity
    lap = normalized_laplacian(w)
    if k == "auto":
        m = min(n, k_hi + 1)
        lam, vec = _smallest_eigen(lap, m)
        if k_hi >= 2:
            gaps = np.diff(lam)[1:k_hi]
            kk = int(np.argmax(gaps)) + 2
        else:
            kk = 1
    elif isinstance(k, int | np.integer) and k >= 1:
        kk = int(min(k, cap))
        lam, vec = _smallest_eigen(lap, kk)
    else:
        raise ConfigError(f"clusters must be 'auto' or an int >= 1; got {k!r}")
    info: dict[str, object] = {"k": kk, "eigenvalues": lam}
    if kk == 1:
        return np.zeros(n, dtype=np.intp), info
    emb = fix_signs(vec[:, :kk])
    if normalize_rows:
        norms = np.linalg.norm(emb, axis=1, keepdims=True)
        emb = emb / np.where(norms > 0, norms, 1.0)
    from sklearn.cluster import KMeans  # lazy: keeps `import localization` light

    km = KMeans(n_clusters=kk, n_init=n_init, random_state=random_state).fit(emb)
    return _relabel(km.labels_), info


def _smallest_eigen(lap: NDArray[np.float64], m: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The m smallest eigenpairs of L_sym, ascending (LAPACK partial; Lanczos was no
    faster at L = 1000: the spectrum of a random swarm's graph is tightly clustered)."""
    return scipy.linalg.eigh(lap, subset_by_index=[0, m - 1])


def _relabel(labels: NDArray[np.intp]) -> NDArray[np.intp]:
    """Renumber clusters 0.. by decreasing size, then first member (deterministic)."""
    uniq, first, counts = np.unique(labels, return_index=True, return_counts=True)
    order = np.lexsort((first, -counts))
    mapping = np.empty(uniq.max() + 1, dtype=np.intp)
    mapping[uniq[order]] = np.arange(uniq.size)
    return mapping[labels]


def complement_membership(
    labels: NDArray[np.intp], d: NDArray[np.float64], *, min_cluster_size: int = 4
) -> NDArray[np.intp]:
    """Merge every cluster smaller than b into its nearest neighbour cluster.

    "Nearest" = the cluster holding the smallest measured range to any of its members
    (the paper's minimum inter-cluster range); a cluster with no measured link out
    joins the largest cluster. Smallest clusters are merged first.

    Returns
    -------
    ndarray of int, shape (n,)
        Relabelled 0.. by decreasing size.
    """
    lab = labels.copy()
    while True:
        ids, counts = np.unique(lab, return_counts=True)
        if ids.size <= 1 or counts.min() >= min_cluster_size:
            break
        small = ids[np.argmin(counts)]
        inside = lab == small
        sub = d[np.ix_(inside, ~inside)]
        if np.isfinite(sub).any():
            col = np.unravel_index(np.argmin(sub), sub.shape)[1]
            target = lab[~inside][col]
        else:
            others = ids != small
            target = ids[others][np.argmax(counts[others])]
        lab[inside] = target
    return _relabel(lab)


def merge_tree(
    labels: NDArray[np.intp], w: NDArray[np.float64]
) -> list[tuple[int, int]]:
    """Order in which cluster maps are merged: (parent, child) edges from cluster 0.

    Cluster 0 is the largest (the paper starts there). The tree is the maximum
    spanning tree of the inter-cluster affinity Σ W_ij, walked breadth-first, so each
    child is aligned to the neighbour it is most strongly linked to. Clusters with no
    link to the tree are left out (the caller reports them as unplaced).
    """
    k = int(labels.max()) + 1
    onehot = np.zeros((labels.size, k))
    onehot[np.arange(labels.size), labels] = 1.0
    aff = onehot.T @ w @ onehot
    np.fill_diagonal(aff, 0.0)
    if k == 1:
        return []
    # MST on "distance" 1/affinity = maximum spanning tree on affinity.
    dist = np.where(aff > 0, 1.0 / np.where(aff > 0, aff, 1.0), 0.0)
    tree = minimum_spanning_tree(dist)
    tree = tree + tree.T
    order, pred = breadth_first_order(tree, 0, directed=False, return_predecessors=True)
    return [(int(pred[c]), int(c)) for c in order[1:]]


def cluster_gaps(labels: NDArray[np.intp], d: NDArray[np.float64]) -> NDArray[np.float64]:
    """(k, k) smallest measured range between the members of every two clusters (inf: no link)."""
    k = int(labels.max()) + 1
    rows = np.stack([d[labels == a].min(axis=0) for a in range(k)])  # (k, n)
    gaps = np.stack([rows[:, labels == b].min(axis=1) for b in range(k)], axis=1)
    np.fill_diagonal(gaps, np.inf)
    return gaps


def greedy_merge_order(labels: NDArray[np.intp], d: NDArray[np.float64]) -> list[tuple[int, int]]:
    """The paper's merge order: from the largest cluster C_r, the adjacent cluster with
    the smallest range next (§III-D), as (parent, child) pairs in merge order.

    At each step every not-yet-merged cluster with a measured link to the merged
    ones is a candidate (Adj(C_r)); the one holding the smallest such range is
    merged next, and its parent is the merged cluster at the other end of that
    link (its public nodes are shared with that cluster). Ties go to the lower
    cluster index. Clusters never linked to the merged ones are left out.
    """
    gaps = cluster_gaps(labels, d)
    k = gaps.shape[0]
    merged = [0]
    order: list[tuple[int, int]] = []
    while len(merged) < k:
        rest = np.setdiff1d(np.arange(k), merged)
        sub = gaps[np.ix_(merged, rest)]
        if not np.isfinite(sub).any():
            break
        # smallest range first; among equal ranges the lowest child, then parent, index
        flat = np.lexsort((np.repeat(merged, rest.size), np.tile(rest, len(merged)), sub.ravel()))[0]
        p, c = merged[flat // rest.size], int(rest[flat % rest.size])
        order.append((int(p), c))
        merged.append(c)
    return order


def public_nodes(
    a: NDArray[np.intp], b: NDArray[np.intp], d: NDArray[np.float64], *, per_side: int = 2
) -> NDArray[np.intp]:
    """Public nodes of two adjacent clusters: ``per_side`` nodes from each side.

    Each side's candidates are ranked by their smallest measured range to the other
    cluster (the paper's "smallest elements of the range matrix", erratum §6.6);
    nodes with no link across come last, in index order.

    Parameters
    ----------
    a, b : ndarray of int
        Member indices of the two clusters.
    d : ndarray, shape (n, n)
        Symmetric ranges, ``np.inf`` = missing.

    Returns
    -------
    ndarray of int
        Sorted node indices (2·per_side of them when both clusters are big enough).
    """
    cross = d[np.ix_(a, b)]
    pick_a = a[np.lexsort((a, cross.min(axis=1)))[:per_side]]
    pick_b = b[np.lexsort((b, cross.min(axis=0)))[:per_side]]
    return np.sort(np.concatenate([pick_a, pick_b]))
