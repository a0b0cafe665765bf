"""The spectral toolbox: Welch PSD in JAX, peaks, designations, Table 7, spectrogram, order tracking, Campbell.

One concern per module, lowest first (each imports only those above it):

- `segments`: the Welch segment-length rules of the package (the spectrum command's `default_nperseg`, the fit's
  `resolution_segment_length`, the diagnosis's `averaging_segment_length`, Campbell and order segments).
- `estimation`: the JAX Welch estimator `welch` (equals `scipy.signal.welch` to round-off; jit, grad and vmap go
  through it), `welch_numpy`, its statistics `window_statistics`, and `spectrogram` (the short-time estimate).
- `peaks`: `find_peaks` (prominence in dB, parabolic placement), `pick_peaks` (tonal and broad passes with
  thresholds from the estimator's false-alarm rate, `false_alarm_prominence_db`).
- `designations`: `model_lines`, `designate`, `designate_with` (orders, modes and sidebands of the model at the run's
  speed, tolerances scaled with the bin width) and the paper's Table 7 (`table7`, `unpaired`, `format_table7`).
- `orders`: computed order tracking (`order_spectrum`), the reference speed of a record (`reference_speed_rad_s`) and
  Campbell data of ramps (`campbell`).
- `record`: the per-record spectrum of `torsion-jax spectrum` (`spectrum_of`, `speed_stats`, `simulate_side`,
  `peaks_json`); the command itself is `commands.spectrum.run_spectrum` (docs/formats.md §4, docs/spectra.md).

Every public name of these modules is importable from `torsion_jax.spectra`.

Units: frequencies [Hz], PSDs [unit²/Hz] of the channel's SI unit, order spectra [unit²/order], levels [dB re 1
unit²/Hz].
"""

from __future__ import annotations

from .designations import (
    SIDEBAND_MAX_ZETA,
    TOL_BINS,
    Line,
    designate,
    designate_with,
    format_table7,
    model_lines,
    table7,
    unpaired,
)
from .estimation import CORRELATED_BINS, TWO_PI, frames, get_window, spectrogram, welch, welch_numpy, window_statistics
from ..model.orders import DOF_SHAFT
from .orders import (
    Campbell,
    angle_from_speed,
    campbell,
    order_spectrum,
    reference_speed_rad_s,
    resample_to_angle,
)
from .peaks import (
    BROAD_SMOOTH_BINS,
    FALSE_ALARM,
    TONAL_WLEN_BINS,
    Peak,
    false_alarm_prominence_db,
    find_peaks,
    parabolic_peak,
    pick_peaks,
    to_db,
)
from .record import TWIN_SEED, ChannelSpectrum, peaks_json, simulate_side, spectrum_of, speed_stats
from .segments import (
    CAMPBELL_MIN_SLICES,
    MAX_BIN_HZ,
    MIN_AVERAGES,
    MIN_BIN_HZ,
    MIN_NPERSEG,
    MIN_SEGMENTS,
    RESOLUTION_MIN_SAMPLES,
    averaging_segment_length,
    campbell_segment_length,
    default_nperseg,
    n_segments,
    order_segment_revolutions,
    resolution_segment_length,
)

__all__ = [
    # segments
    "CAMPBELL_MIN_SLICES", "MAX_BIN_HZ", "MIN_AVERAGES", "MIN_BIN_HZ", "MIN_NPERSEG", "MIN_SEGMENTS",
    "RESOLUTION_MIN_SAMPLES", "averaging_segment_length", "campbell_segment_length", "default_nperseg", "n_segments",
    "order_segment_revolutions", "resolution_segment_length",
    # estimation
    "CORRELATED_BINS", "TWO_PI", "frames", "get_window", "spectrogram", "welch", "welch_numpy", "window_statistics",
    # peaks
    "BROAD_SMOOTH_BINS", "FALSE_ALARM", "TONAL_WLEN_BINS", "Peak", "false_alarm_prominence_db", "find_peaks",
    "parabolic_peak", "pick_peaks", "to_db",
    # designations and Table 7
    "SIDEBAND_MAX_ZETA", "TOL_BINS", "Line", "designate", "designate_with", "format_table7", "model_lines", "table7",
    "unpaired",
    # orders and Campbell
    "DOF_SHAFT", "Campbell", "angle_from_speed", "campbell", "order_spectrum", "reference_speed_rad_s",
    "resample_to_angle",
    # the per-record spectrum of the command
    "TWIN_SEED", "ChannelSpectrum", "peaks_json", "simulate_side", "spectrum_of", "speed_stats",
]
