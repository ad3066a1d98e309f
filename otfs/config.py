"""OTFS link configuration: grid, powers, pilot guard, timing model, link budget.

All values are SI (Hz, s, m) except the ``_db``/``_dbm``/``_dbi`` fields, which are
converted once, here, by the derived properties. Derived quantities (bin sizes,
guard geometry, bits per frame) live on :class:`OtfsConfig` so that every module
reads them from one place.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from swarmloc.errors import ConfigError
from swarmloc.validate import check_int, check_real, invalid

__all__ = ["SPEED_OF_LIGHT", "LinkBudget", "NlosPath", "OtfsConfig"]

SPEED_OF_LIGHT = 299_792_458.0
"""m/s; every delay ↔ distance conversion uses it (one-way ranging, d = c·τ)."""

MODULATIONS: dict[str, int] = {"qpsk": 2, "16qam": 4}
PULSES = ("ideal", "rect")
TIMINGS = ("waveform", "fast")


def _finite(owner: str, name: str, value: object) -> float:
    return check_real(f"{owner}.{name}", value, what="a finite real number")


def _positive(owner: str, name: str, value: object) -> float:
    v = _finite(owner, name, value)
    if v <= 0.0:
        raise invalid(f"{owner}.{name}", "> 0", value)
    return v


def _int_at_least(owner: str, name: str, value: object, low: int) -> int:
    return check_int(f"{owner}.{name}", value, lo=low)


@dataclass(frozen=True)
class LinkBudget:
    """Free-space link budget that turns distance into pilot SNR.

    The received power is ``P_tx + G_tx + G_rx − FSPL(d)`` with
    ``FSPL = 20·log10(4π·d·f_c/c)`` (distances below 1 m are clipped to 1 m, the
    far-field formula's edge). Noise power is ``−174 dBm/Hz + 10·log10(B) + NF``.
    ``tx_power_dbm`` is the *average* power of the whole frame, so the share the
    pilot gets falls when the data/pilot ratio rises (see :func:`otfs.budget.pilot_snr_db`).

    Parameters
    ----------
    tx_power_dbm : float
        Average transmit power over the frame.
    tx_antenna_gain_dbi, rx_antenna_gain_dbi : float
        Antenna gains towards each other.
    noise_figure_db : float
        Receiver noise figure, >= 0.
    bandwidth_hz : float or None
        Noise bandwidth; ``None`` means the occupied band ``M·Δf``.
    """

    tx_power_dbm: float = 20.0
    tx_antenna_gain_dbi: float = 0.0
    rx_antenna_gain_dbi: float = 0.0
    noise_figure_db: float = 7.0
    bandwidth_hz: float | None = None

    def __post_init__(self) -> None:
        for name in ("tx_power_dbm", "tx_antenna_gain_dbi", "rx_antenna_gain_dbi"):
            _finite("LinkBudget", name, getattr(self, name))
        if _finite("LinkBudget", "noise_figure_db", self.noise_figure_db) < 0.0:
            raise ConfigError(
                f"LinkBudget.noise_figure_db must be >= 0; got {self.noise_figure_db!r}"
            )
        if self.bandwidth_hz is not None:
            _positive("LinkBudget", "bandwidth_hz", self.bandwidth_hz)


@dataclass(frozen=True)
class NlosPath:
    """One extra (non-line-of-sight) path, the same on every link, random phase per link.

    Parameters
    ----------
    excess_delay_m : float
        Extra path length over the LoS path, >= 0 (metres, so ``excess/c`` seconds).
    relative_power_db : float
        Power relative to the LoS path (e.g. -6.0).
    doppler_offset_hz : float
        Doppler of this path minus the LoS Doppler.
    """

    excess_delay_m: float
    relative_power_db: float
    doppler_offset_hz: float = 0.0

    def __post_init__(self) -> None:
        if _finite("NlosPath", "excess_delay_m", self.excess_delay_m) < 0.0:
            raise ConfigError(f"NlosPath.excess_delay_m must be >= 0; got {self.excess_delay_m!r}")
        _finite("NlosPath", "relative_power_db", self.relative_power_db)
        _finite("NlosPath", "doppler_offset_hz", self.doppler_offset_hz)


@dataclass(frozen=True)
class OtfsConfig:
    """One OTFS frame per link: grid, powers, embedded pilot, timing and receiver options.

    Defaults are the paper's Fig. 6 setting (M = N = 32, Δf = 552.3 kHz,
    f_c = 5.1 GHz, pilot SNR 25 dB) with a −10 dB data/pilot ratio.

    Parameters
    ----------
    M, N : int
        Delay bins (subcarriers) and Doppler bins (symbols), each >= 4.
    delta_f_hz : float
        Subcarrier spacing Δf; delay bin 1/(MΔf), Doppler bin Δf/N.
    carrier_hz : float
        Carrier frequency; Doppler ν = −v·f_c/c for radial speed v (v > 0 receding).
    pilot_snr_db : float
        Pilot SNR ``|x_p|²/σ²`` in the DD domain when no link budget is given.
    data_to_pilot_db : float
        Energy of one data symbol relative to the pilot's.
    modulation : {"qpsk", "16qam"}
        Gray-mapped square QAM on every data bin.
    residual_span_bins : int
        Largest residual delay (delay bins, = samples) the pilot guard holds after
        coarse timing; also the cyclic-prefix length of the ``"rect"`` pulse frame.
    guard_margin_bins : int
        Extra guard bins on each side, so that data shifted by the largest residual
        stays clear of the pilot search region ``[0, span + 1]``.
    estimation_half_width : int
        Half-width (delay bins) of the estimation window centred on the pilot peak;
        at most ``span + margin``, the pilot–data distance.
    doppler_window_bins : int
        Half-height (Doppler bins) of the pilot estimation window; the guard itself
        covers the whole Doppler axis (fractional Doppler leaks along all of it).
    detection_threshold_db : float
        Minimum matched-filter pilot SNR estimate ``|ĥ|²‖model‖²/σ²`` for a detection.
    timing : {"waveform", "fast"}
        Coarse acquisition (:mod:`otfs.timing`): the preamble correlator run on the
        simulated time-domain waveform, or its fast statistical model (the correlator's
        two lags around the arrival drawn directly; checked against the waveform).
    preamble_length : int
        Samples of the Zadoff–Chu acquisition preamble sent before each frame (odd,
        >= 15; 127 = 7.2 µs, 12 % of the frame's air time at the defaults).
    preamble_power_db : float
        Preamble sample power relative to the frame's mean sample power.
    acquisition_window_samples : int
        Lags searched after the transmitter's frame start (128: arrivals up to
        ``acquisition_range_m`` = 2155 m; a longer link is a miss).
    acquisition_false_alarm : float
        Probability, per search of noise alone, that any lag crosses the lock
        threshold (0 < p < 1); sets the threshold.
    timing_backoff_samples : int
        Samples by which the receive window is opened early so residuals are >= 0.
    newton_iterations : int
        Alternating delay/Doppler Newton rounds of the off-grid refinement (>= 1);
        2 already converges (a third changes the RMSE by < 0.1 mm).
    data_aided : bool
        After the first decisions, re-estimate delay, Doppler and gain from the whole
        decided frame and detect again (one path, ideal pulses). ``False`` is the
        paper's receiver: pilot-only CSI and range.
    pulse : {"ideal", "rect"}
        Ideal bi-orthogonal pulses (the paper's DD input–output relation) or
        rectangular pulses with one cyclic prefix per frame (Raviteja et al. 2018).
    link_budget : LinkBudget or None
        If given, the pilot SNR of each link comes from its distance.
    nlos_paths : tuple of NlosPath
        Extra paths on every link (``"ideal"`` pulses only).
    """

    M: int = 32
    N: int = 32
    delta_f_hz: float = 552.3e3
    carrier_hz: float = 5.1e9
    pilot_snr_db: float = 25.0
    data_to_pilot_db: float = -10.0
    modulation: str = "qpsk"
    residual_span_bins: int = 4
    guard_margin_bins: int = 2
    estimation_half_width: int = 3
    doppler_window_bins: int = 2
    detection_threshold_db: float = 13.0
    timing: str = "waveform"
    preamble_length: int = 127
    preamble_power_db: float = 0.0
    acquisition_window_samples: int = 128
    acquisition_false_alarm: float = 1e-9
    timing_backoff_samples: int = 2
    newton_iterations: int = 2
    data_aided: bool = False
    pulse: str = "ideal"
    link_budget: LinkBudget | None = None
    nlos_paths: tuple[NlosPath, ...] = field(default=())

    def __post_init__(self) -> None:
        o = "OtfsConfig"
        _int_at_least(o, "M", self.M, 4)
        _int_at_least(o, "N", self.N, 4)
        _positive(o, "delta_f_hz", self.delta_f_hz)
        _positive(o, "carrier_hz", self.carrier_hz)
        _finite(o, "pilot_snr_db", self.pilot_snr_db)
        _finite(o, "data_to_pilot_db", self.data_to_pilot_db)
        _finite(o, "detection_threshold_db", self.detection_threshold_db)
        if self.modulation not in MODULATIONS:
            raise ConfigError(
                f"{o}.modulation must be one of {sorted(MODULATIONS)}; got {self.modulation!r}"
            )
        if self.pulse not in PULSES:
            raise ConfigError(f"{o}.pulse must be one of {list(PULSES)}; got {self.pulse!r}")
        _int_at_least(o, "residual_span_bins", self.residual_span_bins, 0)
        _int_at_least(o, "guard_margin_bins", self.guard_margin_bins, 1)
        _int_at_least(o, "doppler_window_bins", self.doppler_window_bins, 1)
        _int_at_least(o, "estimation_half_width", self.estimation_half_width, 1)
        _int_at_least(o, "timing_backoff_samples", self.timing_backoff_samples, 0)
        _int_at_least(o, "newton_iterations", self.newton_iterations, 1)
        if self.timing not in TIMINGS:
            raise ConfigError(f"{o}.timing must be one of {list(TIMINGS)}; got {self.timing!r}")
        _int_at_least(o, "preamble_length", self.preamble_length, 15)
        if self.preamble_length % 2 == 0:
            raise ConfigError(
                f"{o}.preamble_length must be odd (a Zadoff–Chu sequence); got {self.preamble_length}"
            )
        _finite(o, "preamble_power_db", self.preamble_power_db)
        _int_at_least(o, "acquisition_window_samples", self.acquisition_window_samples, 1)
        pfa = _finite(o, "acquisition_false_alarm", self.acquisition_false_alarm)
        if not 0.0 < pfa < 1.0:
            raise ConfigError(
                f"{o}.acquisition_false_alarm must be in (0, 1); got {self.acquisition_false_alarm!r}"
            )
        if self.timing_backoff_samples > self.residual_span_bins:
            raise ConfigError(
                f"{o}.timing_backoff_samples must be <= residual_span_bins "
                f"({self.residual_span_bins}); got {self.timing_backoff_samples}"
            )
        guard = self.guard_columns
        if guard > self.M - 1:
            raise ConfigError(
                f"{o}: the delay guard 2·(residual_span_bins + guard_margin_bins) + 1 = {guard} "
                f"bins leaves no data column in M = {self.M}; it must be <= M - 1"
            )
        if self.estimation_half_width > self.guard_half_bins:
            raise ConfigError(
                f"{o}.estimation_half_width must be <= residual_span_bins + guard_margin_bins "
                f"= {self.guard_half_bins} (it would reach the data); got {self.estimation_half_width}"
            )
        if 2 * self.doppler_window_bins + 1 > self.N:
            raise ConfigError(
                f"{o}.doppler_window_bins must satisfy 2·w + 1 <= N = {self.N}; "
                f"got {self.doppler_window_bins}"
            )
        if self.link_budget is not None and not isinstance(self.link_budget, LinkBudget):
            raise ConfigError(
                f"{o}.link_budget must be a LinkBudget or None; got {self.link_budget!r}"
            )
        if not isinstance(self.nlos_paths, tuple) or not all(
            isinstance(p, NlosPath) for p in self.nlos_paths
        ):
            raise ConfigError(
                f"{o}.nlos_paths must be a tuple of NlosPath; got {self.nlos_paths!r}"
            )
        if not isinstance(self.data_aided, bool):
            raise ConfigError(f"{o}.data_aided must be a bool; got {self.data_aided!r}")
        if self.data_aided and (self.pulse != "ideal" or self.nlos_paths):
            raise ConfigError(
                f"{o}.data_aided needs pulse='ideal' and no nlos_paths (one-path TF model); "
                f"got pulse={self.pulse!r} with {len(self.nlos_paths)} NLoS path(s)"
            )
        if self.nlos_paths and self.pulse != "ideal":
            raise ConfigError(
                f"{o}.nlos_paths need pulse='ideal' (the rect-pulse equalizer is single-path); "
                f"got pulse={self.pulse!r} with {len(self.nlos_paths)} NLoS path(s)"
            )

    def replace(self, **changes: object) -> OtfsConfig:
        """A copy with some fields changed (validated again)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ConfigError(f"OtfsConfig has no field(s) {sorted(unknown)}")
        return replace(self, **changes)  # type: ignore[arg-type]

    # ---- physical bins -------------------------------------------------------------
    @property
    def sample_period_s(self) -> float:
        """Delay bin = sample period 1/(MΔf) (56.6 ns at the defaults)."""
        return 1.0 / (self.M * self.delta_f_hz)

    @property
    def delay_bin_m(self) -> float:
        """One delay bin as one-way distance c/(MΔf) (16.97 m at the defaults)."""
        return SPEED_OF_LIGHT * self.sample_period_s

    @property
    def wrap_m(self) -> float:
        """Unambiguous one-way distance of the DD delay axis, c/Δf (543 m)."""
        return SPEED_OF_LIGHT / self.delta_f_hz

    @property
    def acquisition_range_m(self) -> float:
        """Longest one-way distance the coarse acquisition searches, (W − 1)·c·Ts (2155 m)."""
        return (self.acquisition_window_samples - 1) * self.delay_bin_m

    @property
    def doppler_bin_hz(self) -> float:
        """Doppler bin Δf/N (17.26 kHz at the defaults)."""
        return self.delta_f_hz / self.N

    @property
    def frame_s(self) -> float:
        """Frame duration N/Δf without the prefix (57.9 µs at the defaults)."""
        return self.N / self.delta_f_hz

    @property
    def max_speed_mps(self) -> float:
        """Largest |radial speed| whose Doppler stays one bin inside the estimation window."""
        return (
            (self.doppler_window_bins - 1 + 0.5)
            * self.doppler_bin_hz
            * SPEED_OF_LIGHT
            / self.carrier_hz
        )

    # ---- powers ----------------------------------------------------------------------
    @property
    def data_to_pilot(self) -> float:
        """Linear data/pilot energy ratio ρ."""
        return 10.0 ** (self.data_to_pilot_db / 10.0)

    @property
    def bits_per_symbol(self) -> int:
        return MODULATIONS[self.modulation]

    # ---- frame geometry --------------------------------------------------------------
    @property
    def guard_half_bins(self) -> int:
        """Guard extent on each side of the pilot in delay: span + margin."""
        return self.residual_span_bins + self.guard_margin_bins

    @property
    def guard_columns(self) -> int:
        return 2 * self.guard_half_bins + 1

    @property
    def pilot_bin(self) -> tuple[int, int]:
        """(Doppler index k_p, delay index l_p) of the embedded pilot."""
        return self.N // 2, self.M // 2

    @property
    def data_symbols(self) -> int:
        """Data symbols per frame: every bin outside the guard columns."""
        return self.N * (self.M - self.guard_columns)

    @property
    def bits_per_frame(self) -> int:
        return self.data_symbols * self.bits_per_symbol

    @property
    def window_dopplers(self) -> np.ndarray:
        """(R,) relative Doppler offsets of the pilot estimation window."""
        w = self.doppler_window_bins
        return np.arange(-w, w + 1)
