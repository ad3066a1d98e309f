"""Rerun recording of a swarm run: one call per polling round.

:class:`SwarmRecorder` owns a dedicated ``rerun.RecordingStream`` (never the
global one), so several recorders and tests do not interfere. The entity tree
and timelines are listed in :mod:`viz.paths`; the layout in :mod:`viz.blueprint`.

Frames: every position array given for one round (``estimate``, ``truth``,
``tracks``) must be in the same frame. When truth is known the caller passes the
estimate already aligned to truth (``localization.metrics.align``); otherwise
the raw estimate in its own arbitrary rigid frame. The world is drawn
right-handed with Z up.

A recording is valid (``rerun rrd verify`` passes) only once its stream is
closed. The recorder closes on ``close()``, on leaving its ``with`` block
(exception or not) and at interpreter exit; a caller with SIGINT/SIGTERM
handlers calls ``close()`` from them. A process killed without running any of
these (SIGKILL, default SIGTERM) leaves a file without its footer: ``rerun rrd
verify`` rejects it, ``rerun rrd verify --check-footers false`` still reads it.
"""

from __future__ import annotations

import atexit
import logging
import math
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr
from scipy.spatial.distance import cdist

from swarmloc.errors import ConfigError, RangeMatrixError, SwarmlocError, describe
from swarmloc.validate import check_int, check_real
from viz import colors, live, paths
from viz.blueprint import default_blueprint

__all__ = [
    "UNCLUSTERED_CLASS_ID",
    "MeasuredLinks",
    "SwarmRecorder",
    "cluster_class_ids",
    "measured_links",
]

logger = logging.getLogger(__name__)

UNCLUSTERED_CLASS_ID = 65535
"""Class id of a placed UAV that belongs to no cluster (class id k = cluster k)."""

_LEVELS = {
    "critical": rr.TextLogLevel.CRITICAL,
    "error": rr.TextLogLevel.ERROR,
    "warning": rr.TextLogLevel.WARN,
    "warn": rr.TextLogLevel.WARN,
    "info": rr.TextLogLevel.INFO,
    "debug": rr.TextLogLevel.DEBUG,
    "trace": rr.TextLogLevel.TRACE,
}

# Sizes in UI points (negative radii), so the picture reads the same for a
# 100 m and a 10 km swarm.
_R_ESTIMATE = -5.0
_R_TRUTH = -3.5
_R_PUBLIC = -9.0
_R_TRACK = -1.2
_R_ERROR = -1.2
_R_LINK = -0.8
_CLASS_BLOCK = 32  # annotation context grows in blocks of this many clusters

_RESIDUAL_RMS_KEY = "accuracy/range_residual_rms_m"
_RESIDUAL_MAX_KEY = "accuracy/range_residual_max_m"


def cluster_class_ids(num_uavs: int, clusters: Sequence[np.ndarray] | None) -> np.ndarray:
    """Class id per UAV: the index of the first cluster that holds it.

    Parameters
    ----------
    num_uavs : int
        L.
    clusters : list of int arrays, or None
        Node indices per cluster; clusters may overlap (public nodes).

    Returns
    -------
    (L,) uint16
        Cluster index, :data:`UNCLUSTERED_CLASS_ID` where no cluster holds the UAV.
    """
    ids = np.full(num_uavs, UNCLUSTERED_CLASS_ID, dtype=np.uint16)
    if clusters is None:
        return ids
    if len(clusters) >= UNCLUSTERED_CLASS_ID:
        raise SwarmlocError(
            f"clusters must number fewer than {UNCLUSTERED_CLASS_ID}; got {len(clusters)}"
        )
    # Reverse order so the lowest cluster index wins for shared nodes.
    for k in range(len(clusters) - 1, -1, -1):
        ids[_index_array(clusters[k], num_uavs, f"clusters[{k}]")] = k
    return ids


def _index_array(values: Any, num_uavs: int, name: str) -> np.ndarray:
    idx = np.asarray(values).reshape(-1)
    if idx.size == 0:
        return idx.astype(np.intp)
    if not np.issubdtype(idx.dtype, np.integer):
        raise SwarmlocError(f"{name} must hold integer UAV indices; got dtype {idx.dtype}")
    if idx.min() < 0 or idx.max() >= num_uavs:
        raise SwarmlocError(
            f"{name} must hold indices in [0, {num_uavs}); got {describe(idx.tolist())}"
        )
    return idx.astype(np.intp)


