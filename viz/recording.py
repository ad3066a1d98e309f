"""Rerun recording of a swarm run: one call per polling round.

:class:`SwarmRecorder` owns a dedicated ``rerun.RecordingStream`` (never the
global one), so several recorders and tests do not interfere. The entity tree
and timelines are listed in :mod:`viz.paths`; the layout in :mod:`viz.blueprint`.

Frames: every position array given for one round (``estimate``, ``truth``,
``tracks``, ``status_positions``, ``position_cov``, ``anchors``) must be in the
same frame. When truth is known the caller passes the estimate already aligned
to truth (``localization.metrics.align``); otherwise the raw estimate in its own
arbitrary rigid frame, drawn right-handed with Z up. With ``frame="ned"`` the
positions are local NED (x north, y east, z down): the world is declared Z down
and the N, E, D axes are drawn.

How wrong and how sure: errors of a good map are centimetres in a kilometre, so
the error arrows and 3σ ellipsoids are drawn magnified by ``error_scale`` about
each estimate (named in the swarm view's title); positions are never scaled.

The ``.rrd`` is streamed without a footer (``rrd_footer="close"``): the SDK's
file sink would otherwise keep every chunk's manifest in memory until the file
is closed, and a station logs a few dozen chunks a round (rerun-sdk 0.41; the
numbers are in docs/results.md, "Soak"). At ``close()`` the file
gets its footer from ``rerun rrd optimize`` in a child process
(:func:`viz.rrd.write_footer`), so the file at ``rrd_path`` is then complete:
``rerun rrd verify`` passes. The recorder closes on ``close()``, on leaving
its ``with`` block (exception or not) and at interpreter exit; a caller with
SIGINT/SIGTERM handlers calls ``close()`` from them. A process killed without
running any of these (SIGKILL, default SIGTERM), or a failed footer step,
leaves a file without its footer: ``rerun rrd verify`` rejects it, ``rerun rrd
verify --check-footers false`` and the viewer still read it.
"""

from __future__ import annotations

import atexit
import logging
import math
import queue
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from swarmloc.errors import ConfigError, RangeMatrixError, SwarmlocError, describe
from swarmloc.validate import check_int, check_real
from viz import colors, live, paths, rrd
from viz.blueprint import default_blueprint

