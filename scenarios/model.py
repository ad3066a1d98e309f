"""The scenario model: a TOML file → a frozen, validated :class:`Scenario`.

A scenario describes the simulated world and how the ground station treats it:
the swarm and its volume, the initial formation, the motion model, the air side's
ranging physics (OTFS or Gaussian ranging, retention, range limit, NLoS outliers),
the network (packet loss, signing, assembly timeout, the link's rate), the polling rounds, the
localization options and the tracker. Every section of the file is optional;
every missing key takes the default documented on its dataclass field, and those
defaults *are* the embedded default scenario (``scenarios/default.toml`` spells
them all out, and a test keeps the two equal).

Schema (section → keys; see the section classes for units, ranges and defaults)::

    name, description, seed                       top level
    [swarm]         size
    [volume]        side_m | box_m = [x, y, z]
    [formation]     kind, blobs, blob_radius_m, layer_thickness_m, fill
    [motion]        kind, speed_mps, jitter_mps, jitter_time_s
    [ranging]       model, sigma_m, retention, max_range_m, nlos_fraction, nlos_bias_m
    [otfs]          M, N, delta_f_hz, carrier_hz, pilot_snr_db, data_to_pilot_db
    [otfs.link_budget]  tx_power_dbm, tx_antenna_gain_dbi, rx_antenna_gain_dbi,
                    noise_figure_db, bandwidth_hz      (optional: present = on)
    [network]       packet_loss, burst_length, signing, assembly_timeout_s, link_rate_bps,
                    mtu_bytes, datagram_overhead_bytes, overflow
    [reporting]     policy, k, by, budget_bytes, message
    [rounds]        count, period_s
    [localization]  method, refine, loss, clusters, min_cluster_size, completion,
                    range_sigma_m
    [tracking]      enabled, accel_std_mps2, meas_std_m, gate_sigma,
                    max_coast_rounds, reopen_after_rounds, init_velocity_std_mps,
                    max_speed_mps
    [frame]         datum_lat_deg, datum_lon_deg, datum_alt_m, floor_alt_m
    [anchors]       beacons_ned_m = [[x, y, z], ...], above_ground
    [baro]          enabled, noise_m, offset_m, drift_m_per_sqrt_s
    [clocks]        model, offset_std_s, skew_std_ppm, offset_walk_s_per_sqrt_s,
                    skew_walk_ppm_per_sqrt_s, background
    [autopilot]     guidance, imu_rate_hz, accel_noise_mps2, accel_bias_mps2, kp, kd,
                    uplink_loss, max_age_s, jump_gate_m, station_dies_at_s

The world frame: truth lives in a local NED frame (x north, y east, z down, metres)
whose origin is the geodetic datum; the flight volume's box (x, y, height) sits with
its floor ``floor_alt_m`` above the datum, so a UAV at height h in the box is at
z = −(h + floor_alt_m).

Unknown keys, wrong types and out-of-range values raise
:class:`swarmloc.errors.ScenarioError` whose message names the file, the field's
path, what is allowed and what came, e.g.
``scenario 'x.toml': [motion].speed_mps must be a number >= 0; got -3``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from localization.completion import COMPLETIONS
from localization.options import METHODS as LOCALIZATION_METHODS
from localization.options import LocalizeOptions
from localization.refine import LOSSES
from scenarios.fields import (
    Section,
    bad,
    checked,
    flag,
    int_field,
    integer,
    is_number,
    number,
    one_of,
    real,
    reals,
    set_field,
    text,
)
from scenarios.reporting import BY as REPORTING_BY
from scenarios.reporting import MESSAGES as REPORT_MESSAGES
from scenarios.reporting import POLICIES as REPORTING_POLICIES
from scenarios.reporting import REPORT_FORMATS
from swarmloc.errors import ScenarioError, SwarmlocError, describe

if TYPE_CHECKING:
    from otfs import LinkBudget

__all__ = [
    "FORMATIONS",
    "LOCALIZATION_METHODS",
    "MOTIONS",
    "RANGING_MODELS",
    "RNG_PURPOSES",
    "AnchorsSpec",
    "AutopilotSpec",
    "BaroSpec",
    "ClocksSpec",
    "FormationSpec",
    "FrameSpec",
    "LocalizationSpec",
    "MotionSpec",
    "NetworkSpec",
    "OtfsSpec",
    "RangingSpec",
    "ReportingSpec",
    "RoundsSpec",
    "Scenario",
    "SwarmSpec",
    "TrackingSpec",
    "VolumeSpec",
    "load_scenario",
    "packaged_scenarios",
    "scenario_from_dict",
]

FORMATIONS = ("uniform", "grid", "two-layers", "blobs")
MOTIONS = ("static", "constant-velocity", "random-waypoints", "formation-flight")
RANGING_MODELS = ("otfs", "otfs-abstract", "gaussian")
LINK_TIMING = ("timed", "snapshot")
CLOCK_MODELS = ("ideal", "tcxo")
# Independent random streams drawn from the one scenario seed (Scenario.rng).
RNG_PURPOSES = ("formation", "motion", "air", "network", "localization", "baro", "clocks", "autopilot", "uplink")


@dataclass(frozen=True)
class SwarmSpec(Section):
    """``[swarm]``: the swarm itself.

    Attributes
    ----------
    size : int
        Number of UAVs L (>= 4: a 3-D relative map needs at least four nodes).
    """

    SECTION: ClassVar[str] = "swarm"
    size: int = int_field(50, lo=4, hi=100_000)


@dataclass(frozen=True)
class VolumeSpec(Section):
    """``[volume]``: the box the swarm flies in, corner at the origin.

    In the file give either ``side_m`` (a cube) or ``box_m = [x, y, z]``.

    Attributes
    ----------
    box_m : tuple of 3 floats
        Edge lengths in metres (> 0), default a 1000 m cube (the paper's volume).
    """

    SECTION: ClassVar[str] = "volume"
    box_m: tuple[float, float, float] = reals(
        (1000.0, 1000.0, 1000.0),
        "a list of 3 numbers > 0 (metres)",
        lambda box: all(b > 0 for b in box),
    )


@dataclass(frozen=True)
class FormationSpec(Section):
    """``[formation]``: how the UAVs are placed at t = 0.

    Attributes
    ----------
    kind : str
        ``"uniform"`` (i.i.d. uniform in the box, the paper's setting), ``"grid"``
        (a near-cubic lattice filling the box), ``"two-layers"`` (two horizontal
        slabs at 1/4 and 3/4 of the height), ``"blobs"`` (clustered: ``blobs``
        balls of radius ``blob_radius_m``).
    blobs : int
        Number of blobs for ``"blobs"`` (>= 1, <= swarm size).
    blob_radius_m : float
        Radius of each blob (> 0); must fit in the box.
    layer_thickness_m : float
        Thickness of each slab for ``"two-layers"`` (>= 0; 0 = exactly planar).
    fill : float
        The formation spans this fraction (0, 1] of each box edge, centred in the
        box (1 = the whole box); < 1 leaves room for a formation to fly.
    """

    SECTION: ClassVar[str] = "formation"
    kind: str = one_of("uniform", FORMATIONS)
    blobs: int = int_field(5, lo=1)
    blob_radius_m: float = real(100.0, lo=0, lo_open=True)
    layer_thickness_m: float = real(50.0, lo=0)
    fill: float = real(1.0, lo=0, hi=1, lo_open=True)


@dataclass(frozen=True)
class MotionSpec(Section):
    """``[motion]``: how the UAVs move between rounds.

    Attributes
    ----------
    kind : str
        ``"static"``; ``"constant-velocity"`` (each UAV a random direction at
        ``speed_mps``, mirror reflection at the walls); ``"random-waypoints"``
        (fly at ``speed_mps`` to a uniform random waypoint, then pick the next);
        ``"formation-flight"`` (one common velocity at ``speed_mps`` for the whole
        swarm, turning together at the walls, plus a small per-UAV velocity jitter).
    speed_mps : float
        Speed of every UAV (>= 0, <= 343: subsonic).
    jitter_mps : float
        ``"formation-flight"`` only: RMS per-UAV velocity jitter (>= 0).
    jitter_time_s : float
        ``"formation-flight"`` only: correlation time of the jitter and of the pull
        back to the nominal formation slot (> 0).
    """

    SECTION: ClassVar[str] = "motion"
    kind: str = one_of("random-waypoints", MOTIONS)
    speed_mps: float = real(10.0, lo=0, hi=343)
    jitter_mps: float = real(0.5, lo=0, hi=343)
    jitter_time_s: float = real(10.0, lo=0, lo_open=True)


@dataclass(frozen=True)
class RangingSpec(Section):
    """``[ranging]``: the air side's ranging physics (see :mod:`scenarios.air`).

    Attributes
    ----------
    model : str
        ``"otfs"`` (every link simulated by :func:`otfs.simulate_links` with the
        ``[otfs]`` parameters), ``"otfs-abstract"`` (the link abstraction calibrated
        on it, :func:`otfs.abstract.sample_links`: the same results drawn from tables,
        for large swarms; ``[otfs] data_to_pilot_db`` must lie in its tables' range,
        −20 … 0 dB) or ``"gaussian"`` (true distance + N(0, sigma_m²)).
    sigma_m : float
        ``"gaussian"`` only: range noise standard deviation in metres (>= 0).
    retention : float
        Retention ratio in (0, 1]: each unordered pair i–j is kept with this
        probability, both directions together (the paper removes entries of the
        symmetric range matrix). 1 keeps every link; default 0.8.
    max_range_m : float
        Links longer than this fail (> 0; ``inf`` = no limit). A hard link-budget
        cutoff applied in both models, on top of any SNR-based detection in OTFS.
    nlos_fraction : float
        Fraction of unordered pairs in [0, 1) whose first-arriving path is a
        reflection: both directions get the same positive bias.
    nlos_bias_m : tuple of 2 floats
        [low, high] of the uniform NLoS excess path length in metres (0 <= low <= high).
    nearest_k : int
        0 (default): every link in range is measured. k >= 1: a pair is measured only
        when one of the two UAVs is among the other's k nearest (each UAV ranges its
        k nearest neighbours), the k-nearest graphs of large swarms.
    timing : str
        ``"timed"`` (default): each link is measured when its transmitter's slot in
        the round comes (:func:`scenarios.air.slot_times`), at both UAVs' positions
        of that instant. ``"snapshot"``: the whole round at the positions of its
        start (what the product did before; exact at L = 50, optimistic at L = 1000).
    """

    SECTION: ClassVar[str] = "ranging"
    model: str = one_of("otfs", RANGING_MODELS)
    sigma_m: float = real(0.5, lo=0)
    retention: float = real(0.8, lo=0, hi=1, lo_open=True)
    max_range_m: float = real(math.inf, lo=0, lo_open=True, allow_inf=True)
    nlos_fraction: float = real(0.0, lo=0, hi=1, hi_open=True)
    nlos_bias_m: tuple[float, float] = reals(
        (20.0, 200.0),
        "a list [low, high] of finite numbers with 0 <= low <= high (metres)",
        lambda b: 0 <= b[0] <= b[1],
    )
    nearest_k: int = int_field(0, lo=0)
    timing: str = one_of("timed", LINK_TIMING)


def _link_budget(section: str, key: str, value: object) -> Any:
    """``[otfs.link_budget]`` → :class:`otfs.LinkBudget` (otfs imported only if given)."""
    if value is None:
        return None
    import otfs

    if isinstance(value, otfs.LinkBudget):
        return value
    cls = otfs.LinkBudget
    name = f"{section}.{key}"
    if not isinstance(value, Mapping):
        raise ScenarioError(f"[{name}] must be a table of keys; got {describe(value)}")
    allowed = [f.name for f in fields(cls)]
    for k in value:
        if k not in allowed:
            raise ScenarioError(f"[{name}] has unknown key {k!r}; allowed: {', '.join(allowed)}")
    try:
        return cls(**value)
    except SwarmlocError as exc:
        raise ScenarioError(f"[{name}]: {exc}") from None


@dataclass(frozen=True)
class OtfsSpec(Section):
    """``[otfs]``: the OTFS frame every UAV transmits (DESIGN §3, §5).

    Names follow :class:`otfs.OtfsConfig`; these checks are the scenario's own,
    :meth:`config` builds the real config (which checks the rest).

    Attributes
    ----------
    M, N : int
        Delay and Doppler bins (>= 4). Paper: 32 × 32.
    delta_f_hz : float
        Subcarrier spacing (> 0). Paper: 552.3 kHz.
    carrier_hz : float
        Carrier frequency (> 0). Paper: 5.1 GHz.
    pilot_snr_db : float
        Pilot SNR in dB (finite). Paper: 25 dB.
    data_to_pilot_db : float
        Data-to-pilot power ratio in dB (finite, <= 30). Paper sweeps −20 … 0 dB.
    link_budget : otfs.LinkBudget or None
        From the optional ``[otfs.link_budget]`` table (keys ``tx_power_dbm``,
        ``tx_antenna_gain_dbi``, ``rx_antenna_gain_dbi``, ``noise_figure_db``,
        ``bandwidth_hz``; see :class:`otfs.LinkBudget`): each link's pilot SNR then
        follows from its distance, so long links fade out. None = every link has
        ``pilot_snr_db`` (the paper's setting).
    """

    SECTION: ClassVar[str] = "otfs"
    M: int = int_field(32, lo=4, hi=4096)
    N: int = int_field(32, lo=4, hi=4096)
    delta_f_hz: float = real(552.3e3, lo=0, lo_open=True)
    carrier_hz: float = real(5.1e9, lo=0, lo_open=True)
    pilot_snr_db: float = real(25.0, lo=-50, hi=100)
    data_to_pilot_db: float = real(-10.0, lo=-100, hi=30)
    link_budget: LinkBudget | None = field(default=None, metadata={"check": _link_budget})

    def config(self) -> Any:
        """The :class:`otfs.OtfsConfig` for these parameters.

        Raises
        ------
        ScenarioError
            If ``otfs`` rejects the combination (its message is kept, under ``[otfs]``).
        """
        import otfs

        try:
            return otfs.OtfsConfig(
                M=self.M,
                N=self.N,
                delta_f_hz=self.delta_f_hz,
                carrier_hz=self.carrier_hz,
                pilot_snr_db=self.pilot_snr_db,
                data_to_pilot_db=self.data_to_pilot_db,
                link_budget=self.link_budget,
            )
        except SwarmlocError as exc:
            raise ScenarioError(f"[otfs]: {exc}") from exc


MAX_MAVLINK_FRAME = 280
"""A signed MAVLink 2 frame at most: 10 header + 255 payload + 2 CRC + 13 signature
(``mavlink_bridge.wire.MAX_PACKET``; scenarios do not import the wire layer)."""


def _mtu(section: str, key: str, value: object) -> int:
    requirement = (
        f"an int in [{MAX_MAVLINK_FRAME}, 65507] (at least one signed MAVLink 2 frame, at most one UDP payload)"
    )
    if not isinstance(value, int | np.integer) or isinstance(value, bool) or not MAX_MAVLINK_FRAME <= value <= 65507:
        raise bad(section, key, requirement, value)
    return int(value)


@dataclass(frozen=True)
class NetworkSpec(Section):
    """``[network]``: the relay → ground-station link (applied by the swarm node).

    Attributes
    ----------
    packet_loss : float
        Fraction of MAVLink packets dropped, in [0, 1).
    burst_length : float
        1 = independent (Bernoulli) losses. Greater = Gilbert–Elliott bursts with
        this mean run length of consecutive lost packets; it must be at least the
        independent model's mean run 1/(1 − packet_loss). See
        :class:`scenarios.air.PacketLossModel`.
    signing : bool
        MAVLink 2 message signing on the link.
    assembly_timeout_s : float
        The ground station closes an incomplete round after this long (> 0).
    link_rate_bps : float
        The relay → station data link's rate in bits per second (finite, > 0). The relay
        paces each round's datagrams to it (:class:`mavlink_bridge.pacing.LinkPacer`):
        a round occupies the link for (bytes + overhead) · 8 / rate. Default 64e6
        (8 MB/s: the pacing that keeps a large round from overflowing the station's
        socket buffer on loopback); a swarm radio is 1e6–10e6.
    mtu_bytes : int
        Largest datagram payload the relay coalesces MAVLink packets into, in
        [280, 65507] (one MAVLink 2 frame with signature .. one UDP payload). Default
        1472 (Ethernet MTU less IPv4 + UDP headers).
    datagram_overhead_bytes : int
        Bytes each datagram adds on the link beyond its MAVLink frames (>= 0): 0 = the
        link carries the frames only; 28 = IPv4 + UDP headers.
    overflow : str
        A round whose airtime does not fit its period: ``"late"`` (it is sent whole and
        the next round starts once the link is free: rounds slip) or ``"drop"`` (the
        relay stops sending it when it has held the link for one period: the rest is
        lost and the station sees an incomplete round).
    """

    SECTION: ClassVar[str] = "network"
    packet_loss: float = real(0.0, lo=0, hi=1, hi_open=True)
    burst_length: float = real(1.0, lo=1)
    signing: bool = flag(True)
    assembly_timeout_s: float = real(1.0, lo=0, lo_open=True)
    link_rate_bps: float = real(64e6, lo=0, lo_open=True)
    mtu_bytes: int = checked(1472, _mtu)
    datagram_overhead_bytes: int = int_field(0, lo=0, hi=65535)
    overflow: str = one_of("late", ("late", "drop"))

    def _validate(self) -> None:
        independent_run = 1.0 / (1.0 - self.packet_loss)
        if self.burst_length != 1.0 and self.burst_length < independent_run:
            raise bad(
                self.SECTION,
                "burst_length",
                f"1 (independent) or >= 1/(1 - packet_loss) = {independent_run:.3g}",
                self.burst_length,
            )


@dataclass(frozen=True)
class ReportingSpec(Section):
    """``[reporting]``: which measured links the relay reports (:mod:`scenarios.reporting`).

    Attributes
    ----------
    policy : str
        ``"all"`` (default: every measured link), ``"nearest"`` (each receiver its ``k``
        best links) or ``"budget"`` (at most ``budget_bytes`` of report packets a round,
        links chosen to keep the graph rigid).
    k : int
        ``nearest``: links per receiver; ``budget``: each UAV's best pairs taken before
        the rest. >= 1; default 8. Below 4, or too small a budget, logs a warning with
        the reported graph's numbers (it cannot be rigid), it does not fail.
    by : str
        What "best" means: ``"range"`` (shortest measured range, default) or ``"snr"``.
    budget_bytes : int
        ``budget`` only: bytes of report packets per round, MAVLink framing and signature
        included; at least one signed packet of one link of ``message``. Default 100000.
    message : str
        The report message: ``"full"`` (``SWARM_RANGE_REPORT``, 24 links, 1 mm, Doppler),
        ``"compact"`` (``SWARM_RANGE_COMPACT``, 49 links, 3 cm, no Doppler) or ``"auto"``
        (default: full for ``all``, so today's scenarios are unchanged; compact otherwise).
    """

    SECTION: ClassVar[str] = "reporting"
    policy: str = one_of("all", REPORTING_POLICIES)
    k: int = int_field(8, lo=1)
    by: str = one_of("range", REPORTING_BY)
    budget_bytes: int = int_field(100_000, lo=1)
    message: str = one_of("auto", ("auto", *REPORT_MESSAGES))

    def _validate(self) -> None:
        fmt = REPORT_FORMATS[self.report_message]
        one_packet = fmt.packet_bytes(1, signed=True)
        if self.budget_bytes < one_packet:
            raise bad(
                self.SECTION, "budget_bytes",
                f"an int >= {one_packet} (one signed {self.report_message} report packet of one link)",
                self.budget_bytes,
            )

    @property
    def report_message(self) -> str:
        """The message actually sent: ``message``, with ``"auto"`` resolved."""
        if self.message != "auto":
            return self.message
        return "full" if self.policy == "all" else "compact"


@dataclass(frozen=True)
class RoundsSpec(Section):
    """``[rounds]``: the polling schedule.

    Attributes
    ----------
    count : int
        Number of polling rounds to run (>= 1).
    period_s : float
        Time between rounds in seconds (> 0); the motion advances by this much.
    """

    SECTION: ClassVar[str] = "rounds"
    count: int = int_field(20, lo=1)
    period_s: float = real(0.5, lo=0, lo_open=True)


def _clusters(section: str, key: str, value: object) -> str | int:
    if value == "auto":
        return "auto"
    if (
        isinstance(value, str)
        or not isinstance(value, int | np.integer)
        or isinstance(value, bool)
        or value < 1
    ):
        raise bad(section, key, "'auto' or an int >= 1", value)
    return int(value)


@dataclass(frozen=True)
class LocalizationSpec(Section):
    """``[localization]``: options handed to ``localization.localize``.

    Attributes
    ----------
    method : str
        ``"paper"`` (the paper's algorithm as printed), ``"proposed"`` (the same with
        its errata fixed), ``"proposed-fix"`` (k = 6), ``"mds-map"`` or ``"mds-map-p"``
        (DESIGN §3).
    refine : bool
        Global least-squares refinement on all measured ranges (ours; False = the
        method's own map, which is the paper's only for ``"paper"``).
    loss : str
        Loss of the refinement: ``"huber"`` (default: robust to NLoS outliers and
        to a single absurd range; on clean rounds the same map as ``"linear"``) or
        ``"linear"`` (Gaussian maximum likelihood on every link).
    clusters : str or int
        ``"auto"`` (eigengap) or a fixed cluster count k >= 1 (<= swarm size).
    min_cluster_size : int
        b in the paper (>= 4).
    completion : str
        ``"edm"`` (rank 5 on squared ranges) or ``"als-d"`` (ALS on D with our start and
        measured entries kept) for ``"proposed"``; ``"paper"`` always runs ALS on D as printed.
    range_sigma_m : float
        The ranging accuracy the ground station assumes (> 0), for the
        refinement's weights: a property of the radio (~0.4 m for the paper's OTFS
        frame at 25 dB, DESIGN §5), not of the truth.
    motion_compensation : bool
        With ``[ranging] timing = "timed"``: bring every link to the round's start
        with the tracks' predicted velocities before localizing, its σ widened by the
        velocities' uncertainty (``localization.ranges.ranges_at_epoch``). Default on.
    warm : bool
        The station's rounds with live tracks are localized warm, from the tracks'
        prediction (``localization.warm.warm_localize``), and cold (``localize``) when
        the warm fit does not explain the ranges, in the first round and with anchors.
        False: every round cold. A station choice, not a ``LocalizeOptions`` field.
    """

    SECTION: ClassVar[str] = "localization"
    method: str = one_of("proposed", LOCALIZATION_METHODS)
    refine: bool = flag(True)
    loss: str = one_of("huber", LOSSES)
    clusters: str | int = checked("auto", _clusters)
    min_cluster_size: int = int_field(4, lo=4)
    completion: str = one_of("edm", COMPLETIONS)
    range_sigma_m: float = real(0.5, lo=0, lo_open=True)
    motion_compensation: bool = flag(True)
    warm: bool = flag(True)

    def options(self) -> LocalizeOptions:
        """The options handed to ``localization.localize`` (σ and seed are per call)."""
        return LocalizeOptions(
            method=self.method,
            clusters=self.clusters,
            min_cluster_size=self.min_cluster_size,
            refine=self.refine,
            completion=self.completion,
            loss=self.loss,
        )


@dataclass(frozen=True)
class TrackingSpec(Section):
    """``[tracking]``: the ground station's Kalman tracker (:mod:`localization.tracking`).

    Attributes
    ----------
    enabled : bool
        Track across rounds (False = report the raw per-round maps only).
    accel_std_mps2 : float
        White-acceleration process noise of the constant-velocity model (> 0).
    meas_std_m : float
        Per-axis standard deviation of a node's position in a round's map (> 0).
    gate_sigma : float
        Mahalanobis innovation gate (> 0): a measurement farther than this many
        standard deviations from its track's prediction is rejected.
    max_coast_rounds : int
        A track not seen for more than this many rounds is dropped (>= 0).
    reopen_after_rounds : int
        A track whose measurements were gated out this many rounds in a row is
        re-opened at the new measurement (>= 1).
    init_velocity_std_mps : float
        Per-axis velocity uncertainty of a new track (> 0); about the UAVs' speed.
    max_speed_mps : float
        Fastest a UAV moves relative to the swarm (> 0): a gated jump beyond what a
        reversal at this speed allows is a bad map node, not a manoeuvre.
    """

    SECTION: ClassVar[str] = "tracking"
    enabled: bool = flag(True)
    accel_std_mps2: float = real(0.15, lo=0, lo_open=True)
    meas_std_m: float = real(0.2, lo=0, lo_open=True)
    gate_sigma: float = real(4.0, lo=0, lo_open=True)
    max_coast_rounds: int = int_field(5, lo=0)
    reopen_after_rounds: int = int_field(2, lo=1)
    init_velocity_std_mps: float = real(10.0, lo=0, lo_open=True)
    max_speed_mps: float = real(12.0, lo=0, lo_open=True)

    def tracker_options(self) -> dict[str, object]:
        """Keyword arguments for :class:`localization.tracking.SwarmTracker`."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "enabled"}


@dataclass(frozen=True)
class FrameSpec(Section):
    """``[frame]``: the local NED frame the truth lives in, and its geodetic datum.

    Attributes
    ----------
    datum_lat_deg, datum_lon_deg : float
        WGS-84 latitude in [−90, 90] and longitude in [−180, 180] of the NED origin.
    datum_alt_m : float
        Its altitude (WGS-84 ellipsoid), in [−500, 10000] m.
    floor_alt_m : float
        Height of the flight volume's floor above the datum, metres (finite): the box's
        height h is NED z = −(h + floor_alt_m).
    """

    SECTION: ClassVar[str] = "frame"
    datum_lat_deg: float = real(0.0, lo=-90, hi=90)
    datum_lon_deg: float = real(0.0, lo=-180, hi=180)
    datum_alt_m: float = real(0.0, lo=-500, hi=10_000)
    floor_alt_m: float = real(0.0, lo=-10_000, hi=100_000)

    def to_ned(self, box_positions: np.ndarray) -> np.ndarray:
        """Box coordinates (x, y, height) → NED (x north, y east, z down), shape (L, 3)."""
        p = np.array(box_positions, dtype=float)
        p[..., 2] = -(p[..., 2] + self.floor_alt_m)
        return p

    def velocity_to_ned(self, box_velocities: np.ndarray) -> np.ndarray:
        """Box velocities → NED velocities (the vertical flips: z down)."""
        v = np.array(box_velocities, dtype=float)
        v[..., 2] = -v[..., 2]
        return v


def _beacons(section: str, key: str, value: object) -> tuple[tuple[float, float, float], ...]:
    req = "a list of [x, y, z] NED positions (finite metres)"
    if not isinstance(value, list | tuple):
        raise bad(section, key, req, value)
    out = []
    for b in value:
        if not (isinstance(b, list | tuple) and len(b) == 3 and all(is_number(v) and math.isfinite(v) for v in b)):
            raise bad(section, key, req, value)
        out.append(tuple(float(v) for v in b))
    return tuple(out)


@dataclass(frozen=True)
class AnchorsSpec(Section):
    """``[anchors]``: ground beacons at surveyed NED positions.

    Beacons range and are ranged like UAVs (the same link model); they are nodes
    L .. L + B − 1 of every round, after the UAVs, and the station knows their
    positions. Empty (the default) = no anchors: the station stays relative.

    Attributes
    ----------
    beacons_ned_m : list of [x, y, z]
        Surveyed positions, metres in the scenario's NED frame.
    above_ground : bool
        The ground rule: the UAVs fly above the beacons' plane, which makes 3 beacons
        (or coplanar ones) enough: it picks one of the two mirror images.
    """

    SECTION: ClassVar[str] = "anchors"
    beacons_ned_m: tuple[tuple[float, float, float], ...] = checked((), _beacons)
    above_ground: bool = flag(True)

    def _validate(self) -> None:
        if self.beacons_ned_m:
            from localization.anchored import check_anchors

            try:
                check_anchors(np.array(self.beacons_ned_m), above=self.above_ground, name="beacons_ned_m")
            except SwarmlocError as exc:
                raise ScenarioError(f"[{self.SECTION}].{exc}") from None

    @property
    def count(self) -> int:
        """Number of beacons B."""
        return len(self.beacons_ned_m)


@dataclass(frozen=True)
class BaroSpec(Section):
    """``[baro]``: each UAV's barometric altitude, reported every round.

    A reading is altitude above the datum + b(t) + n, with b a common offset (weather,
    the same for every UAV) that starts at ``offset_m`` and drifts as a random walk,
    and n independent per UAV and round.

    Attributes
    ----------
    enabled : bool
        The UAVs report a baro altitude (``SWARM_BARO``).
    noise_m : float
        Std of n, metres (> 0, <= 10); typical baro 0.5–1 m. The station assumes it.
    offset_m : float
        The common offset at t = 0, metres (finite).
    drift_m_per_sqrt_s : float
        Random-walk intensity of the common offset: its change over t seconds has std
        drift × √t (>= 0).
    """

    SECTION: ClassVar[str] = "baro"
    enabled: bool = flag(False)
    noise_m: float = real(0.7, lo=0, hi=10, lo_open=True)
    offset_m: float = real(0.0, lo=-10_000, hi=10_000)
    drift_m_per_sqrt_s: float = real(0.05, lo=0, hi=100)


def _background(section: str, key: str, value: object) -> bool | str:
    if value == "auto" or isinstance(value, bool | np.bool_):
        return value if isinstance(value, str) else bool(value)
    raise bad(section, key, "true, false or 'auto'", value)


@dataclass(frozen=True)
class ClocksSpec(Section):
    """``[clocks]``: every node's (UAV's and beacon's) own clock (issue 15, :mod:`scenarios.clocks`).

    Without GNSS nothing disciplines the oscillators: node k's clock reads
    t + θ_k(t), θ_k(t) = θ_k(0) + ∫ s_k, with the skew s_k (fractional frequency error)
    itself a random walk. A one-way range rx ← tx is then c·(τ + θ_rx − θ_tx) and its
    carrier is off by f_c·(s_tx − s_rx).

    Attributes
    ----------
    model : str
        ``"ideal"`` (the default): perfect, common clocks, today's behaviour, and the
        numbers below are not used; ``"tcxo"``: clocks drawn with the numbers below
        (their defaults are TCXO-class: skews within ±1 ppm at 2σ).
    offset_std_s : float
        Std of the initial offsets θ_k(0), seconds (>= 0, <= 1e-3); default 1 µs (a
        coarse time transfer, e.g. from the poll, leaves microseconds).
    skew_std_ppm : float
        Std of the initial skews, ppm (>= 0, <= 2).
    offset_walk_s_per_sqrt_s : float
        White frequency noise: the offset's random walk, seconds per √s (>= 0, <= 1e-6).
    skew_walk_ppm_per_sqrt_s : float
        Random-walk frequency noise: the skew's random walk, ppm per √s (>= 0, <= 0.1).
    background : bool or str
        Where the station updates its clock filter: ``true`` in a worker process beside it,
        each round corrected with the last finished estimate propagated to it
        (:mod:`swarmapp.station.clockworker`); ``false`` on the round's critical path, every
        round solved with its own pairs; ``"auto"`` (the default): in the worker from
        ``swarmapp.station.processor.CLOCK_BACKGROUND_ABOVE`` (300) nodes on.
    """

    SECTION: ClassVar[str] = "clocks"
    model: str = one_of("ideal", CLOCK_MODELS)
    offset_std_s: float = real(1e-6, lo=0, hi=1e-3)
    skew_std_ppm: float = real(0.5, lo=0, hi=2)
    offset_walk_s_per_sqrt_s: float = real(1e-10, lo=0, hi=1e-6)
    skew_walk_ppm_per_sqrt_s: float = real(1e-4, lo=0, hi=0.1)
    background: bool | str = checked("auto", _background)


GUIDANCE = ("truth", "onboard")


@dataclass(frozen=True)
class AutopilotSpec(Section):
    """``[autopilot]``: each UAV's simulated autopilot and how the swarm flies on it.

    Attributes
    ----------
    guidance : str
        ``"truth"``: the UAVs fly their planned path exactly (the autopilots still run and
        are scored); ``"onboard"``: each UAV is steered along its plan by its autopilot's
        own estimate (IMU + the ODOMETRY its companion forwards), so truth drifts from the
        plan by the estimation error and latency.
    imu_rate_hz : float
        IMU samples per second (the autopilot's prediction rate), in (0, 1000].
    accel_noise_mps2, accel_bias_mps2 : float
        Per-axis white accelerometer noise (std per sample) and the constant bias (std of
        its draw per UAV and axis), m/s².
    kp, kd : float
        Guidance gains: commanded acceleration kp (p_plan − p̂) + kd (v_plan − v̂) + a_plan.
    uplink_loss : float
        Fraction of uplink packets (station → swarm) lost, in [0, 1).
    max_age_s : float
        A companion forwards no estimate older than this on the swarm clock (> 0).
    jump_gate_m : float
        An estimate farther than this (plus 5 σ) from the last one forwarded, carried
        forward by its velocity, is gated out as implausible (> 0).
    station_dies_at_s : float
        Swarm-clock time at which the uplink stops for good (the station dies); < 0 = never.
    """

    SECTION: ClassVar[str] = "autopilot"
    guidance: str = one_of("truth", GUIDANCE)
    imu_rate_hz: float = real(50.0, lo=0, hi=1000, lo_open=True)
    accel_noise_mps2: float = real(0.05, lo=0, hi=10)
    accel_bias_mps2: float = real(0.02, lo=0, hi=10)
    kp: float = real(0.6, lo=0, hi=100)
    kd: float = real(1.6, lo=0, hi=100)
    uplink_loss: float = real(0.0, lo=0, hi=1, hi_open=True)
    max_age_s: float = real(2.0, lo=0, lo_open=True)
    jump_gate_m: float = real(15.0, lo=0, lo_open=True)
    station_dies_at_s: float = real(-1.0)


_SECTIONS: dict[str, type] = {
    cls.SECTION: cls  # type: ignore[attr-defined]
    for cls in (
        SwarmSpec,
        VolumeSpec,
        FormationSpec,
        MotionSpec,
        RangingSpec,
        OtfsSpec,
        NetworkSpec,
        ReportingSpec,
        RoundsSpec,
        LocalizationSpec,
        TrackingSpec,
        FrameSpec,
        AnchorsSpec,
        BaroSpec,
        ClocksSpec,
        AutopilotSpec,
    )
}
_TOP_LEVEL = ("name", "description", "seed")


# --------------------------------------------------------------------------- scenario


@dataclass(frozen=True)
class Scenario:
    """One validated scenario. Build it with :func:`load_scenario` or :func:`scenario_from_dict`.

    Attributes
    ----------
    name : str
        Short name (the file's stem unless the file says otherwise).
    description : str
        One line on what the scenario shows.
    seed : int
        The one seed every random stream derives from (:meth:`rng`), >= 0.
    swarm, volume, formation, motion, ranging, otfs, network, reporting, rounds, localization,
    tracking, frame, anchors, baro, clocks
        The sections; see their classes.
    source : str
        Where it came from (the path given, a packaged file's name such as
        ``"default.toml"``, or ``"<dict>"``), used in messages.
    """

    name: str = "default"
    description: str = ""
    seed: int = 0
    swarm: SwarmSpec = field(default_factory=SwarmSpec)
    volume: VolumeSpec = field(default_factory=VolumeSpec)
    formation: FormationSpec = field(default_factory=FormationSpec)
    motion: MotionSpec = field(default_factory=MotionSpec)
    ranging: RangingSpec = field(default_factory=RangingSpec)
    otfs: OtfsSpec = field(default_factory=OtfsSpec)
    network: NetworkSpec = field(default_factory=NetworkSpec)
    reporting: ReportingSpec = field(default_factory=ReportingSpec)
    rounds: RoundsSpec = field(default_factory=RoundsSpec)
    localization: LocalizationSpec = field(default_factory=LocalizationSpec)
    tracking: TrackingSpec = field(default_factory=TrackingSpec)
    frame: FrameSpec = field(default_factory=FrameSpec)
    anchors: AnchorsSpec = field(default_factory=AnchorsSpec)
    baro: BaroSpec = field(default_factory=BaroSpec)
    clocks: ClocksSpec = field(default_factory=ClocksSpec)
    autopilot: AutopilotSpec = field(default_factory=AutopilotSpec)
    source: str = field(default="<dict>", compare=False)

    def __post_init__(self) -> None:
        text("", "name", self.name)
        text("", "description", self.description)
        set_field(self, "seed", integer("", "seed", self.seed, lo=0, hi=2**63 - 1))
        for name, cls in _SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise bad("", name, f"a {cls.__name__}", getattr(self, name))
        self._check_cross_fields()

    def _check_cross_fields(self) -> None:
        size = self.swarm.size
        if self.formation.kind == "blobs":
            if self.formation.blobs > size:
                raise bad("formation", "blobs", f"<= [swarm].size = {size}", self.formation.blobs)
            limit = self.formation.fill * min(self.volume.box_m) / 2
            if self.formation.blob_radius_m > limit:
                raise bad(
                    "formation",
                    "blob_radius_m",
                    f"<= half the smallest formation edge, fill × box ({limit:g} m)",
                    self.formation.blob_radius_m,
                )
        height = self.formation.fill * self.volume.box_m[2]
        if self.formation.kind == "two-layers" and self.formation.layer_thickness_m > height / 2:
            raise bad(
                "formation",
                "layer_thickness_m",
                f"<= half the formation height, fill × box height ({height / 2:g} m)",
                self.formation.layer_thickness_m,
            )
        beacons = np.array(self.anchors.beacons_ned_m).reshape(-1, 3)
        if beacons.shape[0] > size:
            raise ScenarioError(f"[anchors].beacons_ned_m must be at most [swarm].size = {size} beacons; got {beacons.shape[0]}")
        floor_z = -self.frame.floor_alt_m
        if beacons.size and self.anchors.above_ground and (beacons[:, 2] < floor_z).any():
            k = int(np.argmin(beacons[:, 2]))
            raise ScenarioError(
                "[anchors].above_ground must be false, or every beacon at or below the flight volume's floor "
                f"(z >= -[frame].floor_alt_m = {floor_z:g}); got beacon {k} at z = {beacons[k, 2]:g}"
            )
        if self.ranging.model == "otfs-abstract":
            from otfs.abstract import check_config

            cfg = self.otfs.config()  # its own [otfs] errors first
            try:
                check_config(cfg)
            except SwarmlocError as exc:
                raise ScenarioError(f"[ranging] model = 'otfs-abstract': {exc}") from None
        clusters = self.localization.clusters
        if isinstance(clusters, int) and clusters > size:
            raise bad("localization", "clusters", f"'auto' or an int in [1, {size}]", clusters)
        if self.localization.min_cluster_size > size:
            raise bad(
                "localization",
                "min_cluster_size",
                f"an int in [4, {size}] ([swarm].size)",
                self.localization.min_cluster_size,
            )

    # ------------------------------------------------------------------ helpers

    @property
    def size(self) -> int:
        """Swarm size L (shortcut for ``swarm.size``)."""
        return self.swarm.size

    @property
    def nodes(self) -> int:
        """Nodes of every round: the L UAVs, then the B beacons."""
        return self.swarm.size + self.anchors.count

    def anchors_model(self) -> Any:
        """The beacons as :class:`localization.anchored.Anchors` (ids L .. L + B − 1), or None."""
        if not self.anchors.count:
            return None
        from localization.anchored import Anchors

        return Anchors(
            ids=np.arange(self.size, self.nodes), positions=np.array(self.anchors.beacons_ned_m),
            above=self.anchors.above_ground,
        )

    def rng(self, purpose: str) -> np.random.Generator:
        """An independent generator for one part of the simulation.

        Each purpose (one of :data:`RNG_PURPOSES`: ``"formation"``, ``"motion"``,
        ``"air"``, ``"network"``, ``"localization"``) gets its own stream from
        ``seed``, so that e.g. turning packet loss on does not change the motion.
        """
        if purpose not in RNG_PURPOSES:
            raise ScenarioError(
                f"Scenario.rng purpose must be one of {', '.join(RNG_PURPOSES)}; got {purpose!r}"
            )
        return np.random.default_rng([self.seed, zlib.crc32(purpose.encode())])

    def to_dict(self) -> dict[str, Any]:
        """The scenario as a TOML-shaped dict; ``scenario_from_dict(s.to_dict()) == s``."""
        out: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "seed": self.seed,
        }
        for name in _SECTIONS:
            out[name] = _toml_shaped(dataclasses.asdict(getattr(self, name)))
        return out

    def updated(self, changes: Mapping[str, object]) -> Scenario:
        """A copy with some keys changed, validated like a file.

        Parameters
        ----------
        changes : mapping
            Dotted keys to new values, e.g. ``{"rounds.count": 3, "seed": 7}``.
        """
        d = self.to_dict()
        for key, value in changes.items():
            section, _, name = key.rpartition(".")
            target = d if not section else d.get(section)
            if not isinstance(target, dict) or (name not in target and section):
                raise ScenarioError(f"scenario {self.source!r}: cannot update unknown key {key!r}")
            target[name] = value
        return scenario_from_dict(d, source=self.source)


# --------------------------------------------------------------------------- loading


def _toml_shaped(table: dict[str, Any]) -> dict[str, Any]:
    # TOML has no null (an absent key is the default) and has arrays, not tuples.
    out: dict[str, Any] = {}
    for key, value in table.items():
        if value is None:
            continue
        if isinstance(value, dict):
            out[key] = _toml_shaped(value)
        elif isinstance(value, tuple):
            out[key] = [list(v) if isinstance(v, tuple) else v for v in value]
        else:
            out[key] = value
    return out


def _from_table(cls: type, table: object, *, extra: tuple[str, ...] = ()) -> Any:
    """Build a section dataclass from its TOML table, rejecting unknown keys."""
    name = cls.SECTION  # type: ignore[attr-defined]
    if not isinstance(table, Mapping):
        raise ScenarioError(f"[{name}] must be a table of keys; got {describe(table)}")
    allowed = [*extra, *(f.name for f in fields(cls))]
    for key in table:
        if key not in allowed:
            raise ScenarioError(f"[{name}] has unknown key {key!r}; allowed: {', '.join(allowed)}")
    return cls(**{k: v for k, v in table.items() if k not in extra})


def _build_section(name: str, table: object) -> object:
    cls = _SECTIONS[name]
    if name == "volume" and isinstance(table, Mapping) and "side_m" in table:
        if "box_m" in table:
            raise ScenarioError("[volume] takes side_m or box_m, not both")
        side = number(name, "side_m", table["side_m"], lo=0, lo_open=True)
        return _from_table(cls, {**table, "box_m": [side, side, side]}, extra=("side_m",))
    return _from_table(cls, table)


def scenario_from_dict(d: Mapping[str, object], *, source: str = "<dict>") -> Scenario:
    """Validate a TOML-shaped mapping into a :class:`Scenario`.

    Parameters
    ----------
    d : mapping
        Top-level keys ``name``, ``description``, ``seed`` and the section tables
        (see the module docstring). Missing keys take their defaults.
    source : str
        Named in every error message (``"scenario '<source>': ..."``).

    Raises
    ------
    ScenarioError
        On an unknown key, a wrong type or an out-of-range value.
    """
    try:
        if not isinstance(d, Mapping):
            raise ScenarioError(f"a scenario must be a table of keys; got {describe(d)}")
        kwargs: dict[str, object] = {}
        for key, value in d.items():
            if key in _SECTIONS:
                kwargs[key] = _build_section(key, value)
            elif key in _TOP_LEVEL:
                kwargs[key] = value
            else:
                allowed = ", ".join([*_TOP_LEVEL, *(f"[{s}]" for s in _SECTIONS)])
                raise ScenarioError(f"unknown top-level key {key!r}; allowed: {allowed}")
        return Scenario(**kwargs, source=source)  # type: ignore[arg-type]
    except ScenarioError as exc:
        raise ScenarioError(f"scenario {source!r}: {exc}") from None


def packaged_scenarios() -> dict[str, Path]:
    """The scenario files shipped in this package, by name (file stem), sorted."""
    root = resources.files(__package__ or "scenarios")
    found = {}
    for entry in root.iterdir():
        if entry.name.endswith(".toml"):
            found[entry.name[: -len(".toml")]] = Path(str(entry))
    return dict(sorted(found.items()))


def load_scenario(path_or_name: str | Path | None = None) -> Scenario:
    """Load and validate a scenario.

    Parameters
    ----------
    path_or_name : str, Path or None
        ``None`` → the embedded default (``default.toml``); a bare name without a
        directory or suffix (``"lossy"``) → that packaged scenario; otherwise a
        path to a TOML file.

    Returns
    -------
    Scenario
        With ``name`` defaulting to the file's stem.

    Raises
    ------
    ScenarioError
        The file is missing, unreadable, not valid TOML, or holds a bad value.
    """
    if path_or_name is None:
        path_or_name = "default"
    path = Path(path_or_name)
    source = str(path)
    if isinstance(path_or_name, str) and path.suffix == "" and path.name == path_or_name:
        packaged = packaged_scenarios()
        if path_or_name not in packaged:
            raise ScenarioError(
                f"unknown scenario {path_or_name!r}; packaged: {', '.join(packaged)} "
                "(or give a path to a .toml file)"
            )
        path = packaged[path_or_name]
        source = path.name
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"scenario {source!r}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario {source!r}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        hint = " (the file ends early: truncated?)" if "end of document" in str(exc) else ""
        raise ScenarioError(f"scenario {source!r}: not valid TOML: {exc}{hint}") from None
    data.setdefault("name", path.stem)
    return scenario_from_dict(data, source=source)
