"""Resonance margins of modes to the excitation order lines over a rotor-speed range, and the capped margin score.

An order k (relative to the rotor speed, `model/orders.py`) sweeps the frequency interval [k n_lo, k n_hi] as the
rotor speed n [rev/s] runs over [n_lo, n_hi]. Mode i at f_i *crosses* the order when f_i lies inside that interval
(f_i/k is a rotor speed of the range: a Campbell crossing). Otherwise its margin to the order is the distance to the
interval in % of the mode's frequency:

    margin_ik = 100 · max(k n_lo − f_i, f_i − k n_hi, 0) / f_i        [%]

`margin_i = min_k margin_ik`, `min_margin = min_i margin_i` (0 when any mode crosses any order).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# A mode this far from every order line [%] counts as safe in `margin_score`, so the score rewards margin only where
# it is lacking (docs/sweeps.md, sensitivity report).
MARGIN_CAP_PCT = 10.0


def resonance_margins(freq_hz, orders, rotor_hz_lo, rotor_hz_hi):
    """Margins of modes to order lines over a rotor-speed range (module docstring).

    **Arguments:**
    - `freq_hz`: eigenfrequencies [Hz], shape (..., m).
    - `orders`: excitation orders relative to the rotor speed [-], shape (K,).
    - `rotor_hz_lo`, `rotor_hz_hi`: rotor speed range [rev/s].

    **Returns:** `(margin_pct (..., m, K), mode_margin_pct (..., m), nearest (..., m) int, min_margin_pct (...),
    n_crossings (...))`.
    """
    orders = jnp.asarray(orders, dtype=jnp.float64)
    f = freq_hz[..., :, None]
    shape = (1,) * (f.ndim - 1) + (orders.shape[0],)
    lo = jnp.reshape(orders * rotor_hz_lo, shape)
    hi = jnp.reshape(orders * rotor_hz_hi, shape)
    dist = jnp.maximum(jnp.maximum(lo - f, f - hi), 0.0)
    pct = 100.0 * dist / f
    mode_margin = jnp.min(pct, axis=-1)
    nearest = jnp.argmin(pct, axis=-1)
    n_cross = jnp.sum(dist == 0.0, axis=(-1, -2))
    return pct, mode_margin, nearest, jnp.min(mode_margin, axis=-1), n_cross


def order_lines_hz(orders, rotor_hz_lo: float, rotor_hz_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The frequency interval [k n_lo, k n_hi] [Hz] of each order k over the rotor speed range [rev/s]: two (K,)
    arrays, for `margins_soa`."""
    orders = np.asarray(orders, dtype=np.float64)
    return orders * rotor_hz_lo, orders * rotor_hz_hi


def margins_soa(freq, line_lo_hz, line_hi_hz):
    """`resonance_margins` on freq (m, B), design axis last, without the (m, K) array: a running minimum over the
    K order lines (unrolled; every operation is elementwise over the designs, so it vectorises).

    **Arguments:** `freq` (m, B) [Hz]; `line_lo_hz`, `line_hi_hz` (K,): each order line's interval
    (`order_lines_hz`).

    **Returns:** `mode_margin` (m, B) [%], `nearest` (m, B) int32, `min_margin` (B,), `n_cross` (B,),
    `critical` (B,) int32 (the mode of `min_margin`).
    """
    best = None
    nearest = None
    n_cross = None
    for k in range(line_lo_hz.shape[0]):
        d = jnp.maximum(jnp.maximum(line_lo_hz[k] - freq, freq - line_hi_hz[k]), 0.0)
        c = (d == 0.0).astype(jnp.int32)
        if best is None:
            best, nearest, n_cross = d, jnp.zeros(freq.shape, jnp.int32), c
        else:
            better = d < best
            best = jnp.where(better, d, best)
            nearest = jnp.where(better, jnp.int32(k), nearest)
            n_cross = n_cross + c
    mode_margin = 100.0 * best / freq
    critical = jnp.argmin(mode_margin, axis=0).astype(jnp.int32)
    return mode_margin, nearest, jnp.min(mode_margin, axis=0), jnp.sum(n_cross, axis=0), critical


def crossing_speeds_rpm(freq_hz: float, order: float, rpm_lo: float, rpm_hi: float) -> float | None:
    """Rotor speed [rpm] at which mode `freq_hz` crosses `order`, or None outside [rpm_lo, rpm_hi]."""
    # the same comparison as `resonance_margins` (k n_lo <= f <= k n_hi with n = rpm/60), so both always agree
    inside = order * (rpm_lo / 60.0) <= freq_hz <= order * (rpm_hi / 60.0)
    return 60.0 * freq_hz / order if inside else None


def margin_score(mode_margin_pct, cap_pct: float = MARGIN_CAP_PCT):
    """J = Σ_i min(margin_i, cap) [%]: the margin summed over the modes, each capped at `cap_pct` (a mode that far
    from every order line is taken as safe, so J rewards margin only where it is lacking)."""
    return jnp.sum(jnp.minimum(mode_margin_pct, cap_pct), axis=-1)
