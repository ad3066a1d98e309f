"""Every node's own clock: offset, skew and their random walks (issue 15, ``[clocks]``).

Without GNSS no common clock disciplines the swarm. Node k (UAV or beacon) reads
t + θ_k(t), where t is true time and

    θ_k(t) = θ_k(0) + ∫₀ᵗ s_k + w_k(t),    s_k(t) = s_k(0) + u_k(t),

θ_k(0) ~ N(0, offset_std_s²), s_k(0) ~ N(0, skew_std_ppm²) (fractional frequency,
stored dimensionless), w a random walk of the offset (white frequency noise,
``offset_walk_s_per_sqrt_s``) and u a random walk of the skew (random-walk frequency
noise, ``skew_walk_ppm_per_sqrt_s``). Within a round (≤ 58 ms) the clock is
offset + skew × time: the walks move it by < 0.03 ns there.

What the air side sees (:func:`scenarios.air.poll_round`): node tx sends its frame when
its clock reads the slot's time, and rx time-stamps it on its own clock, so the one-way
delay it measures is τ + θ_rx(t) − θ_tx(t) (t the transmission), and the carrier it
receives is f_c·(1 + s_tx) against its own f_c·(1 + s_rx): a frequency offset
f_c·(s_tx − s_rx) on top of the Doppler (positive = a transmitter whose clock runs
fast looks like one approaching). The transmission itself happens θ_tx earlier than
scheduled; at 1 µs of offset and 20 m/s that moves a UAV by 20 µm, which is ignored.

The clocks draw from their own stream (``scenario.rng("clocks")``), so turning them on
changes no other draw; ``model = "ideal"`` gives no clock model at all (None) and
today's ranges bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from scenarios.model import Scenario
from swarmloc.errors import ScenarioError

__all__ = ["PPM", "ClockModel"]

PPM = 1e-6
"""One part per million as a fractional frequency."""


class ClockModel:
    """The clocks of ``nodes`` nodes, advanced in true time.

    Parameters
    ----------
    nodes : int
        UAVs and beacons (``scenario.nodes``), >= 1.
    offset_std_s, skew_std_ppm, offset_walk_s_per_sqrt_s, skew_walk_ppm_per_sqrt_s : float
        As ``[clocks]`` (:class:`scenarios.model.ClocksSpec`).
    rng : numpy.random.Generator
        E.g. ``scenario.rng("clocks")``.

    Attributes
    ----------
    t_s : float
        The true time of the state.
    offsets_s : ndarray, shape (nodes,)
        θ_k(t_s), seconds.
    skews : ndarray, shape (nodes,)
        s_k(t_s), dimensionless (1e-6 = 1 ppm).
    """

    def __init__(
        self,
        nodes: int,
        *,
        offset_std_s: float,
        skew_std_ppm: float,
        offset_walk_s_per_sqrt_s: float = 0.0,
        skew_walk_ppm_per_sqrt_s: float = 0.0,
        rng: np.random.Generator,
    ) -> None:
        if isinstance(nodes, bool) or not isinstance(nodes, int | np.integer) or nodes < 1:
            raise ScenarioError(f"ClockModel nodes must be an int >= 1; got {nodes!r}")
        self.offset_walk = float(offset_walk_s_per_sqrt_s)
        self.skew_walk = float(skew_walk_ppm_per_sqrt_s) * PPM
        self._rng = rng
        self.t_s = 0.0
        self.offsets_s = float(offset_std_s) * rng.standard_normal(int(nodes))
        self.skews = float(skew_std_ppm) * PPM * rng.standard_normal(int(nodes))

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> ClockModel | None:
        """The scenario's ``[clocks]``; None for ``model = "ideal"`` (perfect clocks)."""
        c = scenario.clocks
        if c.model == "ideal":
            return None
        return cls(
            scenario.nodes,
            offset_std_s=c.offset_std_s,
            skew_std_ppm=c.skew_std_ppm,
            offset_walk_s_per_sqrt_s=c.offset_walk_s_per_sqrt_s,
            skew_walk_ppm_per_sqrt_s=c.skew_walk_ppm_per_sqrt_s,
            rng=scenario.rng("clocks"),
        )

    def advance(self, t_s: float) -> None:
        """Move the clocks to true time ``t_s`` (not before the current one)."""
        t = float(t_s)
        if not math.isfinite(t) or t < self.t_s - 1e-12:
            raise ScenarioError(f"ClockModel.advance t_s must be finite and >= {self.t_s:g} s; got {t_s!r}")
        dt = max(0.0, t - self.t_s)
        if dt > 0:
            n = self.offsets_s.size
            # the offset integrates the skew (trapezoid over the skew's walk step)
            ds = self.skew_walk * math.sqrt(dt) * self._rng.standard_normal(n)
            dw = self.offset_walk * math.sqrt(dt) * self._rng.standard_normal(n)
            self.offsets_s = self.offsets_s + (self.skews + 0.5 * ds) * dt + dw
            self.skews = self.skews + ds
        self.t_s = t

    def offsets_at(self, dt_s: np.ndarray | float) -> np.ndarray:
        """θ_k(t_s + dt) to first order (within a round): offsets + skews × dt."""
        return self.offsets_s + self.skews * np.asarray(dt_s, dtype=float)
