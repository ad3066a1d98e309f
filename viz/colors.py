"""Colours shared by the Rerun recording and the matplotlib figures.

The same cluster gets the same colour in the live viewer and in the PNGs.
Colours are ``uint8`` RGB rows, shape ``(n, 3)``.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps

__all__ = [
    "ANCHOR_RGB",
    "ERROR_RGB",
    "PUBLIC_RGB",
    "RESIDUAL_CMAP",
    "SERIES_RGB",
    "STATUS_RGB",
    "TRACK_RGB",
    "TRUTH_RGB",
    "UNCERTAINTY_RGBA",
    "UNCLUSTERED_RGB",
    "cluster_colors",
    "residual_colors",
]

TRUTH_RGB = (170, 170, 170)
PUBLIC_RGB = (255, 215, 0)
ERROR_RGB = (25, 25, 25)  # black: no cluster colour is near it
TRACK_RGB = (150, 150, 175)  # pale: a trail is context, not data
UNCLUSTERED_RGB = (255, 255, 255)
ANCHOR_RGB = (20, 20, 20)
UNCERTAINTY_RGBA = (80, 80, 100, 170)

STATUS_RGB: dict[str, tuple[int, int, int]] = {
    "ambiguous": (255, 140, 0),  # a mirror twin or fold: two places fit
    "flexible": (170, 60, 220),  # placed, but free to move (not rigid)
    "unplaced": (220, 30, 30),  # not placed at all this round
}
"""Marker colour of a UAV by ``LocalizationResult.status`` (``"unique"`` is not marked)."""

SERIES_RGB: dict[str, tuple[int, int, int]] = {
    "rmse_raw_m": (31, 119, 180),
    "rmse_tracked_m": (255, 127, 14),
    "crlb_m": (110, 110, 110),
    "rmse_raw_anchor4_m": (44, 160, 44),
    "range_residual_rms_m": (31, 119, 180),
    "range_residual_max_m": (214, 39, 40),
    "total_ms": (110, 110, 110),
    "localize_ms": (31, 119, 180),
    "track_ms": (255, 127, 14),
    "score_ms": (44, 160, 44),
    "record_ms": (214, 39, 40),
    "links_received": (31, 119, 180),
    "rejected_packets": (214, 39, 40),
    "localized_fraction": (44, 160, 44),
    "ambiguous_fraction": (255, 140, 0),
    "packet_loss": (214, 39, 40),
}
"""Fixed colours of the station's series, so a plot's title can name them."""

RESIDUAL_CMAP = "RdYlGn_r"
"""Green (residual 0) → yellow → red (residual ≥ scale)."""

# tab10 then the light half of tab20: 20 distinguishable colours before repeating.
_CLUSTER_TABLE = np.vstack(
    [
        np.asarray(colormaps["tab10"].colors)[:, :3],
        np.asarray(colormaps["tab20"].colors)[1::2, :3],
    ]
)


def cluster_colors(n: int) -> np.ndarray:
    """Colours of clusters ``0 … n-1``; shape ``(n, 3)`` uint8, cycling after 20."""
    idx = np.arange(int(n)) % len(_CLUSTER_TABLE)
    return np.round(_CLUSTER_TABLE[idx] * 255).astype(np.uint8)


def residual_colors(residuals_m: np.ndarray, *, scale_m: float) -> np.ndarray:
    """Colour of each range residual on a fixed scale.

    Parameters
    ----------
    residuals_m : (n,) float
        Absolute range residuals ``|‖p_i − p_j‖ − r_ij|`` in metres.
    scale_m : float
        Residual shown fully red; larger values saturate. A fixed scale keeps
        colours comparable across rounds.

    Returns
    -------
    (n, 3) uint8
    """
    frac = np.clip(np.asarray(residuals_m, dtype=float) / scale_m, 0.0, 1.0)
    rgba = colormaps[RESIDUAL_CMAP](frac)
    return np.round(np.asarray(rgba)[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
