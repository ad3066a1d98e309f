"""The air side's physics: who hears whom in one polling round, and what they measure.

In a polling round every UAV transmits one frame and every other UAV tries to
receive it, so a round has L(L−1) ordered links ``rx ← tx``. All arrays here are
``(L, L)`` and indexed ``[rx, tx]``. A round lasts L frame times (L · 57.9 µs,
2.9 ms at L = 50, 58 ms at L = 1000, DESIGN §5). The UAVs transmit in the order the
round's ``SWARM_POLL`` announces (:func:`transmit_order`, seeded by its
``schedule_seed``, the round index), one frame each, so transmitter k's frame goes
out :func:`slot_times` ``[k]`` after the round's start; with ``[ranging] timing =
"timed"`` (the default) link ``rx ← tx`` is measured at that instant, at both UAVs'
positions then (constant velocity over the round: at 10 m/s and 5 m/s² the
acceleration term is 8 mm after 58 ms), and the two directions of a pair are
measured up to a round apart. ``"snapshot"`` measures the whole round at the
positions of its start.

Order of the effects, and why:

1. **Retention** (the paper's random link removal): each *unordered* pair i–j is
   kept with probability ``retention``, both directions together, because the
   paper removes entries of the symmetric range matrix. A removed pair is not
   simulated at all.
2. **Range limit** ``max_range_m``: longer links fail (a hard link-budget cutoff);
   with ``nearest_k`` only the pairs where one UAV is among the other's k nearest
   are measured.
3. **NLoS**: a fraction of the *unordered* pairs range on a reflected first
   path: both directions see the same excess path length, uniform in
   ``nlos_bias_m``. In the OTFS model that longer path is what the receiver's
   pilot sees (its distance goes into ``simulate_links``); in the Gaussian model
   the bias is added to the true distance.
4. **Ranging**: ``"otfs"`` simulates every surviving ordered link with
   :func:`otfs.simulate_links` (independent noise per direction, detection,
   Doppler, SNR and the bit errors of the frame's data); ``"otfs-abstract"`` draws
   the same results from the link abstraction calibrated on it
   (:func:`otfs.abstract.sample_links`, for large swarms), on the same path (NLoS
   distance, clock offsets and frequency offsets alike); ``"gaussian"`` draws
   ``d + bias + N(0, sigma_m²)`` (clipped at 0), with no Doppler or SNR.

One-way ranging d = c·τ assumes the UAVs' clocks are synchronized (DESIGN §6.8);
with ``[clocks] model = "ideal"`` (the default) the simulation, like the paper, makes
that assumption. With clocks (:mod:`scenarios.clocks`, issue 15) each one-way range
rx ← tx is c·(τ + θ_rx(t) − θ_tx(t)) at its transmission t, and its frequency offset
f_c·(s_tx − s_rx) adds to the Doppler (see :func:`poll_round`).

:class:`PacketLossModel` is the relay → ground-station network's packet loss,
which the swarm node applies to the MAVLink packets it sends.

The world (:func:`world_state`): the truth is in the scenario's NED frame, and the
``[anchors]`` beacons are nodes L .. L + B − 1 of every round after the UAVs, at rest at
their surveyed positions, ranging and ranged through the same link model.
:class:`BaroModel` is each UAV's barometer (``[baro]``).
"""

from __future__ import annotations

import enum
import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenarios.model import OtfsSpec, Scenario
from swarmloc.errors import ScenarioError, describe

__all__ = [
    "BaroModel",
    "LinkQuality",
    "PacketLossModel",
    "RoundMeasurement",
    "link_geometry",
    "poll_round",
    "slot_times",
    "transmit_order",
    "world_state",
]

log = logging.getLogger(__name__)


class LinkQuality(enum.IntFlag):
    """The per-link ``quality`` flag a receiver reports (a uint8 bit field).

    Only what the receiver itself knows: never whether a link is NLoS.
    """

    NONE = 0
    DETECTED = 1  # the pilot was detected; the range is valid
    DOPPLER = 2  # the Doppler estimate is valid
    SNR = 4  # the SNR estimate is valid
    PAYLOAD_OK = 8  # the frame's data decoded with zero bit errors


