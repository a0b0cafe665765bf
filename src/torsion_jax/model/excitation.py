"""Known excitations of the drive unit (design section `[excitation]`, docs/physics.md §1) and motor torque ripple.

- Motor torque: T_m(t, φ₁) = T_in + n(t) + ρ₁ T_in sin(φ₁) + T_ripple(φ₁), with n(t) the broadband motor torque noise,
  ρ₁ = `rotor_order1_torque_rel` and T_ripple of `[torque_ripple]` (`elements.ripple_torque`).
- Static transmission error per mesh (mesh1, mesh2): e(φ_p) = Σ_h a_h sin(h z_p φ_p + ψ_h) with the fixed phases
  ψ_h = 0 (h = 1…H), a_h = `transmission_error_<mesh>_m[h−1]`, z_p the pinion's teeth, φ_p its angle.
- Chain polygon: e_c(φ₇) = a_c sin(z₇ φ₇), z₇ the chainring's teeth, a_c = `chain_polygon_m`.

The deflection of a line-of-action element is δ = r_p φ_p − r_g φ_g − e(φ_p).

**Broadband noise.** The noise is a cubic B-spline n(t) = Σ_k c_k β₃(t/Δ − k) on a grid Δ = 1/(4 B) (B the bandwidth)
whose coefficients c_k are Gaussian, synthesised in the frequency domain with zero power above B and with the
B-spline's own low-pass |β̂₃(f)|² = sinc⁸(fΔ) divided out below B. The one-sided PSD of n(t) is therefore exactly
flat, S_n(f) = RMS²/B for f < B (what the frequency-domain model assumes), and n(t) is C² (an adaptive solver sees
smooth forcing). Spectral images above 1/Δ − B = 3B are attenuated by more than 35 dB.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import elements

NOISE_GRID_PER_BANDWIDTH = 4.0  # grid rate 1/Δ = 4 B


def transmission_error(model, mesh: str, pinion_angle):
    """Static transmission error e(φ_p) [m] of `mesh` ∈ {mesh1, mesh2, chain} at the pinion angle φ_p [rad]."""
    ex = model.excitation
    pinion_angle = jnp.asarray(pinion_angle, dtype=jnp.float64)
    z = getattr(model.teeth, elements.PINION[mesh])
    if mesh == "chain":
        return ex.chain_polygon_m * jnp.sin(z * pinion_angle)
    a = getattr(ex, f"transmission_error_{mesh}_m")
    theta = z * pinion_angle
    s1, c1 = jnp.sin(theta), jnp.cos(theta)
    sh, ch = s1, c1
    out = jnp.zeros_like(theta)
    for h in range(a.shape[0]):  # sin(hθ) by the angle-addition recurrence
        out = out + a[h] * sh
        sh, ch = sh * c1 + ch * s1, ch * c1 - sh * s1
    return out


def transmission_error_rate(model, mesh: str, pinion_angle, pinion_speed):
    """ė = (de/dφ_p) ω_p [m/s]."""
    pinion_angle = jnp.asarray(pinion_angle, dtype=jnp.float64)
    de = jax.jvp(lambda x: transmission_error(model, mesh, x), (pinion_angle,), (jnp.ones_like(pinion_angle),))[1]
    return de * pinion_speed


def transmission_error_and_rate(model, mesh: str, pinion_angle, pinion_speed):
    """(e, ė) together [m, m/s], one forward-mode pass."""
    pinion_angle = jnp.asarray(pinion_angle, dtype=jnp.float64)
    e, de = jax.jvp(lambda x: transmission_error(model, mesh, x), (pinion_angle,), (jnp.ones_like(pinion_angle),))
    return e, de * pinion_speed


def noise_grid_step(model) -> float:
    """Grid step Δ = 1/(4 B) of the noise spline [s] (a static float, from the design value)."""
    return 1.0 / (NOISE_GRID_PER_BANDWIDTH * float(model.excitation.noise_bandwidth_hz))


def noise_coefficients(rms, bandwidth_hz, duration_s: float, dt: float, key) -> jnp.ndarray:
    """B-spline coefficients c_k of band-limited motor torque noise [N m], k = −1 … n+2 (grid step `dt`).

    **Arguments:**
    - `rms`: RMS of the noise [N m]; `bandwidth_hz`: B [Hz] (flat one-sided PSD RMS²/B below B, nothing above).
    - `duration_s`: the time span to cover [s]; `dt`: grid step [s] (static); `key`: a `jax.random` key.

    **Returns:** (n_grid,) coefficients; the noise is n(t) = Σ c_k β₃(t/dt − k + 1), see `noise_at`.
    """
    n = int(math.ceil(duration_s / dt)) + 4
    nfft = 1 << max(4, int(math.ceil(math.log2(n))))
    f = np.fft.rfftfreq(nfft, dt)
    sinc8 = jnp.asarray(np.sinc(f * dt) ** 8)
    f_j = jnp.asarray(f)
    # two-sided per-sample PSD of the coefficients: S_seq = S(f) / (dt sinc⁸(f dt)), S(f) = RMS²/(2B) two-sided
    in_band = (f_j > 0) & (f_j < bandwidth_hz)
    s_seq = jnp.where(in_band, rms**2 / (2.0 * bandwidth_hz * dt * sinc8), 0.0)
    k1, k2 = jax.random.split(key)
    re = jax.random.normal(k1, f.shape, dtype=jnp.float64)
    im = jax.random.normal(k2, f.shape, dtype=jnp.float64)
    spec = jnp.sqrt(nfft * s_seq / 2.0) * (re + 1j * im)  # E|X_k|² = nfft S_seq; irfft divides by nfft
    return jnp.fft.irfft(spec, nfft)[:n]


def bspline3_weights(u):
    """Cubic B-spline weights of the 4 coefficients k−1, k, k+1, k+2 at the fraction u ∈ [0, 1)."""
    u2 = u * u
    u3 = u2 * u
    w0 = (1.0 - u) ** 3 / 6.0
    w1 = (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0
    w2 = (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0
    w3 = u3 / 6.0
    return w0, w1, w2, w3


def noise_at(coeffs, dt, t):
    """The noise n(t) [N m] from the spline coefficients (t ≥ 0; clamped at the ends of the grid)."""
    s = t / dt
    k = jnp.floor(s)
    u = s - k
    i = jnp.clip(k.astype(jnp.int32), 0, coeffs.shape[0] - 4)
    c = jax.lax.dynamic_slice(coeffs, (i,), (4,))
    w0, w1, w2, w3 = bspline3_weights(u)
    return w0 * c[0] + w1 * c[1] + w2 * c[2] + w3 * c[3]


def motor_torque(model, t, rotor_angle, ctx):
    """T_m(t, φ₁) = T_in + n(t) + ρ₁ T_in sin φ₁ + T_ripple(φ₁) [N m] (`ctx`: `simulate.TransientContext`)."""
    tin = ctx.motor_torque
    out = tin * (1.0 + model.excitation.rotor_order1_torque_rel * jnp.sin(rotor_angle))
    if ctx.noise is not None:
        out = out + noise_at(ctx.noise, ctx.noise_dt, t)
    if model.torque_ripple is not None:
        out = out + elements.ripple_torque(model, rotor_angle)
    return out


def ripple_torque(model, rotor_angle):
    """Motor torque ripple at the rotor angle [N m] (see `elements.ripple_torque`)."""
    return elements.ripple_torque(model, rotor_angle)
