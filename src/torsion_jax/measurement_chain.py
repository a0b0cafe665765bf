"""The measurement chain: what a bench record carries besides the drive unit's response.

A speed sensor (laser rotational vibrometer, encoder) does not record the unit's angular velocity alone. What the
Welch estimate of a channel sees, in expectation, is

    S_meas(f) = S_unit(f; S_T) + N_ch,        S_T(f) = g · (RMS² / B) / (1 + (f / f_c)^(2n)),

- `N_ch`: an additive white noise floor per run and channel [unit²/Hz] — the sensor's noise. It shows where the
  unit's response has died out (on the RDU-1 bench: the drive-shaft channel above ~4 kHz, flat to Nyquist).
- the known motor-torque noise S_T, which the design gives as an RMS `motor_torque_noise_Nm` "flat up to about"
  `noise_bandwidth_hz` = B: its level factor g and the shape of its upper edge — a low-pass of corner f_c and order
  n — are uncertain properties of the excitation, not of the unit (a golden sample's rotor channel falls below a
  sharp-edged flat spectrum at 4–5 kHz and keeps falling beyond B).

These are **nuisance parameters**: they are fitted in every fit and every diagnosis step, reported as
`measurement_chain` in `fit.json` and `diagnosis.json`, and never named as a cause of the drive unit. Without them a
fit explains the sensor floor with the unit's parameters (a mode pulled into the band, a damping driven to zero) and
a diagnosis names a false cause (docs/fit.md, "The measurement chain").

Parametrisation (all unconstrained, log space): `noise = (ln g, ln(f_c/B), ln n)`, neutral start
`NOISE_START = (0, 0, ln 4)` — a 4th-order edge at B (order 4 is the middle of what current-controller and
anti-alias low-passes have, 2–8; the fit moves it); floors `ln N_ch`.

Everything here is pure JAX or NumPy on arrays; no model code (the frequency-domain model imports this module).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from .stats import welch_median_bias

NOISE_PARAMS = ("noise_level", "noise_cutoff", "noise_order")
NOISE_START = np.array([0.0, 0.0, math.log(4.0)])
# The range of the excitation shape (ln g, ln(f_c/B), ln n): a level within e^±3 of the design's, a corner between
# 0.14 B and 4.5 B, an edge of order 0.5 to 256. Analog edges (a current controller, an anti-alias low-pass) are of
# order 2 to 8; a digital band limit (a generator's, a recorder's decimation filter) is a wall, which order 256
# resolves to a few bins (at 2 % above the corner it is 44 dB down). The nuisance-only fit (`fit_nuisances`) is
# bounded by it and the diagnosis's fits clip to it (`diagnosis.parameters.noise_params`). Without an upper bound a
# wall has its optimum at n → ∞, where a first-order fit never converges and stops where its step count ends: on the
# synthetic campaigns (a wall at B) a start moved by 0.01 moved a candidate's Wald z from 13 to 3 (docs/diagnose.md,
# "One preparation per campaign"). The bound of the order was 30 before; the fit's own phases are not bounded.
NOISE_LOWER = np.array([-3.0, -2.0, math.log(0.5)])
NOISE_UPPER = np.array([3.0, 1.5, math.log(256.0)])
# A channel whose measured PSD rises less than this far above its own floor on fewer than INFORMATIVE_FRACTION of
# the band's bins carries no response of the unit (first principles: 6 dB = the response is three times the floor;
# a running median over RUNNING_BINS bins has a Welch scatter well below 1 dB, so noise alone does not reach it).
INFORMATIVE_DB = 6.0
INFORMATIVE_FRACTION = 0.02
RUNNING_BINS = 31


def noise_shape(f, noise, bandwidth_hz):
    """Relative motor-noise PSD at `f` [Hz]: g / (1 + (f/f_c)^(2n)) for `noise` = (ln g, ln(f_c/B), ln n)."""
    f = jnp.asarray(f, dtype=jnp.float64)
    g = jnp.exp(noise[0])
    fc = bandwidth_hz * jnp.exp(noise[1])
    n = jnp.exp(noise[2])
    x = jnp.abs(f) / fc
    # (f/fc)^(2n) via exp(2n ln x), safe at f = 0
    lx = jnp.log(jnp.maximum(x, 1e-300))
    return g / (1.0 + jnp.exp(jnp.minimum(2.0 * n * lx, 700.0)))


def motor_noise_psd(rms_Nm, bandwidth_hz, f, noise=None):
    """One-sided motor-torque noise PSD S_T(f) [N² m²/Hz].

    `noise` None: the design's literal reading, RMS²/B flat up to B and zero above. Otherwise the fitted excitation
    shape `noise_shape` (level, corner, order) on the same RMS²/B level.
    """
    f = jnp.asarray(f, dtype=jnp.float64)
    level = rms_Nm**2 / bandwidth_hz
    if noise is None:
        return jnp.where((f >= 0.0) & (f <= bandwidth_hz), level, 0.0)
    return level * noise_shape(f, noise, bandwidth_hz)


def running_median(P: np.ndarray, bins: int = RUNNING_BINS) -> np.ndarray:
    """Running median of `P` (n,) or (n, c) along axis 0 over `bins` bins (edges: nearest-value padding)."""
    from scipy.ndimage import median_filter

    P = np.asarray(P, float)
    size = (bins,) + (1,) * (P.ndim - 1)
    return median_filter(P, size=size, mode="nearest")


def estimate_floor(P: np.ndarray, k_eff: float) -> np.ndarray:
    """Start value of each channel's white floor [unit²/Hz] from a measured PSD on the band (n, c): the lowest
    running median, corrected from median to mean. It is the floor where the unit's response dies out inside the
    band, and an upper bound of it elsewhere (the fit lowers it)."""
    rm = running_median(P)
    return rm.min(axis=0) / welch_median_bias(k_eff)


def informative_fraction(P: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Fraction of bins (per channel) whose running median lies `INFORMATIVE_DB` above the channel's floor."""
    rm = running_median(P)
    return np.mean(rm > np.asarray(floor)[None, :] * 10.0 ** (INFORMATIVE_DB / 10.0), axis=0)


