from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmloc.errors import SwarmlocError
from viz import figures

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 5_000  # a blank canvas of this size is far smaller than a drawn one


def test_rmse_vs_retention_draws_every_curve_and_the_crlb(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    ret = np.linspace(0.2, 1.0, 9)
    curves = {
        m: rng.uniform(1, 50, ret.size)
        for m in ["proposed", "proposed-fix", "mds-map", "mds-map-p"]
    }
    curves["mds-map"][0] = np.nan  # a failed point is a gap, not an error
    path = tmp_path / "out" / "fig4.png"
    fig = figures.plot_rmse_vs_retention(
        ret,
        curves,
        crlb=0.4 / np.sqrt(ret),
        spread={"proposed": [curves["proposed"] * 0.8, curves["proposed"] * 1.2]},
        path=path,
    )
    _assert_png(path)
    (ax,) = fig.axes
    assert [ln.get_label() for ln in ax.get_lines()] == [*curves, "CRLB"]
    assert ax.get_yscale() == "log"


def test_rmse_heatmaps_one_panel_per_method(tmp_path: Path, rng: np.random.Generator) -> None:
    ret, sizes = np.linspace(0.2, 1.0, 5), [20, 50, 100, 200]
    grids = {
        m: rng.uniform(0.5, 40, (4, 5)) for m in ["proposed", "mds-map", "refined", "mds-map-p"]
    }
    grids["refined"][0, 0] = np.nan
    path = tmp_path / "fig5.png"
    fig = figures.plot_rmse_heatmaps(ret, sizes, grids, path=path)
    _assert_png(path)
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_images()]
    assert [ax.get_title() for ax in panels] == list(grids)


def test_isac_has_ber_and_ranging_panels_with_theory_lines(tmp_path: Path) -> None:
    x = np.linspace(-20, 0, 11)
    ber = np.r_[
        np.logspace(-5, -1, 10), 0.0
    ]  # zero BER cannot sit on a log axis: dropped, no error
    path = tmp_path / "fig6.png"
    fig = figures.plot_isac(
        x,
        ber,
        np.linspace(0.4, 3, 11),
        ber_theory=np.logspace(-5, -1, 11),
        ranging_crlb_m=np.full(11, 0.37),
        path=path,
    )
    _assert_png(path)
    ax_ber, ax_rng = fig.axes
    assert len(ax_ber.get_lines()) == 2 and len(ax_rng.get_lines()) == 2
    assert ax_ber.get_yscale() == ax_rng.get_yscale() == "log"


def test_cluster_snapshot_has_membership_merged_and_per_cluster_panels(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    pos = rng.uniform(0, 1000, (30, 3))
    clusters = [np.arange(0, 12), np.arange(10, 22), np.arange(20, 30)]
    maps = [pos[c] - pos[c].mean(axis=0) for c in clusters]
    merged = pos + rng.normal(0, 10, pos.shape)
    merged[4] = np.nan
    path = tmp_path / "fig2.png"
    fig = figures.plot_cluster_snapshot(
        pos,
        clusters,
        public_nodes=[np.array([10, 11]), np.array([20, 21])],
        cluster_maps=maps,
        merged=merged,
        path=path,
    )
    _assert_png(path)
    assert len(fig.axes) == 2 + len(clusters)
    assert fig.axes[1].get_title() == "merged map (29/30 placed)"


def test_figures_reject_mismatched_shapes() -> None:
    with pytest.raises(SwarmlocError, match=r"curves\['a'\] must have shape \(3,\)"):
        figures.plot_rmse_vs_retention([0.2, 0.5, 1.0], {"a": [1.0, 2.0]})
    with pytest.raises(SwarmlocError, match=r"rmse\['a'\] must have shape \(2, 3\)"):
        figures.plot_rmse_heatmaps([0.2, 0.5, 1.0], [20, 50], {"a": np.ones((3, 2))})
    with pytest.raises(SwarmlocError, match="cluster_maps must have one map per cluster"):
        figures.plot_cluster_snapshot(np.zeros((4, 3)), [np.arange(4)], cluster_maps=[])


def test_ablation_one_bar_per_variant_and_retention(tmp_path: Path) -> None:
    table = {"printed": [400.0, 180.0], "printed + edm": [300.0, np.nan], "proposed": [30.0, 2.5]}
    path = tmp_path / "ablation.png"
    fig = figures.plot_ablation(table, [0.5, 0.8], path=path)
    _assert_png(path)
    (ax,) = fig.axes
    assert [t.get_text() for t in ax.get_yticklabels()] == list(table)
    assert sum(np.isfinite(p.get_width()) for p in ax.patches) == 5  # the NaN is no bar
    with pytest.raises(SwarmlocError, match=r"rmse\['printed'\] must have shape \(2,\)"):
        figures.plot_ablation({"printed": [1.0]}, [0.5, 0.8])


def test_timing_panels_per_model(tmp_path: Path) -> None:
    rows = [
        {"timing": t, "pilot_snr_db": s, "lock_probability": min(1.0, s / 20), "integer_error_rate": 0.01,
         "far_range_rmse_m": 3.0 / (1 + s), "range_crlb_m": 2.0 / (1 + s)}
        for t in ("waveform", "fast") for s in (0.0, 10.0, 20.0)
    ]
    path = tmp_path / "timing.png"
    fig = figures.plot_timing(rows, path=path)
    _assert_png(path)
    left, right = fig.axes
    assert len(left.get_lines()) == 4 and len(right.get_lines()) == 4  # 2 models + CRLB, 1.5 × CRLB