__all__ = [
    "RRD_FOOTERS",
    "UNCLUSTERED_CLASS_ID",
    "MeasuredLinks",
    "SwarmRecorder",
    "cluster_class_ids",
    "covariance_ellipsoids",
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
_R_TRUTH = -2.5
_R_PUBLIC = -9.5
_R_STATUS = -8.0
_R_ANCHOR = -10.0
_R_TRACK = -0.9
_TRAIL_ALPHA = 90
_R_ERROR = -1.5
_R_LINK = -0.8
_R_SHELL = -0.6
_SIGMAS = 3.0  # ellipsoid half-axes in standard deviations
_MAX_STATUS_LABELS = 20  # above this many marked UAVs, labels on hover only
FRAMES = ("relative", "ned")
RRD_FOOTERS = ("close", "sdk", "none")
"""How the ``.rrd`` gets its footer: at close by ``rerun rrd optimize`` (bounded memory),
by the SDK (every chunk's manifest held in memory until close), or never."""
_WORKER_LOCK_TIMEOUT_S = 5.0
_WORKER_JOIN_TIMEOUT_S = 30.0
_CLASS_BLOCK = 32  # annotation context grows in blocks of this many clusters

_RESIDUAL_RMS_KEY = "residuals/range_residual_rms_m"
_RESIDUAL_MAX_KEY = "residuals/range_residual_max_m"


def covariance_ellipsoids(
    cov: np.ndarray, *, sigmas: float = _SIGMAS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-axes and orientation of the ``sigmas``-σ ellipsoid of each 3×3 covariance.

    Parameters
    ----------
    cov : (n, 3, 3) float
        Symmetric positive semi-definite covariances; a block with any
        non-finite entry (a UAV that is not localized) is skipped.
    sigmas : float
        Half-axis = ``sigmas`` × √eigenvalue.

    Returns
    -------
    keep : (n,) bool
        Which blocks gave an ellipsoid.
    half_sizes : (m, 3) float
        Half-axes in metres along the ellipsoid's own x, y, z.
    quaternions : (m, 4) float
        Rotation from those axes to the frame, ``xyzw`` (Rerun's order).
    """
    c = np.asarray(cov, dtype=float)
    if c.ndim != 3 or c.shape[1:] != (3, 3):
        raise SwarmlocError(f"position_cov must have shape (L, 3, 3); got shape {c.shape}")
    keep = np.all(np.isfinite(c), axis=(1, 2))
    if not keep.any():
        return keep, np.zeros((0, 3)), np.zeros((0, 4))
    sym = 0.5 * (c[keep] + c[keep].transpose(0, 2, 1))
    w, v = np.linalg.eigh(sym)  # columns of v: principal axes
    # eigh may return a reflection; flip one axis so v is a rotation
    v[np.linalg.det(v) < 0, :, 0] *= -1.0
    half = sigmas * np.sqrt(np.clip(w, 0.0, None))
    return keep, half, Rotation.from_matrix(v).as_quat()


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
    idx, sizes = _index_arrays(clusters, num_uavs, "clusters")
    if idx.size:
        # the lowest cluster index wins for shared nodes
        np.minimum.at(ids, idx, np.repeat(np.arange(len(clusters), dtype=np.uint16), sizes))
    return ids


def _index_arrays(seq: Sequence[Any], num_uavs: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """All index arrays of ``seq`` in one, checked at once (hundreds of clusters at L = 1000).

    Returns the concatenated ``(n,)`` intp indices and each array's length; a bad
    array is named (``clusters[3] must ...``) by checking them one by one.
    """
    parts = [np.asarray(v).reshape(-1) for v in seq]
    sizes = np.array([p.size for p in parts], dtype=np.intp)
    if not parts or not sizes.sum():
        return np.zeros(0, dtype=np.intp), sizes
    idx = np.concatenate(parts)
    if not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= num_uavs:
        for k, v in enumerate(seq):
            _index_array(v, num_uavs, f"{name}[{k}]")
        # integers of mixed kinds can concatenate to floats though each array is fine
        idx = np.concatenate([_index_array(v, num_uavs, f"{name}[{k}]") for k, v in enumerate(seq)])
    return idx.astype(np.intp), sizes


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


_UPPER: dict[int, np.ndarray] = {}


def _upper_mask(num: int) -> np.ndarray:
    """``(num, num)`` bool, True above the diagonal (cached: ``np.triu`` on bools is slow)."""
    mask = _UPPER.get(num)
    if mask is None:
        mask = np.triu(np.ones((num, num), dtype=bool), k=1)
        _UPPER.clear()  # one swarm size at a time (1 MB at L = 1000)
        _UPPER[num] = mask
    return mask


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
    mask = measured | measured.T
    mask &= _upper_mask(num)
    if not placed.all():
        mask &= placed[:, None]
        mask &= placed[None, :]
    # Flat indices and 1-D takes: 2-D fancy indexing is several times slower at large L.
    flat = np.flatnonzero(mask)
    i = np.repeat(np.arange(num, dtype=np.intp), np.count_nonzero(mask, axis=1))
    j = flat - i * num
    mirror = j * num + i
    r_flat, m_flat = r.ravel(), measured.ravel()
    r_ij, r_ji = r_flat.take(flat), r_flat.take(mirror)
    ok_ij, ok_ji = m_flat.take(flat), m_flat.take(mirror)
    r_pair = np.where(ok_ij & ok_ji, 0.5 * (r_ij + r_ji), np.where(ok_ij, r_ij, r_ji))
    # per coordinate: takes from an L-vector stay in cache
    sq = np.zeros(flat.size)
    for axis in range(3):
        col = np.ascontiguousarray(est[:, axis])
        d = col.take(i) - col.take(j)
        sq += d * d
    residual = np.abs(np.sqrt(sq) - r_pair)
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
    rrd_footer : str
        How the file gets its footer (the chunk manifests ``rerun rrd verify`` wants):
        ``"close"`` streams without one and adds it at :meth:`close` with ``rerun rrd
        optimize`` (which also compacts the chunks; the recorder's memory stays flat
        over a long run); ``"sdk"`` lets the SDK write it, holding every chunk's
        manifest in memory until then (grows with the run); ``"none"`` writes none.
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
    error_scale : float
        Magnification (>= 1) of the error arrows and 3σ ellipsoids about each
        estimate; named in the swarm view's title.
    frame : str
        ``"relative"`` (an arbitrary rigid frame, drawn Z up) or ``"ned"``
        (local north-east-down: Z down, with N/E/D axes drawn).
    clocks : bool
        The layout gets the clock estimate's row (:meth:`log_clocks`; ``[clocks]`` not ideal).
    viewer_port, grpc_port, web_port : int
        Ports of the native viewer, the served gRPC stream and the web viewer;
        0 = a free port (the URLs in ``live`` say which).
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
        rrd_footer: str = "close",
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
        error_scale: float = 1.0,
        frame: str = "relative",
        clocks: bool = False,
        viewer_port: int = 9876,
        grpc_port: int = 9877,
        web_port: int = 9090,
        open_browser: bool = False,
        spawn_timeout_s: float = 15.0,
    ) -> None:
        self._validate_options(
            application_id=application_id,
            rrd_path=rrd_path,
            rrd_footer=rrd_footer,
            spawn=spawn,
            serve=serve,
            num_uavs=num_uavs,
            uav_labels=uav_labels,
            track_history=track_history,
            max_links=max_links,
            residual_scale_m=residual_scale_m,
            error_scale=error_scale,
            frame=frame,
            ports={"viewer_port": viewer_port, "grpc_port": grpc_port, "web_port": web_port},
            spawn_timeout_s=spawn_timeout_s,
        )
        self._num_uavs = num_uavs
        self._uav_labels = list(uav_labels) if uav_labels is not None else None
        self._max_links = int(max_links)
        self._residual_scale_m = float(residual_scale_m)
        self._error_scale = float(error_scale)
        self._frame = frame
        self._clocks_styled = False
        self._axes_logged = False
        self._last_track: np.ndarray | None = None
        self._jobs: queue.Queue[Any] = queue.Queue(maxsize=2)
        self._worker: threading.Thread | None = None
        self._lock = threading.RLock()
        self._closed = False
        self._rrd_path = Path(rrd_path) if rrd_path is not None else None
        self._rrd_footer = rrd_footer
        self._logged: set[str] = set()  # entities holding data that a later round may need to clear
        self._styled: dict[str, str] = {}  # metric entity path -> first key that mapped to it
        self._num_classes = 0
        self._label_cache: np.ndarray | None = None

        sinks: list[Any] = []
        problems: list[str] = []
        viewer_url = grpc_url = web_url = None
        viewer_pid = None
        if self._rrd_path is not None:
            self._rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self._rrd_path), write_footer=rrd_footer == "sdk"))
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
            *sinks,
            default_blueprint=default_blueprint(
                scene_bounds_m=scene_bounds_m,
                error_scale=self._error_scale,
                track_history=int(track_history),
                frame=frame,
                clocks=bool(clocks),
            ),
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
        rrd_footer: str,
        spawn: bool,
        serve: bool,
        num_uavs: int | None,
        uav_labels: Sequence[str] | None,
        track_history: int,
        max_links: int,
        residual_scale_m: float,
        error_scale: float,
        frame: str,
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
        if rrd_footer not in RRD_FOOTERS:
            raise ConfigError(
                f"SwarmRecorder.rrd_footer must be one of {list(RRD_FOOTERS)}; got {describe(rrd_footer)}"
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
        check_real("SwarmRecorder.error_scale", error_scale, lo=1, what="a finite float")
        if frame not in FRAMES:
            raise ConfigError(f"SwarmRecorder.frame must be one of {list(FRAMES)}; got {describe(frame)}")
        for name, port in ports.items():
            check_int(f"SwarmRecorder.{name}", port, lo=0, hi=65535)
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
        # NED (x north, y east, z down) is right-handed with Z down
        coords = rr.ViewCoordinates.RIGHT_HAND_Z_DOWN if self._frame == "ned" else rr.ViewCoordinates.RIGHT_HAND_Z_UP
        rec.log(paths.WORLD, coords, static=True)
        self._ensure_classes(_CLASS_BLOCK)
        scale = f" ×{self._error_scale:g}" if self._error_scale != 1 else ""
        rec.log(
            paths.EVENTS_LEGEND,
            rr.TextLog(
                "swarm view: colour = cluster (white = none), gold = public node, grey = truth, "
                f"black arrow = error{scale} (estimate → truth), rings = 3σ ellipsoid{scale}, thin pale line = track trail; "
                "large labelled dots: orange = ambiguous, purple = flexible, red = unplaced; "
                f"world/links (hidden: toggle in the blueprint panel) by residual, green 0 → red ≥ {self._residual_scale_m:g} m",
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
        # On the parent so world/estimate and world/tracks resolve it.
        self._rec.log(paths.WORLD, context, static=True)
        self._num_classes = n

    def _style_metric(self, entity: str, key: str) -> None:
        first = self._styled.get(entity)
        if first is None:
            name = entity.rsplit("/", 1)[-1]
            rgb = colors.SERIES_RGB.get(name)
            if rgb is None:
                rgb = tuple(int(c) for c in colors.cluster_colors(len(self._styled) + 1)[-1])
            # the bound (and a total) drawn wider, so "at the bound" reads as "on the grey line"
            width = 3.5 if name in ("crlb_m", "total_ms") else 2.0
            self._rec.log(
                entity,
                rr.SeriesLines(names=name, colors=rgb, widths=width),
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
        status: Sequence[str] | np.ndarray | None = None,
        status_positions: np.ndarray | None = None,
        position_cov: np.ndarray | None = None,
        anchors: np.ndarray | None = None,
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
            Tracked (filtered) positions, same frame; the steps of the last ``track_history``
            rounds are drawn as one line strip per UAV.
        ranges : (L, L) float, or None
            Measured ranges in metres, ``inf`` (or NaN) = missing; an ordered
            pair measured both ways is averaged. Each measured pair with both
            ends placed is drawn between the estimates, coloured by its
            residual ``|‖p_i − p_j‖ − r_ij|``; the RMS and max residual are
            logged as ``metrics/residuals/range_residual_{rms,max}_m``. These
            are computed and logged by a worker thread (they cost as much as
            the rest of the round at L = 1000): do not modify ``ranges`` after
            the call; :meth:`close` waits for the worker.
        metrics : dict of str to float, or None
            Scalars to plot; each key becomes an entity by
            :func:`viz.paths.metric_entity_path`. Non-finite values are skipped.
        status : (L,) str, or None
            ``LocalizationResult.status`` per UAV; every UAV not ``"unique"``
            with a finite row in ``status_positions`` is marked in
            ``world/status`` by the colour of its status (``viz.colors.STATUS_RGB``).
        status_positions : (L, 3) float, or None
            Where to mark those UAVs (e.g. the map's candidate position of an
            ambiguous one, the track or truth of an unplaced one); default
            ``estimate``.
        position_cov : (L, 3, 3) float, or None
            Position covariance per UAV in the estimate's frame (Fisher
            information or track), NaN where not localized; drawn as 3σ
            ellipsoids about ``estimate``, magnified by ``error_scale``.
        anchors : (A, 3) float, or None
            Anchor positions of the world frame (surveyed beacons, UAVs with a
            fix), drawn in ``world/anchors``.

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
            marks = self._status_marks(est, status, status_positions)
            shells = self._shells(est, position_cov)
            anc = _positions(anchors, "anchors", None) if anchors is not None else None
            class_ids = cluster_class_ids(num, clusters)
            labels = self._labels(num)
            public = (
                np.unique(_index_arrays(public_nodes, num, "public_nodes")[0])
                if public_nodes
                else np.zeros(0, dtype=np.intp)
            )
            rng = None
            if ranges is not None:
                rng = np.asarray(ranges, dtype=float)
                if rng.shape != (num, num):
                    raise RangeMatrixError(
                        f"ranges must have shape ({num}, {num}) matching the estimate; got {rng.shape}"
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
            self._log_or_clear(paths.WORLD_TRACKS, self._tracks(trk))
            self._log_or_clear(paths.WORLD_STATUS, marks(labels) if marks is not None else None)
            self._log_or_clear(paths.WORLD_UNCERTAINTY, shells)
            self._log_or_clear(
                paths.WORLD_ANCHORS,
                rr.Points3D(
                    anc,
                    colors=colors.ANCHOR_RGB,
                    radii=_R_ANCHOR,
                    labels=[f"anchor {k}" for k in range(len(anc))],
                )
                if anc is not None and len(anc)
                else None,
            )
            if self._frame == "ned" and not self._axes_logged:
                self._log_axes(est, tru)
            all_metrics: dict[str, float] = dict(metrics or {})
            # The links and their residuals cost O(links): at L = 1000 as much as the
            # rest of the round, so a worker thread logs them (close() waits for it).
            job = (round_idx, sim_time_s, est.copy(), rng, frozenset(all_metrics))
            self._log_metrics(all_metrics)
        # outside the lock: the worker needs it, and the queue may be full
        self._submit_links(*job)

    # ------------------------------------------------------------- links worker
    def _submit_links(
        self,
        round_idx: int,
        sim_time_s: float | None,
        est: np.ndarray,
        ranges: np.ndarray | None,
        given: frozenset[str],
    ) -> None:
        with self._lock:
            if self._closed:
                return
            if self._worker is None:
                self._worker = threading.Thread(target=self._links_loop, name="swarmloc-links", daemon=True)
                self._worker.start()
        # bounded: a worker that falls behind slows log_round down instead of piling up L×L matrices
        self._jobs.put((round_idx, sim_time_s, est, ranges, given))

    def _links_loop(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                self._log_links(*job)
            except Exception:  # a failing round must not stop the later ones
                logger.exception("logging the links of round %s failed", job[0])
            finally:
                self._jobs.task_done()

    def _log_links(
        self,
        round_idx: int,
        sim_time_s: float | None,
        est: np.ndarray,
        ranges: np.ndarray | None,
        given: frozenset[str],
    ) -> None:
        archetype, metrics = None, {}
        if ranges is not None:
            links = measured_links(est, ranges, max_links=self._max_links)
            d = links.drawn
            if d.size:
                archetype = rr.LineStrips3D(
                    np.stack([est[links.i[d]], est[links.j[d]]], axis=1),
                    colors=colors.residual_colors(links.residual_m[d], scale_m=self._residual_scale_m),
                    radii=_R_LINK,
                )
            if links.residual_m.size:
                res = links.residual_m
                metrics = {
                    _RESIDUAL_RMS_KEY: float(np.sqrt(np.mean(res**2))),
                    _RESIDUAL_MAX_KEY: float(np.max(res)),
                }
        # with a timeout: close() from a signal handler may hold the lock while it waits for us
        if not self._lock.acquire(timeout=_WORKER_LOCK_TIMEOUT_S):
            logger.warning("links of round %s dropped: the recorder is closing", round_idx)
            return
        try:
            if self._closed:
                return
            self._set_time(round_idx, sim_time_s)
            self._log_or_clear(paths.WORLD_LINKS, archetype)
            self._log_metrics({k: v for k, v in metrics.items() if k not in given})
        finally:
            self._lock.release()

    def _stop_worker(self) -> None:
        worker = self._worker
        if worker is None or not worker.is_alive():
            return
        try:
            self._jobs.put(None, timeout=_WORKER_JOIN_TIMEOUT_S)
        except queue.Full:
            logger.warning("the links worker is stuck; its pending rounds are dropped")
            return
        worker.join(timeout=_WORKER_JOIN_TIMEOUT_S)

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
            vectors=self._error_scale * (tru[both] - est[both]),
            colors=colors.ERROR_RGB,
            radii=_R_ERROR,
        )

    def _status_marks(
        self, est: np.ndarray, status: Any | None, where: np.ndarray | None
    ) -> Any | None:
        """A function of the labels giving ``world/status`` (checked before anything is logged)."""
        if status is None:
            return None
        num = est.shape[0]
        st = np.asarray(status).astype(str).reshape(-1)
        if st.shape != (num,):
            raise SwarmlocError(f"status must have shape ({num},); got shape {np.shape(status)}")
        unknown = sorted(set(st.tolist()) - set(colors.STATUS_RGB) - {"unique"})
        if unknown:
            raise SwarmlocError(
                f"status must hold {['unique', *colors.STATUS_RGB]}; got {describe(unknown)}"
            )
        pos = _positions(where, "status_positions", num) if where is not None else est
        marked = np.flatnonzero((st != "unique") & _placed(pos))
        if marked.size == 0:
            return None
        rgb = np.array([colors.STATUS_RGB[k] for k in st[marked]], dtype=np.uint8)

        def points(labels: np.ndarray) -> Any:
            return rr.Points3D(
                pos[marked],
                colors=rgb,
                radii=_R_STATUS,
                labels=[f"{labels[i]}: {st[i]}" for i in marked],
                show_labels=bool(marked.size <= _MAX_STATUS_LABELS),
            )

        return points

    def _shells(self, est: np.ndarray, cov: np.ndarray | None) -> Any | None:
        if cov is None:
            return None
        c = np.asarray(cov, dtype=float)
        if c.shape != (est.shape[0], 3, 3):
            raise SwarmlocError(
                f"position_cov must have shape ({est.shape[0]}, 3, 3) (NaN = not localized); got shape {c.shape}"
            )
        keep = np.all(np.isfinite(c), axis=(1, 2)) & _placed(est)
        if not keep.any():
            return None
        _, half, quat = covariance_ellipsoids(c[keep])
        return rr.Ellipsoids3D(
            centers=est[keep],
            half_sizes=self._error_scale * half,
            quaternions=quat,
            colors=colors.UNCERTAINTY_RGBA,
            line_radii=_R_SHELL,
            fill_mode=rr.components.FillMode.MajorWireframe,  # three rings: the dots stay visible
        )

    def _log_axes(self, est: np.ndarray, tru: np.ndarray | None) -> None:
        """N, E, D arrows at the NED origin, a fifth of the swarm's extent long (once)."""
        pts = est[_placed(est)]
        if tru is not None:
            pts = np.vstack([pts, tru[_placed(tru)]])
        if pts.shape[0] < 2:
            return
        length = 0.2 * float(np.max(np.ptp(pts, axis=0)) or 1.0)
        self._rec.log(
            paths.WORLD_AXES,
            rr.Arrows3D(
                origins=np.zeros((3, 3)),
                vectors=length * np.eye(3),
                colors=[(220, 40, 40), (40, 170, 40), (40, 80, 220)],
                labels=["N", "E", "D"],
                radii=-2.0,
            ),
            static=True,
        )
        self._axes_logged = True

    def _tracks(self, trk: np.ndarray | None) -> Any | None:
        """This round's step of each track, from its last position: one batched entity.

        The trail of the last ``track_history`` rounds is the viewer's visible time
        range on ``world/tracks`` (set in the blueprint), so each round logs O(L)
        data instead of re-sending the whole history.
        """
        if trk is None:
            return None
        last = self._last_track
        self._last_track = trk.copy()
        if last is None or last.shape != trk.shape:
            return None  # first round, or the swarm size changed: old rows name other UAVs
        keep = np.flatnonzero(_placed(last) & _placed(trk))
        if keep.size == 0:
            return None
        strips = np.stack([last[keep], trk[keep]], axis=1)  # (n, 2, 3)
        # one faint colour: the cluster of a UAV changes from round to round, and a
        # trail must not read as an error arrow
        rgba = (*colors.TRACK_RGB, _TRAIL_ALPHA)
        return rr.LineStrips3D(strips, colors=rgba, radii=_R_TRACK)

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

    def log_clocks(
        self,
        round_idx: int,
        sim_time_s: float | None,
        *,
        offsets_s: np.ndarray,
        skews: np.ndarray,
        offset_std_ns: float,
        skew_std_ppm: float,
        pairs: int,
        offset_error_ns: float | None = None,
        skew_error_ppm: float | None = None,
    ) -> None:
        """The round's clock estimate (issue 15): σ and error as time series, every UAV's clock as bars.

        The layout shows them when the recorder was opened with ``clocks=True``
        (:func:`viz.blueprint.default_blueprint`'s clocks row); else they are in the
        recording only.

        Parameters
        ----------
        round_idx, sim_time_s
            The round and its time, as for :meth:`log_round`.
        offsets_s, skews : ndarray, shape (L,)
            Each UAV's estimated offset (s) and skew (1e-6 = 1 ppm), mean-zero gauge;
            drawn in ns and ppm by UAV index (``clocks/uavs/...``).
        offset_std_ns, skew_std_ppm : float
            RMS over the nodes of their σ (``clocks/offset_ns/std``, ``clocks/skew_ppm/std``).
        pairs : int
            Two-way pairs the round's estimate used (``clocks/pairs``).
        offset_error_ns, skew_error_ppm : float, optional
            Gauge-free RMS error against the simulation's clocks, where it has them
            (``clocks/offset_ns/error``, ``clocks/skew_ppm/error``).
        """
        th = np.asarray(offsets_s, dtype=np.float64)
        sk = np.asarray(skews, dtype=np.float64)
        if th.ndim != 1 or sk.shape != th.shape:
            raise SwarmlocError(
                f"log_clocks offsets_s and skews must be two (L,) arrays; got {describe(offsets_s)}, {describe(skews)}"
            )
        with self._lock:
            if self._closed:
                return
            if not self._clocks_styled:
                for base in (paths.CLOCKS_OFFSET, paths.CLOCKS_SKEW):
                    for name, rgb in (("std", colors.SERIES_RGB["rmse_raw_m"]), ("error", (214, 39, 40))):
                        self._rec.log(f"{base}/{name}", rr.SeriesLines(names=name, colors=rgb, widths=2.0), static=True)
                self._clocks_styled = True
            self._set_time(round_idx, sim_time_s)
            values = {
                f"{paths.CLOCKS_OFFSET}/std": offset_std_ns, f"{paths.CLOCKS_SKEW}/std": skew_std_ppm,
                f"{paths.CLOCKS_OFFSET}/error": offset_error_ns, f"{paths.CLOCKS_SKEW}/error": skew_error_ppm,
                paths.CLOCKS_PAIRS: float(pairs),
            }
            for entity, value in values.items():
                if value is not None and math.isfinite(float(value)):
                    self._rec.log(entity, rr.Scalars(float(value)))
            self._rec.log(paths.CLOCKS_UAV_OFFSET, rr.BarChart(np.nan_to_num(th * 1e9)))
            self._rec.log(paths.CLOCKS_UAV_SKEW, rr.BarChart(np.nan_to_num(sk * 1e6)))

    # ------------------------------------------------------------ conveniences
    def log_metrics(
        self, round_idx: int, metrics: Mapping[str, float], *, sim_time_s: float | None = None
    ) -> None:
        """Plot scalars of round ``round_idx`` known only after :meth:`log_round` (e.g. its own cost)."""
        with self._lock:
            if self._closed:
                return
            self._set_time(round_idx, sim_time_s)
            self._log_metrics(metrics)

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
        """Wait for the links worker, then push buffered data to the sinks (the file stays open)."""
        worker = self._worker
        if worker is not None and worker.is_alive():
            self._jobs.join()
        with self._lock:
            if not self._closed:
                self._rec.flush()

    def close(self) -> None:
        """Finish the recording: flush, close the sinks, write the file footer.

        Idempotent and safe to call from a signal handler, ``atexit`` or another
        thread. May take up to ~5 s when a connected viewer has vanished (Rerun
        waits for it before dropping the pending messages). With
        ``rrd_footer="close"`` the footer step reads the file again in a child
        process (seconds for a long run); if it fails the file stays valid
        without a footer and a warning says why.
        """
        if not self._closed:
            self._stop_worker()  # its last rounds first: outside the lock, which it needs
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._rec.disconnect()
            except Exception:  # a failing sink must not stop the caller's shutdown
                logger.exception("closing the Rerun recording failed")
            if self._rrd_path is not None and self._rrd_footer == "close":
                self._write_footer(self._rrd_path)
            atexit.unregister(self.close)
            logger.info("Rerun recording closed%s", f": {self._rrd_path}" if self._rrd_path else "")

    @staticmethod
    def _write_footer(path: Path) -> None:
        try:
            rrd.write_footer(path)
        except SwarmlocError as exc:  # the data is all there; only random access suffers
            logger.warning("%s", exc)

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