@dataclass(frozen=True, eq=False)
class RoundMeasurement:
    """What the receivers measured in one polling round, plus the simulation's truth.

    Every array has shape (L, L) and is indexed ``[rx, tx]``.

    Attributes
    ----------
    ranges : ndarray of float64
        Measured range in metres; ``inf`` where not heard; 0 on the diagonal
        (the range-matrix convention of ``localization.localize``). Not symmetric:
        each direction is its own measurement.
    doppler_hz : ndarray of float64
        Doppler shift of tx's frame at rx (positive = approaching); NaN where none.
    snr_db : ndarray of float64
        The receiver's estimate of the link's pilot SNR (``otfs``'s matched-filter
        ``metric_db``); NaN where none.
    detected : ndarray of bool
        The receiver heard the transmitter (False on the diagonal).
    quality : ndarray of uint8
        :class:`LinkQuality` bits.
    bit_errors, bits : int
        Data bit errors and bits carried, summed over the detected links of the
        round (the ISAC communication figure; 0 and 0 in the Gaussian model).
        Frames that were not detected are not counted here (they are missing
        links, see ``detected``).
    true_distances_m : ndarray of float64
        Simulation truth: the geometric distances (for scoring only).
    attempted : ndarray of bool
        Simulation truth: the links that survived retention and the range limit
        and so were simulated.
    nlos : ndarray of bool
        Simulation truth: the links ranged on a reflected (biased) path.
    clock_range_m : ndarray of float64, optional
        Simulation truth: c·(θ_rx − θ_tx) at each link's transmission, the clocks'
        part of ``ranges``; None with ideal clocks.
    """

    ranges: np.ndarray
    doppler_hz: np.ndarray
    snr_db: np.ndarray
    detected: np.ndarray
    quality: np.ndarray
    bit_errors: int
    bits: int
    true_distances_m: np.ndarray
    attempted: np.ndarray
    nlos: np.ndarray
    clock_range_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        shape = self.ranges.shape
        if len(shape) != 2 or shape[0] != shape[1]:
            raise ScenarioError(f"RoundMeasurement.ranges must be (L, L); got shape {shape}")
        for name in (
            "doppler_hz",
            "snr_db",
            "detected",
            "quality",
            "true_distances_m",
            "attempted",
            "nlos",
        ):
            if getattr(self, name).shape != shape:
                raise ScenarioError(
                    f"RoundMeasurement.{name} must have shape {shape}; got {getattr(self, name).shape}"
                )

    @property
    def size(self) -> int:
        """Swarm size L."""
        return int(self.ranges.shape[0])

    @property
    def ber(self) -> float:
        """Bit error rate of the round's data (NaN if no bits were carried)."""
        return self.bit_errors / self.bits if self.bits else math.nan


