"""Link abstraction of :func:`otfs.simulate_links`: calibrated tables, sampled in bulk.

The full frame simulation simulates every frame; a polling round of a 1000-UAV swarm has
up to 10⁶ links. :func:`sample_links` returns the same :class:`otfs.LinkResults` by
drawing each link's outcome from tables measured once with the full simulation
(:func:`calibrate`; ``swarmloc calibrate`` or ``python -m otfs.abstract`` regenerates
the packaged ``otfs/data/abstract.npz``), in pure vectorized NumPy. Its speed
(``swarmloc bench otfs``) and its agreement with the simulation are in docs/results.md
("OTFS link abstraction"); ``tests/otfs/test_abstract.py`` checks the agreement.

What the tables hold
--------------------
For every node of a grid over the pilot SNR (dB, :data:`SNR_GRID_DB`), the data/pilot
ratio (:data:`RATIO_GRID_DB`) and the folded fractional delay ψ (:data:`PSI_GRID`):

* ``p_det``: the probability that the receiver reports the link (lock, pilot
  detection and the timing consistency check of :mod:`otfs.timing` together);
* for the detected links, the empirical distribution (quantiles at :data:`LEVELS`) of
  the range error ``range_m − d``, of the Doppler error ``doppler_hz − ν``, and of the
  receiver's SNR metric relative to the true pilot SNR ``metric_db − snr_db``;
  the same metric distribution for the missed links;
* ``p_zero``, the probability that a detected frame has no bit error (the
  ``PAYLOAD_OK`` flag), and the quantiles of the bit errors of the others;
* ``edge_factor``: the detection near the edge of the receiver's Doppler window
  relative to its centre, per bin of |v| / ``max_speed_mps`` (clock frequency offsets
  can take a link there; inside, the errors do not depend on the Doppler).

Storing quantiles, not moments, keeps the tails: the worst links of the calibration
are drawn again at their rate (down to about 1/(links per node)).

Why the fractional delay is an axis. With a fractional delay the data leak into the
pilot guard through the Dirichlet tails (see :mod:`otfs`); at a whole-sample delay
they do not, so at high SNR and data/pilot ratio the range error grows many-fold from
ψ = 0 to ψ = 0.5. The delay's fractional part is ψ' = (d / c·Ts) mod 1, folded to
ψ = min(ψ', 1 − ψ') (the statistics are symmetric in it).

What the distance does not change. Beyond the 543 m wrap the coarse timing
acquisition places the window, and the error statistics are those of the residual:
measured flat in distance from one delay bin to the acquisition range. The one
distance effect of the receiver is the acquisition window: a delay beyond
``acquisition_window_samples − 0.5`` samples (2163 m at the defaults) is never found —
a miss, as in the simulation. The distance enters otherwise through the link budget
(the per-link SNR, the same :func:`otfs.budget.pilot_snr_db` as the simulation) and ψ.

NLoS. :func:`scenarios.air.poll_round` hands the reflected path's length (distance +
NLoS bias) to the link model as its distance, for both models alike: the abstraction
ranges, and budgets, that longer path as the simulation does.

Interpolation and clamping
--------------------------
Once per data/pilot ratio (cached) the tables are resampled to a fine grid (0.25 dB,
ψ steps of 1/64): error quantiles geometrically (their scale goes as a power of SNR and
ratio), probabilities in the logit (they cross the waterfall as a sigmoid), metric
quantiles linearly; across the ratio the bit-error fields at equal *data* SNR (pilot
SNR + ratio), which sets them. Per link, the SNR and ψ pick one of the two bracketing
fine nodes at random with the interpolation weights. A ratio outside
:data:`RATIO_GRID_DB` is a :class:`~swarmloc.errors.ConfigError`. An SNR outside
:data:`SNR_GRID_DB` is **clamped** to the grid's end: below 6 dB the detection
probability is 6 dB's (≤ 10⁻³), above 60 dB the errors are 60 dB's (centimetres; an
over-estimate for a stronger link). The reported ``snr_db`` is always the link's own.

Not modelled: correlation between links (the two directions of a pair, or successive
rounds of one link, are independent draws given their geometry — as in the
simulation, whose noise is independent per frame); correlation inside a link (its
range, Doppler, metric and bit errors are drawn independently, where the simulation
correlates them weakly); extra multipath (``OtfsConfig.nlos_paths``), the data-aided
receiver, other pulses, grids, thresholds or modulations than the tables' (refused:
the configuration is checked field by field); links shorter than one delay bin
(17 m, where the simulation's detection dips a few %); events rarer than about one in
the links per grid node.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from otfs.budget import pilot_snr_db
from otfs.config import SPEED_OF_LIGHT, OtfsConfig
from otfs.link import LinkResults, check_link_inputs, simulate_links
from swarmloc.errors import ConfigError, describe

__all__ = [
    "LEVELS",
    "PSI_GRID",
    "RATIO_GRID_DB",
    "SNR_GRID_DB",
    "AbstractTables",
    "calibrate",
    "check_config",
    "default_tables",
    "load_tables",
    "packaged_path",
    "regenerate",
    "sample_links",
]

log = logging.getLogger(__name__)

SNR_GRID_DB = np.array(
    [*range(6, 25), 26, 28, 30, 33, 36, 40, 45, 50, 55, 60], dtype=float
)
"""Pilot SNR nodes (dB): 1 dB steps through the detection waterfall (6–24 dB), coarser above."""

RATIO_GRID_DB = np.array([-20.0, -15.0, -10.0, -5.0, 0.0])
"""Data/pilot ratio nodes (dB): the paper's sweep range."""

