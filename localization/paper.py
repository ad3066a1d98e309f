"""``method="paper"``: the paper's clustered pipeline exactly as printed.

Lei, Ping, Liang, Ding, Zhang, *Relative Localization of UAV Swarms in GNSS-Denied
Conditions*, §III. Each step, and where it comes from (section letters as the rest
of this package cites them; the paper's PDF is not in this repository, so its
equation numbers are not quoted here):

1. Similarity (§III-A): W_ij = exp(−d_ij²/(2σ²)) for every i, j — so W_ii = exp(0)
   = 1 as printed — and 0 where d_ij is not measured (d = ∞).
2. Normalized Laplacian (§III-A): printed Γ^{-1/2}(**D** − W)Γ^{-1/2}; run as
   Γ^{-1/2}(Γ − W)Γ^{-1/2}, Γ = diag(W 1) (**erratum E1**: with the range matrix D,
   which holds ∞ for every missing link, the printed formula has no finite value).
3. k by the largest eigengap of L_sym (§III-A), 2 ≤ k ≤ min(n // b, 20).
4. k-means on the rows of U_k, the k eigenvectors of the smallest eigenvalues, as
   they are (no row normalization) (§III-A).
5. Membership complement (§III-A): clusters smaller than b join the cluster with
   the smallest range to them; b = ``min_cluster_size``.
6. Merge order (§III-D): from the largest cluster C_r, the cluster of Adj(C_r) with
   the smallest range to the merged ones next (:func:`greedy_merge_order`); each
   merged pair shares public nodes, ``public_per_side`` (2) from each side, the
   nodes nearest the other cluster (the printed "smallest four elements of the range
   matrix", DESIGN.md §6.6), added to both clusters before completion.
7. Completion (§III-B): ALS on D itself, min Σ_Ω (D_ij − u_iᵀv_j)² + λ(‖U‖² + ‖V‖²),
   from a random start, and D̂ = U Vᵀ replaces the whole matrix, measured entries
   and diagonal included (:func:`~localization.completion.complete_as_printed`).
8. Classical MDS (§III-C) on D̂: B = −½ J (D̂∘D̂) J. Printed: "the eigenvectors of
   the three smallest eigenvalues" and P = U′Λ′; run with the three **largest** and
   P = U′Λ′^{1/2} (**erratum E2**: the printed form returns the noise subspace, not a
   map, DESIGN.md §6.2). B is not symmetric because U Vᵀ is not; its symmetric part
   ½(B + Bᵀ) is decomposed (**erratum E3**: an eigendecomposition into the real,
   orthogonal U′ and Λ′ the text uses exists only for a symmetric B).
9. Procrustes (§III-D): R = U Vᵀ from the SVD of the public nodes' cross-covariance
   (no determinant fix, so a reflection is admitted, DESIGN.md §6.5),
   t = mean(p_q) − R mean(p); the child's other nodes go to R p + t, and every
   shared node to ½(R p + t + p_q) (:func:`~localization.merge.merge_in_order`).

Parameters the paper leaves open (ours, named and defaulted in
:class:`~localization.options.LocalizeOptions`): the ALS rank (``completion_rank``,
default :data:`PAPER_RANK`), λ (``completion_lam``, on the matrix scaled to unit
RMS over Ω), K_max (``completion_max_iter``) and the ALS stopping tolerance 1e-3; the
k-means restarts (``kmeans_n_init``); the kernel width σ (``kernel_sigma``, default
the median measured range); the eigengap search's upper end. ``localize`` runs this,
like every method, on each rigid component of the measurement graph (ours).

:data:`DEVIATIONS` are the choices the errata-fixed ``"proposed"`` pipeline makes
differently; ``paper_deviations`` switches any of them on, alone or together (the
ablation study of docs/results.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .clustering import (
    complement_membership,
    gaussian_similarity,
    greedy_merge_order,
    merge_tree,
    spectral_clusters,
)
from .completion import complete_as_printed
from .deviations import DEVIATIONS
from .mds import classical_mds
from .merge import merge_in_order

if TYPE_CHECKING:
    from .options import LocalizeOptions

__all__ = ["DEVIATIONS", "PAPER_RANK", "PaperMap", "paper_cluster_map", "paper_map"]

PAPER_RANK = 5
"""ALS rank on D (ours: the paper gives none). Chosen by measurement among 2–8 (docs/results.md)."""

EDM_RANK = 5
"""Rank of D∘D for points in 3-D (DESIGN.md §5): the rank of the ``"edm"`` deviation."""

@dataclass(frozen=True)
class PaperMap:
    """Output of :func:`paper_map` for one (rigid) component.

    Attributes
    ----------
    positions : ndarray, shape (n, 3)
        The merged map; NaN rows for clusters that could not be merged.
    labels : ndarray of int, shape (n,)
        Cluster per node after the membership complement (0 = largest).
    public_nodes : list of ndarray of int
        Per merge, the shared nodes the fit used, in merge order.
    info : dict
        ``k`` (eigengap), ``order`` (the (parent, child) merges), ``failed``
        (clusters not merged), ``degenerate`` (shared sets enlarged, "borrow" only),
        ``deviations``.
    """

    positions: NDArray[np.float64]
    labels: NDArray[np.intp]
    public_nodes: list[NDArray[np.intp]]
    info: dict[str, object] = field(default_factory=dict)


def paper_cluster_map(
    d: NDArray[np.float64],
    *,
    rank: int,
    lam: float,
    max_iter: int,
    rng: np.random.Generator,
    deviations: frozenset[str] = frozenset(),
) -> NDArray[np.float64]:
    """One cluster's map: completion (step 7) then classical MDS (step 8), shape (n, 3)."""
    full = complete_as_printed(
        d,
        rank=EDM_RANK if "edm" in deviations else rank,
        lam=lam,
        max_iter=max_iter,
        rng=rng,
        squared="edm" in deviations,
        shortest_path_start="shortest-path-start" in deviations,
        keep_measured="keep-measured" in deviations,
    )
    sq = full**2
    # Erratum E3: the symmetric part of B = −½ J (D̂∘D̂) J, i.e. MDS of ½(D̂∘D̂ + (D̂∘D̂)ᵀ).
    return classical_mds(np.sqrt(0.5 * (sq + sq.T)))


