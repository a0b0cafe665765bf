"""Order lines under rotor-speed fluctuation: the structure function D_θ of the rotor angle driven by the motor-torque
noise, and the Welch-expected shape of a wandering line on the bins of a Hann segment (lag domain)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

TWO_PI = 2.0 * math.pi
# lag samples per Welch segment of the line shapes (`windowed_line_psd_uniform`): each line is modelled over
# ±LINE_LAGS/2 bins around it (high mesh harmonics at light load spread over more than ±32 bins: measured on the
# calibration units' light-load runs)
LINE_LAGS = 128
_N_WANDER_GRID = 600  # log-spaced frequencies for the rotor-angle structure function


def line_lags(segment_s, m: int = LINE_LAGS):
    """The lags j·T/m, j = 0 … m [s], of a Welch segment T = `segment_s` [s] long."""
    return jnp.arange(m + 1) * (segment_s / m)


def wander_cosines(noise_bandwidth_hz, segment_s, m: int = LINE_LAGS):
    """(m+1, n_g) cos 2πf_g τ_j of `structure_from_angle_psd` on `wander_grid(noise_bandwidth_hz)` at the lags
    j·T/m of a segment T = `segment_s` [s]: they depend on the run and the design's motor-noise bandwidth only, so a
    run prepared for many evaluations of its model PSD computes them once (`welch_psd_model`'s `wander_cos`); in a
    model PSD they are most of the line-wander integral (77,400 float64 cosines per run at m = 128)."""
    return _wander_cos_table(wander_grid(noise_bandwidth_hz), line_lags(segment_s, m))


def _wander_cos_table(fg, tau):
    """(n, n_g) cos 2πf_g τ_j: the one expression of the prepared (`wander_cosines`) and the computed cosines."""
    return jnp.cos((TWO_PI * fg)[None, :] * tau[:, None])


def _hann_autocorrelation(m: int) -> np.ndarray:
    """Normalised autocorrelation c(s) of a Hann window at the lags s = j/m of its length, j = 0 … m (c(0) = 1):
    the lag-domain form of `hann_kernel` (K(u) = ∫ c(s) e^{−2πius} ds)."""
    n = 256 * m
    w = np.sin(np.pi * (np.arange(n) + 0.5) / n) ** 2
    c = np.asarray([np.dot(w[: n - j * 256], w[j * 256 :]) for j in range(m + 1)])
    return c / c[0]


def wander_grid(noise_bandwidth_hz):
    """Log-spaced frequencies 10⁻⁵ B … B [Hz] on which the rotor-angle structure function is integrated."""
    B = noise_bandwidth_hz
    return jnp.exp(jnp.linspace(jnp.log(1e-5 * B), jnp.log(B), _N_WANDER_GRID))


def structure_from_angle_psd(fg, S, tau, record_s=None, cosines=None):
    """D_θ(τ) = ∫ S_θ(f) · 2(1 − cos 2πfτ) df [rad²] at the lags `tau` (n,) [s] from a one-sided angle PSD `S` on the
    grid `fg` (`wander_grid`), trapezoid. Speed components slower than the record (`record_s`) are part of the
    measured mean speed, which places the lines, so S_θ is high-passed at 1/record_s (first order,
    (f/f_r)²/(1 + (f/f_r)²)); this also stands for a record that starts from a steady speed. `cosines`: the
    (n, n_g) cos 2πfτ, if computed already (`wander_cosines`)."""
    if record_s is not None:
        x2 = (fg * record_s) ** 2
        S = S * x2 / (1.0 + x2)
    if cosines is None:
        cosines = _wander_cos_table(fg, tau)
    integrand = S[None, :] * 2.0 * (1.0 - cosines)  # (n, n_g)
    dfg = jnp.diff(fg)
    return jnp.sum(0.5 * (integrand[:, 1:] + integrand[:, :-1]) * dfg[None, :], axis=1)


_HANN_AC_BY_M: dict[int, np.ndarray] = {}


def hann_autocorrelation(m: int) -> np.ndarray:
    """`_hann_autocorrelation(m)`, cached per m."""
    if m not in _HANN_AC_BY_M:
        _HANN_AC_BY_M[m] = _hann_autocorrelation(m)
    return _HANN_AC_BY_M[m]


def chirp_autocorrelation(chirp_hz_s, tau, T):
    """(L, n) normalised windowed autocorrelation of a linear chirp under a Hann segment T long [s], at the lags
    `tau` (n,) [s], for the chirp rates `chirp_hz_s` (L,) [Hz/s] (a line whose frequency moves by β·T within one
    segment: an order line of a run-up). For x(t) = exp(iφ(t)), φ'' = 2πβ, the segment's windowed product at lag τ
    is exp(i2πf_cτ)·∫ w(u + τ/2) w(u − τ/2) cos(2πβτu) du (u about the segment's middle; the window is even, so the
    integral is real), in closed form for the Hann window w(v) = ½(1 + cos av), a = 2π/T, |v| ≤ T/2:

        ∫ = ¼[(1 + ½ cos aτ) I(0) + 2 cos(aτ/2) I(a) + ½ I(2a)],   I(p) = h[S((p − k)h) + S((p + k)h)],

    h = (T − τ)/2, k = 2πβτ, S(x) = sin x / x; divided by its value 3T/8 at τ = 0. At β = 0 it is the Hann
    window's autocorrelation (`hann_autocorrelation`, within 1e-4: the continuous against the sampled window)."""
    a = TWO_PI / T
    tau = jnp.asarray(tau)[None, :]
    h = jnp.maximum(0.5 * (T - tau), 0.0)
    k = TWO_PI * jnp.asarray(chirp_hz_s)[:, None] * tau

    def S(x):
        return jnp.sinc(x / math.pi)

    def I_(p):  # I(p) of the docstring
        return h * (S((p - k) * h) + S((p + k) * h))

    num = 0.25 * ((1.0 + 0.5 * jnp.cos(a * tau)) * I_(0.0) + 2.0 * jnp.cos(0.5 * a * tau) * I_(a) + 0.5 * I_(2.0 * a))
    return num / (3.0 * T / 8.0)


def lag_line_weights(order, Dth, T, chirp_hz_s=None):
    """Lags τ_j = j T/m (j = 0 … m, T the Welch segment length [s]) and the (L, m+1) weights of the Welch-expected
    wandering line, w_j c(τ_j/T) exp(−o² D_θ(τ_j)/2) (trapezoid: τ = 0 once, ±τ_j twice), so that the line shape at
    an offset ν is Σ_j weight_j cos(2πντ_j). `Dth` (m+1,) is D_θ at those lags (m = len(Dth) − 1, by default
    `LINE_LAGS`), `order` (L,) the line orders. A line of a run-up: `chirp_hz_s` (L,) its frequency's rate [Hz/s]
    within a segment (c becomes `chirp_autocorrelation`)."""
    m = Dth.shape[0] - 1
    tau = line_lags(T, m)  # the lags of D_θ (`psd.line_structure`)
    wts = jnp.full(m + 1, 2.0).at[0].set(1.0) * (T / m)
    c = (jnp.asarray(hann_autocorrelation(m))[None, :] if chirp_hz_s is None
         else chirp_autocorrelation(chirp_hz_s, tau, T))
    g = c * jnp.exp(-0.5 * (order[:, None] ** 2) * Dth[None, :])  # (L, m+1)
    return tau, g * wts[None, :]


def angle_structure(rotor_receptance, S_T_of, noise_bandwidth_hz, tau, record_s=None, cosines=None):
    """D_θ(τ) [rad²] at the lags `tau` (n,) [s] of the rotor angle driven by the motor-torque noise, from any model's
    rotor receptance: `rotor_receptance(ω)` the rotor angle per unit rotor torque (vmappable), `S_T_of(f)` the
    motor-noise PSD [N² m²/Hz]; integrated on `wander_grid` by `structure_from_angle_psd` (high-passed at
    1/`record_s`; `cosines`: `wander_cosines` at these lags, if computed already). The one implementation behind the
    fit's and the diagnosis's line wander."""
    fg = wander_grid(noise_bandwidth_hz)
    h = jax.vmap(rotor_receptance)(TWO_PI * fg)
    return structure_from_angle_psd(fg, jnp.abs(h) ** 2 * S_T_of(fg), tau, record_s, cosines)


def windowed_line_psd(f, f0, order, Dth, T, power, chirp_hz_s=None):
    """(n_b, n_ch) sum over the L lines at `f0` (L,) [Hz], of orders `order` (L,) and mean-square `power` (L, n_ch),
    of their Welch-expected wandering shapes (`lag_line_weights` with the structure function `Dth` (m+1,) at the
    lags j T/m, T the segment length [s]) on the sorted bin frequencies `f` (n_b,). Each line (and its
    negative-frequency image) is evaluated only on the bins within ±m/2 bins of it (the lag sampling makes the
    shape periodic beyond), found by `searchsorted`, and scattered into the bins: O(L m²) whatever n_b.
    `chirp_hz_s`: a run-up's lines (`lag_line_weights`)."""
    m = Dth.shape[0] - 1
    tau, gw = lag_line_weights(order, Dth, T, chirp_hz_s)  # (L, m+1)
    half = 0.5 * m / T
    n_b = f.shape[0]
    win = jnp.arange(m + 1)[None, :]
    out = jnp.zeros((n_b, power.shape[1]), dtype=power.dtype)
    for centre in (f0, -f0):  # the line and its negative-frequency image
        start = jnp.searchsorted(f, centre - half)  # (L,)
        ib = start[:, None] + win  # (L, m+1): covers every bin in [centre − half, centre + half]
        ok = ib < n_b
        ibc = jnp.where(ok, ib, n_b - 1)
        nu = f[ibc] - centre[:, None]  # (L, m+1)
        ph = TWO_PI * nu[..., None] * tau[None, None, :]  # (L, m+1, m+1)
        val = jnp.sum(gw[:, None, :] * jnp.cos(ph), axis=-1)
        val = jnp.where(ok & (jnp.abs(nu) < half), val, 0.0)  # (L, m+1)
        contrib = val[:, :, None] * power[:, None, :]  # (L, m+1, n_ch)
        out = out.at[ibc.reshape(-1)].add(contrib.reshape(-1, power.shape[1]))
    return out


def windowed_line_psd_uniform(f_first, n_b, f0, order, Dth, T, power, chirp_hz_s=None, repeat: int = 1,
                              welch_grid: bool = True):
    """`windowed_line_psd` on the uniform grid f_k = f_first + k/T, k = 0 … n_b − 1 (Welch bins of a segment T
    long): the lag sum becomes two matrix products. With the line at bin position p = (f₀ − f_first)T, the m+1 bins
    k = k₀ + i around it (k₀ = ⌈p − m/2⌉) sit at ν_i = (i − δ)/T, δ = p − k₀, and 2πν_iτ_j = 2π(i − δ)j/m, so
    Σ_j w_j cos(2πν_iτ_j) = Σ_j (w_j cos 2πδj/m) cos 2πij/m + (w_j sin 2πδj/m) sin 2πij/m: O(L m) transcendental
    functions instead of O(L m²). `Dth` (m+1,) fixes m (any even m; the support is ±m/2 bins). `chirp_hz_s`: a
    run-up's lines (`lag_line_weights`). `repeat` (static): the lines are `repeat` copies of the L lines of `order`
    and `chirp_hz_s` (L,) at other centres, `f0` and `power` of repeat·L rows, copy-major (a run-up's lines at each
    Welch segment's speed: their lag weights are computed once per order).
    `welch_grid` (static): f_first is a multiple of 1/T (a Welch grid's bins k/T, any band's first bin), so that the
    negative-frequency image of a line, whose shape is even, is its own window's part below −f_first folded back
    (the bin at −k_first − k mirrors bin k_first + k): one evaluation per line instead of two (the same values, to
    round-off; tests/test_runup_lines.py). False: the image evaluated about −f₀ as a line of its own."""
    m = Dth.shape[0] - 1
    tau, gw = lag_line_weights(order, Dth, T, chirp_hz_s)  # (L, m+1)
    if repeat > 1:
        gw = jnp.tile(gw, (repeat, 1))
    j = jnp.arange(m + 1, dtype=jnp.float64)
    ii = jnp.arange(m + 1)
    Cm = jnp.cos(TWO_PI * jnp.outer(j, j) / m)  # (i, j)
    Sm = jnp.sin(TWO_PI * jnp.outer(j, j) / m)
    out = jnp.zeros((n_b, power.shape[1]), dtype=power.dtype)
    for centre in ((f0,) if welch_grid else (f0, -f0)):  # the line (and, off a Welch grid, its image apart)
        p = (centre - f_first) * T
        k0 = jax.lax.stop_gradient(jnp.ceil(p - 0.5 * m))
        delta = p - k0  # (L,)
        ph = TWO_PI * delta[:, None] * j[None, :] / m
        if chirp_hz_s is None:
            val = (gw * jnp.cos(ph)) @ Cm.T + (gw * jnp.sin(ph)) @ Sm.T  # (L, m+1) over i
        else:
            # the same sum by an FFT (a run-up's lines are many: O(m log m) each instead of O(m²)):
            # Σ_j a_j cos(2πij/m) + b_j sin(2πij/m) = Re Σ_{j<m} (a_j − i b_j) e^{2πiij/m} + a_m, i = 0 … m
            a, b = gw * jnp.cos(ph), gw * jnp.sin(ph)
            v = m * jnp.real(jnp.fft.ifft(a[:, :m] - 1j * b[:, :m], axis=-1)) + a[:, m:]
            val = jnp.concatenate([v, v[:, :1]], axis=1)  # i = m is i = 0 (period m)
        ib = k0.astype(jnp.int32)[:, None] + ii[None, :]
        val = jnp.where(jnp.abs(ii[None, :] - delta[:, None]) < 0.5 * m, val, 0.0)
        targets = [ib]
        if welch_grid:  # bin ib < 0 lies at (k_first + ib)/T; the image's bin k at (k_first + k)/T = −that
            k_first = jax.lax.stop_gradient(jnp.round(f_first * T)).astype(jnp.int32)
            targets.append(-2 * k_first - ib)
        for tb in targets:
            ok = (tb >= 0) & (tb < n_b)
            contrib = jnp.where(ok, val, 0.0)[:, :, None] * power[:, None, :]
            out = out.at[jnp.clip(tb, 0, n_b - 1).reshape(-1)].add(contrib.reshape(-1, power.shape[1]))
    return out