def link_geometry(
    positions: np.ndarray, velocities: np.ndarray, slot_s: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Distances and radial speeds of every ordered pair.

    Parameters
    ----------
    positions, velocities : ndarray, shape (L, 3)
        Metres and m/s.
    slot_s : ndarray, shape (L,), optional
        Each node's transmit time (:func:`slot_times`): link ``rx ← tx`` is taken at
        ``slot_s[tx]``, both UAVs moved on at constant velocity. None: all at once.

    Returns
    -------
    distances_m : ndarray, shape (L, L)
        ``|p_rx − p_tx|`` (symmetric, 0 on the diagonal).
    radial_speeds_mps : ndarray, shape (L, L)
        d/dt of the distance: positive = receding (the ``otfs`` convention);
        0 on the diagonal and for coincident UAVs.
    """
    dp = positions[:, None, :] - positions[None, :, :]
    dv = velocities[:, None, :] - velocities[None, :, :]
    if slot_s is not None:
        dp = dp + dv * slot_s[None, :, None]
    d = np.linalg.norm(dp, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        radial = np.where(d > 0, np.einsum("ijk,ijk->ij", dp, dv) / np.where(d > 0, d, 1.0), 0.0)
    return d, radial


def transmit_order(schedule_seed: int, size: int) -> np.ndarray:
    """The order in which the round's ``size`` nodes transmit: a permutation drawn
    from ``SWARM_POLL.schedule_seed`` alone, so the swarm and the station agree on it
    without sending it (and no other random stream is touched)."""
    return np.random.default_rng(int(schedule_seed)).permutation(int(size))


def slot_times(schedule_seed: int, size: int, frame_s: float) -> np.ndarray:
    """(size,) seconds after the round's start at which each node transmits its frame."""
    t = np.empty(int(size))
    t[transmit_order(schedule_seed, size)] = np.arange(int(size)) * float(frame_s)
    return t


def frame_seconds(scenario: Scenario) -> float:
    """One transmit slot: the OTFS frame N/Δf (57.9 µs at the defaults)."""
    return float(scenario.otfs.N) / float(scenario.otfs.delta_f_hz)


def _symmetric_mask(size: int, p: float, rng: np.random.Generator) -> np.ndarray:
    """Bernoulli(p) per unordered pair, mirrored; False on the diagonal."""
    upper = np.triu(rng.random((size, size)) < p, k=1)
    return upper | upper.T


def _nearest(distances: np.ndarray, k: int) -> np.ndarray:
    """Pairs where either UAV is among the other's k nearest (symmetric, zero diagonal)."""
    n = distances.shape[0]
    d = distances + np.diag(np.full(n, np.inf))
    k = min(k, n - 1)
    nearest = np.argpartition(d, k - 1, axis=1)[:, :k]
    mask = np.zeros((n, n), dtype=bool)
    mask[np.repeat(np.arange(n), k), nearest.ravel()] = True
    return mask | mask.T


def _check_state(positions: object, velocities: object) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(positions, dtype=float)
    v = np.asarray(velocities, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ScenarioError(
            f"poll_round positions must be a finite (L, 3) array; got shape {p.shape}"
        )
    if v.shape != p.shape or not np.all(np.isfinite(v)):
        raise ScenarioError(
            f"poll_round velocities must be a finite array of shape {p.shape}; got shape {v.shape}"
        )
    return p, v


@functools.lru_cache(maxsize=8)
def _otfs_config(spec: OtfsSpec) -> object:
    return spec.config()


def _link_model(model: str) -> Callable[..., Any]:
    """``simulate_links``'s signature and result: the full frame simulation or its abstraction."""
    if model == "otfs-abstract":
        from otfs.abstract import sample_links

        return sample_links
    import otfs

    return otfs.simulate_links


def poll_round(
    scenario: Scenario,
    positions: np.ndarray,
    velocities: np.ndarray,
    rng: np.random.Generator,
    *,
    silent: np.ndarray | None = None,
    slot_s: np.ndarray | None = None,
    clock_offsets_s: np.ndarray | None = None,
    clock_skews: np.ndarray | None = None,
) -> RoundMeasurement:
    """Simulate one polling round: every UAV transmits once, the others receive.

    Parameters
    ----------
    scenario : Scenario
        Its ``[ranging]`` and ``[otfs]`` sections are used.
    positions : ndarray, shape (L, 3)
        True positions in metres at the round's time.
    velocities : ndarray, shape (L, 3)
        True velocities in m/s (for the Doppler of the OTFS model).
    rng : numpy.random.Generator
        Retention, NLoS and ranging noise (e.g. ``scenario.rng("air")``, reused
        across rounds).
    silent : ndarray of bool, shape (L,), optional
        A fault: these UAVs' radios are off this round, so they neither transmit
        nor receive. Their links are drawn as usual and then blanked, so the other
        links see the same random draws as without the fault.
    slot_s : ndarray, shape (L,), optional
        Each node's transmit time after the round's start (:func:`slot_times`): link
        ``rx ← tx`` is measured at ``slot_s[tx]``, with ``positions`` and
        ``velocities`` those of the round's start. None: all at the start (snapshot).
    clock_offsets_s, clock_skews : ndarray, shape (L,), optional
        Every node's clock offset θ at the round's start (seconds) and skew s
        (dimensionless, 1e-6 = 1 ppm), e.g. :class:`scenarios.clocks.ClockModel`'s
        ``offsets_s`` / ``skews``. Link ``rx ← tx``, sent at t = ``slot_s[tx]``, then
        measures ``c·(θ_rx + s_rx·t − θ_tx − s_tx·t)`` more than its distance, and its
        carrier is off by ``f_c·(s_tx − s_rx)`` Hz (a fast transmitter looks like an
        approaching one). Gaussian model: added to the noisy range (not clipped at 0:
        a pseudo-range may be negative). OTFS models (``"otfs"`` and ``"otfs-abstract"``
        alike): the frequency offset is handed to the link model as the equivalent
        radial speed, so the receiver estimates it like Doppler, and a link whose total
        lies outside the receiver's Doppler window is not detected; the offset is added
        to the measured range *after* the link model, because it moves the receiver's time reference, not the
        signal: path loss, SNR and the timing acquisition are the true distance's.
        None (the default): ideal clocks, today's ranges bit for bit.

    Returns
    -------
    RoundMeasurement
        Arrays (L, L) indexed ``[rx, tx]``; see the module docstring for the model.

    Raises
    ------
    ScenarioError
        Bad state arrays, or OTFS parameters the ``otfs`` package rejects.
    """
    p, v = _check_state(positions, velocities)
    size = p.shape[0]
    off = np.zeros(size, dtype=bool) if silent is None else np.asarray(silent)
    if off.shape != (size,) or off.dtype != bool:
        raise ScenarioError(
            f"poll_round silent must be a bool array of shape ({size},); got {describe(silent)}"
        )
    cut = off[:, None] | off[None, :]
    spec = scenario.ranging
    slot = None if slot_s is None else np.asarray(slot_s, dtype=np.float64)
    if slot is not None and (slot.shape != (size,) or not np.isfinite(slot).all() or (slot < 0).any()):
        raise ScenarioError(f"poll_round slot_s must be {size} finite times >= 0 (seconds); got {describe(slot_s)}")
    distances, radial = link_geometry(p, v, slot)
    clock_m, cfo_mps = _clock_terms(size, clock_offsets_s, clock_skews, slot_s)

    attempted = (
        _symmetric_mask(size, spec.retention, rng)
        if spec.retention < 1
        else ~np.eye(size, dtype=bool)
    )
    attempted &= distances <= spec.max_range_m
    if spec.nearest_k:
        attempted &= _nearest(distances, spec.nearest_k)
    nlos = np.zeros((size, size), dtype=bool)
    bias = np.zeros((size, size))
    if spec.nlos_fraction > 0:
        nlos = _symmetric_mask(size, spec.nlos_fraction, rng) & attempted
        upper = np.triu(rng.uniform(*spec.nlos_bias_m, size=(size, size)), k=1)
        bias = np.where(nlos, upper + upper.T, 0.0)

    ranges = np.full((size, size), np.inf)
    doppler = np.full((size, size), np.nan)
    snr = np.full((size, size), np.nan)
    detected = np.zeros((size, size), dtype=bool)
    quality = np.zeros((size, size), dtype=np.uint8)
    bit_errors = bits = 0
    rx, tx = np.nonzero(attempted)

    if spec.model == "gaussian":
        noisy = distances[rx, tx] + bias[rx, tx] + spec.sigma_m * rng.standard_normal(rx.size)
        ranges[rx, tx] = np.maximum(noisy, 0.0)
        if clock_m is not None:
            ranges[rx, tx] += clock_m[rx, tx]
        detected[rx, tx] = True
        quality[rx, tx] = LinkQuality.DETECTED
    else:
        cfg = _otfs_config(scenario.otfs)
        speed = radial[rx, tx]
        if cfo_mps is not None:
            # the carrier offset is Doppler to the receiver; outside its window it hears nothing
            speed = speed + cfo_mps[rx, tx]
            inside = np.abs(speed) <= cfg.max_speed_mps
            rx, tx, speed = rx[inside], tx[inside], speed[inside]
        links = _link_model(spec.model)(distances[rx, tx] + bias[rx, tx], speed, cfg, rng=rng)
        heard = np.asarray(links.detected, dtype=bool)
        r, t = rx[heard], tx[heard]
        ranges[r, t] = np.asarray(links.range_m, dtype=float)[heard]
        if clock_m is not None:
            ranges[r, t] += clock_m[r, t]
        doppler[r, t] = np.asarray(links.doppler_hz, dtype=float)[heard]
        # The receiver reports its own matched-filter SNR estimate, not the truth.
        snr[r, t] = np.asarray(links.metric_db, dtype=float)[heard]
        detected[r, t] = True
        errors = np.asarray(links.bit_errors)[heard]
        flag = np.full(r.size, LinkQuality.DETECTED, dtype=np.uint8)
        flag |= np.where(np.isfinite(doppler[r, t]), np.uint8(LinkQuality.DOPPLER), np.uint8(0))
        flag |= np.where(np.isfinite(snr[r, t]), np.uint8(LinkQuality.SNR), np.uint8(0))
        flag |= np.where(errors == 0, np.uint8(LinkQuality.PAYLOAD_OK), np.uint8(0))
        quality[r, t] = flag
        on = ~cut[r, t]  # a silent receiver decoded nothing
        bit_errors = int(errors[on].sum())
        bits = int(np.asarray(links.bits)[heard][on].sum())

    if cut.any():
        ranges[cut], doppler[cut], snr[cut] = np.inf, np.nan, np.nan
        detected[cut] = attempted[cut] = nlos[cut] = False
        quality[cut] = 0
    np.fill_diagonal(ranges, 0.0)
    log.debug(
        "round: %d of %d ordered links attempted, %d heard, %d NLoS",
        rx.size,
        size * (size - 1),
        int(detected.sum()),
        int(nlos.sum()),
    )
    return RoundMeasurement(
        ranges=ranges,
        doppler_hz=doppler,
        snr_db=snr,
        detected=detected,
        quality=quality,
        bit_errors=bit_errors,
        bits=bits,
        true_distances_m=distances,
        attempted=attempted,
        nlos=nlos,
        clock_range_m=clock_m,
    )


def _clock_terms(
    size: int, offsets: object, skews: object, slot_s: object
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(L, L) c·(θ_rx − θ_tx) at each link's transmission, and the frequency offset as the
    equivalent radial speed c·(s_rx − s_tx) (ν = −v·f_c/c); (None, None) for ideal clocks."""
    if offsets is None and skews is None:
        return None, None
    from otfs import SPEED_OF_LIGHT

    arrays = []
    for name, value in (("clock_offsets_s", offsets), ("clock_skews", skews)):
        a = np.zeros(size) if value is None else np.asarray(value, dtype=np.float64)
        if a.shape != (size,) or not np.isfinite(a).all():
            raise ScenarioError(f"poll_round {name} must be {size} finite numbers; got {describe(value)}")
        arrays.append(a)
    theta, s = arrays
    if (np.abs(s) >= 1e-3).any():
        raise ScenarioError(
            f"poll_round clock_skews must be fractional frequencies with |s| < 1e-3; got max {np.abs(s).max():g}"
        )
    t_tx = np.zeros(size) if slot_s is None else np.asarray(slot_s, dtype=np.float64)
    # θ_k at tx's transmission, to first order within the round
    at_tx = theta[:, None] + s[:, None] * t_tx[None, :]
    diff = at_tx - np.diag(at_tx)[None, :]
    np.fill_diagonal(diff, 0.0)
    return SPEED_OF_LIGHT * diff, SPEED_OF_LIGHT * (s[:, None] - s[None, :])


def world_state(scenario: Scenario, positions: np.ndarray, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every node of a round in NED: the UAVs (from the motion's box coordinates), then the beacons.

    Parameters
    ----------
    positions, velocities : ndarray, shape (L, 3)
        The motion model's state, box coordinates (x, y, height).

    Returns
    -------
    positions_ned, velocities_ned : ndarray, shape (L + B, 3)
        NED metres and m/s; beacons at rest. A reflection of the box coordinates, so
        every distance, and so every range, is the same as before.
    """
    frame = scenario.frame
    p = frame.to_ned(positions)
    v = frame.velocity_to_ned(velocities)
    if scenario.anchors.count:
        beacons = np.array(scenario.anchors.beacons_ned_m, dtype=float)
        p = np.vstack([p, beacons])
        v = np.vstack([v, np.zeros_like(beacons)])
    return p, v


class BaroModel:
    """Each UAV's barometric altitude: the truth + a common drifting offset + its own noise.

    h_i(t) = −z_i(t) + b(t) + n_i, b(0) = ``offset_m``, b a random walk with increments
    N(0, drift² Δt); n_i ~ N(0, ``noise_m``²) independent per UAV and reading.

    Parameters
    ----------
    noise_m, offset_m, drift_m_per_sqrt_s : float
        As ``[baro]``.
    rng : numpy.random.Generator
        E.g. ``scenario.rng("baro")`` (its own stream: baro on or off changes nothing else).
    """

    def __init__(self, *, noise_m: float, offset_m: float, drift_m_per_sqrt_s: float, rng: np.random.Generator) -> None:
        self.noise_m = float(noise_m)
        self.drift = float(drift_m_per_sqrt_s)
        self.offset_m = float(offset_m)
        self._t: float | None = None
        self._rng = rng

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> BaroModel | None:
        """The scenario's ``[baro]``, or None when it is off."""
        b = scenario.baro
        if not b.enabled:
            return None
        return cls(noise_m=b.noise_m, offset_m=b.offset_m, drift_m_per_sqrt_s=b.drift_m_per_sqrt_s,
                   rng=scenario.rng("baro"))

    def read(self, t_s: float, positions_ned: np.ndarray) -> np.ndarray:
        """The readings at ``t_s`` (not before the last), shape (L,), metres up."""
        if self._t is not None:
            if t_s < self._t:
                raise ScenarioError(f"BaroModel.read t_s must not go backwards: last {self._t}, got {t_s}")
            self.offset_m += self.drift * math.sqrt(t_s - self._t) * float(self._rng.standard_normal())
        self._t = float(t_s)
        p = np.asarray(positions_ned, dtype=float)
        return -p[:, 2] + self.offset_m + self.noise_m * self._rng.standard_normal(p.shape[0])


class PacketLossModel:
    """Which packets the relay → ground-station network drops, in send order.

    A two-state Gilbert–Elliott chain: in the *bad* state every packet is lost,
    in the *good* state none. With loss fraction p and mean burst (run of lost
    packets) b, P(bad → good) = 1/b and P(good → bad) = p / ((1 − p) b), so the
    long-run loss is p. ``burst_length = 1`` means independent losses (Bernoulli
    p), which is the chain with b = 1/(1 − p); a burstier network needs
    b >= 1/(1 − p).

    Parameters
    ----------
    loss : float
        Long-run fraction of packets lost, in [0, 1).
    burst_length : float
        1 = independent losses, else the mean run length of lost packets.
    rng : numpy.random.Generator
        E.g. ``scenario.rng("network")``.
    """

    def __init__(self, *, loss: float, burst_length: float = 1.0, rng: np.random.Generator) -> None:
        if not (isinstance(loss, int | float) and 0.0 <= loss < 1.0):
            raise ScenarioError(
                f"PacketLossModel loss must be a number in [0, 1); got {describe(loss)}"
            )
        independent_run = 1.0 / (1.0 - loss)
        if not isinstance(burst_length, int | float) or not (
            burst_length == 1.0 or burst_length >= independent_run
        ):
            raise ScenarioError(
                "PacketLossModel burst_length must be 1 (independent) or >= 1/(1 - loss) = "
                f"{independent_run:.3g}; got {describe(burst_length)}"
            )
        self.loss = float(loss)
        self.burst_length = float(burst_length) if burst_length != 1.0 else independent_run
        self._rng = rng
        self._p_bad_good = 1.0 / self.burst_length
        self._p_good_bad = self.loss / ((1.0 - self.loss) * self.burst_length) if loss else 0.0
        # Start in the stationary distribution so the first packets are not special.
        self._bad = bool(rng.random() < self.loss)

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, *, rng: np.random.Generator | None = None
    ) -> PacketLossModel:
        """The scenario's ``[network]`` loss, on ``rng`` or ``scenario.rng("network")``."""
        net = scenario.network
        return cls(
            loss=net.packet_loss,
            burst_length=net.burst_length,
            rng=scenario.rng("network") if rng is None else rng,
        )

    def drops(self, n: int) -> np.ndarray:
        """Fate of the next ``n`` packets.

        Returns
        -------
        ndarray of bool, shape (n,)
            True = the packet is lost.
        """
        n = int(n)
        if n < 0:
            raise ScenarioError(f"PacketLossModel.drops n must be >= 0; got {n}")
        out = np.empty(n, dtype=bool)
        if self.loss == 0:
            out[:] = False
            return out
        u = self._rng.random(n)
        if math.isclose(self._p_good_bad + self._p_bad_good, 1.0):
            # Independent losses: the chain has no memory.
            out[:] = u < self.loss
            return out
        bad = self._bad
        # The chain is sequential; n is a round's packet count (tens to thousands).
        for k in range(n):
            bad = u[k] >= self._p_bad_good if bad else u[k] < self._p_good_bad
            out[k] = bad
        self._bad = bad
        return out