def paper_map(
    d: NDArray[np.float64],
    options: LocalizeOptions,
    *,
    random_state: int = 0,
) -> PaperMap:
    """The paper's clustered map of one connected range matrix, steps 1–9 above.

    Parameters
    ----------
    d : ndarray, shape (n, n)
        Symmetric ranges in metres, ``np.inf`` = missing, zero diagonal.
    options : LocalizeOptions
        Uses ``clusters``, ``min_cluster_size``, ``kernel_sigma``, ``public_per_side``,
        ``planarity_tol`` (with "borrow"), ``completion_rank`` (None =
        :data:`PAPER_RANK`), ``completion_lam``, ``completion_max_iter``,
        ``kmeans_n_init`` and ``paper_deviations``.
    random_state : int
        Seeds k-means and the ALS starts.

    Returns
    -------
    PaperMap
    """
    dev = frozenset(options.paper_deviations)
    rng = np.random.default_rng(random_state)
    w = gaussian_similarity(d, sigma=options.kernel_sigma, zero_diagonal="zero-diagonal" in dev)
    labels, cinfo = spectral_clusters(
        d,
        similarity=w,
        k=options.clusters,
        min_cluster_size=options.min_cluster_size,
        random_state=random_state,
        normalize_rows="row-normalize" in dev,
        n_init=options.kmeans_n_init,
    )
    labels = complement_membership(labels, d, min_cluster_size=options.min_cluster_size)
    if "mst-order" in dev:
        order = merge_tree(labels, w)
    else:
        order = greedy_merge_order(labels, d)
    rank = PAPER_RANK if options.completion_rank is None else options.completion_rank

    def maps(sets: list[NDArray[np.intp]]) -> list[NDArray[np.float64]]:
        return [
            paper_cluster_map(
                d[np.ix_(s, s)],
                rank=rank,
                lam=options.completion_lam,
                max_iter=options.completion_max_iter,
                rng=rng,
                deviations=dev,
            )
            for s in sets
        ]

    outcome = merge_in_order(
        d,
        labels,
        order,
        maps,
        per_side=options.public_per_side,
        average_shared="keep-parent" not in dev,
        reflection="so3" not in dev,
        borrow="borrow" in dev,
        planarity_tol=options.planarity_tol,
    )
    return PaperMap(
        positions=outcome.positions,
        labels=labels,
        public_nodes=outcome.public_nodes,
        info={
            "k": int(cinfo["k"]),
            "order": order,
            "failed": outcome.failed,
            "degenerate": outcome.degenerate,
            "deviations": sorted(dev),
        },
    )
