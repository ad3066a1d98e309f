"""OTFS ISAC link simulator: embedded-pilot ranging and data detection, batched.

One OTFS frame per transmitter→receiver link gives the range the receiver would
report (d̂ = c·τ̂), its Doppler, whether the pilot was detected, and the bit errors
of the data carried in the same frame::

    from otfs import OtfsConfig, simulate_links
    cfg = OtfsConfig()          # M = N = 32, Δf = 552.3 kHz, f_c = 5.1 GHz, 25 dB, −10 dB
    links = simulate_links(distances_m, radial_speeds_mps, cfg, rng=np.random.default_rng(0))
    links.range_m, links.doppler_hz, links.detected, links.snr_db, links.bit_errors, links.bits

Model (DESIGN §5 numbers at the defaults)
-----------------------------------------
Grid and frame (:mod:`otfs.frame`). M delay × N Doppler bins; delay bin
1/(MΔf) = 56.6 ns = 16.97 m, Doppler bin Δf/N = 17.26 kHz (≈ 1015 m/s at 5.1 GHz),
frame N/Δf = 57.9 µs. One embedded pilot (Raviteja, Phan, Hong 2019) of energy 1
at the grid centre; a guard of whole delay columns (the full Doppler axis, since
UAV Doppler is < 0.05 bin and purely fractional) of ``±(span + margin)`` = ±6 bins;
Gray QPSK or 16-QAM data of energy ρ = data/pilot on the other 19 × 32 bins
(1216 QPSK bits per frame).

Channel (:mod:`otfs.channel`). One LoS path — optional extra NLoS paths — with
fractional delay and Doppler: ideal pulses give the multiplicative TF channel
``H[n, m] = h e^{j2πνnT} e^{−j2πmΔfτ}``, i.e. the DD product of Dirichlet kernels with
their phase terms (the paper's model, default), or rectangular pulses with one
cyclic prefix per frame (Raviteja et al. 2018, ``pulse="rect"``). AWGN of unit
variance per bin; the pilot SNR sets ``|h|²``. Both are checked in the tests against
independent references (explicit ISFFT → TF multiply → SFFT, closed-form Dirichlet
convolution, and a time-domain simulation with the prefix for integer delays).

Ranging (:mod:`otfs.estimation`, :mod:`otfs.timing`). The DD delay axis wraps at
1/Δf = 543 m and a guard holding the whole swarm span would leave no data, so a
coarse timing acquisition places the receive window: a 127-sample Zadoff–Chu
preamble before the frame, correlated in the time domain with the link's
fractional delay, Doppler and noise (``timing="waveform"``; ``"fast"`` draws the
same correlator's statistics directly), locked when the normalized peak passes a
threshold set for a 1e-9 false-alarm probability per search; the window opens
``timing_backoff_samples`` before the peak, and the pilot measures only the
residual delay (≤ ``residual_span_bins`` = 4 bins) with an off-grid ML refinement
(Newton on the Dirichlet matched-filter cost). Range = c·Ts·(n_c + τ̂). No lock, a
pilot below ``detection_threshold_db``, an estimate outside the guard span, or a
pilot residual that disagrees with the correlator's arrival is a missed
detection: range ``inf``, Doppler NaN — never a short or aliased range. Nothing
of this reads the true delay except the channel itself. One-way ranging (d = c·τ) assumes the
transmitter's frame start is known on a common time base: synchronized clocks
(DESIGN §6.8); a clock offset δ adds c·δ to every range of that receiver.

Sign conventions. ``radial_speeds_mps`` is d/dt of the distance, positive when
receding; the Doppler is ``ν = −v·f_c/c`` (negative when receding), and
``doppler_hz`` estimates that ν.

Detection (:mod:`otfs.detection`). TF-domain equalization with the estimated
channel (one path: zero forcing = MMSE up to a scalar; several paths: per-bin
MMSE), SFFT, hard Gray decisions, bit errors against the sent bits. An undetected
frame counts all its bits as errors (the frame is lost). ``data_aided=True`` adds one
decision-directed re-estimate of delay, Doppler and gain from the whole decided
frame (beyond the paper).

Why the ISAC trade-off has a knee. With a fractional delay every data symbol
leaks into the guard through the 1/d tails of the Dirichlet kernel; summed over
all data columns the leakage is ≈ −15 dB relative to one data symbol and nearly
flat across the guard. It equals the noise floor (−25 dB relative to a 25 dB
pilot) at data/pilot ≈ −10 dB: below that ranging and BER follow theory, above it
the interference on the pilot's estimates grows with the data power as fast as the
data SNR does, so ranging degrades and the BER stops falling. ``data_aided=True``
removes the knee: the data then carry channel information instead of interference.
The measured curves are in docs/results.md (Fig. 6).

Link budget (:mod:`otfs.budget`). Optional: transmit power, antenna gains, noise
figure and bandwidth → free-space path loss → pilot SNR, so long links fail
realistically.

Speed. Chunks of links (``chunk_size``) on ``workers`` threads, complex64, frames
stored Doppler-reversed so that each (I)SFFT is one 2-D FFT, FFTW plans per thread
when pyFFTW is installed (:mod:`otfs.fft`, else scipy.fft), exponential-radius
Gaussian noise. ``swarmloc bench otfs`` measures it.

The experiment of the paper's Fig. 6 calls :func:`sweep_data_to_pilot`.
"""

from __future__ import annotations

from otfs.config import SPEED_OF_LIGHT, LinkBudget, NlosPath, OtfsConfig
from otfs.link import FrameResults, LinkResults, simulate_frames, simulate_links
from otfs.sweep import sweep_data_to_pilot

__all__ = [
    "SPEED_OF_LIGHT",
    "FrameResults",
    "LinkBudget",
    "LinkResults",
    "NlosPath",
    "OtfsConfig",
    "simulate_frames",
    "simulate_links",
    "sweep_data_to_pilot",
]
