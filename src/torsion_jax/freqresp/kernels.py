"""The Hann window's spectral kernels: how a Welch estimate sees a tone and a resonance (`freqresp` docstring)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# Hann kernel: adjacent-bin correlation of Welch |X|² estimates, ρ_k = |Σ w² e^{-2πikn/N}|² / (Σ w²)²:
# ρ_1 = (1/4 / 3/8)² = 4/9, ρ_2 = (1/16 / 3/8)² = 1/36. Effective bins per independent observation 1 + 2Σρ_k.
HANN_BIN_CORRELATION = 1.0 + 2.0 * (4.0 / 9.0 + 1.0 / 36.0)


def hann_kernel(u):
    """Welch's spectral kernel of the Hann window in bin units, K(u), with ∫ K du = 1 and Σ_k K(k − u) = 1."""
    u = jnp.asarray(u, dtype=jnp.float64)
    w = 0.5 * jnp.sinc(u) + 0.25 * jnp.sinc(u - 1.0) + 0.25 * jnp.sinc(u + 1.0)
    return (8.0 / 3.0) * w * w


def _dirichlet(nu, L, fs):
    """D(ν) = Σ_{n<L} e^{−i2πνn/fs} (magnitude and phase), safe at ν = 0 (mod fs)."""
    x = jnp.pi * nu / fs
    s = jnp.sin(x)
    small = jnp.abs(s) < 1e-12
    ratio = jnp.where(small, L * jnp.cos(L * x) / jnp.where(small, jnp.cos(x), 1.0),
                      jnp.sin(L * x) / jnp.where(small, 1.0, s))
    return ratio * jnp.exp(-1j * x * (L - 1))


def welch_line_kernel(nu, L, fs):
    """|W(ν)|² / (f_s Σ w²) [1/Hz] for the periodic Hann window of length L (scipy's Welch window), exact for finite
    L: a sinusoid of amplitude a at f_k gives the expected one-sided Welch density (a²/2)·kernel(f − f_k) (+ its
    image at f + f_k). `hann_kernel` is its large-L form in bin units (kernel = hann_kernel(ν L/f_s) L/f_s)."""
    d = fs / L
    W = 0.5 * _dirichlet(nu, L, fs) - 0.25 * _dirichlet(nu - d, L, fs) - 0.25 * _dirichlet(nu + d, L, fs)
    sum_w2 = 3.0 * L / 8.0
    return jnp.abs(W) ** 2 / (fs * sum_w2)


def hann_kernel_np(u):
    """`hann_kernel` in NumPy (for the static quadrature weights of a `PsdPlan`)."""
    u = np.asarray(u, dtype=float)
    w = 0.5 * np.sinc(u) + 0.25 * np.sinc(u - 1.0) + 0.25 * np.sinc(u + 1.0)
    return (8.0 / 3.0) * w * w
