"""The deviations of the errata-fixed pipeline from the paper's printed algorithm.

Named once here, so that :mod:`localization.options` can validate
``paper_deviations`` and :mod:`localization.paper` can switch them on.
"""

from __future__ import annotations

__all__ = ["DEVIATIONS"]

DEVIATIONS: dict[str, str] = {
    "edm": "ALS on D∘D at rank 5 instead of on D (DESIGN §6.3)",
    "shortest-path-start": "ALS started from the SVD of the shortest-path-filled matrix, not at random",
    "keep-measured": "measured entries kept, only missing ones filled (symmetric, zero diagonal)",
    "row-normalize": "rows of U_k scaled to unit length before k-means (Ng-Jordan-Weiss)",
    "zero-diagonal": "W_ii = 0 instead of exp(0) = 1",
    "mst-order": "merge along the maximum spanning tree of cluster affinity, breadth first",
    "keep-parent": "shared nodes keep the merged frame's coordinates (no averaging)",
    "borrow": "coplanar shared sets detected and enlarged with placed parent nodes (DESIGN §6.5)",
    "so3": "rotation-only Procrustes, det R = +1 (in neither pipeline; the printed R = UVᵀ reflects)",
}
"""Each deviation from the printed algorithm that :func:`paper_map` can switch on.
All but ``"so3"`` are what ``method="proposed"`` does instead."""