PSI_GRID = np.arange(9) / 16.0
"""Folded fractional delay nodes ψ ∈ [0, 0.5] (samples)."""

LEVELS = np.array(
    [0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075]
    + [round(0.1 + 0.05 * k, 2) for k in range(17)]
    + [0.925, 0.95, 0.97, 0.98, 0.99, 0.995, 0.998, 0.999, 1.0]
)
"""Quantile levels of the stored distributions (dense in both tails)."""

EDGE_BINS = 16
"""Bins of |v| / max_speed_mps for the detection near the Doppler window's edge."""

DATA_FILE = "abstract.npz"

# OtfsConfig fields the tables vary over or take per link; every other field must match.
_FREE_FIELDS = ("pilot_snr_db", "data_to_pilot_db", "link_budget")
_CALIBRATION_SPEED_MPS = 100.0
_LINKS_PER_NODE = 1536
_SEED = 20260418
_MIN_SAMPLES = 16  # fewer missed links than this in all: their metric is the detected links'
_RARE_DETECTION = 0.25
_EXTRA_BATCHES = 3
_POOL_BELOW = 256


@dataclasses.dataclass(frozen=True, eq=False)
class AbstractTables:
    """The calibrated tables (see the module docstring for what each holds).

    Attributes
    ----------
    snr_db, ratio_db, psi, levels : ndarray
        The grid axes and the quantile levels (Q,).
    p_det : (R, S, P) ndarray
    range_q, doppler_q, metric_q, metric_miss_q, bits_q : (R, S, P, Q) ndarray
        Quantiles of the range error (m), Doppler error (Hz), metric − SNR (dB) of the
        detected and of the missed links, and bit errors of detected frames with errors.
    p_zero : (R, S, P) ndarray
        P(no bit error | detected).
    edge_factor : (EDGE_BINS,) ndarray
        Detection relative to the window's centre per bin of |v| / ``max_speed_mps``.
    config : dict
        The :class:`OtfsConfig` fields the tables hold for (all but ``_FREE_FIELDS``).
    meta : dict
        Calibration seed, links per node and wall-clock seconds.
    """

    snr_db: np.ndarray
    ratio_db: np.ndarray
    psi: np.ndarray
    levels: np.ndarray
    p_det: np.ndarray
    range_q: np.ndarray
    doppler_q: np.ndarray
    metric_q: np.ndarray
    metric_miss_q: np.ndarray
    p_zero: np.ndarray
    bits_q: np.ndarray
    edge_factor: np.ndarray
    config: dict
    meta: dict

    _ARRAYS = (
        "snr_db", "ratio_db", "psi", "levels", "p_det", "range_q", "doppler_q", "metric_q",
        "metric_miss_q", "p_zero", "bits_q", "edge_factor",
    )

    def save(self, path: str | Path) -> None:
        """Write the tables to ``path`` (compressed ``.npz``)."""
        arrays = {k: np.asarray(getattr(self, k)) for k in self._ARRAYS}
        np.savez_compressed(
            path, **arrays, config=json.dumps(self.config), meta=json.dumps(self.meta)
        )

    @classmethod
    def load(cls, path: str | Path) -> AbstractTables:
        """Read tables written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in cls._ARRAYS}
            return cls(**arrays, config=json.loads(str(z["config"])), meta=json.loads(str(z["meta"])))


def _config_fields(cfg: OtfsConfig) -> dict:
    """The fields of ``cfg`` the tables are specific to, JSON-able."""
    out = {}
    for f in dataclasses.fields(cfg):
        if f.name in _FREE_FIELDS:
            continue
        value = getattr(cfg, f.name)
        out[f.name] = [dataclasses.asdict(p) for p in value] if f.name == "nlos_paths" else value
    return out


# ---- calibration ----------------------------------------------------------------------


def _node_links(
    n: int, cfg: OtfsConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances at each ψ node (either side of a whole sample), speeds, node index."""
    node = np.repeat(np.arange(PSI_GRID.size), n)
    mirror = rng.random(node.size) < 0.5
    frac = np.where(mirror, 1.0 - PSI_GRID[node], PSI_GRID[node])
    whole = rng.integers(1, cfg.acquisition_window_samples - 2, node.size)
    d = (whole + frac) * cfg.delay_bin_m
    v = rng.uniform(-_CALIBRATION_SPEED_MPS, _CALIBRATION_SPEED_MPS, node.size)
    return d, v, node