def check_informative(where: str, run: str, channels, quantities, *, P: np.ndarray, floor: np.ndarray, f: np.ndarray):
    """Raise `InputError` for the first channel whose measured PSD `P` (n, c) on the band `f` (n,) stays within
    `INFORMATIVE_DB` of its floor on all but `INFORMATIVE_FRACTION` of the bins: the sensor floor covers the band,
    the channel holds no response of the unit to fit (one sentence naming the file, the run and the channel)."""
    from .errors import InputError

    frac = informative_fraction(P, floor)
    for c, ch in enumerate(channels):
        if frac[c] < INFORMATIVE_FRACTION:
            unit = "(rad/s)²/Hz" if quantities[c] == "angular_velocity" else "rad²/Hz"
            raise InputError(
                f"{where}: run '{run}' channel '{ch}' rises more than {INFORMATIVE_DB:g} dB above its noise floor "
                f"({floor[c]:.3g} {unit}) on {100 * frac[c]:.1f} % of the band {f[0]:.4g}–{f[-1]:.4g} Hz; expected a "
                f"response above the sensor floor on at least {100 * INFORMATIVE_FRACTION:g} % of it (the floor covers "
                "the band: a sensor or wiring fault?)."
            )


def fit_nuisances(S_bb, S_lines, f, P, beta, bandwidth_hz, *, noise0=None, log_floor0=None):
    """Nuisance-only fit with the unit fixed: (noise (3,), log_floor per run) minimising the log residuals
    ln P̂ − ln(S_bb·shape + S_lines + N) − β over all runs (SciPy least squares on NumPy arrays: no compile).

    **Arguments:** per run lists of `S_bb` (n, c) broadband model PSD at the design's flat level RMS²/B (no edge),
    `S_lines` (n, c), `f` (n,), `P` (n, c) measured, `beta` (bias of the log of the estimate); `bandwidth_hz` B.

    **Returns:** `(noise, [log_floor (c,)…])`.
    """
    from scipy.optimize import least_squares

    R = len(P)
    nc = [p.shape[1] for p in P]
    noise0 = NOISE_START if noise0 is None else np.asarray(noise0, float)
    if log_floor0 is None:
        log_floor0 = [np.log(estimate_floor(p, 8.0)) for p in P]
    x0 = np.concatenate([noise0] + [np.asarray(v, float) for v in log_floor0])
    lP = [np.log(p) for p in P]

    def unpack(x):
        out, k = [], 3
        for c in nc:
            out.append(x[k : k + c])
            k += c
        return x[:3], out

    def shape_np(ff, nz):
        g, fc, n = math.exp(nz[0]), bandwidth_hz * math.exp(nz[1]), math.exp(nz[2])
        lx = np.log(np.maximum(np.abs(ff) / fc, 1e-300))
        return g / (1.0 + np.exp(np.minimum(2.0 * n * lx, 700.0)))

    def res(x):
        nz, lf = unpack(x)
        out = []
        for r in range(R):
            S = S_bb[r] * shape_np(f[r], nz)[:, None] + S_lines[r] + np.exp(lf[r])[None, :]
            out.append((lP[r] - np.log(S) - beta[r]).ravel())
        return np.concatenate(out)

    lo = np.concatenate([NOISE_LOWER, np.full(sum(nc), -200.0)])
    hi = np.concatenate([NOISE_UPPER, np.full(sum(nc), 200.0)])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    sol = least_squares(res, x0, bounds=(lo, hi), method="trf", x_scale=1.0, max_nfev=200)
    nz, lf = unpack(sol.x)
    return np.asarray(nz), [np.asarray(v) for v in lf]


__all__ = [
    "INFORMATIVE_DB",
    "check_informative",
    "NOISE_PARAMS",
    "NOISE_LOWER",
    "NOISE_START",
    "NOISE_UPPER",
    "estimate_floor",
    "fit_nuisances",
    "informative_fraction",
    "motor_noise_psd",
    "noise_shape",
    "running_median",
]