def _positions(values: Any, name: str, num_uavs: int | None) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or (num_uavs is not None and arr.shape[0] != num_uavs):
        want = f"({num_uavs}, 3)" if num_uavs is not None else "(L, 3)"
        raise SwarmlocError(
            f"{name} must have shape {want} (NaN rows = unplaced); got shape {arr.shape}"
        )
    return arr


def _placed(arr: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(arr), axis=1)


@dataclass(frozen=True)
class MeasuredLinks:
    """Measured pairs between placed UAVs and their range residuals after the fit.

    Attributes
    ----------
    i, j : (n,) int
        Pair indices, ``i < j``, ordered by (i, j).
    residual_m : (n,) float
        ``|‖p_i − p_j‖ − r_ij|``.
    drawn : (m,) int
        Indices into ``i``/``j`` of the pairs to draw, ``m <= max_links``.
    """

    i: np.ndarray
    j: np.ndarray
    residual_m: np.ndarray
    drawn: np.ndarray


def measured_links(estimate: np.ndarray, ranges: np.ndarray, *, max_links: int) -> MeasuredLinks:
    """Pairs with a measured range and both ends placed, with their residuals.

    Parameters
    ----------
    estimate : (L, 3) float
        Positions, NaN rows = unplaced.
    ranges : (L, L) float
        Measured ranges, ``inf``/NaN = missing. Ordered pairs measured both
        ways are averaged; a pair measured one way uses that measurement.
    max_links : int
        Most pairs in ``drawn``: above it, an evenly strided subset of the
        (i, j)-ordered pairs, so the choice is deterministic and spread over
        the whole swarm.

    Returns
    -------
    MeasuredLinks
    """
    est = np.asarray(estimate, dtype=float)
    num = est.shape[0]
    r = np.asarray(ranges, dtype=float)
    if r.shape != (num, num):
        raise RangeMatrixError(
            f"ranges must have shape ({num}, {num}) matching the estimate; got {r.shape}"
        )
    measured = np.isfinite(r)
    placed = _placed(est)
    mask = np.triu(measured | measured.T, k=1)
    mask &= placed[:, None]
    mask &= placed[None, :]
    # Flat indices and 1-D takes: cheaper than 2-D fancy indexing at large L.
    flat = np.flatnonzero(mask)
    i, j = np.divmod(flat, num)
    mirror = j * num + i
    r_flat, m_flat = r.ravel(), measured.ravel()
    r_ij, r_ji = r_flat.take(flat), r_flat.take(mirror)
    ok_ij, ok_ji = m_flat.take(flat), m_flat.take(mirror)
    r_pair = np.where(ok_ij & ok_ji, 0.5 * (r_ij + r_ji), np.where(ok_ij, r_ij, r_ji))
    pos = np.where(placed[:, None], est, 0.0)
    residual = np.abs(cdist(pos, pos).ravel().take(flat) - r_pair)
    if i.size > max_links:
        # Step (n-1)/(max_links-1) > 1, so the rounded indices are strictly increasing.
        drawn = np.linspace(0, i.size - 1, max_links).round().astype(np.intp)
    else:
        drawn = np.arange(i.size, dtype=np.intp)
    return MeasuredLinks(i=i, j=j, residual_m=residual, drawn=drawn)


