"""The uplink: what the station sends back to the swarm after each round.

Per UAV of an anchored (NED) round, its track's position, velocity, position covariance,
velocity spread and a status, as ``SWARM_NAV_ESTIMATE`` chunks of 7 UAVs
(:func:`mavlink_bridge.messages.encode_nav`), stamped with the round's swarm-clock time.
Each chunk stands alone: a lost one costs its 7 UAVs one round, which their autopilots
coast through on the IMU. A relative station (no anchors) sends no positions: they would
be in a frame no autopilot shares.

Status (:data:`mavlink_bridge.messages.NAV_STATUS`): ``localized`` — this round's map
updated the track; ``ambiguous`` — the map placed the UAV but could not tell it from its
mirror twin, the track is predicted; ``coasting`` — a track without a measurement this
round; ``lost`` — no track (sent with unknown position, so the UAV knows it is on its own).

Beside them, with ``[clocks]`` not ideal (issue 15), every node's clock estimate as
``SWARM_CLOCK_ESTIMATE`` chunks of 10 (:func:`clock_estimates`), in either frame: the
swarm's shared time base, a by-product of the two-way ranges (the companions turn it
into each UAV's shared time, :class:`swarmapp.swarm.companion.SharedTime`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mavlink_bridge import messages
from mavlink_bridge.messages import NAV_STATUS, ClockEstimate, NavEstimate

__all__ = ["clock_estimates", "clock_uplink_bytes_per_round", "round_estimates", "uplink_bytes_per_round"]


def clock_estimates(round_idx: int, t_s: float, estimate: Any) -> list[ClockEstimate]:
    """The round's ``SWARM_CLOCK_ESTIMATE`` chunks: every node's offset, skew and their σ
    (``estimate``: a :class:`localization.clocks.ClockEstimate`, mean-zero gauge) at the
    round's swarm-clock time ``t_s``, nodes ``0 .. N-1`` (UAVs, then beacons)."""
    return messages.encode_clock_estimate(
        round_idx, t_s, estimate.offsets_s, estimate.offset_std_s, estimate.skews, estimate.skew_std,
    )


def clock_uplink_bytes_per_round(num_nodes: int, *, signed: bool = True) -> tuple[int, int]:
    """(packets, bytes on the wire) of one round's clock uplink for ``num_nodes`` nodes,
    framed with the real encoder: every message is its whole 235-byte payload (its last
    field, ``count``, is never 0, so MAVLink 2 trims nothing), 260 bytes signed."""
    from mavlink_bridge.framing import PacketEncoder

    rng = np.random.default_rng(0)
    n = num_nodes
    msgs = messages.encode_clock_estimate(
        1000, 500.0, rng.normal(0.0, 1e-6, n), np.full(n, 1.5e-10), rng.normal(0.0, 5e-7, n), np.full(n, 1e-10),
    )
    enc = PacketEncoder(system_id=255, component_id=190, key=bytes(32) if signed else None)
    packets = enc.encode(msgs)
    return len(packets), sum(len(p) for p in packets)


def round_estimates(
    round_idx: int,
    t_s: float,
    tracker: Any,
    update: Any,
    result: Any,
    uav: np.ndarray,
    *,
    epoch: int = 0,
) -> list[NavEstimate]:
    """The round's ``SWARM_NAV_ESTIMATE`` chunks, or ``[]`` unless the tracks are in NED.

    Parameters
    ----------
    round_idx, t_s : the round and its swarm-clock time.
    tracker : localization.tracking.SwarmTracker, after this round's update.
    update : TrackerUpdate or None (no map this round: the tracks are predicted to ``t_s``).
    result : LocalizationResult or None — the round's map (for "ambiguous").
    uav : ndarray of bool, shape (n,) — the rows that are UAVs (beacons are not sent).
    epoch : frame epoch (mod 256), stepped when the tracks were restarted.
    """
    if not tracker.fixed_frame:
        return []
    ids = np.flatnonzero(uav)
    n = len(ids)
    pos = np.full((n, 3), np.nan)
    vel = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    vstd = np.full(n, np.nan)
    rows = ids[ids < len(tracker.positions)]
    k = len(rows)
    if update is None:  # predicted to the round's time, covariance as of the last update
        pos[:k] = tracker.predicted(t_s)[rows]
    else:
        pos[:k] = tracker.positions[rows]
    vel[:k] = tracker.velocities[rows]
    cov[:k] = tracker.position_cov[rows]
    with np.errstate(invalid="ignore"):
        vstd[:k] = np.sqrt(np.trace(tracker.velocity_cov[rows], axis1=1, axis2=2) / 3.0)
    status = np.full(n, NAV_STATUS["coasting"], dtype=np.uint8)
    if update is not None:
        inl = np.zeros(n, dtype=bool)
        inl[:k] = np.asarray(update.inliers)[rows]
        status[inl] = NAV_STATUS["localized"]
    if result is not None:
        amb = np.zeros(n, dtype=bool)
        st = np.asarray(result.status)
        m = min(len(st), n)
        amb[:m] = st[ids[:m]] == "ambiguous"
        status[amb & (status != NAV_STATUS["localized"])] = NAV_STATUS["ambiguous"]
    lost = ~np.isfinite(pos).all(axis=1)
    status[lost] = NAV_STATUS["lost"]
    pos[lost] = np.nan
    return messages.encode_nav(round_idx, t_s, pos, vel, cov, vstd, status, ids=ids, epoch=epoch % 256)


def uplink_bytes_per_round(num_uavs: int, *, signed: bool = True) -> tuple[int, int]:
    """(packets, bytes on the wire) of one round's uplink for ``num_uavs`` localized UAVs.

    Measured by framing a synthetic round with the real encoder (the last chunk is
    shorter: MAVLink 2 trims its trailing zeros).
    """
    from mavlink_bridge.framing import PacketEncoder

    rng = np.random.default_rng(0)
    n = num_uavs
    a = rng.normal(size=(n, 3, 3)) * 0.1
    msgs = messages.encode_nav(
        1000, 500.0, rng.uniform(-1000, 1000, (n, 3)), rng.normal(size=(n, 3)) * 10,
        a @ a.transpose(0, 2, 1), np.full(n, 0.05), np.zeros(n, dtype=np.uint8),
    )
    enc = PacketEncoder(system_id=255, component_id=190, key=bytes(32) if signed else None)
    packets = enc.encode(msgs)
    return len(packets), sum(len(p) for p in packets)
