"""The response PSD of a run: the broadband response to the motor-torque noise and the order lines (`tones`) through
the run operator (`operator`), shaped as a Hann-window Welch estimate sees them (`kernels`, `lines`): on a static
`PsdPlan` (the fit's entry, `psd_from_plan`) or on a uniform bin grid as arrays (the diagnosis's, `welch_psd_model`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import measurement_chain as _mc
from .kernels import hann_kernel, hann_kernel_np
from .lines import LINE_LAGS, angle_structure, line_lags, windowed_line_psd, windowed_line_psd_uniform
from .operator import Extension, linearisation_operator
from .tones import linearisation_tone_table, msv_coupled_forces

TWO_PI = 2.0 * math.pi
QUANTITIES = ("angular_velocity", "angle")


def _quantity_factor(quantities: tuple[str, ...], omega):
    """(n, n_ch) complex factor: iω for angular velocity, 1 for angle."""
    cols = []
    for q in quantities:
        if q == "angular_velocity":
            cols.append(1j * omega)
        elif q == "angle":
            cols.append(jnp.ones_like(omega) + 0j)
        else:
            raise ValueError(f"quantity {q!r} is not supported; expected one of {QUANTITIES}")
    return jnp.stack(cols, axis=-1)


def _noise_psd(excitation, f, noise=None):
    """One-sided motor-torque noise PSD S_T(f) [N² m²/Hz] of the design's `excitation`: RMS²/bandwidth below the
    bandwidth and 0 above, or with `noise` = (ln g, ln(f_c/B), ln n) the fitted excitation shape of the measurement
    chain (`measurement_chain.motor_noise_psd`)."""
    return _mc.motor_noise_psd(excitation.motor_torque_noise_Nm, excitation.noise_bandwidth_hz, f, noise)


class _Response(eqx.Module):
    """The parts of a run's expected spectrum before the line shapes: the model's `Linearisation`, the operator, the
    broadband PSD at the nodes (n_n, n_ch), and the lines (frequencies f₀ [Hz], orders, mean squares (L, n_ch)) or
    None."""

    lin: Any
    op: Any
    broadband: Any
    f0: Any
    orders: Any
    power: Any


def _response(model, T, w1, nodes, dofs, quantities, *, noise, extension, include_tones, matrices) -> _Response:
    lin = model.linearisation(T, w1)
    op = linearisation_operator(lin, extension, matrices=matrices)
    idx = jnp.asarray([d if isinstance(d, int) else lin.dof_index(d) for d in dofs])
    b = lin.unit_vector("rotor")
    wn = TWO_PI * nodes
    X = jax.vmap(lambda w: op.solve(w, b))(wn)[:, idx] * _quantity_factor(quantities, wn)
    S = jnp.abs(X) ** 2 * _noise_psd(lin.excitation, nodes, noise)[:, None]
    if not include_tones:
        return _Response(lin, op, S, None, None, None)
    f0, order, power = _tones(lin, op, w1, idx, quantities, extension)
    return _Response(lin, op, S, f0, order, power)


def _tones(lin, op, w1, idx, quantities, extension):
    """The order lines of a run at rotor speed `w1` [rad/s]: frequencies f₀ (L,) [Hz], orders (L,) and mean squares
    (L, n_ch) of the channels `idx` (DOF indices) through the operator `op` of the linearisation `lin`."""
    tab = linearisation_tone_table(lin, extension)
    A = tab.A if extension is None else msv_coupled_forces(extension, tab, op, w1)
    order = jnp.asarray(tab.orders)
    wk = order * w1
    Y = jax.vmap(lambda w, a, bb, e: op.solve(w, a + 1j * w * bb + op.te_force_update(w, e)))(
        wk, A, tab.B, tab.te)[:, idx] * _quantity_factor(quantities, wk)
    return wk / TWO_PI, order, 0.5 * jnp.abs(Y) ** 2


def sweep_offsets(span_s, n_avg: int):
    """The times (n_avg,) [s], about the middle of a run-up segment, of the centres of its `n_avg` Welch segments
    (50 % overlap), which cover the span `span_s` = K·hop [s]: each centre the middle of its hop."""
    return (-0.5 + (jnp.arange(n_avg) + 0.5) / n_avg) * span_s


def _swept_lines(model, T, w1, dofs, quantities, extension, matrices, rotor_accel, span_s, n_avg: int):
    """The order lines of a run-up segment: the rotor speed ω₁ + α t moves across the segment (α = `rotor_accel`
    [rad/s²]), so each line is placed at the centre of each of its `n_avg` Welch segments (`sweep_offsets`: the
    order's frequency o·ω there) with 1/`n_avg` of the power, its frequency moving at o·α/2π [Hz/s] within the Hann
    segment (`lines.chirp_autocorrelation`), the response solved at each centre's speed through the operator of the
    segment's mean speed (the tangent is the static load's, the bench load damping b = T G²/ω₁ the mean speed's). A
    resonance crossed within the segment is so sized: against the Welch estimate of a chirped tone crossing a
    resonance (tests/test_runup_lines.py) within 1 dB bin by bin (solved at 5 speeds, the power held over each fifth:
    1.4 dB off at order 48; interpolated linear in log power between them: 5.5 % of the line's power lost).

    **Returns:** (f₀ (n_avg·L,), orders (L,), power (n_avg·L, n_ch), chirp [Hz/s] (L,)): the L lines at each of
    the n_avg speeds, speed-major (`lines.windowed_line_psd_uniform`'s `repeat`)."""
    lin = model.linearisation(T, w1)
    op = linearisation_operator(lin, extension, matrices=matrices)
    idx = jnp.asarray([d if isinstance(d, int) else lin.dof_index(d) for d in dofs])
    ws = w1 + rotor_accel * sweep_offsets(span_s, n_avg)
    f0, order, power = jax.vmap(lambda w: _tones(lin, op, w, idx, quantities, extension))(ws)  # (n, L), …
    order = order[0]  # the same orders at every speed
    return f0.reshape(-1), order, power.reshape(-1, power.shape[-1]) / n_avg, order * rotor_accel / TWO_PI


def _line_structure(lin, op, segment_s, record_s, noise, m: int = LINE_LAGS, cosines=None):
    """D_θ (m+1,) of the run's rotor angle at the lags j·T/m (`angle_structure` of the operator's rotor receptance);
    `cosines`: `wander_cosines(noise_bandwidth_hz, segment_s, m)` of the design, or None to compute them."""
    r = lin.dof_index("rotor")
    b = lin.unit_vector("rotor")
    ex = lin.excitation
    return angle_structure(lambda w: op.solve(w, b)[r], lambda f: _noise_psd(ex, f, noise),
                           ex.noise_bandwidth_hz, line_lags(segment_s, m), record_s, cosines)


def _fine_nodes(f0, df, fine_bins: int, oversample: int, half_width_bins: int):
    """Nodes (n_n,) of the kernel quadrature of the lowest `fine_bins` bins of a uniform grid f_k = f₀ + k·df: spacing
    df/`oversample` from f₀ − `half_width_bins`·df; some may be ≤ 0 (`_fine_smooth` weights them 0)."""
    j = jnp.arange((fine_bins - 1 + 2 * half_width_bins) * oversample + 1)
    return f0 + (j / oversample - half_width_bins) * df


def _fine_smooth(S_nodes, nodes, fine_bins: int, oversample: int, half_width_bins: int):
    """(fine_bins, n_ch): bin b is Σ_u K(u) S(f_b − u·df) / Σ_u K(u) over u = −hw … hw in steps 1/`oversample`
    (the Hann kernel, nodes ≤ 0 dropped): what `make_plan` does for its fine bins, on `_fine_nodes`."""
    u = np.arange(-half_width_bins * oversample, half_width_bins * oversample + 1) / oversample
    idx = jnp.asarray(np.arange(fine_bins)[:, None] * oversample + np.arange(u.size)[None, :])  # (fine_bins, J)
    w = jnp.asarray(hann_kernel_np(u))[None, :] * (nodes[idx] > 0.0)
    w = w / jnp.sum(w, axis=1, keepdims=True)
    return jnp.einsum("bj,bjc->bc", w, S_nodes[idx])


def welch_psd_model(model, motor_torque_Nm, rotor_speed_rad_s, freqs, *, dofs, quantities, segment_s, record_s,
                    noise=None, floor=None, extension: Extension | None = None, include_tones: bool = True,
                    matrices=None, wander_cos=None, fine_bins: int = 0, oversample: int = 1,
                    half_width_bins: int = 8, rotor_accel=None, span_s=None, n_avg: int = 0,
                    welch_grid: bool = True):
    """Expected Welch PSD (n_b, n_ch) of a run on the uniform bin grid `freqs` (f_k = f₀ + k/T, may be traced):
    broadband response at the bin frequencies plus the wandering order lines of a Hann segment T = `segment_s` [s]
    over a record `record_s` [s] long, plus the sensor floors `floor` (n_ch,) [unit²/Hz]. The same model as
    `psd_from_plan` (whose plan fixes the bins statically); `dofs` names or indices, `quantities` one per DOF.
    `wander_cos`: the run's `wander_cosines(model.excitation.noise_bandwidth_hz, segment_s)`, computed once where the
    model PSD of one run is evaluated many times (the same values; None computes them here).
    `fine_bins`, `oversample`, `half_width_bins` (static): the lowest `fine_bins` bins integrate the broadband
    response against the Hann kernel over ±`half_width_bins` bins on nodes df/`oversample` apart, as `make_plan`'s
    `fine_below_hz` bins do (resonances narrower than a few bins: at a bin's centre S misses what the kernel's main
    lobe gathers from a mode one or two bins away); 0: S at the bin frequencies.
    `rotor_accel` [rad/s²], `span_s` [s], `n_avg` (static; 0: a steady run): a run-up segment's lines, evaluated at
    the speed of each of its `n_avg` Welch segments across the span they cover (`_swept_lines`); the broadband
    response is the steady model's at the segment's mean speed `rotor_speed_rad_s`. `welch_grid` (static): f₀ is a
    multiple of 1/T, as every Welch grid's bins (the lines' negative-frequency images folded from their own windows,
    `windowed_line_psd_uniform`); False for any other uniform grid."""
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    n_b = freqs.shape[0]
    if welch_grid and include_tones and not any(isinstance(x, jax.core.Tracer) for x in (freqs, segment_s)):
        k_first = float(freqs[0]) * segment_s
        if abs(k_first - round(k_first)) > 1e-6 * max(1.0, abs(k_first)):
            raise ValueError(f"freqs[0] = {float(freqs[0])} Hz is not a multiple of 1/segment_s = "
                             f"{1.0 / segment_s} Hz; expected a Welch grid's bins, or welch_grid=False")
    fine_bins = min(int(fine_bins), n_b)
    nodes = freqs
    if fine_bins > 0:
        fine = _fine_nodes(freqs[0], 1.0 / segment_s, fine_bins, oversample, half_width_bins)
        # nodes ≤ 0 evaluated at a tiny positive frequency, weighted 0
        nodes = jnp.concatenate([freqs, jnp.where(fine > 0.0, fine, 1e-3 / (segment_s * oversample))])
    res = _response(model, T, w1, nodes, dofs, tuple(quantities), noise=noise, extension=extension,
                    include_tones=include_tones, matrices=matrices)
    S = res.broadband[:n_b]
    if fine_bins > 0:
        sm = _fine_smooth(res.broadband[n_b:], fine, fine_bins, oversample, half_width_bins)
        S = jnp.concatenate([sm, S[fine_bins:]], axis=0)
    if include_tones:
        Dth = _line_structure(res.lin, res.op, segment_s, record_s, noise, cosines=wander_cos)
        f0, orders, power, chirp = res.f0, res.orders, res.power, None
        if n_avg:
            f0, orders, power, chirp = _swept_lines(model, T, w1, dofs, tuple(quantities), extension, matrices,
                                                    rotor_accel, span_s, n_avg)
        S = S + windowed_line_psd_uniform(freqs[0], freqs.shape[0], f0, orders, Dth=Dth, T=segment_s,
                                           power=power, chirp_hz_s=chirp, repeat=max(n_avg, 1), welch_grid=welch_grid)
    if floor is not None:
        S = S + jnp.asarray(floor)[None, :]
    return S


def mesh_force_statistics(model, motor_torque_Nm, rotor_speed_rad_s, sample_rate_hz, *, noise=None,
                          extension: Extension | None = None, n_grid: int = 400):
    """(2,) static mesh forces F₀ and (2,) standard deviations σ_F of the dynamic mesh forces c·δ̃ of mesh1, mesh2
    [N] of a run under the linear(ised) model: the broadband part ∫ |c gᵀH e_rotor|² S_T df over the noise band
    (trapezoid on `n_grid` points, up to min(2B, f_s/2)) plus the tonal lines' mean squares. The teeth lose contact
    where the dynamic force exceeds the static one; for a Gaussian force that happens a fraction Φ(−F₀/σ_F)."""
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    lin = model.linearisation(T, w1)
    op = linearisation_operator(lin, extension)
    B = lin.excitation.noise_bandwidth_hz
    fgrid = jnp.linspace(1.0, jnp.minimum(2.0 * B, 0.5 * sample_rate_hz), n_grid)
    g = op.g[1:]  # (2, N)
    b = lin.unit_vector("rotor")
    Hd = jax.vmap(lambda f: g @ op.solve(TWO_PI * f, b))(fgrid)
    y = jnp.abs(Hd) ** 2 * _noise_psd(lin.excitation, fgrid, noise)[:, None]  # (n, 2)
    var_bb = jnp.sum(0.5 * (y[1:] + y[:-1]) * jnp.diff(fgrid)[:, None], axis=0)
    tab = linearisation_tone_table(lin, extension)
    wk = jnp.asarray(tab.orders) * w1
    dx = jax.vmap(lambda w, a, bb, e: g @ op.solve(w, a + 1j * w * bb) - e)(wk, tab.A, tab.B, tab.te)
    var_t = 0.5 * jnp.sum(jnp.abs(dx) ** 2, axis=0)
    return jnp.stack([lin.static_load("mesh1"), lin.static_load("mesh2")]), op.c[1:] * jnp.sqrt(var_bb + var_t)


@dataclass(frozen=True)
class PsdPlan:
    """Static evaluation plan of a Welch-consistent model PSD on a grid of bins (built once, outside jit).

    **Fields:**
    - `freqs_hz` (n_b,): bin frequencies; `df_hz`: Welch bin width fs/nperseg (None: no window smoothing).
    - `nodes_hz` (n_n,): frequencies where H is evaluated (all > 0).
    - `index` (n_b, J), `weight` (n_b, J): bin b is Σ_j weight[b, j] S(nodes[index[b, j]]) (weights sum to 1).
    - `line_shape`: `"hann"` (Welch leakage of a tone) or `"bin"` (power/df in the nearest bin).
    - `phase_noise`, `record_s`: with a record length [s] (and `line_shape="hann"`), the order lines are spread as the
      rotor-speed fluctuation of the linearised model spreads them (`windowed_line_psd_uniform`); None: fixed-frequency
      lines.
    - `rotor_accel` [rad/s²], `span_s` [s], `n_avg`: a run-up segment's swept lines (`welch_psd_model`); 0: steady.
    """

    freqs_hz: np.ndarray
    df_hz: float | None
    nodes_hz: np.ndarray
    index: np.ndarray
    weight: np.ndarray
    line_shape: str = "hann"
    phase_noise: bool = True
    record_s: float | None = None
    rotor_accel: float = 0.0
    span_s: float = 0.0
    n_avg: int = 0


def make_plan(
    freqs_hz,
    df_hz: float | None = None,
    *,
    fine_below_hz: float = 0.0,
    oversample: int = 8,
    half_width_bins: int = 8,
    line_shape: str = "hann",
    record_s: float | None = None,
    rotor_accel: float = 0.0,
    span_s: float = 0.0,
    n_avg: int = 0,
) -> PsdPlan:
    """Build a `PsdPlan`: bins below `fine_below_hz` integrate S against the Hann kernel K on a grid of spacing
    df/`oversample` over ±`half_width_bins` bins (for resonances narrower than a few bins); other bins take S at the
    bin frequency (S smooth on the bin scale: the kernel's effect is second order). ±8 bins: the kernel's sidelobes
    fall as u⁻⁶, and a narrow peak 40 dB over a dip 5–8 bins away still leaks into it (the light-load freewheel mode
    at 20 Hz into the drive shaft's dip at 30 Hz: 3.4 % lost at ±4 bins, 0.17 % at ±8, against a brute-force
    convolution).

    **Arguments:**
    - `freqs_hz`: bin frequencies (Welch grid, k·df) [Hz], concrete; `df_hz`: Welch bin width [Hz] or None.
    - `fine_below_hz` [Hz], `oversample` [-], `half_width_bins` [-]: the smoothing quadrature.
    - `line_shape`: `"hann"` or `"bin"`.
    - `record_s`, `rotor_accel`, `span_s`, `n_avg`: see `PsdPlan`.
    """
    f = np.asarray(freqs_hz, dtype=float)
    if f.ndim != 1 or f.size == 0:
        raise ValueError("freqs_hz must be a non-empty 1-D array")
    if line_shape not in ("hann", "bin"):
        raise ValueError(f"line_shape {line_shape!r}; expected 'hann' or 'bin'")
    if df_hz is None or fine_below_hz <= 0.0:
        return PsdPlan(f, df_hz, f.copy(), np.arange(f.size)[:, None], np.ones((f.size, 1)), line_shape,
                       record_s=record_s, rotor_accel=rotor_accel, span_s=span_s, n_avg=n_avg)
    fine = f < fine_below_hz
    n_fine = int(fine.sum())
    u = np.arange(-half_width_bins * oversample, half_width_bins * oversample + 1) / oversample
    J = u.size
    nodes = [f[~fine]]
    index = np.zeros((f.size, J), dtype=np.int64)
    weight = np.zeros((f.size, J))
    coarse_idx = np.flatnonzero(~fine)
    index[coarse_idx, 0] = np.arange(coarse_idx.size)
    weight[coarse_idx, 0] = 1.0
    if n_fine:
        lo = f[fine].min() - half_width_bins * df_hz
        hi = f[fine].max() + half_width_bins * df_hz
        step = df_hz / oversample
        k0 = int(np.floor(lo / step))
        k1 = int(np.ceil(hi / step))
        grid = np.arange(k0, k1 + 1) * step
        base = coarse_idx.size
        nodes.append(np.where(grid > 0.0, grid, step * 1e-3))
        for b in np.flatnonzero(fine):
            kc = int(round(f[b] / step))
            ks = kc + np.round(u * oversample).astype(int)
            w = hann_kernel_np(u) * (grid[ks - k0] > 0.0)
            index[b] = base + ks - k0
            weight[b] = w / w.sum()
    return PsdPlan(f, df_hz, np.concatenate(nodes), index, weight, line_shape, record_s=record_s,
                   rotor_accel=rotor_accel, span_s=span_s, n_avg=n_avg)


def psd_from_plan(
    model,
    motor_torque_Nm,
    rotor_speed_rpm,
    plan: PsdPlan,
    dofs=("rotor", "driveshaft"),
    quantity="angular_velocity",
    include_tones: bool = True,
    *,
    matrices=None,
    noise=None,
    floor=None,
    extension: Extension | None = None,
):
    """Model PSD on the bins of `plan` (see `response_psd`), shape (n_b, n_ch) [(rad/s)²/Hz or rad²/Hz].

    `matrices`: optional tangent `(M, C_t, D_t)` of the run without the bench load (default `linearized(model, T)`;
    the load damping of the operating point is added). `noise`: the measurement chain's excitation shape
    (ln g, ln(f_c/B), ln n) or None (the design's flat noise up to B); `floor`: (n_ch,) white sensor floors added to
    each channel [unit²/Hz] or None (see `measurement_chain`); `extension`: an `Extension` (the diagnosis's causes)
    or None.
    """
    quantities = (quantity,) * len(dofs) if isinstance(quantity, str) else tuple(quantity)
    if len(quantities) != len(dofs):
        raise ValueError("quantity must be one string or one per DOF")
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    rpm = jnp.asarray(rotor_speed_rpm, dtype=jnp.float64)
    w1 = rpm * (TWO_PI / 60.0)
    res = _response(model, T, w1, jnp.asarray(plan.nodes_hz), tuple(dofs), quantities, noise=noise,
                    extension=extension, include_tones=include_tones, matrices=matrices)
    S = jnp.einsum("bj,bjc->bc", jnp.asarray(plan.weight), res.broadband[jnp.asarray(plan.index)])
    if include_tones:
        if plan.n_avg:
            f0, orders, power, chirp = _swept_lines(model, T, w1, tuple(dofs), quantities, extension, matrices,
                                                    plan.rotor_accel, plan.span_s, plan.n_avg)
            S = S + _plan_lines(plan, _Response(res.lin, res.op, res.broadband, f0, orders, power), noise, chirp,
                                plan.n_avg)
        else:
            S = S + _plan_lines(plan, res, noise)
    if floor is not None:
        S = S + jnp.asarray(floor)[None, :]
    return S


def _uniform_positions(f: np.ndarray, df: float) -> np.ndarray | None:
    """Bin numbers k with f = f[0] + k·df when every frequency sits on that grid (Welch bins, any band mask)."""
    k = np.rint((f - f[0]) / df)
    if np.all(np.abs(f[0] + k * df - f) <= 1e-9 * max(df, 1.0)) and np.all(np.diff(k) > 0):
        return k.astype(int)
    return None


def _plan_lines(plan: PsdPlan, res: _Response, noise=None, chirp=None, repeat: int = 1):
    """(n_b, n_ch) PSD of the lines of `res` on the plan's bins: wandering Welch lines (`plan.record_s` given), fixed
    Hann-leakage lines, or power/df in the nearest bin (`line_shape="bin"` or no `df_hz`)."""
    f = jnp.asarray(plan.freqs_hz)
    df = plan.df_hz if plan.df_hz is not None else (
        float(np.median(np.diff(plan.freqs_hz))) if plan.freqs_hz.size > 1 else 1.0)
    f0, power = res.f0, res.power
    if plan.line_shape == "hann" and plan.df_hz is not None:
        if plan.phase_noise and plan.record_s is not None:
            Dth = _line_structure(res.lin, res.op, 1.0 / df, plan.record_s, noise)
            pos = _uniform_positions(plan.freqs_hz, df)
            if pos is None:
                order, ch = res.orders, chirp
                if repeat > 1:
                    order, ch = jnp.tile(order, repeat), jnp.tile(chirp, repeat)
                return windowed_line_psd(f, f0, order, Dth, 1.0 / df, power, ch)
            k_first = plan.freqs_hz[0] / df
            full = windowed_line_psd_uniform(f[0], int(pos[-1]) + 1, f0, res.orders, Dth=Dth, T=1.0 / df, power=power,
                                             chirp_hz_s=chirp, repeat=repeat,
                                             welch_grid=bool(abs(k_first - round(k_first)) <= 1e-9 * max(1.0, k_first)))
            return full[jnp.asarray(pos)]
        u = (f[:, None] - f0[None, :]) / df
        ui = (f[:, None] + f0[None, :]) / df  # the negative-frequency image
        shape = (hann_kernel(u) + hann_kernel(ui)) / df  # (n_b, L)
    else:
        nearest = jnp.argmin(jnp.abs(f[:, None] - f0[None, :]), axis=0)  # (L,)
        inside = (f0 >= f[0] - 0.5 * df) & (f0 <= f[-1] + 0.5 * df)
        shape = (jnp.arange(f.shape[0])[:, None] == nearest[None, :]) * inside[None, :] / df
    return shape @ power


def response_psd(
    model,
    motor_torque_Nm,
    rotor_speed_rpm,
    freqs_hz,
    dofs=("rotor", "driveshaft"),
    quantity="angular_velocity",
    df_hz=None,
    include_tones: bool = True,
    *,
    fine_below_hz: float | None = None,
    oversample: int = 8,
    line_shape: str = "hann",
    record_s: float | None = None,
):
    """One-sided PSD of the linear(ised) model response to the known excitations.

    S_y = |s H|² S_T for the broadband motor-torque noise (H = (C − ω²M + iωD)⁻¹ b, b on the rotor) plus the tonal
    lines of `tonal_forcing`. With `df_hz` (a Welch bin width) the result is what a Hann-window Welch estimate of the
    response gives in expectation: tones as Hann-leakage lines (A²/2)·K((f − f₀)/df)/df, and bins below
    `fine_below_hz` smoothed by the kernel (the `freqresp` docstring). Without `df_hz`: plain S_y at `freqs_hz`,
    tones as power/spacing in the nearest bin.

    **Arguments:**
    - `model`: an `AbstractDriveModel` (`DriveUnit`, `ExtendedDriveUnit`).
    - `motor_torque_Nm` [N m], `rotor_speed_rpm` [rpm]: the operating point (mean values).
    - `freqs_hz`: frequencies [Hz], shape (n_f,), concrete (a NumPy array or list).
    - `dofs`: DOF names of the output channels; `quantity`: `"angular_velocity"` or `"angle"`, or one per DOF.
    - `df_hz`: Welch bin width fs/nperseg [Hz] or None; `include_tones`: add the order lines.
    - `fine_below_hz`: bins below this are kernel-smoothed (default: 0 — no broadband smoothing).
    - `oversample`, `line_shape`, `record_s`: see `make_plan` (`record_s`, the record length [s], turns on the
      speed-fluctuation broadening of the lines).

    **Returns:** array (n_f, n_ch) [(rad/s)²/Hz or rad²/Hz]. Pure JAX in the model (jit, grad, vmap over models).
    """
    plan = make_plan(
        freqs_hz, df_hz, fine_below_hz=fine_below_hz or 0.0, oversample=oversample, line_shape=line_shape,
        record_s=record_s,
    )
    return psd_from_plan(model, motor_torque_Nm, rotor_speed_rpm, plan, dofs=tuple(dofs), quantity=quantity,
                         include_tones=include_tones)