class SwarmRecorder:
    """Rerun recording of a swarm run, one :meth:`log_round` per polling round.

    Parameters
    ----------
    application_id : str
        Rerun application id (groups recordings in the viewer).
    rrd_path : str or Path or None
        File to write (parent directories are created). None = live only.
    spawn : bool
        Stream to a native viewer on ``127.0.0.1:viewer_port``, starting one if
        none listens there. Without a display this is skipped with a warning.
    serve : bool
        Serve the recording over gRPC on ``127.0.0.1:grpc_port`` and a web
        viewer on ``web_port``; the URL is in ``live.web_url`` (and logged at INFO).
    num_uavs : int or None
        L. When given, every array must have L rows; when None, L is taken from
        each round's estimate (the track history restarts if it changes).
    uav_labels : sequence of str or None
        Label per UAV (e.g. MAVLink system ids); default ``"uav<i>"``.
    recording_name : str or None
        Name shown in the viewer's recording list.
    recording_id : str or None
        Fixed recording id (to merge several files into one recording); default random.
    scene_bounds_m : (lower (3,), upper (3,)) or None
        Box the default camera frames; None = viewer auto-fit.
    track_history : int
        Rounds of history drawn in ``world/tracks``.
    max_links : int
        Most links drawn per round in ``world/links``; above it an evenly
        strided subset of the measured pairs (ordered by (i, j)) is drawn.
        Residual metrics always use all links.
    residual_scale_m : float
        Range residual drawn fully red (colour scale 0 … this, saturating).
    viewer_port, grpc_port, web_port : int
        Ports of the native viewer, the served gRPC stream and the web viewer.
    open_browser : bool
        With ``serve``, also open the system browser.
    spawn_timeout_s : float
        How long to wait for a spawned viewer to open its port.

    Raises
    ------
    ConfigError
        Bad option, or none of ``rrd_path``, ``spawn``, ``serve`` asked for.

    Attributes
    ----------
    live : viz.live.LiveStatus
        What live viewing this recorder got (viewer/gRPC/web URLs, problems).

    Notes
    -----
    Live viewing never raises: what failed is in ``live.problems`` and logged
    as a warning, and the file recording goes on. If no sink at all could be
    opened the recorder is a no-op.

    Examples
    --------
    >>> with SwarmRecorder(rrd_path="run.rrd", num_uavs=50) as rec:  # doctest: +SKIP
    ...     rec.log_round(0, 0.0, estimate=p, clusters=c, truth=t, ranges=r,
    ...                   metrics={"rmse_raw_m": 1.2, "links_received": 980})
    """

    def __init__(
        self,
        application_id: str = "swarmloc",
        *,
        rrd_path: str | Path | None,
        spawn: bool = False,
        serve: bool = False,
        num_uavs: int | None = None,
        uav_labels: Sequence[str] | None = None,
        recording_name: str | None = None,
        recording_id: str | None = None,
        scene_bounds_m: tuple[np.ndarray, np.ndarray] | None = None,
        track_history: int = 20,
        max_links: int = 5000,
        residual_scale_m: float = 5.0,
        viewer_port: int = 9876,
        grpc_port: int = 9877,
        web_port: int = 9090,
        open_browser: bool = False,
        spawn_timeout_s: float = 15.0,
    ) -> None:
        self._validate_options(
            application_id=application_id,
            rrd_path=rrd_path,
            spawn=spawn,
            serve=serve,
            num_uavs=num_uavs,
            uav_labels=uav_labels,
            track_history=track_history,
            max_links=max_links,
            residual_scale_m=residual_scale_m,
            ports={"viewer_port": viewer_port, "grpc_port": grpc_port, "web_port": web_port},
            spawn_timeout_s=spawn_timeout_s,
        )
        self._num_uavs = num_uavs
        self._uav_labels = list(uav_labels) if uav_labels is not None else None
        self._max_links = int(max_links)
        self._residual_scale_m = float(residual_scale_m)
        self._history: deque[np.ndarray] = deque(maxlen=int(track_history))
        self._lock = threading.RLock()
        self._closed = False
        self._rrd_path = Path(rrd_path) if rrd_path is not None else None
        self._logged: set[str] = set()  # entities holding data that a later round may need to clear
        self._styled: dict[str, str] = {}  # metric entity path -> first key that mapped to it
        self._num_classes = 0
        self._num_cluster_maps = 0
        self._label_cache: np.ndarray | None = None

        sinks: list[Any] = []
        problems: list[str] = []
        viewer_url = grpc_url = web_url = None
        viewer_pid = None
        if self._rrd_path is not None:
            self._rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self._rrd_path)))
        if spawn:
            viewer_url, problem, viewer_pid = live.connect_native_viewer(
                port=viewer_port, timeout_s=spawn_timeout_s
            )
            if viewer_url is not None:
                sinks.append(rr.GrpcSink(viewer_url))
            if problem:
                problems.append(problem)
        if serve:
            served, problem = live.serve_web_viewer(
                grpc_port=grpc_port, web_port=web_port, open_browser=open_browser
            )
            if served is not None:
                sinks.append(served.sink)
                grpc_url, web_url = served.grpc_url, served.web_url
            if problem:
                problems.append(problem)
        self.live = live.LiveStatus(
            viewer_url=viewer_url,
            viewer_pid=viewer_pid,
            grpc_url=grpc_url,
            web_url=web_url,
            problems=tuple(problems),
        )
        for problem in problems:
            logger.warning("%s", problem)
        if web_url:
            logger.info("Rerun web viewer: %s", web_url)
        if grpc_url:
            logger.info("Rerun gRPC stream: %s (connect with `rerun %s`)", grpc_url, grpc_url)

        self._rec = rr.RecordingStream(
            application_id,
            recording_id=recording_id,
            default_enabled=bool(sinks),
            send_properties=True,
        )
        if not sinks:
            logger.warning("no Rerun sink could be opened; the recorder records nothing")
            self._closed = True
            return
        self._rec.set_sinks(
            *sinks, default_blueprint=default_blueprint(scene_bounds_m=scene_bounds_m)
        )
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._log_static()
        atexit.register(self.close)

    # ----------------------------------------------------------------- options
    @staticmethod
    def _validate_options(
        *,
        application_id: str,
        rrd_path: str | Path | None,
        spawn: bool,
        serve: bool,
        num_uavs: int | None,
        uav_labels: Sequence[str] | None,
        track_history: int,
        max_links: int,
        residual_scale_m: float,
        ports: Mapping[str, int],
        spawn_timeout_s: float,
    ) -> None:
        if not isinstance(application_id, str) or not application_id:
            raise ConfigError(
                f"SwarmRecorder.application_id must be a non-empty str; got {describe(application_id)}"
            )
        if rrd_path is None and not spawn and not serve:
            raise ConfigError(
                "SwarmRecorder needs rrd_path, spawn=True or serve=True; got none of them"
            )
        if num_uavs is not None and (not isinstance(num_uavs, int | np.integer) or num_uavs < 1):
            raise ConfigError(
                f"SwarmRecorder.num_uavs must be an int >= 1 or None; got {describe(num_uavs)}"
            )
        if uav_labels is not None and num_uavs is not None and len(uav_labels) != num_uavs:
            raise ConfigError(
                f"SwarmRecorder.uav_labels must have num_uavs={num_uavs} entries; got {len(uav_labels)}"
            )
        check_int("SwarmRecorder.track_history", track_history, lo=2)
        check_int("SwarmRecorder.max_links", max_links, lo=1)
        check_real("SwarmRecorder.residual_scale_m", residual_scale_m, lo=0, lo_open=True, what="a finite float")
        for name, port in ports.items():
            check_int(f"SwarmRecorder.{name}", port, lo=1, hi=65535)
        if not (isinstance(spawn_timeout_s, int | float) and spawn_timeout_s >= 0):
            raise ConfigError(
                f"SwarmRecorder.spawn_timeout_s must be >= 0; got {describe(spawn_timeout_s)}"
            )

    # -------------------------------------------------------------- properties
    @property
    def rrd_path(self) -> Path | None:
        """The file being written, or None."""
        return self._rrd_path

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran (further logging is ignored)."""
        return self._closed

    @property
    def recording_id(self) -> str | None:
        """Rerun recording id of this stream."""
        return self._rec.get_recording_id()

    # ------------------------------------------------------------------ static
    def _log_static(self) -> None:
        rec = self._rec
        rec.log(paths.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._ensure_classes(_CLASS_BLOCK)
        rec.log(
            paths.EVENTS,
            rr.TextLog(
                f"world/links colour = |‖p_i − p_j‖ − r_ij|: green 0 m → red ≥ {self._residual_scale_m:g} m; "
                "world/estimate colour = cluster (white = no cluster), gold = public nodes",
                level=rr.TextLogLevel.INFO,
            ),
            static=True,
        )

    def _ensure_classes(self, needed: int) -> None:
        """Static annotation context covering cluster ids ``0 … needed-1``."""
        if needed <= self._num_classes:
            return
        n = _CLASS_BLOCK * math.ceil(needed / _CLASS_BLOCK)
        rgb = colors.cluster_colors(n)
        infos = [
            rr.AnnotationInfo(id=k, label=f"cluster {k}", color=tuple(int(c) for c in rgb[k]))
            for k in range(n)
        ]
        infos.append(
            rr.AnnotationInfo(
                id=UNCLUSTERED_CLASS_ID, label="no cluster", color=colors.UNCLUSTERED_RGB
            )
        )
        context = rr.AnnotationContext([rr.ClassDescription(info=i) for i in infos])
        # On the parent so world/estimate, world/tracks and cluster_maps all resolve it.
        self._rec.log(paths.WORLD, context, static=True)
        self._rec.log(paths.CLUSTER_MAPS, context, static=True)
        self._num_classes = n

    def _style_metric(self, entity: str, key: str) -> None:
        first = self._styled.get(entity)
        if first is None:
            rgb = colors.cluster_colors(len(self._styled) + 1)[-1]
            self._rec.log(
                entity,
                rr.SeriesLines(names=entity.rsplit("/", 1)[-1], colors=rgb, widths=2.0),
                static=True,
            )
            self._styled[entity] = key
        elif first != key:
            logger.warning(
                "metric keys %r and %r both map to %s; the later value wins", first, key, entity
            )
            self._styled[entity] = key

    # --------------------------------------------------------------- per round
    def _labels(self, num_uavs: int) -> np.ndarray:
        """Labels of UAVs ``0 … num_uavs-1``, shape ``(num_uavs,)`` (cached per size)."""
        cached = self._label_cache
        if cached is not None and len(cached) == num_uavs:
            return cached
        if self._uav_labels is not None:
            if len(self._uav_labels) < num_uavs:
                raise SwarmlocError(
                    f"uav_labels has {len(self._uav_labels)} entries but {num_uavs} UAVs were logged"
                )
            labels = np.asarray(self._uav_labels[:num_uavs], dtype=object)
        else:
            labels = np.asarray([f"uav{i}" for i in range(num_uavs)], dtype=object)
        self._label_cache = labels
        return labels

    def _set_time(self, round_idx: int, sim_time_s: float | None) -> None:
        if not isinstance(round_idx, int | np.integer) or round_idx < 0:
            raise SwarmlocError(f"round_idx must be an int >= 0; got {describe(round_idx)}")
        if sim_time_s is not None and not math.isfinite(float(sim_time_s)):
            raise SwarmlocError(f"sim_time_s must be finite; got {describe(sim_time_s)}")
        self._rec.set_time(paths.ROUND_TIMELINE, sequence=int(round_idx))
        if sim_time_s is not None:
            self._rec.set_time(paths.SIM_TIME_TIMELINE, duration=float(sim_time_s))
        else:
            # Rerun's time is sticky per thread: without this an event would
            # carry the sim_time of whatever round was logged last.
            self._rec.disable_timeline(paths.SIM_TIME_TIMELINE)

    def _log_or_clear(self, entity: str, archetype: Any | None) -> None:
        """Log ``archetype``, or clear ``entity`` if it held data and has none now."""
        if archetype is not None:
            self._rec.log(entity, archetype)
            self._logged.add(entity)
        elif entity in self._logged:
            self._rec.log(entity, rr.Clear(recursive=False))
            self._logged.discard(entity)

    def log_round(
        self,
        round_idx: int,
        sim_time_s: float,
        *,
        estimate: np.ndarray,
        clusters: Sequence[np.ndarray] | None = None,
        public_nodes: Sequence[np.ndarray] | None = None,
        truth: np.ndarray | None = None,
        tracks: np.ndarray | None = None,
        ranges: np.ndarray | None = None,
        metrics: Mapping[str, float] | None = None,
    ) -> None:
        """Log one polling round on the ``round`` and ``sim_time`` timelines.

        Parameters
        ----------
        round_idx : int
            Polling-round index (``round`` sequence timeline), >= 0.
        sim_time_s : float
            Time of the round in seconds (``sim_time`` duration timeline).
        estimate : (L, 3) float
            Estimated positions, NaN rows = unplaced (not drawn). Aligned to
            truth when truth is known, else in the estimator's raw frame.
        clusters : list of int arrays, or None
            Node indices per cluster; colours the estimate (first cluster wins
            for shared nodes, white = in no cluster).
        public_nodes : list of int arrays, or None
            Shared nodes per merged pair; their union is highlighted.
        truth : (L, 3) float, or None
            True positions, same frame as ``estimate`` (simulation only).
        tracks : (L, 3) float, or None
            Tracked (filtered) positions, same frame; the last ``track_history``
            rounds are drawn as one line strip per UAV.
        ranges : (L, L) float, or None
            Measured ranges in metres, ``inf`` (or NaN) = missing; an ordered
            pair measured both ways is averaged. Each measured pair with both
            ends placed is drawn between the estimates, coloured by its
            residual ``|‖p_i − p_j‖ − r_ij|``; the RMS and max residual are
            logged as ``metrics/accuracy/range_residual_{rms,max}_m``.
        metrics : dict of str to float, or None
            Scalars to plot; each key becomes an entity by
            :func:`viz.paths.metric_entity_path`. Non-finite values are skipped.

        Raises
        ------
        SwarmlocError
            An array of the wrong shape, or indices out of range.

        Notes
        -----
        An entity that had data in an earlier round and gets none now (e.g.
        ``ranges=None``) is cleared, so the viewer never shows stale data as
        current. After :meth:`close` this does nothing.
        """
        with self._lock:
            if self._closed:
                logger.debug("log_round(%s) after close ignored", round_idx)
                return
            est = _positions(estimate, "estimate", self._num_uavs)
            num = est.shape[0]
            tru = _positions(truth, "truth", num) if truth is not None else None
            trk = _positions(tracks, "tracks", num) if tracks is not None else None
            class_ids = cluster_class_ids(num, clusters)
            labels = self._labels(num)
            public = (
                np.unique(
                    np.concatenate(
                        [
                            _index_array(p, num, f"public_nodes[{k}]")
                            for k, p in enumerate(public_nodes)
                        ]
                    )
                )
                if public_nodes
                else np.zeros(0, dtype=np.intp)
            )
            links = (
                measured_links(est, ranges, max_links=self._max_links)
                if ranges is not None
                else None
            )

            self._set_time(round_idx, sim_time_s)
            placed = _placed(est)
            if clusters:
                self._ensure_classes(len(clusters))
            self._log_or_clear(
                paths.WORLD_ESTIMATE,
                rr.Points3D(
                    est[placed],
                    class_ids=class_ids[placed],
                    labels=labels[placed],
                    radii=_R_ESTIMATE,
                ),
            )
            pub = public[placed[public]]
            self._log_or_clear(
                paths.WORLD_PUBLIC,
                rr.Points3D(
                    est[pub],
                    colors=colors.PUBLIC_RGB,
                    radii=_R_PUBLIC,
                    labels=labels[pub],
                    show_labels=False,
                )
                if pub.size
                else None,
            )
            self._log_or_clear(paths.WORLD_TRUTH, self._truth(tru))
            self._log_or_clear(paths.WORLD_ERROR, self._errors(est, tru))
            self._log_or_clear(paths.WORLD_TRACKS, self._tracks(trk, class_ids))
            all_metrics: dict[str, float] = dict(metrics or {})
            if links is not None:
                d = links.drawn
                self._log_or_clear(
                    paths.WORLD_LINKS,
                    rr.LineStrips3D(
                        np.stack([est[links.i[d]], est[links.j[d]]], axis=1),
                        colors=colors.residual_colors(
                            links.residual_m[d], scale_m=self._residual_scale_m
                        ),
                        radii=_R_LINK,
                    )
                    if d.size
                    else None,
                )
                if links.residual_m.size:
                    res = links.residual_m
                    all_metrics.setdefault(_RESIDUAL_RMS_KEY, float(np.sqrt(np.mean(res**2))))
                    all_metrics.setdefault(_RESIDUAL_MAX_KEY, float(np.max(res)))
            else:
                self._log_or_clear(paths.WORLD_LINKS, None)
            self._log_metrics(all_metrics)

    def _truth(self, tru: np.ndarray | None) -> Any | None:
        if tru is None:
            return None
        return rr.Points3D(tru[_placed(tru)], colors=colors.TRUTH_RGB, radii=_R_TRUTH)

    def _errors(self, est: np.ndarray, tru: np.ndarray | None) -> Any | None:
        if tru is None:
            return None
        both = _placed(est) & _placed(tru)
        if not np.any(both):
            return None
        return rr.Arrows3D(
            origins=est[both],
            vectors=tru[both] - est[both],
            colors=colors.ERROR_RGB,
            radii=_R_ERROR,
        )

    def _tracks(self, trk: np.ndarray | None, class_ids: np.ndarray) -> Any | None:
        if trk is None:
            return None
        if self._history and self._history[-1].shape != trk.shape:
            self._history.clear()  # swarm size changed: old rows name other UAVs
        self._history.append(trk.copy())
        hist = np.stack(self._history)  # (h, L, 3)
        ok = np.all(np.isfinite(hist), axis=2)  # (h, L)
        keep = np.flatnonzero(ok.sum(axis=0) >= 2)
        if keep.size == 0:
            return None
        if np.all(ok[:, keep]):
            # Equal-length strips as one (n, h, 3) array: Rerun's fast path.
            strips: np.ndarray | list[np.ndarray] = np.ascontiguousarray(
                hist[:, keep].transpose(1, 0, 2)
            )
        else:
            strips = [hist[ok[:, i], i] for i in keep]
        return rr.LineStrips3D(strips, class_ids=class_ids[keep], radii=_R_TRACK)

    def _log_metrics(self, metrics: Mapping[str, float]) -> None:
        for key, value in metrics.items():
            entity = paths.metric_entity_path(key)
            try:
                v = float(value)
            except (TypeError, ValueError) as exc:
                raise SwarmlocError(
                    f"metrics[{key!r}] must be a real number; got {describe(value)}"
                ) from exc
            self._style_metric(entity, key)
            if math.isfinite(v):
                self._rec.log(entity, rr.Scalars(v))

    # ------------------------------------------------------------ conveniences
    def log_event(
        self,
        round_idx: int,
        text: str,
        *,
        level: str = "warning",
        sim_time_s: float | None = None,
    ) -> None:
        """Add a line to the ``events`` text log at round ``round_idx``.

        Parameters
        ----------
        round_idx : int
            Round the event belongs to.
        text : str
            E.g. ``"round 12 timed out: 43/50 reports"``, ``"graph not rigid"``,
            ``"uav7 silent for 3 rounds"``, ``"5 packets failed signature check"``.
        level : str
            ``critical``, ``error``, ``warning`` (``warn``), ``info``, ``debug``, ``trace``.
        sim_time_s : float or None
            Also place the event on the ``sim_time`` timeline.
        """
        lvl = _LEVELS.get(str(level).lower())
        if lvl is None:
            raise SwarmlocError(f"level must be one of {sorted(_LEVELS)}; got {describe(level)}")
        with self._lock:
            if self._closed:
                logger.debug("log_event after close ignored: %s", text)
                return
            self._set_time(round_idx, sim_time_s)
            self._rec.log(paths.EVENTS, rr.TextLog(str(text), level=lvl))

    def flush(self) -> None:
        """Push buffered data to the sinks now (the file stays open)."""
        with self._lock:
            if not self._closed:
                self._rec.flush()

    def close(self) -> None:
        """Finish the recording: flush, write the file footer, stop the gRPC server.

        Idempotent and safe to call from a signal handler, ``atexit`` or another
        thread. May take up to ~5 s when a connected viewer has vanished (Rerun
        waits for it before dropping the pending messages).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._rec.disconnect()
            except Exception:  # a failing sink must not stop the caller's shutdown
                logger.exception("closing the Rerun recording failed")
            atexit.unregister(self.close)
            logger.info("Rerun recording closed%s", f": {self._rrd_path}" if self._rrd_path else "")

    def __enter__(self) -> SwarmRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None and not self._closed:
            try:
                with self._lock:
                    self._rec.log(
                        paths.EVENTS,
                        rr.TextLog(
                            f"recording interrupted by {exc_type.__name__}: {exc}",
                            level=rr.TextLogLevel.ERROR,
                        ),
                    )
            except Exception:  # the close below matters more than this note
                logger.exception("could not log the interruption event")
        self.close()
