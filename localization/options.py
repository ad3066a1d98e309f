"""``LocalizeOptions``: every algorithmic choice of :func:`localization.localize`, validated once.

One frozen object carries the options from a scenario's ``[localization]`` section, the
ground station and the studies to :func:`localize`, so the names and their checks live
here only. Data that belong to a call — the ranges, their σ, the seed — stay arguments
of :func:`localize`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from swarmloc.errors import ConfigError
from swarmloc.validate import check_bool, check_choice, check_int, invalid, is_int

from .completion import COMPLETIONS, DEFAULT_MAX_ITER
from .deviations import DEVIATIONS
from .refine import LOSSES

__all__ = ["METHODS", "METHOD_LABELS", "LocalizeOptions"]

METHODS = ("paper", "proposed", "proposed-fix", "mds-map", "mds-map-p", "patch-sync")

METHOD_LABELS: dict[str, str] = {
    "paper": "paper (as printed)",
    "proposed": "proposed (errata fixed)",
    "proposed-fix": "proposed-Fix k=6 (errata fixed)",
    "mds-map": "MDS-MAP",
    "mds-map-p": "MDS-MAP(P)",
    "patch-sync": "patch synchronization (ours)",
}
"""What each method is, for every place a user reads it (CSV, figures, docs, CLI)."""


@dataclass(frozen=True)
class LocalizeOptions:
    """Options of :func:`localization.localize` (DESIGN.md §3).

    Attributes
    ----------
    method : {"paper", "proposed", "proposed-fix", "mds-map", "mds-map-p", "patch-sync"}
        "paper": the algorithm as printed (:mod:`localization.paper`); "proposed":
        the same pipeline with the errata of DESIGN.md §6 fixed ("-fix": k = 6);
        "patch-sync" (ours): local maps of small globally rigid patches, orientations
        synchronized at once, grown by merges and trilateration
        (:mod:`localization.coldstart`), the cold start for flat, wide swarms.
    clusters : "auto" or int
        k for the clustered methods: "auto" = eigengap ("proposed-fix": 6).
    min_cluster_size : int
        b, the membership-complement threshold (>= 4).
    refine : bool
        Global weighted least-squares refinement on all measured ranges.
    completion : {"edm", "als-d"}
        Cluster completion of "proposed" (:mod:`localization.completion`); "paper"
        always runs ALS on D as printed.
    completion_rank, completion_lam, completion_max_iter
        ALS rank (None = 5; "paper": :data:`localization.paper.PAPER_RANK`), ridge λ
        (on the unit-RMS matrix), K_max — none of them given by the paper.
    kmeans_n_init : int
        k-means restarts of "paper" (ours: the paper gives none; "proposed" uses 1).
    paper_deviations : tuple of str
        Deviations from the printed algorithm switched on in "paper", from
        :data:`localization.paper.DEVIATIONS` (the ablation study); empty = as printed.
    public_per_side : int
        Public nodes per side of a merged cluster pair (the paper: 2).
    planarity_tol : float
        Shared-node sets thinner than this are degenerate for the merge.
    allow_reflection : bool
        Procrustes merge over O(3) (DESIGN.md §6.5, as the printed R = U Vᵀ); False =
        SO(3) only, which neither the paper as printed nor ours does.
    kernel_sigma : float or None
        Gaussian-kernel width of the similarity, metres (None: median measured range).
    loss : {"linear", "huber"}
        Refinement loss; "huber" for NLoS outliers.
    huber_scale : float
        Huber threshold in units of the range σ.
    baro_growth : bool
        With baro altitudes: claim, and place, UAVs that ranges to >= 3 claimed
        neighbours plus their altitude determine (:mod:`localization.anchored`), grown
        outwards from the claimed UAVs. Off by default: it trusts the claimed UAVs, so on
        graphs where the relative checks miss a fold it grows the fold too (docs/geometry.md).
    blas_threads : int or None
        BLAS/OpenMP threads during the call, restored afterwards; None leaves the
        process setting (on this 2-core machine one thread is fastest: spin-waiting
        BLAS threads cost more than they gain on these matrix sizes).
    """

    method: str = "proposed"
    clusters: int | str = "auto"
    min_cluster_size: int = 4
    refine: bool = True
    completion: str = "edm"
    completion_rank: int | None = None
    completion_lam: float = 1e-2
    completion_max_iter: int = DEFAULT_MAX_ITER
    kmeans_n_init: int = 10
    paper_deviations: tuple[str, ...] = ()
    public_per_side: int = 2
    planarity_tol: float = 0.05
    allow_reflection: bool = True
    kernel_sigma: float | None = None
    loss: str = "linear"
    huber_scale: float = 1.345
    baro_growth: bool = False
    blas_threads: int | None = 1

    def __post_init__(self) -> None:
        check_choice("method", self.method, METHODS)
        k = self.clusters
        if not (k == "auto" or (is_int(k) and k >= 1)):
            raise invalid("clusters", "'auto' or an int >= 1", k)
        if not is_int(self.min_cluster_size) or self.min_cluster_size < 4:
            raise invalid("min_cluster_size", "an int >= 4 (a 3-D map needs 4)", self.min_cluster_size)
        check_bool("refine", self.refine)
        check_choice("completion", self.completion, COMPLETIONS)
        if self.completion_rank is not None and not (is_int(self.completion_rank) and self.completion_rank >= 1):
            raise invalid("completion_rank", "None or an int >= 1", self.completion_rank)
        if not (isinstance(self.completion_lam, float | int) and self.completion_lam >= 0):
            raise invalid("completion_lam", "a float >= 0", self.completion_lam)
        check_int("completion_max_iter", self.completion_max_iter, lo=1)
        check_int("kmeans_n_init", self.kmeans_n_init, lo=1)
        if not isinstance(self.paper_deviations, tuple) or not set(self.paper_deviations) <= set(DEVIATIONS):
            raise invalid("paper_deviations", f"a tuple of names from {sorted(DEVIATIONS)}", self.paper_deviations)
        if self.paper_deviations and self.method != "paper":
            raise ConfigError(
                f"paper_deviations apply to method 'paper' only; got {self.paper_deviations!r} "
                f"with method {self.method!r}"
            )
        check_int("public_per_side", self.public_per_side, lo=1)
        if not (isinstance(self.planarity_tol, float | int) and 0 <= self.planarity_tol < 1):
            raise invalid("planarity_tol", "a float in [0, 1)", self.planarity_tol)
        if self.kernel_sigma is not None and not (
            isinstance(self.kernel_sigma, float | int) and np.isfinite(self.kernel_sigma) and self.kernel_sigma > 0
        ):
            raise invalid("kernel_sigma", "None or finite metres > 0", self.kernel_sigma)
        check_choice("loss", self.loss, LOSSES)
        if not (isinstance(self.huber_scale, float | int) and np.isfinite(self.huber_scale) and self.huber_scale > 0):
            raise invalid("huber_scale", "> 0 (units of σ)", self.huber_scale)
        check_bool("baro_growth", self.baro_growth)
        if self.blas_threads is not None and not (is_int(self.blas_threads) and self.blas_threads >= 1):
            raise invalid("blas_threads", "None or an int >= 1", self.blas_threads)

    def updated(self, **changes: object) -> LocalizeOptions:
        """A copy with some options changed (validated); unknown names are an error."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ConfigError(f"localize got unknown option(s) {unknown}; allowed: {sorted(known)}")
        return replace(self, **changes) if changes else self
