"""Welch segment lengths: the package's rules for how long a segment (and so how wide a bin) each analysis uses.

A Welch estimate trades resolution against scatter: a segment of N samples gives bins fs/N wide, and a record of n
samples holds K = (n − N)/(N/2) + 1 segments at 50 % overlap, the variance of the estimate falling as ≈ 1/K. Each
rule below settles that trade for one consumer, always as a power of two (the FFT's fast size):

- `default_nperseg(fs, duration_s, df_target_hz=None)`: the finest bin with ≥ `MIN_SEGMENTS` averages (or the
  widest bin no wider than a target); `torsion-jax spectrum` and the toolbox (docs/spectra.md).
- `resolution_segment_length(n_samples)`: the finest bin with ≥ 7 averages, from the sample count alone; the fit
  (`fit.default_nperseg`).
- `averaging_segment_length(fs, n_samples)`: ≥ `MIN_AVERAGES` averages and a bin in [`MIN_BIN_HZ`, `MAX_BIN_HZ`]
  where the record allows; the diagnosis (`diagnosis.campaign.choose_nperseg`).
- `campbell_segment_length(n_samples)`: the finest bin with ≥ `CAMPBELL_MIN_SLICES` time slices; `spectra.campbell`.
- `order_segment_revolutions(revolutions)`: the finest order resolution with ≥ `MIN_SEGMENTS` averages;
  `spectra.order_spectrum`.

`n_segments` counts the segments of a record.
"""

from __future__ import annotations

import math

from ..errors import InputError

MIN_SEGMENTS = 8  # the spectrum command's fewest Welch averages (relative variance of the estimate ≈ 1/8)
MIN_NPERSEG = 16  # the shortest segment the spectrum command accepts [samples] (9 bins)

# the diagnosis's frequency resolution: at least this many Welch averages, and a bin no wider than this
MIN_AVERAGES = 15
MAX_BIN_HZ = 5.0
MIN_BIN_HZ = 1.0  # finer bins buy nothing for modes of a few % damping
RESOLUTION_MIN_SAMPLES = 64  # the fit's shortest record: 4 segments of 16 samples

CAMPBELL_MIN_SLICES = 32  # the fewest time slices of a Campbell diagram (spectrogram at 50 % overlap)


def n_segments(n: int, nperseg: int, noverlap: int | None = None) -> int:
    """Number of Welch segments of `nperseg` samples, hop `nperseg − noverlap` (default 50 % overlap), that fit in
    `n` samples (trailing samples that fill no segment are dropped, as `welch` does)."""
    noverlap = nperseg // 2 if noverlap is None else noverlap
    return (n - nperseg) // (nperseg - noverlap) + 1


def default_nperseg(
    fs: float,
    duration_s: float,
    df_target_hz: float | None = None,
    *,
    min_segments: int = MIN_SEGMENTS,
    where: str = "record",
) -> int:
    """Welch segment length for a record: a power of two, at least `min_segments` 50 %-overlapping segments.

    With `df_target_hz` the segment is the shortest power of two whose bin fs/N is at most the target; a record too
    short to give that resolution with `min_segments` averages is an `InputError` (docs/formats.md §5). Without a
    target, the finest resolution that still averages `min_segments` segments (variance of the estimate ≈
    1/segments), and no segment shorter than `MIN_NPERSEG`. The segment of `torsion-jax spectrum` (docs/spectra.md).

    **Arguments:**
    - `fs`: sample rate [Hz]; `duration_s`: record length [s].
    - `df_target_hz`: wanted bin width [Hz] or None.
    - `min_segments`: fewest averaged segments; `where`: names the record in the error message.

    **Returns:** nperseg [samples].
    """
    n = int(round(duration_s * fs))
    # 50 % overlap: (n - N) / (N / 2) + 1 >= min_segments  <=>  N <= 2 n / (min_segments + 1)
    n_max = 2 * n / (min_segments + 1)
    if df_target_hz is not None:
        if not (df_target_hz > 0 and math.isfinite(df_target_hz)):
            raise ValueError(f"df_target_hz {df_target_hz!r}; expected a positive number.")
        N = 1 << max(1, math.ceil(math.log2(fs / df_target_hz)))
        if N > n_max:
            need = (min_segments + 1) * N / 2 / fs
            raise InputError(
                f"{where}: record of {duration_s:g} s is too short for a frequency resolution of {df_target_hz:g} Hz; "
                f"expected at least {need:g} s ({min_segments} Welch segments of {N} samples at {fs:g} Hz)."
            )
        return N
    if n_max < MIN_NPERSEG:
        raise InputError(
            f"{where}: record of {duration_s:g} s ({n} samples) is too short for a spectrum; expected at least "
            f"{(min_segments + 1) * (MIN_NPERSEG // 2) / fs:g} s ({min_segments} segments of {MIN_NPERSEG} samples)."
        )
    return 1 << int(math.floor(math.log2(n_max)))


