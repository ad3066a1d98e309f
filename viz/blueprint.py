"""The default Rerun viewer layout of a swarmloc recording.

::

    ┌──────────────────────────────┬──────────────────────────────────┐
    │ Swarm                        │ Gauge-free RMSE, m   (accuracy)  │
    │  Spatial3DView origin=world  │ Latency, ms          (latency)   │
    │  (world/links hidden)        │ Residual, m │ Count  (residuals, network)
    │                              │ Fraction             (fractions) │
    │                              │ Clock, ns        │ skew, ppm     │  (clocks=True)
    │                              │ Events | Clock per UAV (tabs)    │
    └──────────────────────────────┴──────────────────────────────────┘
       column shares 3 : 2; time panel collapsed, following the last round

The blueprint and selection panels start collapsed, so the views get the
screen. There is no cluster-maps view: the station's result carries no
per-cluster local maps, and cluster memberships and public nodes are drawn in
the swarm view (``swarmloc experiment clusters`` records the paper's Figs. 2/3).
"""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb
from rerun.blueprint.archetypes import TextLogColumns
from rerun.blueprint.components import TextLogColumn

from swarmloc.errors import ConfigError, describe
from viz import paths

__all__ = ["default_blueprint", "eye_for_bounds"]


def eye_for_bounds(lower_m: np.ndarray, upper_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at target for an axis-aligned box.

    The eye sits above one corner, 1.2 box diagonals from the centre, so the
    whole box is in view with Z up and the vertical spread visible.

    Parameters
    ----------
    lower_m, upper_m : (3,) float
        Opposite corners of the scene box in metres.

    Returns
    -------
    position, look_target : (3,) float
    """
    lo = np.asarray(lower_m, dtype=float).reshape(-1)
    hi = np.asarray(upper_m, dtype=float).reshape(-1)
    if (
        lo.shape != (3,)
        or hi.shape != (3,)
        or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
    ):
        raise ConfigError(
            f"scene_bounds_m must be two finite 3-vectors (lower, upper); got {describe(lower_m)}, {describe(upper_m)}"
        )
    if np.any(hi <= lo):
        raise ConfigError(
            f"scene_bounds_m upper corner must exceed lower corner on every axis; got {lo.tolist()}, {hi.tolist()}"
        )
    centre = 0.5 * (lo + hi)
    diagonal = float(np.linalg.norm(hi - lo))
    direction = np.array([0.75, -1.0, 0.6])
    position = centre + 1.2 * diagonal * direction / np.linalg.norm(direction)
    return position, centre


def _series_title(title: str, names: tuple[str, ...]) -> str:
    """``"Accuracy, m — raw (blue) · CRLB (grey)"``: the legend in the title, off the data."""
    return f"{title} — " + " · ".join(names) if names else title


CLOCK_WINDOW_ROUNDS = 20
"""The clock plots show the last rounds only: the first round's σ (the a-priori skew,
~0.5 ppm) is thousands of times the settled one (~1e-4 ppm) and would flatten the rest."""


def _clock_series(origin: str, title: str, legend: rrb.PlotLegend) -> rrb.TimeSeriesView:
    """One clock plot: the estimate's RMS σ over the nodes and, with truth, its RMS error."""
    return rrb.TimeSeriesView(
        name=_series_title(title, ("σ blue", "error red")),
        origin=origin,
        plot_legend=legend,
        time_ranges=rrb.VisibleTimeRanges(
            timeline=paths.ROUND_TIMELINE,
            start=rrb.TimeRangeBoundary.cursor_relative(seq=-(CLOCK_WINDOW_ROUNDS - 1)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        ),
    )


def default_blueprint(
    *,
    scene_bounds_m: tuple[np.ndarray, np.ndarray] | None = None,
    error_scale: float = 1.0,
    track_history: int = 20,
    frame: str = "relative",
    clocks: bool = False,
) -> rrb.Blueprint:
    """The default layout: the swarm beside one plot per unit and the event log.

    Parameters
    ----------
    scene_bounds_m : (lower (3,), upper (3,)) or None
        Box the camera frames (e.g. the scenario cube, in the frame the estimate
        is logged in). ``None`` lets the viewer fit the camera to the data.
    error_scale : float
        Magnification of the error arrows and 3σ ellipsoids (named in the
        swarm view's title, so the picture is never read at the wrong scale).
    track_history : int
        Rounds of track steps shown as a trail (the visible time range of
        ``world/tracks``; every other entity shows its latest value).
    frame : str
        ``"ned"``: the accuracy plot holds errors in NED against the anchored CRLB
        (no fit), and is titled so; ``"relative"``: gauge-free errors.
    clocks : bool
        Add a row with the clock estimate (issue 15): offset σ and error in ns beside
        skew σ and error in ppm over the last ``CLOCK_WINDOW_ROUNDS`` rounds, and a tab
        beside the events with every UAV's offset as bars (``clocks/...``,
        :meth:`viz.recording.SwarmRecorder.log_clocks`).

    Returns
    -------
    rerun.blueprint.Blueprint

    Notes
    -----
    The measured links are hidden (an entity override, toggled in the
    blueprint panel): the first picture is the swarm, not its graph. Plot
    legends are off and the series' colours (``viz.colors.SERIES_RGB``) are
    named in each title instead, because an in-plot legend covers data at any
    corner; hovering a curve names it too.
    """
    eye = None
    if scene_bounds_m is not None:
        position, target = eye_for_bounds(*scene_bounds_m)
        eye = rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital,
            position=position,
            look_target=target,
            eye_up=(0.0, 0.0, 1.0),
        )
    scale = "" if error_scale == 1 else f" ×{error_scale:g}"
    swarm = rrb.Spatial3DView(
        name=(
            "Swarm — colour: cluster · gold: public node · grey: truth · "
            f"black arrow: error{scale} · rings: 3σ{scale} (legend in Events)"
        ),
        origin=paths.WORLD,
        eye_controls=eye,
        line_grid=rrb.LineGrid3D(visible=True),
        overrides={
            paths.WORLD_LINKS: rrb.EntityBehavior(visible=False),
            paths.WORLD_TRACKS: [
                rrb.VisibleTimeRanges(
                    timeline=paths.ROUND_TIMELINE,
                    start=rrb.TimeRangeBoundary.cursor_relative(seq=-(int(track_history) - 1)),
                    end=rrb.TimeRangeBoundary.cursor_relative(),
                )
            ],
        },
    )
    no_legend = rrb.PlotLegend(visible=False)

    def series(group: str, title: str, names: tuple[str, ...] = (), **kw: object) -> rrb.TimeSeriesView:
        unit = paths.METRIC_UNITS[group]
        head = title if unit in ("count", "fraction") else f"{title}, {unit}"
        return rrb.TimeSeriesView(
            name=_series_title(head, names),
            origin=f"{paths.METRICS}/{group}",
            plot_legend=no_legend,
            **kw,  # type: ignore[arg-type]
        )

    events = rrb.TextLogView(
        name="Events",
        origin=paths.EVENTS,
        # the entity path says nothing here (all are events): its width goes to the text
        columns=TextLogColumns(
            text_log_columns=[
                TextLogColumn("LogLevel"),
                TextLogColumn("Body"),
                TextLogColumn("EntityPath", visible=False),
            ]
        ),
    )
    right = rrb.Vertical(
        series(
            "accuracy",
            "NED RMSE (no fit)" if frame == "ned" else "Gauge-free RMSE",
            ("raw (blue)", "tracked (orange)", "anchored CRLB (grey)" if frame == "ned" else "CRLB (grey)"),
        ),
        series("latency", "Latency", ("total (grey)", "localize (blue)", "track (orange)", "record (red)")),
        rrb.Horizontal(
            series("residuals", "Residual", ("rms blue", "max red")),
            series("network", "Count", ("links blue", "rejected red")),
        ),
        series(
            "fractions",
            "Fraction",
            ("UAVs localized (green)", "UAVs ambiguous (orange)", "reports lost (red)"),
            axis_y=rrb.ScalarAxis(range=(-0.02, 1.05)),
        ),
        *(
            [rrb.Horizontal(
                _clock_series(paths.CLOCKS_OFFSET, "Clock, ns", no_legend),  # the offset: a longer title is cut in half a column
                _clock_series(paths.CLOCKS_SKEW, "skew, ppm", no_legend),
            )]
            if clocks else []
        ),
        events if not clocks else rrb.Tabs(
            events,
            rrb.BarChartView(name="Clock offset per UAV, ns", origin=paths.CLOCKS_UAV_OFFSET, plot_legend=no_legend),
            active_tab=0,
        ),
        row_shares=[3, 2, 2, 2, *([2] if clocks else []), 3],
    )
    return rrb.Blueprint(
        rrb.Horizontal(swarm, right, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=paths.ROUND_TIMELINE, state="collapsed", play_state="following"),
    )
