"""Matplotlib figures of the experiments (paper Figs. 2–6), written as PNGs.

Figures are built on :class:`matplotlib.figure.Figure` directly, never through
``pyplot``: no display, no global figure registry to leak in long sweeps, and
the Agg renderer does the PNG. Each ``plot_*`` returns the figure and, given
``path``, also saves it (see :func:`save_figure`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from swarmloc.errors import SwarmlocError, describe
from viz import colors

__all__ = [
    "plot_ablation",
    "plot_cluster_snapshot",
    "plot_geometry",
    "plot_isac",
    "plot_motion",
    "plot_rmse_heatmaps",
    "plot_rmse_vs_retention",
    "plot_timing",
    "save_figure",
]

_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` (PNG unless the suffix says otherwise); return the path.

    Parent directories are created.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    return out


def _vector(values: object, name: str, length: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1 or (length is not None and arr.shape[0] != length):
        want = f"({length},)" if length is not None else "1-D"
        raise SwarmlocError(f"{name} must have shape {want}; got shape {arr.shape}")
    return arr


def _positive(values: np.ndarray) -> np.ndarray:
    """NaN where a log axis cannot show the value (<= 0 or non-finite)."""
    return np.where(np.isfinite(values) & (values > 0), values, np.nan)


def _finish(fig: Figure, path: str | Path | None) -> Figure:
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_rmse_vs_retention(
    retention: Sequence[float],
    curves: Mapping[str, Sequence[float]],
    *,
    crlb: Sequence[float] | None = None,
    spread: Mapping[str, Sequence[Sequence[float]]] | None = None,
    ylabel: str = "RMSE (m)",
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """RMSE against the range-retention ratio, one line per method (paper Fig. 4).

    Parameters
    ----------
    retention : (R,) float
        Retention ratios (fraction of pairs measured), x axis.
    curves : dict of label to (R,) float
        RMSE per retention for each method; NaN = no result (gap in the line).
    crlb : (R,) float, optional
        The bound, drawn as a dashed black line labelled "CRLB".
    spread : dict of label to (2, R) float, optional
        Lower and upper band (e.g. quartiles over trials) for some curves.
    ylabel, title : str
    path : str or Path, optional
        Save the PNG here.

    Returns
    -------
    matplotlib.figure.Figure
        One axes, log y; ``len(curves)`` method lines (+1 for the CRLB).
    """
    x = _vector(retention, "retention")
    if not curves:
        raise SwarmlocError("curves must hold at least one method; got none")
    # many curves: the legend goes beside the axes, where it hides none of them
    outside = len(curves) > 6
    fig = Figure(figsize=(9.6 if outside else 6.4, 4.8 if outside else 4.4), layout="constrained")
    ax = fig.add_subplot()
    palette = colors.cluster_colors(len(curves)) / 255.0
    for k, (label, values) in enumerate(curves.items()):
        y = _positive(_vector(values, f"curves[{label!r}]", len(x)))
        ax.plot(x, y, marker=_MARKERS[k % len(_MARKERS)], color=palette[k], label=label)
        if spread and label in spread:
            band = np.asarray(spread[label], dtype=float)
            if band.shape != (2, len(x)):
                raise SwarmlocError(
                    f"spread[{label!r}] must have shape (2, {len(x)}); got {band.shape}"
                )
            ax.fill_between(
                x, _positive(band[0]), _positive(band[1]), color=palette[k], alpha=0.15, lw=0
            )
    if crlb is not None:
        ax.plot(x, _positive(_vector(crlb, "crlb", len(x))), "k--", label="CRLB")
    ax.set_yscale("log")
    ax.set_xlabel("retention ratio")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if outside:
        ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    else:
        ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return _finish(fig, path)


def plot_rmse_heatmaps(
    retention: Sequence[float],
    sizes: Sequence[int],
    rmse: Mapping[str, np.ndarray],
    *,
    annotate: bool = True,
    cbar_label: str = "RMSE (m)",
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """RMSE over retention × swarm size, one heatmap per method (paper Fig. 5).

    Parameters
    ----------
    retention : (R,) float
        Columns.
    sizes : (S,) int
        Rows (swarm sizes L).
    rmse : dict of label to (S, R) float
        RMSE per (size, retention); NaN = no result (blank cell).
    annotate : bool
        Write the value in each cell.
    cbar_label, title : str
    path : str or Path, optional

    Returns
    -------
    matplotlib.figure.Figure
        One heatmap axes per method sharing one logarithmic colour scale, plus a colour bar.
    """
    x = _vector(retention, "retention")
    rows = _vector(sizes, "sizes")
    if not rmse:
        raise SwarmlocError("rmse must hold at least one method; got none")
    grids = {}
    for label, grid in rmse.items():
        g = _positive(np.asarray(grid, dtype=float))
        if g.shape != (len(rows), len(x)):
            raise SwarmlocError(
                f"rmse[{label!r}] must have shape ({len(rows)}, {len(x)}); got {g.shape}"
            )
        grids[label] = g
    finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()])
    lo, hi = (finite.min(), finite.max()) if finite.size else (1.0, 10.0)
    norm = LogNorm(vmin=lo, vmax=max(hi, lo * 1.0001))
    n = len(grids)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(4.2 * ncols + 1.0, 3.4 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    image = None
    for ax, (label, g) in zip(axes.flat, grids.items(), strict=False):
        image = ax.imshow(g, norm=norm, cmap="viridis", aspect="auto", origin="lower")
        ax.set_xticks(range(len(x)), [f"{v:g}" for v in x], fontsize="small")
        ax.set_yticks(range(len(rows)), [f"{int(v)}" for v in rows])
        ax.set_xlabel("retention ratio")
        ax.set_ylabel("swarm size L")
        ax.set_title(label)
        if annotate:
            for (i, j), v in np.ndenumerate(g):
                if np.isfinite(v):
                    ax.text(
                        j,
                        i,
                        f"{v:.3g}",
                        ha="center",
                        va="center",
                        fontsize="x-small",
                        color="white" if norm(v) < 0.6 else "black",
                    )
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.colorbar(image, ax=axes, label=cbar_label)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_isac(
    data_to_pilot_db: Sequence[float],
    ber: Sequence[float],
    ranging_rmse_m: Sequence[float],
    *,
    ber_theory: Sequence[float] | None = None,
    ranging_crlb_m: Sequence[float] | None = None,
    label: str = "simulated",
    extra: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """BER and ranging RMSE against the data/pilot power ratio (paper Fig. 6).

    Two panels side by side, both log y: left the measured BER with the
    theory line (QPSK, perfect CSI), right the ranging RMSE with the delay CRLB.

    Parameters
    ----------
    data_to_pilot_db : (P,) float
        x axis, dB.
    ber : (P,) float
        Measured bit error rate; 0 (no error seen) is left out of the log plot.
    ranging_rmse_m : (P,) float
        Measured ranging RMSE in metres.
    ber_theory : (P,) float, optional
    ranging_crlb_m : (P,) float, optional
        Square root of the delay CRLB, in metres.
    label : str
        Legend of the ``ber`` / ``ranging_rmse_m`` curves.
    extra : dict of label to ((P,) ber, (P,) ranging RMSE), optional
        Further receivers on the same axes (e.g. a data-aided estimator).
    title : str, optional
    path : str or Path, optional

    Returns
    -------
    matplotlib.figure.Figure
        Axes 0 = BER, axes 1 = ranging RMSE.
    """
    x = _vector(data_to_pilot_db, "data_to_pilot_db")
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    ax_ber, ax_rng = fig.subplots(1, 2)
    ax_ber.plot(x, _positive(_vector(ber, "ber", len(x))), "o-", label=label)
    if ber_theory is not None:
        ax_ber.plot(
            x,
            _positive(_vector(ber_theory, "ber_theory", len(x))),
            "k--",
            label="theory (perfect CSI)",
        )
    ax_ber.set_ylabel("bit error rate")
    ax_rng.plot(
        x,
        _positive(_vector(ranging_rmse_m, "ranging_rmse_m", len(x))),
        "s-",
        color="C0",
        label=label,
    )
    for k, (name, (ber_k, rmse_k)) in enumerate((extra or {}).items()):
        ax_ber.plot(x, _positive(_vector(ber_k, f"extra[{name!r}] ber", len(x))), "^-",
                    color=f"C{k + 1}", label=name)
        ax_rng.plot(x, _positive(_vector(rmse_k, f"extra[{name!r}] rmse", len(x))), "^-",
                    color=f"C{k + 1}", label=name)
    if ranging_crlb_m is not None:
        ax_rng.plot(
            x,
            _positive(_vector(ranging_crlb_m, "ranging_crlb_m", len(x))),
            "k--",
            label="delay CRLB",
        )
    seen = np.asarray(ber, dtype=float)
    seen = seen[np.isfinite(seen) & (seen > 0)]
    # Q(√SNR) falls to 1e-70 at high data power: show what a simulation can count
    ax_ber.set_ylim(bottom=max(1e-10, 0.1 * seen.min()) if seen.size else 1e-10)
    ax_rng.set_ylabel("ranging RMSE (m)")
    for ax in (ax_ber, ax_rng):
        ax.set_yscale("log")
        ax.set_xlabel("data/pilot power (dB)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def _points(values: object, name: str, rows: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or (rows is not None and arr.shape[0] != rows):
        want = f"({rows}, 3)" if rows is not None else "(n, 3)"
        raise SwarmlocError(f"{name} must have shape {want}; got shape {arr.shape}")
    return arr


def _label_axes(ax: object) -> None:
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def _scatter_clusters(
    ax: object, pos: np.ndarray, clusters: Sequence[np.ndarray], rgb: np.ndarray
) -> None:
    member = np.zeros(len(pos), dtype=bool)
    for k, idx in enumerate(clusters):
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        member[idx] = True
        p = pos[idx]
        ax.scatter(
            p[:, 0], p[:, 1], p[:, 2], s=18, color=rgb[k], label=f"cluster {k}", depthshade=False
        )
    if not member.all():
        p = pos[~member]
        ax.scatter(
            p[:, 0],
            p[:, 1],
            p[:, 2],
            s=18,
            facecolors="none",
            edgecolors="grey",
            label="no cluster",
            depthshade=False,
        )


def plot_cluster_snapshot(
    positions: np.ndarray,
    clusters: Sequence[np.ndarray],
    *,
    public_nodes: Sequence[np.ndarray] | None = None,
    cluster_maps: Sequence[np.ndarray] | None = None,
    merged: np.ndarray | None = None,
    max_cluster_panels: int = 12,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """3-D snapshot of cluster memberships, per-cluster maps and the merged map (paper Figs. 2/3).

    Parameters
    ----------
    positions : (L, 3) float
        Where to draw each UAV in the membership panel (truth in simulation).
    clusters : list of int arrays
        Members of each cluster (may overlap); colours match the Rerun recording.
    public_nodes : list of int arrays, optional
        Shared nodes, ringed in black in the membership panel.
    cluster_maps : list of (n_k, 3) float, optional
        Each cluster's local map (its own frame), ``len == len(clusters)`` and
        ``len(cluster_maps[k]) == len(clusters[k])``; one small panel each, up
        to ``max_cluster_panels``.
    merged : (L, 3) float, optional
        The merged global map (aligned to ``positions`` if it is truth), NaN
        rows = unplaced; drawn with grey lines to ``positions``.
    max_cluster_panels : int
        Most per-cluster panels drawn (the title says how many were left out).
    title : str, optional
    path : str or Path, optional

    Returns
    -------
    matplotlib.figure.Figure
        Axes 0 = memberships, then the merged map (if given), then the cluster maps.
    """
    pos = _points(positions, "positions")
    num = len(pos)
    for k, idx in enumerate(clusters):
        idx = np.asarray(idx).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= num):
            raise SwarmlocError(
                f"clusters[{k}] must hold indices in [0, {num}); got {describe(idx.tolist())}"
            )
    if cluster_maps is not None and len(cluster_maps) != len(clusters):
        raise SwarmlocError(
            f"cluster_maps must have one map per cluster ({len(clusters)}); got {len(cluster_maps)}"
        )
    rgb = colors.cluster_colors(max(len(clusters), 1)) / 255.0
    n_maps = min(len(cluster_maps), max_cluster_panels) if cluster_maps is not None else 0
    map_cols = min(max(n_maps, 1), 6)
    map_rows = math.ceil(n_maps / map_cols) if n_maps else 0
    top = 2 if merged is not None else 1
    fig = Figure(figsize=(11.0, 5.0 + 2.2 * map_rows), layout="constrained")
    grid = fig.add_gridspec(1 + map_rows, 6, height_ratios=[2.5] + [1.0] * map_rows)
    span = 6 // top
    ax_mem = fig.add_subplot(grid[0, 0:span], projection="3d")
    _scatter_clusters(ax_mem, pos, clusters, rgb)
    if public_nodes:
        pub = np.unique(
            np.concatenate([np.asarray(p, dtype=np.intp).reshape(-1) for p in public_nodes])
        )
        if pub.size:
            p = pos[pub]
            ax_mem.scatter(
                p[:, 0],
                p[:, 1],
                p[:, 2],
                s=70,
                facecolors="none",
                edgecolors="black",
                linewidths=1.2,
                label="public nodes",
                depthshade=False,
            )
    ax_mem.set_title(f"memberships ({len(clusters)} clusters)")
    _label_axes(ax_mem)
    ax_mem.legend(fontsize="x-small", loc="upper left", ncols=2)
    if merged is not None:
        est = _points(merged, "merged", num)
        ok = np.all(np.isfinite(est), axis=1)
        ax_mer = fig.add_subplot(grid[0, span:], projection="3d")
        ax_mer.scatter(
            est[ok, 0],
            est[ok, 1],
            est[ok, 2],
            s=14,
            color="C0",
            label="merged map",
            depthshade=False,
        )
        ax_mer.scatter(
            pos[:, 0],
            pos[:, 1],
            pos[:, 2],
            s=14,
            facecolors="none",
            edgecolors="grey",
            label="reference",
            depthshade=False,
        )
        for i in np.flatnonzero(ok):
            ax_mer.plot(*np.stack([est[i], pos[i]], axis=1), color="grey", lw=0.6)
        ax_mer.set_title(f"merged map ({int(ok.sum())}/{num} placed)")
        _label_axes(ax_mer)
        ax_mer.legend(fontsize="x-small", loc="upper left")
    for k in range(n_maps):
        local = _points(
            cluster_maps[k], f"cluster_maps[{k}]", len(np.asarray(clusters[k]).reshape(-1))
        )
        ax = fig.add_subplot(grid[1 + k // map_cols, k % map_cols], projection="3d")
        ax.scatter(local[:, 0], local[:, 1], local[:, 2], s=10, color=rgb[k], depthshade=False)
        ax.set_title(f"cluster {k} map (n={len(local)})", fontsize="small")
        ax.tick_params(labelsize=5)
    if cluster_maps is not None and len(cluster_maps) > n_maps:
        fig.text(
            0.99,
            0.01,
            f"{len(cluster_maps) - n_maps} more cluster maps not shown",
            ha="right",
            fontsize="small",
        )
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_geometry(rows: Sequence[Mapping[str, object]], path: str | Path | None = None) -> Figure:
    """The geometry study: each method against links per UAV, flat vs cube swarms.

    Four rows of panels (one column per geometry), per method: the median gauge-free
    RMSE of every placed UAV over the CRLB (what the paper reports), the median RMSE of
    the localized UAVs over the CRLB, the mean coverage (fraction localized), and the
    false-localization rate (localized UAVs outside max(3 m, 5 σ_pred)).

    Parameters
    ----------
    rows : sequence of dict
        The study's CSV rows: ``geometry``, ``method``, ``target_links_per_uav``,
        ``crlb_m``, ``rmse_gauge_free_m``, ``rmse_localized_over_crlb``, ``coverage``,
        ``false_rate``.
    path : str or Path, optional
        Save the PNG here.
    """
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    if not rows:
        raise SwarmlocError("rows must hold at least one trial; got none")
    geometries = list(dict.fromkeys(str(r["geometry"]) for r in rows))
    methods = list(dict.fromkeys(str(r["method"]) for r in rows))
    palette = colors.cluster_colors(len(methods)) / 255.0
    fig = Figure(figsize=(5.2 * len(geometries), 11.0), layout="constrained")
    axes = fig.subplots(4, len(geometries), squeeze=False, sharex=True)

    def placed_ratio(row: Mapping[str, object]) -> float:
        return float(row["rmse_gauge_free_m"]) / float(row["crlb_m"])  # type: ignore[arg-type]

    panels = (
        (placed_ratio, np.nanmedian, "RMSE / CRLB, all placed UAVs", True),
        (lambda row: float(row["rmse_localized_over_crlb"]), np.nanmedian, "RMSE / CRLB, localized UAVs", True),  # type: ignore[arg-type]
        (lambda row: float(row["coverage"]), np.nanmean, "fraction localized", False),  # type: ignore[arg-type]
        (lambda row: float(row["false_rate"]), np.nanmean, "false-localization rate", False),  # type: ignore[arg-type]
    )
    for c, geometry in enumerate(geometries):
        for r, (value, reduce, label, log) in enumerate(panels):
            ax = axes[r, c]
            for m, method in enumerate(methods):
                sel = [row for row in rows if row["geometry"] == geometry and row["method"] == method]
                xs = sorted({float(row["target_links_per_uav"]) for row in sel})  # type: ignore[arg-type]
                ys = []
                for x in xs:
                    vals = np.array([value(row) for row in sel if float(row["target_links_per_uav"]) == x])  # type: ignore[arg-type]
                    ys.append(reduce(vals) if np.isfinite(vals).any() else np.nan)
                y = np.asarray(ys, dtype=float)
                ax.plot(xs, _positive(y) if log else y, marker=_MARKERS[m % len(_MARKERS)], color=palette[m], label=method)
            if log:
                ax.set_yscale("log")
                ax.axhline(1.0, color="k", ls="--", lw=1)
                ax.yaxis.set_major_formatter(ScalarFormatter())
                ax.yaxis.set_minor_formatter(NullFormatter())
            elif r == 2:
                ax.set_ylim(-0.03, 1.03)
            else:
                top = max(ax.get_ylim()[1], 1e-3)
                ax.set_ylim(-0.03 * top, top)
            if r == 0:
                ax.set_title(f"{geometry} swarm")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
            if r == len(panels) - 1:
                ax.set_xlabel("links per UAV")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncols=len(methods), fontsize="small")
    return _finish(fig, path)


def plot_ablation(
    rmse: Mapping[str, Sequence[float]],
    retention: Sequence[float],
    *,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Ablation bars: one row per variant, one bar per retention, log RMSE axis.

    Parameters
    ----------
    rmse : dict of label to (R,) float
        Median RMSE of each variant at each retention (NaN: no bar).
    retention : (R,) float
    title : str, optional
    path : str or Path, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    x = _vector(retention, "retention")
    if not rmse:
        raise SwarmlocError("rmse must hold at least one variant; got none")
    labels = list(rmse)
    fig = Figure(figsize=(8.0, 0.42 * len(labels) + 1.4), layout="constrained")
    ax = fig.add_subplot()
    height = 0.8 / len(x)
    for j, r in enumerate(x):
        vals = _positive(np.array([_vector(rmse[m], f"rmse[{m!r}]", len(x))[j] for m in labels]))
        pos = np.arange(len(labels)) + (j - (len(x) - 1) / 2) * height
        ax.barh(pos, vals, height=height, color=f"C{j}", label=f"retention {r:g}")
        for p_, v in zip(pos, vals, strict=True):
            if np.isfinite(v):
                ax.text(v * 1.05, p_, f"{v:.3g}", va="center", fontsize="x-small")
    ax.set_yticks(range(len(labels)), labels, fontsize="small")
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("median gauge-free RMSE (m)")
    ax.grid(True, axis="x", which="both", alpha=0.3)
    ax.legend(fontsize="small", loc="lower right")
    if title:
        ax.set_title(title)
    return _finish(fig, path)


def plot_timing(
    rows: Sequence[Mapping[str, object]],
    *,
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Coarse acquisition per pilot SNR: lock probability and integer-error rate (left),
    ranging of the links beyond the delay wrap against the CRLB (right).

    Parameters
    ----------
    rows : list of dict
        :func:`scenarios.studies.timing_study` rows (keys ``timing``, ``pilot_snr_db``,
        ``lock_probability``, ``integer_error_rate``, ``far_range_rmse_m``,
        ``range_crlb_m``).
    title : str, optional
    path : str or Path, optional

    Returns
    -------
    matplotlib.figure.Figure
        Axes 0 = acquisition, axes 1 = ranging.
    """
    models = sorted({str(r["timing"]) for r in rows}, reverse=True)
    if not models:
        raise SwarmlocError("rows must hold at least one timing model; got none")
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    ax_l, ax_r = fig.subplots(1, 2)
    for k, model in enumerate(models):
        sel = sorted((r for r in rows if r["timing"] == model), key=lambda r: float(r["pilot_snr_db"]))
        snr = np.array([float(r["pilot_snr_db"]) for r in sel])
        style = "-" if k == 0 else "--"
        ax_l.plot(snr, [float(r["lock_probability"]) for r in sel], "o" + style, color="C0",
                  label=f"lock probability ({model})")
        ax_l.plot(snr, _positive(np.array([float(r["integer_error_rate"]) for r in sel])), "s" + style,
                  color="C1", label=f"P(integer error ≠ 0 | lock) ({model})")
        ax_r.plot(snr, _positive(np.array([float(r["far_range_rmse_m"]) for r in sel])), "o" + style,
                  color="C0", label=f"range RMSE, links 543–2000 m ({model})")
        if k == 0:
            ax_r.plot(snr, [float(r["range_crlb_m"]) for r in sel], "k--", label="delay CRLB")
            ax_r.plot(snr, [1.5 * float(r["range_crlb_m"]) for r in sel], "k:", label="1.5 × CRLB")
    ax_l.set_yscale("log")
    ax_l.set_ylim(1e-5, 1.5)
    ax_l.set_ylabel("probability")
    ax_r.set_yscale("log")
    ax_r.set_ylabel("ranging RMSE where detected (m)")
    for ax in (ax_l, ax_r):
        ax.set_xlabel("pilot SNR (dB)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="x-small")
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_motion(rows: Sequence[Mapping[str, object]], path: str | Path | None = None) -> Figure:
    """The motion study: RMSE over the CRLB against swarm size, per speed and variant.

    Parameters
    ----------
    rows : list of dict
        :func:`scenarios.motion_study.motion_study` rows (keys ``L``, ``speed_mps``,
        ``variant``, ``rmse_m``, ``crlb_m``).
    path : str or Path, optional

    Returns
    -------
    matplotlib.figure.Figure
        One panel per speed.
    """
    speeds = sorted({float(r["speed_mps"]) for r in rows})
    if not speeds:
        raise SwarmlocError("rows must hold at least one speed; got none")
    fig = Figure(figsize=(5.0 * len(speeds), 4.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(speeds), sharey=True))
    variants = ("snapshot", "timed", "compensated")
    for ax, speed in zip(axes, speeds, strict=True):
        for k, variant in enumerate(variants):
            sel = [r for r in rows if float(r["speed_mps"]) == speed and r["variant"] == variant]
            sizes = sorted({int(r["L"]) for r in sel})  # type: ignore[call-overload]
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all NaN: nothing localized
                ratio = [
                    float(np.nanmedian([float(r["rmse_m"]) / float(r["crlb_m"]) for r in sel if int(r["L"]) == n]))  # type: ignore[call-overload]
                    for n in sizes
                ]
            ax.plot(sizes, ratio, _MARKERS[k] + "-", label=variant)
            for n, q in zip(sizes, ratio, strict=True):
                if not np.isfinite(q):  # the fit claimed nothing: say so where the point would be
                    ax.annotate(f"{variant}: nothing localized", (n, 1.0), xytext=(-10, 12),
                                textcoords="offset points", ha="right", fontsize="small", color=f"C{k}")
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("UAVs L (a round lasts L × 57.9 µs)")
        ax.set_title(f"{speed:g} m/s, random headings")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("median RMSE / CRLB (localized UAVs)")
    axes[0].legend(fontsize="small", loc="upper left")
    return _finish(fig, path)
