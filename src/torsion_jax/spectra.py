"""The spectral toolbox: Welch PSD in JAX, peaks, designations, Table 7, spectrogram, order tracking, Campbell.

- `welch` is a pure JAX Welch estimate (one-sided density, Hann window, 50 % overlap, constant detrend by default) that
  equals `scipy.signal.welch` with the same explicit settings to round-off, so a spectral loss can be differentiated
  through it. `default_nperseg` chooses the segment from the record and a target resolution — never scipy's 256.
- `find_peaks` picks peaks by prominence in dB and places each by parabolic interpolation of the dB values of three
  bins; `pick_peaks` runs it twice (narrow tonal lines, broad resonances) with thresholds set by the false-alarm rate
  of the Welch estimate itself (a Monte Carlo of white noise through the same estimator), not by the data at hand.
- `designate` names a peak after the model's excitation orders at the run's speed (`model/orders.py`), its modes and
  the sidebands (mode ± mesh order, order ± shaft order), with tolerances that scale with the bin width (plus the
  line's own spread: speed fluctuation for orders, the half-power bandwidth for modes); else "unknown".
- `table7` pairs measured and simulated peaks by designation and frequency (the paper's Table 7).
- `spectrogram` (STFT, equal to `scipy.signal.spectrogram` in PSD mode), `order_spectrum` (computed order tracking:
  the rotor speed integrated to angle, the signal resampled uniformly in angle, Welch over revolutions) and
  `campbell` (spectrogram against rotor speed with order and mode lines) for ramp-ups.
- `commands.spectrum.run_spectrum(args)` is the `torsion-jax spectrum` command (docs/formats.md §4).

Units: frequencies [Hz], PSDs [unit²/Hz] of the channel's SI unit, order spectra [unit²/order], levels [dB re 1
unit²/Hz].
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .errors import InputError

TWO_PI = 2.0 * math.pi

# --- windows and segments ---------------------------------------------------------------------------------------------


def get_window(window: str | Sequence[float] | np.ndarray, nperseg: int) -> np.ndarray:
    """A periodic (DFT-even) window of length `nperseg`, as `scipy.signal.get_window` makes it for spectra.

    **Arguments:** `window`: `"hann"`, `"hamming"`, `"boxcar"`, or an array of length `nperseg`.
    """
    if isinstance(window, str):
        k = np.arange(nperseg)
        if window in ("hann", "hanning"):
            return 0.5 - 0.5 * np.cos(TWO_PI * k / nperseg)
        if window == "hamming":
            return 0.54 - 0.46 * np.cos(TWO_PI * k / nperseg)
        if window in ("boxcar", "rect", "rectangular"):
            return np.ones(nperseg)
        raise ValueError(f"window {window!r}; expected 'hann', 'hamming', 'boxcar' or an array.")
    w = np.asarray(window, dtype=np.float64)
    if w.shape != (nperseg,):
        raise ValueError(f"window has shape {w.shape}; expected ({nperseg},).")
    return w


def _segments(x, nperseg: int, step: int):
    """Segments of the last axis, shape (..., n_segments, nperseg); trailing samples that fill no segment dropped."""
    n = x.shape[-1]
    nseg = (n - nperseg) // step + 1
    idx = np.arange(nseg)[:, None] * step + np.arange(nperseg)[None, :]
    return x[..., idx]


def _last_axis(v, ndim: int):
    """`v` of shape (n,) reshaped to broadcast along the last axis of an ndim array (strict rank promotion)."""
    return jnp.reshape(jnp.asarray(v), (1,) * (ndim - 1) + (-1,))


def _detrend(seg, detrend: str | None):
    if detrend in (None, False, "none"):
        return seg
    if detrend == "constant":
        return seg - jnp.mean(seg, axis=-1, keepdims=True)
    if detrend == "linear":
        n = seg.shape[-1]
        tc = jnp.arange(n, dtype=seg.dtype) - 0.5 * (n - 1)
        seg = seg - jnp.mean(seg, axis=-1, keepdims=True)
        tcb = _last_axis(tc, seg.ndim)
        slope = jnp.sum(seg * tcb, axis=-1, keepdims=True) / jnp.sum(tc * tc)
        return seg - slope * tcb
    raise ValueError(f"detrend {detrend!r}; expected 'constant', 'linear' or None.")


def _one_sided_density(X, w: np.ndarray, fs: float, nperseg: int):
    P = (X.real**2 + X.imag**2) / (fs * float(np.sum(w * w)))
    if nperseg % 2 == 0:
        P = P.at[..., 1:-1].multiply(2.0)
    else:
        P = P.at[..., 1:].multiply(2.0)
    return P


def welch(x, fs: float, nperseg: int, noverlap: int | None = None, window="hann", detrend="constant"):
    """One-sided Welch PSD estimate along the last axis, in JAX (jit, grad and vmap go through it).

    P(f_k) = (2 / (fs Σw²)) · mean_s |Σ_n w_n (x_{s,n} − x̄_s) e^{−2πi kn/N}|², the factor 2 left off at DC and
    Nyquist; segments of N = `nperseg` samples, hop N − `noverlap`, as `scipy.signal.welch(x, fs, window, nperseg,
    noverlap, detrend=detrend, scaling="density")`, which it equals to round-off.

    **Arguments:**
    - `x`: samples, shape (..., n).
    - `fs`: sample rate [Hz].
    - `nperseg`: segment length [samples] — always explicit (see `default_nperseg`).
    - `noverlap`: overlap [samples], default `nperseg // 2`.
    - `window`: `"hann"` (default), `"hamming"`, `"boxcar"` or an array; `detrend`: `"constant"`, `"linear"`, None.

    **Returns:** `(f, P)`: frequencies [Hz] (NumPy, shape (nperseg//2 + 1,)) and the PSD [unit²/Hz], shape
    (..., nperseg//2 + 1).

    **Reference:** P. D. Welch, IEEE Trans. Audio Electroacoust. 15(2), 1967.
    """
    nperseg = int(nperseg)
    noverlap = nperseg // 2 if noverlap is None else int(noverlap)
    x = jnp.asarray(x, dtype=jnp.float64)
    n = x.shape[-1]
    if not 0 < nperseg <= n:
        raise ValueError(f"nperseg {nperseg}; expected 1 ≤ nperseg ≤ {n} (the record length).")
    if not 0 <= noverlap < nperseg:
        raise ValueError(f"noverlap {noverlap}; expected 0 ≤ noverlap < nperseg = {nperseg}.")
    w = get_window(window, nperseg)
    seg = _detrend(_segments(x, nperseg, nperseg - noverlap), detrend)
    X = jnp.fft.rfft(seg * _last_axis(w, seg.ndim), axis=-1)
    P = jnp.mean(_one_sided_density(X, w, float(fs), nperseg), axis=-2)
    return np.fft.rfftfreq(nperseg, 1.0 / float(fs)), P


def welch_numpy(x, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    """`welch` (Hann, 50 % overlap, mean removed per segment) on the last axis of a NumPy array, NumPy out: the
    measured spectrum of the fit, the diagnosis and the diagnosis's simulated candidates."""
    f, P = welch(np.asarray(x, dtype=np.float64), fs, nperseg)
    return np.asarray(f), np.asarray(P)


def window_statistics(nperseg: int, n_samples: int) -> tuple[float, float, int]:
    """(K_eff, c_bins, K) of a Hann Welch estimate with 50 % overlap of `n_samples` in segments of `nperseg`: the
    statistics every consumer of a measured Welch spectrum (fit, diagnosis) uses.

    A Welch estimate with K segments is, per bin, P̂ ≈ S · χ²_{2K_eff} / (2 K_eff), with K_eff < K because
    overlapping segments are correlated (Welch 1967): 1/K_eff = (1/K) [1 + 2 Σ_{j=1}^{K−1} (1 − j/K) ρ_j],
    ρ_j = (Σ_n w_n w_{n+jR})² / (Σ_n w_n²)², R the hop (ρ₁ = 1/36 for Hann at 50 %). Neighbouring bins correlate through
    the window's leakage, |Σ w_n² e^{−i2πmn/L}|² / (Σ w²)² for bins m apart (4/9 for m = 1 with Hann): a sum over n
    bins carries the information of n / c_bins independent ones, c_bins = 1 + 2 Σ_{m≤4} ρ_bin(m).
    """
    import scipy.signal

    w = scipy.signal.get_window("hann", nperseg)
    hop = nperseg - nperseg // 2
    K = 1 + (n_samples - nperseg) // hop
    s2 = np.sum(w**2)
    rho = []
    for j in range(1, K):
        sh = j * hop
        if sh >= nperseg:
            break
        rho.append((np.sum(w[: nperseg - sh] * w[sh:]) / s2) ** 2)
    var = (1.0 + 2.0 * sum((1 - (j + 1) / K) * r for j, r in enumerate(rho))) / K
    n = np.arange(nperseg)
    c_bins = 1.0 + 2.0 * sum(abs(np.sum(w**2 * np.exp(-2j * np.pi * m * n / nperseg))) ** 2 / s2**2 for m in range(1, 5))
    return float(1.0 / var), float(c_bins), int(K)


def n_segments(n: int, nperseg: int, noverlap: int | None = None) -> int:
    noverlap = nperseg // 2 if noverlap is None else noverlap
    return (n - nperseg) // (nperseg - noverlap) + 1


def default_nperseg(
    fs: float,
    duration_s: float,
    df_target_hz: float | None = None,
    *,
    min_segments: int = 8,
    where: str = "record",
) -> int:
    """Welch segment length for a record: a power of two, at least `min_segments` 50 %-overlapping segments.

    With `df_target_hz` the segment is the shortest power of two whose bin fs/N is at most the target; a record too
    short to give that resolution with `min_segments` averages is an `InputError` (docs/formats.md §5). Without a target, the
    finest resolution that still averages `min_segments` segments (variance of the estimate ≈ 1/segments).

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
    if n_max < 16:
        raise InputError(
            f"{where}: record of {duration_s:g} s ({n} samples) is too short for a spectrum; expected at least "
            f"{(min_segments + 1) * 8 / fs:g} s ({min_segments} segments of 16 samples)."
        )
    return 1 << int(math.floor(math.log2(n_max)))


def spectrogram(x, fs: float, nperseg: int, noverlap: int | None = None, window="hann", detrend="constant"):
    """Short-time Fourier PSD (spectrogram) along the last axis, in JAX.

    Equals `scipy.signal.spectrogram(x, fs, window, nperseg, noverlap, detrend=detrend, scaling="density",
    mode="psd")` to round-off.

    **Returns:** `(f, t, S)`: frequencies [Hz] (nf,), segment centre times [s] (nt,), PSD (..., nf, nt) [unit²/Hz].
    """
    nperseg = int(nperseg)
    noverlap = nperseg // 8 if noverlap is None else int(noverlap)
    x = jnp.asarray(x, dtype=jnp.float64)
    if not 0 < nperseg <= x.shape[-1] or not 0 <= noverlap < nperseg:
        raise ValueError(f"nperseg {nperseg}, noverlap {noverlap}; expected 0 ≤ noverlap < nperseg ≤ n.")
    step = nperseg - noverlap
    w = get_window(window, nperseg)
    seg = _detrend(_segments(x, nperseg, step), detrend)
    S = _one_sided_density(jnp.fft.rfft(seg * _last_axis(w, seg.ndim), axis=-1), w, float(fs), nperseg)
    nseg = seg.shape[-2]
    t = (nperseg / 2 + step * np.arange(nseg)) / float(fs)
    return np.fft.rfftfreq(nperseg, 1.0 / float(fs)), t, jnp.swapaxes(S, -1, -2)


# --- peaks ------------------------------------------------------------------------------------------------------------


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


TONAL_WLEN_BINS = 33  # a tone must stand out within ±16 bins (4 Hann main-lobe widths each side)
BROAD_SMOOTH_BINS = 9  # a resonance spans many bins; smoothing over 9 cuts the estimator's scatter by ~3
FALSE_ALARM = 0.05  # probability that a pure-noise spectrum yields one spurious peak, per pass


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


# --- designations -----------------------------------------------------------------------------------------------------


SIDEBAND_MAX_ZETA = 0.1  # Q = 1/(2ζ) ≥ 5: a mode sharp enough for its parametric sidebands to show


class Line(NamedTuple):
    """A frequency the model explains: `name` (the designation), `frequency_hz`, its tolerance `tol_hz`, `rank`
    (0 order, 1 mode, 2 order sideband, 3 mode sideband: the lower wins a tie), `family`, and the `kind` of peak it
    makes: "tonal" (a forced line: orders and their sidebands) or "broad" (a resonance: modes and their sidebands
    under parametric excitation, as wide as the mode)."""

    name: str
    frequency_hz: float
    tol_hz: float
    rank: int
    family: str
    kind: str = "tonal"


def _resonates(zeta: float) -> bool:
    """Whether a mode of damping ratio ζ makes a visible peak: its dynamic amplification 1/(2ζ√(1−ζ²)) reaches √2
    (the top a half-power step above the quasi-static level; ζ ≲ 0.38). Above 1/√2 there is no peak at all."""
    z = abs(float(zeta))
    return z < 1.0 / math.sqrt(2.0) and 1.0 / (2.0 * max(z, 1e-300) * math.sqrt(1.0 - z * z)) >= math.sqrt(2.0)


def model_lines(
    model,
    rotor_speed_rpm: float,
    df_hz: float,
    *,
    modes_hz: Sequence[float] | None = None,
    damping_ratios: Sequence[float] | None = None,
    tol_bins: float = 1.5,
    speed_spread_rel: float = 0.0,
    fmax_hz: float | None = None,
) -> list[Line]:
    """Every line the model explains at a rotor speed, with its tolerance.

    Tolerances: `tol_bins`·`df_hz` (the peak placement and the bin), plus for an order k the spread of the line
    k·f_r·`speed_spread_rel` (the measured speed drift), plus for a mode the half-power half-width ζ_i f_i
    (`damping_ratios`, if known). Sidebands add the tolerances of their parts. Modes too damped to make a peak
    (`_resonates`) are left out.

    **Arguments:**
    - `model`: the design model; `rotor_speed_rpm` [rpm]; `df_hz`: the bin width [Hz].
    - `modes_hz`: mode frequencies [Hz] (default `modal.frequencies_hz(model)`).
    """
    from .model.orders import excitation_orders, shaft_speed_ratios

    fr = float(rotor_speed_rpm) / 60.0
    base = tol_bins * float(df_hz)
    if modes_hz is None:
        from .modal import frequencies_hz

        modes_hz = np.asarray(frequencies_hz(model))
    modes_hz = [float(x) for x in modes_hz]
    zetas = [0.0] * len(modes_hz) if damping_ratios is None else [float(z) for z in damping_ratios]
    lines: list[Line] = []
    orders = excitation_orders(model)
    for o in orders:
        fo = o.order * fr
        lines.append(Line(o.name, fo, base + fo * speed_spread_rel, 0, o.family, "tonal"))
    peaked = [(i, fm, z) for i, (fm, z) in enumerate(zip(modes_hz, zetas, strict=True), 1) if _resonates(z)]
    for i, fm, z in peaked:
        lines.append(Line(f"mode {i}", fm, base + abs(z) * fm, 1, "mode", "broad"))
    # order ± order: a mesh (or chain) order modulated by the rotation of either of its shafts
    sp = shaft_speed_ratios(model)
    shafts = {
        "mesh1": [("rotor order 1", 1.0), ("intermediate shaft order 1", sp["intermediate"])],
        "mesh2": [("intermediate shaft order 1", sp["intermediate"]), ("driveshaft order 1", sp["driveshaft"])],
        "chain": [("driveshaft order 1", sp["driveshaft"]), ("sprocket order 1", sp["sprocket"])],
    }
    meshes = [o for o in orders if o.family in shafts]
    for o in meshes:
        for sname, sord in shafts[o.family]:
            for sign, s in (("+", 1.0), ("-", -1.0)):
                fo = (o.order + s * sord) * fr
                if fo > 0:
                    spread = (o.order + sord) * fr * speed_spread_rel
                    name = f"sideband {o.name} {sign} {sname}"
                    lines.append(Line(name, fo, 2 * base + spread, 2, "sideband", "tonal"))
    # mode ± mesh order (parametric excitation by the mesh stiffness variation). Such a sideband is weaker than its
    # mode by the modulation depth (5–30 %), so it stands out only beside a sharp mode: quality factor Q ≥ 5
    # (ζ ≤ 0.1), and only for the first mesh harmonic, whose stiffness variation dominates.
    sharp = [(i, fm, z) for i, fm, z in peaked if abs(z) <= SIDEBAND_MAX_ZETA]
    for o in meshes:
        if o.family == "chain" or o.harmonic > 1:
            continue
        fo = o.order * fr
        for i, fm, z in sharp:
            tol = 2 * base + abs(z) * fm + fo * speed_spread_rel
            lines.append(Line(f"sideband {o.name} + mode {i}", fo + fm, tol, 3, "sideband", "broad"))
            if fo > fm:
                lines.append(Line(f"sideband {o.name} - mode {i}", fo - fm, tol, 3, "sideband", "broad"))
            elif fm > fo:
                lines.append(Line(f"sideband mode {i} - {o.name}", fm - fo, tol, 3, "sideband", "broad"))
    if fmax_hz is not None:
        lines = [ln for ln in lines if ln.frequency_hz - ln.tol_hz <= fmax_hz]
    return lines


def designate_with(frequency_hz: float, lines: Sequence[Line], kind: str | None = None) -> str:
    """The designation of a peak among precomputed `lines`: the best-ranked line whose tolerance holds it (nearest,
    with the smallest distance among equal ranks), else "unknown". With `kind` ("tonal" or "broad", from
    `pick_peaks`) only lines that make that kind of peak: a narrow line is an order or an order sideband, a broad one
    a mode or a mode sideband — a narrow line at a mode that no order explains stays "unknown"."""
    best = None
    for ln in lines:
        if kind is not None and ln.kind != kind:
            continue
        d = abs(frequency_hz - ln.frequency_hz)
        if d <= ln.tol_hz:
            key = (ln.rank, d)
            if best is None or key < best[0]:
                best = (key, ln.name)
    return best[1] if best else "unknown"


def designate(
    frequency_hz: float,
    model,
    rotor_speed_rpm: float,
    modes_hz: Sequence[float] | None = None,
    tol: float | None = None,
    *,
    df_hz: float | None = None,
    tol_bins: float = 1.5,
    damping_ratios: Sequence[float] | None = None,
    speed_spread_rel: float = 0.0,
) -> str:
    """The designation of one peak: "rotor order 1", "mesh1 x2", "chain x1", "EMAG order 24", "mode 2",
    "sideband mesh1 x1 - mode 3", "sideband mesh2 x1 + intermediate shaft order 1", … or "unknown".

    **Arguments:**
    - `frequency_hz`: the peak [Hz]; `model`; `rotor_speed_rpm`: the run's (measured mean) rotor speed [rpm].
    - `modes_hz`: mode frequencies [Hz] (default: the model's).
    - `tol`: an absolute tolerance [Hz] for every line, or None for the bin-width rule of `model_lines`
      (`df_hz` then required: the Welch bin width fs/nperseg).
    """
    if tol is None:
        if df_hz is None:
            raise ValueError("designate needs df_hz (the bin width) or an explicit tol [Hz].")
        lines = model_lines(
            model,
            rotor_speed_rpm,
            df_hz,
            modes_hz=modes_hz,
            damping_ratios=damping_ratios,
            tol_bins=tol_bins,
            speed_spread_rel=speed_spread_rel,
        )
    else:
        lines = [ln._replace(tol_hz=float(tol)) for ln in model_lines(model, rotor_speed_rpm, 1.0, modes_hz=modes_hz)]
    return designate_with(float(frequency_hz), lines)


# --- Table 7 ----------------------------------------------------------------------------------------------------------


def _pk(p) -> tuple[float, float, str]:
    if isinstance(p, dict):
        return float(p["frequency_hz"]), float(p.get("level_db", float("nan"))), str(p["designation"])
    return float(p[0]), float(p[1]), str(p[2])


def table7(measured_peaks, simulated_peaks, *, max_shift_rel: float = 0.25) -> list[dict]:
    """The paper's Table 7: measured and simulated peaks paired, with the deviation in %.

    Pairing: (1) equal designations (not "unknown"), nearest in frequency, each peak used once; (2) a remaining
    measured peak with no designation of its own, or designated a mode, is paired with the nearest remaining
    simulated *mode* peak within `max_shift_rel` (a resonance the design model places elsewhere: that shift is what
    the table is for); it takes the simulated designation. A measured peak of kind "tonal" (a narrow line) is never
    paired with a mode this way: a line no order explains is an unknown excitation, not a shifted resonance.

    **Arguments:** peaks as dicts `{frequency_hz, level_db, designation}` or tuples `(f, level_db, designation)`.

    **Returns:** rows `{designation, measured_hz, simulated_hz, deviation_pct, measured_level_db,
    simulated_level_db, paired_by}` sorted by measured frequency; deviation = 100 (simulated − measured)/measured.
    """
    meas = [_pk(p) for p in measured_peaks]
    sim = [_pk(p) for p in simulated_peaks]
    kinds = [p.get("kind", "broad") if isinstance(p, dict) else "broad" for p in measured_peaks]
    used_m: set[int] = set()
    used_s: set[int] = set()
    rows = []

    def row(i, j, des, how):
        fm, lm, _ = meas[i]
        fs_, ls, _ = sim[j]
        used_m.add(i)
        used_s.add(j)
        rows.append(
            dict(
                designation=des,
                measured_hz=fm,
                simulated_hz=fs_,
                deviation_pct=100.0 * (fs_ - fm) / fm,
                measured_level_db=lm,
                simulated_level_db=ls,
                paired_by=how,
            )
        )

    # (1) by designation: all candidate pairs, closest first
    cand = sorted(
        (abs(meas[i][0] - sim[j][0]), i, j)
        for i in range(len(meas))
        for j in range(len(sim))
        if meas[i][2] != "unknown" and meas[i][2] == sim[j][2]
    )
    for _, i, j in cand:
        if i not in used_m and j not in used_s:
            row(i, j, meas[i][2], "designation")
    # (2) shifted resonances
    cand = sorted(
        (abs(meas[i][0] - sim[j][0]) / meas[i][0], i, j)
        for i in range(len(meas))
        for j in range(len(sim))
        if (meas[i][2] == "unknown" or meas[i][2].startswith("mode "))
        and kinds[i] != "tonal"
        and sim[j][2].startswith("mode ")
        and abs(meas[i][0] - sim[j][0]) <= max_shift_rel * meas[i][0]
    )
    for _, i, j in cand:
        if i not in used_m and j not in used_s:
            row(i, j, sim[j][2], "frequency")
    return sorted(rows, key=lambda r: r["measured_hz"])


def unpaired(measured_peaks, simulated_peaks, rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """The peaks that `table7` left unpaired: (measured only, simulated only), as `{frequency_hz, level_db,
    designation}`. Measured-only designated lines are what the model does not excite (e.g. torque-ripple orders)."""
    used_m = {r["measured_hz"] for r in rows}
    used_s = {r["simulated_hz"] for r in rows}

    def rest(peaks, used):
        out = []
        for p in peaks:
            f, lvl, des = _pk(p)
            if f not in used:
                out.append(dict(frequency_hz=f, level_db=lvl, designation=des))
        return out

    return rest(measured_peaks, used_m), rest(simulated_peaks, used_s)


def format_table7(rows: list[dict], title: str = "", measured_only=(), simulated_only=()) -> str:
    """Plain-text Table 7: designation, measured Hz, simulated Hz, deviation %."""
    out = [title] if title else []
    out.append(f"{'designation':<44} {'measured [Hz]':>14} {'simulated [Hz]':>15} {'deviation [%]':>14}")
    for r in rows:
        out.append(
            f"{r['designation']:<44} {r['measured_hz']:>14.2f} {r['simulated_hz']:>15.2f} {r['deviation_pct']:>+14.2f}"
        )
    if not rows:
        out.append("(no peaks paired)")
    for label, peaks in (("measured only", measured_only), ("simulated only", simulated_only)):
        named = [p for p in peaks if p["designation"] != "unknown"]
        n_unknown = len(peaks) - len(named)
        if peaks:
            items = ", ".join(f"{p['designation']} {p['frequency_hz']:.1f} Hz" for p in named)
            extra = f"{n_unknown} unknown" if n_unknown else ""
            out.append(f"{label}: " + "; ".join(x for x in (items, extra) if x))
    return "\n".join(out)


# --- order tracking ---------------------------------------------------------------------------------------------------


def _cubic_interp(x, u):
    """Keys cubic convolution (a = −½) of uniform samples `x` at fractional indices `u` (JAX)."""
    n = x.shape[-1]
    i = jnp.floor(u)
    s = u - i
    i = i.astype(jnp.int32)
    xs = [x[..., jnp.clip(i + k, 0, n - 1)] for k in (-1, 0, 1, 2)]
    w_m1 = ((-0.5 * s + 1.0) * s - 0.5) * s
    w_0 = (1.5 * s - 2.5) * s * s + 1.0
    w_1 = ((-1.5 * s + 2.0) * s + 0.5) * s
    w_2 = (0.5 * s - 0.5) * s * s
    return w_m1 * xs[0] + w_0 * xs[1] + w_1 * xs[2] + w_2 * xs[3]


def angle_from_speed(speed_rad_s, fs: float):
    """Rotation angle θ(t_i) = ∫ ω dt by the trapezoidal rule, θ(0) = 0 [rad] (JAX)."""
    w = jnp.asarray(speed_rad_s, dtype=jnp.float64)
    inc = 0.5 * (w[1:] + w[:-1]) / float(fs)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(inc)])


def resample_to_angle(x, fs: float, speed_rad_s, samples_per_rev: int):
    """Computed order tracking: `x` resampled at uniform angle steps 2π/`samples_per_rev` of the shaft whose speed
    is `speed_rad_s` (integrated to angle, inverted by interpolation, then cubic interpolation of x).

    **Returns:** `(x_theta, revolutions)`: resampled signal and the revolutions it spans.
    """
    theta = angle_from_speed(speed_rad_s, fs)
    revs = float(theta[-1]) / TWO_PI
    m = int(math.floor(revs * samples_per_rev))
    grid = jnp.arange(m) * (TWO_PI / samples_per_rev)
    t_idx = jnp.interp(grid, theta, jnp.arange(theta.shape[0], dtype=jnp.float64))
    return _cubic_interp(jnp.asarray(x, dtype=jnp.float64), t_idx), revs


def order_spectrum(
    x,
    fs: float,
    speed_rad_s,
    *,
    samples_per_rev: int | None = None,
    revs_per_segment: int | None = None,
    min_segments: int = 8,
    where: str = "record",
):
    """Order spectrum by computed order tracking: resample to the angle domain, Welch over revolutions.

    **Arguments:**
    - `x`: signal (n,); `fs`: sample rate [Hz]; `speed_rad_s`: the reference shaft's speed at each sample (n,) [rad/s]
      (positive: the angle must increase).
    - `samples_per_rev`: angular sampling (default: a power of two ≥ fs / slowest rev/s, so no content of the record
      aliases); `revs_per_segment`: Welch segment in revolutions (default: the finest with `min_segments`).

    **Returns:** `(orders, P)`: orders [-] and the order PSD [unit²/order] (its integral over orders is the variance).
    """
    speed = np.asarray(speed_rad_s, dtype=np.float64)
    if speed.min() <= 0:
        raise InputError(
            f"{where}: the reference speed reaches {speed.min():.4g} rad/s; expected a positive speed for order "
            "tracking."
        )
    if samples_per_rev is None:
        samples_per_rev = 1 << math.ceil(math.log2(fs / (speed.min() / TWO_PI)))
    xr, revs = resample_to_angle(x, fs, speed, samples_per_rev)
    if revs_per_segment is None:  # the finest order resolution that averages `min_segments` 50 %-overlapping segments
        revs_per_segment = 1 << int(math.floor(math.log2(max(1.0, 2 * revs / (min_segments + 1)))))
    nper = int(revs_per_segment * samples_per_rev)
    if nper > xr.shape[0]:
        raise InputError(
            f"{where}: {revs:.3g} revolutions are too few for order segments of {revs_per_segment} revolutions."
        )
    return welch(xr, float(samples_per_rev), nper)


# --- Campbell ---------------------------------------------------------------------------------------------------------


@dataclass
class Campbell:
    """Campbell diagram data of a ramp: spectrogram against rotor speed, with order and mode lines.

    **Fields:** `frequency_hz` (nf,), `time_s` (nt,), `rotor_speed_rpm` (nt,), `psd` (nt, nf) [unit²/Hz],
    `order_lines` [(name, order)], `mode_lines` [(name, f_hz)], `channel`.
    """

    frequency_hz: np.ndarray
    time_s: np.ndarray
    rotor_speed_rpm: np.ndarray
    psd: np.ndarray
    order_lines: list = field(default_factory=list)
    mode_lines: list = field(default_factory=list)
    channel: str = ""


def _dof_speed_ratios(model) -> dict[str, float]:
    """Speed of each DOF per unit rotor speed: 1 for rotor/pinion1 without a model, all 8 with one."""
    if model is None:
        return {"rotor": 1.0, "pinion1": 1.0}
    from .model.orders import shaft_speed_ratios

    sp = shaft_speed_ratios(model)
    return {
        "rotor": 1.0,
        "pinion1": 1.0,
        "wheel1": sp["intermediate"],
        "pinion2": sp["intermediate"],
        "wheel2": sp["driveshaft"],
        "driveshaft": sp["driveshaft"],
        "chainring": sp["driveshaft"],
        "sprocket": sp["sprocket"],
    }


def reference_speed_rad_s(meas, model=None) -> tuple[np.ndarray, str]:
    """The rotor speed at each sample [rad/s] and where it came from.

    An angular-velocity channel on a DOF with a known speed ratio (rotor first; the others need the `model`'s tooth
    numbers) is scaled to the rotor; else an angle channel on such a DOF, differentiated; else the nominal operating
    point (the steady speed or the linear ramp).
    """
    ratio = _dof_speed_ratios(model)
    order = sorted(range(len(meas.channels)), key=lambda j: meas.channels[j].dof != "rotor")
    for quantity in ("angular_velocity", "angle"):
        for j in order:
            c = meas.channels[j]
            if c.dof in ratio and c.quantity == quantity:
                x = np.asarray(meas.data[:, j], dtype=np.float64)
                if quantity == "angle":
                    x = np.gradient(x, 1.0 / meas.sample_rate_hz)
                return x / ratio[c.dof], f"channel {c.name}"
    rpm = meas.rotor_speed_at(meas.time)
    return rpm * TWO_PI / 60.0, "operating point"


def campbell(meas, channel: str, model=None, *, nperseg: int | None = None, modes_hz=None) -> Campbell:
    """Campbell data of `channel` of a (ramp) measurement: spectrogram (50 % overlap) against the rotor speed.

    The rotor speed of each slice is the mean of the reference speed (`reference_speed_rad_s`) over the slice.
    Default segment: the largest power of two with at least 32 slices.
    """
    j = meas.channel_index(channel)
    fs = float(meas.sample_rate_hz)
    n = meas.n_samples
    if nperseg is None:
        nperseg = 1 << int(math.floor(math.log2(max(16, 2 * n / 33))))
    noverlap = nperseg // 2
    x = np.asarray(meas.data[:, j])
    if meas.channels[j].quantity == "angle":
        x = np.gradient(x, 1.0 / fs)
    f, t, S = spectrogram(x, fs, nperseg, noverlap)
    speed, _ = reference_speed_rad_s(meas, model)
    seg = _segments(jnp.asarray(speed), nperseg, nperseg - noverlap)
    rpm = np.asarray(jnp.mean(seg, axis=-1)) * 60.0 / TWO_PI
    order_lines, mode_lines = [], []
    if model is not None:
        from .model.orders import excitation_orders

        order_lines = [(o.name, o.order) for o in excitation_orders(model)]
        if modes_hz is None:
            from .modal import frequencies_hz

            modes_hz = np.asarray(frequencies_hz(model))
        mode_lines = [(f"mode {i}", float(fm)) for i, fm in enumerate(modes_hz, 1)]
    return Campbell(frequency_hz=np.asarray(f), time_s=np.asarray(t), rotor_speed_rpm=rpm, psd=np.asarray(S).T,
                    order_lines=order_lines, mode_lines=mode_lines, channel=channel)


# --- the spectrum command ---------------------------------------------------------------------------------------------


@dataclass
class ChannelSpectrum:
    name: str
    quantity: str
    f: np.ndarray
    P: np.ndarray
    peaks: list
    designations: list


def spectrum_of(meas, nperseg: int, lines: list | None) -> list[ChannelSpectrum]:
    fs = float(meas.sample_rate_hz)
    out = []
    for j, c in enumerate(meas.channels):
        detrend = "linear" if c.quantity == "angle" else "constant"
        f, P = welch(meas.data[:, j], fs, nperseg, detrend=detrend)
        P = np.asarray(P)
        peaks = pick_peaks(f, P, meas.n_samples, nperseg)
        des = [designate_with(p.frequency_hz, lines, p.kind) if lines is not None else "unknown" for p in peaks]
        out.append(ChannelSpectrum(c.name, c.quantity, f, P, peaks, des))
    return out


def peaks_json(cs: ChannelSpectrum) -> list[dict]:
    return [
        dict(
            frequency_hz=p.frequency_hz,
            level_db=p.level_db,
            designation=d,
            prominence_db=p.prominence_db,
            kind=p.kind,
        )
        for p, d in zip(cs.peaks, cs.designations, strict=True)
    ]


def speed_stats(meas, model=None, nperseg: int | None = None) -> tuple[float, float, str]:
    """Mean rotor speed [rpm], the relative spread of the speed averaged over Welch segments (the drift that widens
    an order line; the torsional vibration inside a segment makes sidebands, not a shift), and the source."""
    w, src = reference_speed_rad_s(meas, model)
    if meas.run == "ramp" or src == "operating point":
        return meas.mean_rotor_speed_rpm, 0.0, src
    mean = float(np.mean(w))
    spread = 0.0
    if nperseg is not None and nperseg <= w.size:
        seg = np.asarray(_segments(jnp.asarray(w), nperseg, nperseg // 2).mean(axis=-1))
        spread = float(np.std(seg) / abs(mean)) if seg.size > 1 else 0.0
    return mean * 60.0 / TWO_PI, spread, src


def simulate_side(model, meas, duration_s):
    """The simulated twin of a run (`simulate.simulate_like`, seed 0)."""
    from .simulate import simulate_like

    return simulate_like(model, meas, seed=0, duration_s=duration_s)