def _quantiles(x: np.ndarray) -> np.ndarray:
    return np.quantile(x, LEVELS) if x.size else np.zeros(LEVELS.size)


def _point(
    cfg: OtfsConfig, n: int, rng: np.random.Generator, calls: list[int]
) -> tuple[np.ndarray, ...]:
    """Every table entry at one (SNR, ratio): arrays over the ψ nodes.

    Where fewer than :data:`_RARE_DETECTION` of the links are detected (the foot of the
    waterfall), :data:`_EXTRA_BATCHES` more batches are simulated so that the detected
    links' distributions rest on more than a few dozen links per node; a ψ node with fewer
    than :data:`_POOL_BELOW` detected links then takes its distributions from all ψ nodes
    pooled (at such SNRs noise, not the data's leakage, sets the error). The number of
    links simulated is appended to ``calls``.
    """
    batches = [_node_links(n, cfg, rng)]
    links = [simulate_links(batches[0][0], batches[0][1], cfg, rng=rng)]
    if 0.0 < links[0].detected.mean() < _RARE_DETECTION:
        for _ in range(_EXTRA_BATCHES):
            batches.append(_node_links(n, cfg, rng))
            links.append(simulate_links(batches[-1][0], batches[-1][1], cfg, rng=rng))
    d, v, node = (np.concatenate([b[i] for b in batches]) for i in range(3))
    det = np.concatenate([lk.detected for lk in links])
    err = np.concatenate([lk.range_m for lk in links]) - d
    dop = np.concatenate([lk.doppler_hz for lk in links]) + v * cfg.carrier_hz / SPEED_OF_LIGHT
    rel = np.concatenate([lk.metric_db - lk.snr_db for lk in links])
    errors = np.concatenate([lk.bit_errors for lk in links])
    calls.append(d.size)
    p = PSI_GRID.size
    out = [np.empty(p), *(np.empty((p, LEVELS.size)) for _ in range(4)), np.empty(p),
           np.empty((p, LEVELS.size))]
    for k in range(p):
        at = node == k
        out[0][k] = det[at].mean()
        hit = at & det if (at & det).sum() >= _POOL_BELOW else det
        miss = at & ~det if (at & ~det).sum() >= _POOL_BELOW else ~det
        out[1][k] = _quantiles(err[hit])
        out[2][k] = _quantiles(dop[hit])
        out[3][k] = _quantiles(rel[hit])
        out[4][k] = _quantiles(rel[miss]) if miss.sum() >= _MIN_SAMPLES else out[3][k]
        e = errors[hit]
        out[5][k] = np.mean(e == 0) if e.size else 1.0
        out[6][k] = _quantiles(e[e > 0].astype(float))
    return tuple(out)