def resolution_segment_length(n_samples: int) -> int:
    """The fit's segment: the largest power of two ≤ n/4, so at least 7 Hann segments at 50 % overlap (bin
    fs/nperseg). It asks for the finest bins the record allows with a few averages, since the fit weighs every bin by
    its Welch statistics (`window_statistics`) and needs the lines resolved; the rule of `fit.default_nperseg`.

    **Arguments:** `n_samples`: record length [samples], at least `RESOLUTION_MIN_SAMPLES`.

    **Returns:** nperseg [samples].
    """
    if n_samples < RESOLUTION_MIN_SAMPLES:
        raise ValueError(
            f"record too short: {n_samples} samples; expected at least {RESOLUTION_MIN_SAMPLES} for a Welch estimate."
        )
    return 1 << int(math.floor(math.log2(n_samples / 4.0)))


def averaging_segment_length(fs: float, n_samples: int) -> int:
    """The diagnosis's segment: a power of two giving ≥ `MIN_AVERAGES` averages, a bin ≤ `MAX_BIN_HZ` wide where the
    record allows (≥ 7 averages kept), and never finer than `MIN_BIN_HZ` (nor shorter than 64 samples). It favours
    averages over resolution, since the diagnosis's likelihood-ratio statistics need a well-averaged estimate and its
    modes of a few % damping are wider than `MIN_BIN_HZ`; the rule of `diagnosis.campaign.choose_nperseg`.

    **Arguments:** `fs`: sample rate [Hz]; `n_samples`: record length [samples].

    **Returns:** nperseg [samples].
    """
    n_max = 2 * n_samples // (MIN_AVERAGES + 1)  # K = 2n/L − 1 ≥ MIN_AVERAGES
    L = 2 ** int(math.floor(math.log2(max(n_max, 16))))
    while fs / L > MAX_BIN_HZ and 2 * L <= n_samples // 4:
        L *= 2
    while fs / L < MIN_BIN_HZ and L > 64:
        L //= 2
    return int(L)


def campbell_segment_length(n_samples: int) -> int:
    """The Campbell diagram's segment: the largest power of two (at least `MIN_NPERSEG`) whose spectrogram at 50 %
    overlap has at least `CAMPBELL_MIN_SLICES` slices, K = 2n/N − 1 ≥ 32: the finest bins that still show the ramp
    as a speed axis. Used by `spectra.campbell`.

    **Arguments:** `n_samples`: record length [samples].

    **Returns:** nperseg [samples].
    """
    return 1 << int(math.floor(math.log2(max(MIN_NPERSEG, 2 * n_samples / (CAMPBELL_MIN_SLICES + 1)))))


def order_segment_revolutions(revolutions: float, min_segments: int = MIN_SEGMENTS) -> int:
    """The order spectrum's segment in revolutions: the largest power of two (at least 1) that averages
    `min_segments` 50 %-overlapping segments over `revolutions`, the finest order resolution (1/revs per bin) with
    that scatter; `default_nperseg`'s rule in the angle domain. Used by `spectra.order_spectrum`.

    **Arguments:** `revolutions`: revolutions of the reference shaft the record spans; `min_segments`.

    **Returns:** revolutions per segment.
    """
    return 1 << int(math.floor(math.log2(max(1.0, 2 * revolutions / (min_segments + 1)))))
