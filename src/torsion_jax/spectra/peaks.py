"""Peaks of a PSD: picking by prominence in dB, placement by parabolic interpolation, false-alarm thresholds.

`find_peaks` picks peaks by prominence in dB and places each by parabolic interpolation of the dB values of three
bins; `pick_peaks` runs it twice (narrow tonal lines, broad resonances) with thresholds set by the false-alarm rate of
the Welch estimate itself (`false_alarm_prominence_db`: a Monte Carlo of white noise through the same estimator), not
by the data at hand. What a peak is called is `spectra.designations`.

Units: frequencies [Hz], levels and prominences [dB re 1 unit²/Hz].
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import numpy as np

TONAL_WLEN_BINS = 33  # a tone must stand out within ±16 bins (4 Hann main-lobe widths each side)
BROAD_SMOOTH_BINS = 9  # a resonance spans many bins; smoothing over 9 cuts the estimator's scatter by ~3
FALSE_ALARM = 0.05  # probability that a pure-noise spectrum yields one spurious peak, per pass


class Peak(NamedTuple):
    """A spectral peak: `frequency_hz` and `level_db` from the parabola through the dB values of three bins,
    `prominence_db` (scipy's topographic prominence), the bin `index`, and `kind` ("tonal" or "broad")."""

    frequency_hz: float
    level_db: float
    prominence_db: float
    index: int
    kind: str = "tonal"


def to_db(P, floor: float = 1e-300):
    """10 log10(P) [dB re 1 unit²/Hz], with a tiny floor so empty bins stay finite."""
    return 10.0 * np.log10(np.maximum(np.asarray(P, dtype=np.float64), floor))


def parabolic_peak(L: np.ndarray, k: int) -> tuple[float, float]:
    """Vertex of the parabola through (k−1, L[k−1]), (k, L[k]), (k+1, L[k+1]).

    **Returns:** `(offset, level)`: offset from bin k in bins (|offset| ≤ ½) and the level at the vertex.
    p = ½(a − c)/(a − 2b + c), level = b − ¼(a − c)p (J. O. Smith, Spectral Audio Signal Processing, "Quadratic
    interpolation of spectral peaks").
    """
    if k <= 0 or k >= len(L) - 1:
        return 0.0, float(L[k])
    a, b, c = float(L[k - 1]), float(L[k]), float(L[k + 1])
    den = a - 2.0 * b + c
    if den >= 0.0:  # not a strict local maximum (flat top): no interpolation
        return 0.0, b
    p = 0.5 * (a - c) / den
    p = min(0.5, max(-0.5, p))
    return p, b - 0.25 * (a - c) * p


def _smooth(L: np.ndarray, bins: int) -> np.ndarray:
    """Running mean of `L` over `bins` bins (edges repeated), or `L` itself for `bins` ≤ 1."""
    if bins <= 1:
        return L
    from scipy.ndimage import uniform_filter1d

    return uniform_filter1d(L, size=int(bins), mode="nearest")


def find_peaks(
    f,
    P,
    *,
    min_prominence_db: float = 6.0,
    wlen_bins: int | None = None,
    smooth_bins: int = 1,
    fmin: float | None = None,
    fmax: float | None = None,
    max_peaks: int | None = None,
    kind: str = "tonal",
) -> list[Peak]:
    """Peaks of a PSD by prominence in dB, placed by parabolic interpolation of three dB bins.

    **Arguments:**
    - `f`: frequencies [Hz], evenly spaced, (nf,); `P`: PSD (nf,) [unit²/Hz].
    - `min_prominence_db`: least prominence [dB] (see `pick_peaks` for thresholds from the estimator's statistics).
    - `wlen_bins`: prominence window [bins] (None: the whole spectrum), as in `scipy.signal.find_peaks`.
    - `smooth_bins`: running mean of the dB spectrum before picking (1: none) — for broad resonance peaks.
    - `fmin`, `fmax`: band [Hz] (DC and the Nyquist bin are never peaks).
    - `max_peaks`: keep the most prominent ones.

    **Returns:** the peaks, sorted by frequency.
    """
    from scipy.signal import find_peaks as _sp_find_peaks

    f = np.asarray(f, dtype=np.float64)
    if f.size < 5:
        return []
    df = float(f[1] - f[0])
    # DC (zero after detrending) and the last bin are left out: a −3000 dB floor beside bin 1 is no valley
    L = np.full(f.size, np.nan)
    L[1:-1] = _smooth(to_db(np.asarray(P)[1:-1]), smooth_bins)
    kw: dict[str, Any] = {"prominence": float(min_prominence_db)}
    if wlen_bins:
        kw["wlen"] = int(wlen_bins) | 1
    idx, props = _sp_find_peaks(L[1:-1], **kw)
    idx = idx + 1
    keep = (idx > 1) & (idx < len(L) - 2)
    if fmin is not None:
        keep &= f[idx] >= fmin
    if fmax is not None:
        keep &= f[idx] <= fmax
    idx, prom = idx[keep], props["prominences"][keep]
    if max_peaks is not None and idx.size > max_peaks:
        top = np.argsort(-prom, kind="stable")[:max_peaks]
        idx, prom = idx[top], prom[top]
    out = []
    for k, pr in zip(idx, prom, strict=True):
        off, lvl = parabolic_peak(L, int(k))
        out.append(Peak(float(f[k] + off * df), float(lvl), float(pr), int(k), kind))
    return sorted(out, key=lambda p: p.frequency_hz)


@functools.lru_cache(maxsize=64)
def false_alarm_prominence_db(
    n: int,
    nperseg: int,
    noverlap: int,
    *,
    wlen_bins: int | None,
    smooth_bins: int,
    alpha: float = FALSE_ALARM,
    trials: int = 32,
    seed: int = 0,
) -> float:
    """Prominence [dB] that a Welch spectrum of pure white noise exceeds anywhere with probability `alpha`.

    The Welch estimate scatters about the true PSD (≈ χ² with ~2·segments degrees of freedom, correlated across
    bins by the window and the overlap); this Monte Carlo runs white noise of the same length through the same
    estimator and the same peak picker and takes the (1 − alpha) quantile of the largest prominence. A peak above it
    is a line or a resonance, not scatter. Depends only on the estimator's settings, never on the data.
    """
    from scipy.signal import find_peaks as _sp_find_peaks
    from scipy.signal import welch as _sp_welch

    rng = np.random.default_rng(seed)
    best = np.empty(trials)
    kw: dict[str, Any] = {"prominence": 0.0}
    if wlen_bins:
        kw["wlen"] = int(wlen_bins) | 1
    for i in range(trials):
        _, P = _sp_welch(rng.standard_normal(n), 1.0, "hann", nperseg, noverlap, detrend="constant")
        L = _smooth(to_db(P[1:-1]), smooth_bins)
        _, props = _sp_find_peaks(L, **kw)
        best[i] = props["prominences"].max() if props["prominences"].size else 0.0
    return float(np.quantile(best, 1.0 - alpha))


def pick_peaks(
    f, P, n_samples: int, nperseg: int, noverlap: int | None = None, *, max_peaks: int = 60, fmin=None, fmax=None
) -> list[Peak]:
    """Tonal lines and broad resonances of a Welch PSD, each pass above its false-alarm threshold.

    Pass 1 (tonal): prominence within ±16 bins above `false_alarm_prominence_db` for that window. Pass 2 (broad):
    the dB spectrum smoothed over 9 bins, whole-spectrum prominence above its own threshold; a broad peak within
    9 bins of a tonal one is the same peak and dropped. Both thresholds come from the estimator (record length,
    segment, overlap), so a different unit or campaign is treated alike.
    """
    noverlap = nperseg // 2 if noverlap is None else noverlap
    th_t = false_alarm_prominence_db(n_samples, nperseg, noverlap, wlen_bins=TONAL_WLEN_BINS, smooth_bins=1)
    th_b = false_alarm_prominence_db(n_samples, nperseg, noverlap, wlen_bins=None, smooth_bins=BROAD_SMOOTH_BINS)
    tonal = find_peaks(f, P, min_prominence_db=th_t, wlen_bins=TONAL_WLEN_BINS, fmin=fmin, fmax=fmax)
    broad = find_peaks(f, P, min_prominence_db=th_b, smooth_bins=BROAD_SMOOTH_BINS, fmin=fmin, fmax=fmax, kind="broad")
    t_idx = np.array([p.index for p in tonal])
    broad = [b for b in broad if not (t_idx.size and np.min(np.abs(t_idx - b.index)) <= BROAD_SMOOTH_BINS)]
    allp = tonal + broad
    if len(allp) > max_peaks:
        allp = sorted(allp, key=lambda p: -p.prominence_db)[:max_peaks]
    return sorted(allp, key=lambda p: p.frequency_hz)
