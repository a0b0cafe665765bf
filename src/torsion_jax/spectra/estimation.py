"""The Welch estimator in JAX and its statistics: the package's one measured-spectrum pipeline.

`welch` is a pure JAX Welch estimate (one-sided density, Hann window, 50 % overlap, constant detrend by default) that
equals `scipy.signal.welch` with the same explicit settings to round-off, so a spectral loss can be differentiated
through it; `welch_numpy` is the same on NumPy arrays (the fit's and the diagnosis's measured spectra);
`window_statistics` gives the effective averages and bin correlation of such an estimate; `spectrogram` is the
short-time estimate built from the same segments, window and scaling. The segment length is always explicit (rules in
`spectra.segments`) — never scipy's 256.

Units: frequencies [Hz], PSDs [unit²/Hz] of the signal's unit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

TWO_PI = 2.0 * math.pi
# bins m = 1…4 on either side enter the neighbouring-bin correlation c_bins (Hann's w² has DFT content at m ≤ 2 only,
# so the sum is complete)
CORRELATED_BINS = 4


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


def frames(x, nperseg: int, step: int):
    """Segments of the last axis, shape (..., n_segments, nperseg); trailing samples that fill no segment dropped."""
    n = x.shape[-1]
    nseg = (n - nperseg) // step + 1
    idx = np.arange(nseg)[:, None] * step + np.arange(nperseg)[None, :]
    return x[..., idx]


def _last_axis(v, ndim: int):
    """`v` of shape (n,) reshaped to broadcast along the last axis of an ndim array (strict rank promotion)."""
    return jnp.reshape(jnp.asarray(v), (1,) * (ndim - 1) + (-1,))


def _detrend(seg, detrend: str | None):
    """Each segment less its mean ("constant") or its least-squares line ("linear"), or unchanged (None)."""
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
    """|X|² / (fs Σw²), doubled at every bin but DC (and Nyquist for an even `nperseg`): the one-sided density."""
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
    - `nperseg`: segment length [samples] — always explicit (rules in `spectra.segments`).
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
    seg = _detrend(frames(x, nperseg, nperseg - noverlap), detrend)
    X = jnp.fft.rfft(seg * _last_axis(w, seg.ndim), axis=-1)
    P = jnp.mean(_one_sided_density(X, w, float(fs), nperseg), axis=-2)
    return np.fft.rfftfreq(nperseg, 1.0 / float(fs)), P


def welch_numpy(x, fs: float, nperseg: int, detrend: str = "constant") -> tuple[np.ndarray, np.ndarray]:
    """`welch` (Hann, 50 % overlap, mean removed per segment, or its line: `detrend="linear"`, a run-up's segments)
    on the last axis of a NumPy array, NumPy out: the measured spectrum of the fit, the diagnosis and the
    diagnosis's simulated candidates."""
    f, P = welch(np.asarray(x, dtype=np.float64), fs, nperseg, detrend=detrend)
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
    c_bins = 1.0 + 2.0 * sum(
        abs(np.sum(w**2 * np.exp(-2j * np.pi * m * n / nperseg))) ** 2 / s2**2 for m in range(1, CORRELATED_BINS + 1)
    )
    return float(1.0 / var), float(c_bins), int(K)


def spectrogram(x, fs: float, nperseg: int, noverlap: int | None = None, window="hann", detrend="constant"):
    """Short-time Fourier PSD (spectrogram) along the last axis, in JAX.

    Equals `scipy.signal.spectrogram(x, fs, window, nperseg, noverlap, detrend=detrend, scaling="density",
    mode="psd")` to round-off.

    **Returns:** `(f, t, S)`: frequencies [Hz] (nf,), segment centre times [s] (nt,), PSD (..., nf, nt) [unit²/Hz].
    """
    nperseg = int(nperseg)
    noverlap = nperseg // 8 if noverlap is None else int(noverlap)  # scipy.signal.spectrogram's default overlap
    x = jnp.asarray(x, dtype=jnp.float64)
    if not 0 < nperseg <= x.shape[-1] or not 0 <= noverlap < nperseg:
        raise ValueError(f"nperseg {nperseg}, noverlap {noverlap}; expected 0 ≤ noverlap < nperseg ≤ n.")
    step = nperseg - noverlap
    w = get_window(window, nperseg)
    seg = _detrend(frames(x, nperseg, step), detrend)
    S = _one_sided_density(jnp.fft.rfft(seg * _last_axis(w, seg.ndim), axis=-1), w, float(fs), nperseg)
    nseg = seg.shape[-2]
    t = (nperseg / 2 + step * np.arange(nseg)) / float(fs)
    return np.fft.rfftfreq(nperseg, 1.0 / float(fs)), t, jnp.swapaxes(S, -1, -2)