def _edge_factor(cfg: OtfsConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """Detection per bin of |v| / max_speed_mps, relative to the inner half's (at 30 dB)."""
    c = cfg.replace(pilot_snr_db=30.0, data_to_pilot_db=-10.0)
    frac = (np.repeat(np.arange(EDGE_BINS), n) + rng.random(EDGE_BINS * n)) / EDGE_BINS
    v = frac * c.max_speed_mps * np.where(rng.random(frac.size) < 0.5, -1.0, 1.0)
    d = rng.uniform(c.delay_bin_m, c.acquisition_range_m - c.delay_bin_m, frac.size)
    det = simulate_links(d, v, c, rng=rng).detected.reshape(EDGE_BINS, n).mean(axis=1)
    centre = det[: EDGE_BINS // 2].mean()
    return np.clip(det / centre, 0.0, 1.0)


def calibrate(
    cfg: OtfsConfig | None = None,
    *,
    links_per_node: int = _LINKS_PER_NODE,
    seed: int = _SEED,
    snr_db: np.ndarray = SNR_GRID_DB,
    ratio_db: np.ndarray = RATIO_GRID_DB,
) -> AbstractTables:
    """Measure the tables with :func:`otfs.simulate_links`.

    At every (ratio, SNR) node one call (four at the waterfall's foot) simulates
    ``links_per_node`` links at each ψ node
    (distances ``(k + ψ)·c·Ts`` or ``(k + 1 − ψ)·c·Ts``, k uniform over the acquisition
    window, radial speeds uniform in ±100 m/s), with the pilot SNR fixed (no link budget).

    Parameters
    ----------
    cfg : OtfsConfig, optional
        The receiver; default ``OtfsConfig()``. Its SNR, ratio and link budget are replaced.
    links_per_node : int
        Links per (ratio, SNR, ψ) node (default 1536: ~2.7 M links in all with the
        extra batches at the foot of the waterfall, see :func:`_point`).
    seed : int
    snr_db, ratio_db : ndarray
        The grid (increasing).

    Returns
    -------
    AbstractTables
    """
    base = (OtfsConfig() if cfg is None else cfg).replace(link_budget=None)
    if base.nlos_paths:
        raise ConfigError(f"calibrate: cfg.nlos_paths must be empty; got {base.nlos_paths!r}")
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    shape = (len(ratio_db), len(snr_db))
    parts: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(shape[0])]
    calls: list[int] = []
    for i, ratio in enumerate(ratio_db):
        for snr in snr_db:
            c = base.replace(pilot_snr_db=float(snr), data_to_pilot_db=float(ratio))
            parts[i].append(_point(c, links_per_node, rng, calls))
            log.info("calibrated ratio %+g dB, SNR %g dB (%.0f s)", ratio, snr,
                     time.perf_counter() - t0)
    stacked = [np.array([[p[f] for p in row] for row in parts]) for f in range(7)]
    edge = _edge_factor(base, 2 * links_per_node, rng)
    seconds = time.perf_counter() - t0
    links = sum(calls) + 2 * EDGE_BINS * links_per_node
    return AbstractTables(
        snr_db=np.asarray(snr_db, dtype=float),
        ratio_db=np.asarray(ratio_db, dtype=float),
        psi=PSI_GRID.copy(),
        levels=LEVELS.copy(),
        p_det=stacked[0],
        range_q=stacked[1].astype(np.float32),
        doppler_q=stacked[2].astype(np.float32),
        metric_q=stacked[3].astype(np.float32),
        metric_miss_q=stacked[4].astype(np.float32),
        p_zero=stacked[5],
        bits_q=stacked[6].astype(np.float32),
        edge_factor=edge,
        config=_config_fields(base),
        meta={"seed": int(seed), "links_per_node": int(links_per_node), "links": int(links),
              "seconds": round(seconds, 1)},
    )


# ---- tables in use --------------------------------------------------------------------


@functools.cache
def default_tables() -> AbstractTables:
    """The tables shipped with the package (``otfs/data/abstract.npz``)."""
    ref = resources.files("otfs") / "data" / DATA_FILE
    with resources.as_file(ref) as path:
        if not path.is_file():
            raise ConfigError(
                f"otfs.abstract: the table file {path} is missing; regenerate it with "
                "`python -m otfs.abstract`"
            )
        return AbstractTables.load(path)


def load_tables(path: str | Path | None = None) -> AbstractTables:
    """Tables from ``path``, or the packaged ones."""
    return default_tables() if path is None else AbstractTables.load(path)


def check_config(cfg: OtfsConfig, tables: AbstractTables | None = None) -> None:
    """Raise :class:`~swarmloc.errors.ConfigError` unless the tables hold for ``cfg``.

    Every :class:`OtfsConfig` field but the pilot SNR, the data/pilot ratio and the
    link budget must be the calibration's, and the ratio within the tables' range.
    """
    tables = default_tables() if tables is None else tables
    got = _config_fields(cfg)
    for name, want in tables.config.items():
        if got.get(name) != want:
            raise ConfigError(
                f"otfs-abstract: the link tables hold for OtfsConfig.{name} = {want!r}; "
                f"got {got.get(name)!r} (regenerate them with `python -m otfs.abstract`)"
            )
    lo, hi = tables.ratio_db[0], tables.ratio_db[-1]
    if not lo <= cfg.data_to_pilot_db <= hi:
        raise ConfigError(
            f"otfs-abstract: data_to_pilot_db must be in [{lo:g}, {hi:g}] dB (the tables' "
            f"range); got {cfg.data_to_pilot_db!r}"
        )


FINE_SNR_STEP_DB = 0.25
FINE_PSI_NODES = 33
"""The sampler's grid: the tables resampled to 0.25 dB and ψ steps of 1/64 once per ratio."""


@dataclasses.dataclass(frozen=True, eq=False)
class _Slice:
    """The tables at one data/pilot ratio on the fine grid, flattened over (SNR, ψ) cells."""

    snr0_db: float
    n_snr: int
    p_det: np.ndarray  # (S·P,)
    range_q: np.ndarray  # (S·P, Q) float32
    doppler_q: np.ndarray
    metric_both_q: np.ndarray  # (2·S·P, Q): the detected links' rows, then the missed links'
    p_zero: np.ndarray
    bits_q: np.ndarray


def _weights(nodes: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower node index and upper weight of each ``x`` (clamped to the nodes)."""
    f = np.interp(x, nodes, np.arange(nodes.size, dtype=float))
    i = np.minimum(f.astype(np.intp), nodes.size - 2)
    return i, f - i


_P_CLIP = 1e-6


def _mix(lo: np.ndarray, hi: np.ndarray, w: np.ndarray, mode: str) -> np.ndarray:
    """Interpolate between two nodes' values with weight ``w`` on ``hi``.

    ``"linear"``; ``"geometric"`` for error quantiles, whose scale goes as a power of the
    SNR and the ratio (where both have the same sign, else linear); ``"logit"`` for
    probabilities, which cross the waterfall as a sigmoid (linear interpolation of a
    convex foot overestimates it: +7 % at 11.5 dB).
    """
    w = np.asarray(w, dtype=float)
    if mode == "logit":
        a = np.clip(lo, _P_CLIP, 1.0 - _P_CLIP)
        b = np.clip(hi, _P_CLIP, 1.0 - _P_CLIP)
        x = (1.0 - w) * np.log(a / (1.0 - a)) + w * np.log(b / (1.0 - b))
        p = 1.0 / (1.0 + np.exp(-x))
        # the clip's ends back to exact 0 and 1, so a certain outcome stays certain
        return np.where(p <= _P_CLIP * 1.0001, 0.0, np.where(p >= 1.0 - _P_CLIP * 1.0001, 1.0, p))
    linear = (1.0 - w) * lo + w * hi
    if mode == "linear":
        return linear
    same = (lo * hi) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        geo = np.sign(lo) * np.exp((1.0 - w) * np.log(np.abs(lo)) + w * np.log(np.abs(hi)))
    return np.where(same, geo, linear)


def _along(a: np.ndarray, nodes: np.ndarray, x: np.ndarray, axis: int, mode: str) -> np.ndarray:
    """``a`` interpolated along ``axis`` from ``nodes`` to the points ``x``."""
    i, w = _weights(nodes, x)
    shape = [1] * a.ndim
    shape[axis] = w.size
    return _mix(np.take(a, i, axis=axis), np.take(a, i + 1, axis=axis), w.reshape(shape), mode)


_MODES = {"range_q": "geometric", "doppler_q": "geometric", "metric_q": "linear",
          "metric_miss_q": "linear", "p_det": "logit", "p_zero": "logit", "bits_q": "geometric"}
_DATA_FIELDS = ("p_zero", "bits_q")  # interpolated across the ratio at equal data SNR


@functools.lru_cache(maxsize=16)
def _slice(tables: AbstractTables, ratio_db: float) -> _Slice:
    """The tables at ``ratio_db`` on the fine (SNR, ψ) grid.

    The receiver's fields (detection, range, Doppler, metric) are interpolated across the
    ratio at equal pilot SNR; the bit errors at equal *data* SNR (pilot SNR + ratio), which
    sets them: the node below is read 'ratio − node' dB higher in pilot SNR, the one above
    lower (clamped to the grid).
    """
    snr = np.arange(tables.snr_db[0], tables.snr_db[-1] + 1e-9, FINE_SNR_STEP_DB)
    psi = np.linspace(0.0, 0.5, FINE_PSI_NODES)
    i, w = _weights(tables.ratio_db, np.array([ratio_db]))
    i, w = int(i[0]), float(w[0])
    out = {}
    for name, mode in _MODES.items():
        a = getattr(tables, name).astype(float)
        per_node = []
        for k in (i, i + 1):
            at_snr = snr + (ratio_db - tables.ratio_db[k] if name in _DATA_FIELDS else 0.0)
            fine = _along(a[k], tables.snr_db, at_snr, 0, mode)
            per_node.append(_along(fine, tables.psi, psi, 1, mode))
        mixed = _mix(per_node[0], per_node[1], np.asarray(w), mode)
        out[name] = np.ascontiguousarray(
            mixed.reshape(snr.size * psi.size, *a.shape[3:]), dtype=np.float32
        )
    out["metric_both_q"] = np.concatenate([out.pop("metric_q"), out.pop("metric_miss_q")])
    return _Slice(snr0_db=float(snr[0]), n_snr=int(snr.size), **out)


_U_BITS = 16
_U_SCALE = float(1 << _U_BITS)


@functools.cache
def _level_lut(levels_key: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Lower level index and weight of every 16-bit uniform (the inverse CDF's abscissa).

    ``u = (j + 0.5) / 2¹⁶`` for ``j`` = 0 … 2¹⁶ − 1, so a draw never lands on level 1.
    """
    levels = np.asarray(levels_key)
    u = (np.arange(1 << _U_BITS) + 0.5) / _U_SCALE
    pos = np.interp(u, levels, np.arange(levels.size, dtype=float))
    k = np.minimum(pos.astype(np.int32), levels.size - 2)
    return k, (pos - k).astype(np.float32)


def _draw(q: np.ndarray, row: np.ndarray, j: np.ndarray, lut: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Inverse-CDF draw: quantile rows ``q[row]`` at the 16-bit uniforms ``j``."""
    k, w = lut[0][j], lut[1][j]
    flat = row * np.int32(q.shape[1]) + k
    qf = q.ravel()
    lo = qf[flat]
    return lo + (qf[flat + 1] - lo) * w


def _uniforms(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Eight independent 16-bit uniform integers per link, from two raw 64-bit draws."""
    raw = rng.integers(0, np.iinfo(np.uint64).max, size=(2, n), dtype=np.uint64, endpoint=True)
    parts = raw.view(np.uint16).reshape(2, n, 4)
    return [parts[a, :, b] for a in range(2) for b in range(4)]


def _pick(frac_index: np.ndarray, j: np.ndarray, n_nodes: int) -> np.ndarray:
    """One of the two bracketing nodes, the upper with probability of the fractional part."""
    lower = np.floor(frac_index)
    node = lower.astype(np.int32) + (j < (frac_index - lower) * np.float32(_U_SCALE))
    return np.minimum(node, n_nodes - 1)


def sample_links(
    distances_m: np.ndarray,
    radial_speeds_mps: np.ndarray,
    cfg: OtfsConfig | None = None,
    *,
    rng: np.random.Generator,
    tables: AbstractTables | None = None,
) -> LinkResults:
    """Draw the outcome of ``n`` links from the abstraction: :func:`otfs.simulate_links`'s result.

    Parameters
    ----------
    distances_m : (n,) float
        One-way distances (>= 0) of the first-arriving path (with an NLoS bias if any).
    radial_speeds_mps : (n,) float
        d/dt of the distance (positive receding), ``|v| <= cfg.max_speed_mps``.
    cfg : OtfsConfig, optional
        Default ``OtfsConfig()``. Every field but the pilot SNR, the data/pilot ratio
        (within the tables' range) and the link budget must be the tables'.
    rng : numpy.random.Generator
    tables : AbstractTables, optional
        Default: the packaged tables.

    Returns
    -------
    LinkResults
        Same fields and conventions as :func:`otfs.simulate_links` (range ``inf``,
        Doppler NaN and all bits lost where not detected).

    Raises
    ------
    ConfigError
        Bad arrays, a configuration the tables do not hold for.
    """
    cfg = OtfsConfig() if cfg is None else cfg
    if not isinstance(cfg, OtfsConfig):
        raise ConfigError(f"sample_links: cfg must be an OtfsConfig; got {describe(cfg)}")
    tables = default_tables() if tables is None else tables
    check_config(cfg, tables)
    d, v = check_link_inputs("sample_links", distances_m, radial_speeds_mps, cfg, rng)
    vmax = cfg.max_speed_mps
    sl = _slice(tables, float(cfg.data_to_pilot_db))
    n = d.shape[0]

    snr = pilot_snr_db(d, cfg)
    u_samples = d / cfg.delay_bin_m
    frac = (u_samples - np.floor(u_samples)).astype(np.float32)
    psi = np.minimum(frac, np.float32(1.0) - frac)
    j = _uniforms(rng, n)
    s_idx = np.clip((snr - sl.snr0_db) * (1.0 / FINE_SNR_STEP_DB), 0.0, sl.n_snr - 1)
    cell = _pick(s_idx.astype(np.float32), j[0], sl.n_snr) * np.int32(FINE_PSI_NODES)
    cell += _pick(psi * np.float32(2 * (FINE_PSI_NODES - 1)), j[1], FINE_PSI_NODES)
    p = sl.p_det[cell]
    edge = np.abs(v) >= _edge_start(tables) * vmax
    if edge.any():
        bins = np.minimum((np.abs(v[edge]) / vmax * EDGE_BINS).astype(np.intp), EDGE_BINS - 1)
        p[edge] *= tables.edge_factor[bins]
    det = j[2] < p * np.float32(_U_SCALE)
    det &= u_samples <= cfg.acquisition_window_samples - 0.5

    lut = _level_lut(tuple(tables.levels))
    range_m = np.where(det, d + _draw(sl.range_q, cell, j[3], lut), np.inf)
    nu = v * (-cfg.carrier_hz / SPEED_OF_LIGHT)
    doppler = np.where(det, nu + _draw(sl.doppler_q, cell, j[4], lut), np.nan)
    # one table for the metric: the detected links' rows, then the missed links'
    metric = snr + _draw(sl.metric_both_q, np.where(det, cell, cell + sl.p_det.size), j[5], lut)
    bits = cfg.bits_per_frame
    errors = _bit_errors(sl, cell, j[6], lut)
    return LinkResults(
        range_m=range_m,
        doppler_hz=doppler,
        detected=det,
        snr_db=snr,
        bit_errors=np.where(det, errors, bits),
        bits=np.full(n, bits, dtype=np.int64),
        metric_db=metric,
    )


def _edge_start(tables: AbstractTables) -> float:
    """|v| / max_speed_mps from which the edge factor is below 1 (1.0 when never)."""
    below = np.flatnonzero(tables.edge_factor < 1.0)
    return float(below[0]) / EDGE_BINS if below.size else 1.0


def _bit_errors(sl: _Slice, cell: np.ndarray, j: np.ndarray, lut: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """0 with probability ``p_zero``, else a draw from the errored frames' quantiles."""
    p0 = sl.p_zero[cell] * np.float32(_U_SCALE)
    clean = j < p0
    # the uniform above p0, stretched back to a full 16-bit uniform
    tail = (j - p0) / np.maximum(np.float32(_U_SCALE) - p0, np.float32(1.0))
    jt = np.clip(tail * np.float32(_U_SCALE), 0, _U_SCALE - 1).astype(np.int32)
    errors = np.maximum(np.rint(_draw(sl.bits_q, cell, jt, lut)), 1.0)
    return np.where(clean, 0, errors).astype(np.int64)


# ---- regeneration: `swarmloc calibrate`, or `python -m otfs.abstract` ----------------------


def packaged_path() -> Path:
    """Where the packaged tables live in the source tree (``otfs/data/abstract.npz``)."""
    return Path(__file__).with_name("data") / DATA_FILE


def regenerate(
    out: str | Path | None = None, *, links_per_node: int = _LINKS_PER_NODE, seed: int = _SEED
) -> AbstractTables:
    """Calibrate the default receiver on the default grid and write the tables.

    Parameters
    ----------
    out : path, optional
        Default :func:`packaged_path` (what ``sample_links`` then reads).
    links_per_node, seed : int
        See :func:`calibrate` (defaults: 1536 links per node, 2.05 M links, ~4 min on
        two cores).

    Returns
    -------
    AbstractTables
    """
    if isinstance(links_per_node, bool) or not isinstance(links_per_node, int) or links_per_node < 16:
        raise ConfigError(f"links_per_node must be an int >= 16; got {describe(links_per_node)}")
    path = packaged_path() if out is None else Path(out)
    tables = calibrate(links_per_node=links_per_node, seed=seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tables.save(path)
    if path.resolve() == packaged_path().resolve():
        default_tables.cache_clear()
        _slice.cache_clear()
    log.info("wrote %s: %d links in %.0f s", path, tables.meta["links"], tables.meta["seconds"])
    return tables


if __name__ == "__main__":
    from swarmloc.entry import limit_blas_threads  # one BLAS thread, as every entry point

    limit_blas_threads()
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    regenerate()
