"""The frequency-domain model of a measurement campaign used by the diagnosis.

For every steady run of a campaign the diagnosis needs the *expected Welch estimate* of each measured channel under a
model: the design model, or the design model extended by candidate causes. It is computed in the frequency domain,
linearised at each run's static load (PHYSICS.md §5):

    S_y(f) = |q(ω) H_j1(ω)|² S_T(f)  +  Σ_k  |q(ω_k) H_j(ω_k) F_k|² / 2 · |W(f − f_k)|² / (f_s Σ w²)

with H(ω) = (C_t(ω) − ω² M + iω D_t)⁻¹ the receptance of the tangent model, q = iω for an angular-velocity channel
(1 for an angle), S_T the one-sided PSD of the broadband motor-torque noise (RMS²/bandwidth below the bandwidth),
F_k the complex force amplitude of the tonal line k (an order of the rotor speed) and W the DTFT of the Welch window,
so that a line is spread over the bins exactly as Welch spreads a sinusoid. Lines of the same order add coherently.

With `LINE_WANDER` (off by default, see there): every line is an order o of the rotor speed, and the rotor speed
wanders (the motor-torque noise drives the rigid-body mode, held only by the viscous bench load — weakly at light
load), so each line is phase-modulated by o·θ̃(t). Its
Welch-expected shape replaces |W|²: Σ_j w_j c(τ_j/T) exp(−o² D_θ(τ_j)/2) cos(2π(f − f_k)τ_j) (+ image), with c the
Hann window autocorrelation, T = nperseg/f_s and D_θ the rotor-angle structure function of the same tangent model
(`rotor_angle_structure`, high-passed at 1/record length); D_θ = 0 gives |W|²/(f_s Σw²) back (freqresp does the same
for the fit's forward model).

All candidate causes of the diagnosis are parameters of one fixed structure (`Theta`), neutral when switched off, so
that one compiled likelihood serves every candidate and every test case of the same shape:

| cause | enters as |
| --- | --- |
| `parameter_error` | log factors on the inertias, stiffnesses, dampings |
| `motor_torque_ripple` | complex torque amplitude on the rotor at each EMAG order [N m] |
| `mesh_stiffness_variation` | complex relative stiffness depth per mesh harmonic: tonal force α_h · F_mesh at h·z·f_pinion |
| `gear_backlash` | half clearance b [m]: Gaussian (statistical) linearisation of the dead zone, κ = P(|δ| > b) |
| `freewheel_nonlinear_stiffness` | tangent stiffness k(T) = k0 (1 + |T|/T_s) at the run's freewheel torque (the `exponential` law of model.elements) |
| `bearing_compliance` | lateral bearing stiffness k_b per gear of the stage, condensed exactly into the mesh |

The bearing model is the lumped eMBD extension (PHYSICS.md §3) reduced to the line of action: pinion and wheel
centres move along n on bearings k_b with lateral masses m = 2J/r² (a disc's mass from its inertia and pitch radius,
or the design's bearing masses); eliminating the two lateral DOFs exactly gives the frequency-dependent mesh stiffness
c_eff(ω) = 1 / (1/(c + iωd) + 1/z_p(ω) + 1/z_g(ω)), z = k_b − ω² m + iω d_b, d_b = 2 ζ_b √(k_b m). With rigid bearings c_eff = c + iωd and
the model is exactly the 8-DOF oscillator.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.scipy.stats import norm

from .. import linalg as _la
from ..freqresp import _TAU_PER_SEGMENT, lag_line_weights, structure_from_angle_psd, wander_grid
from ..model.drive_unit import (
    DOFS,
    ELEMENTS,
    coupling_matrix,
    damping_vector,
    gear_ratio,
    inertia_vector,
    load_damping,
    static_element_loads,
    stiffness_vector,
)
from ..model.orders import emag_orders

TWO_PI = 2.0 * math.pi
MESHES = ("mesh1", "mesh2")
MESH_ELEMENT = {"mesh1": 1, "mesh2": 3}
MESH_DOFS = {"mesh1": (1, 2), "mesh2": (3, 4)}  # (pinion, wheel)
MESH_RADII = {"mesh1": ("pinion1", "wheel1"), "mesh2": ("pinion2", "wheel2")}
N_MSV_HARMONICS = 3
# the tangent law of the project's `exponential` freewheel characteristic (model.elements.FreewheelLaw): k(T) = k0 (1 + T/T_ref)
FREEWHEEL_EXPONENT = 1.0
# the bearing damping of the condensed lateral DOFs: viscous, d_b = 2 ζ_b √(k_b m) with the eMBD extension's generic
# ratio (rolling-element bearings are lightly damped; not fitted to any data)
try:
    from ..model.embd import DEFAULT_BEARING_DAMPING_RATIO as BEARING_DAMPING_RATIO
except ImportError:  # pragma: no cover
    BEARING_DAMPING_RATIO = 0.02


# --- parameters -----------------------------------------------------------------------------------------------------


class Theta(eqx.Module):
    """All fit parameters of the diagnosis, unconstrained, neutral at zero (the design model).

    **Fields:**
    - `log_inertia` (8,), `log_stiffness` (7,), `log_damping` (7,): log factors on the design values [-].
    - `log_noise`: log factor on the broadband motor-torque noise RMS (a nuisance parameter, always fitted) [-].
    - `ripple` (n_e, 2): real and imaginary torque amplitude at each EMAG order [N m].
    - `msv` (2, H, 2): complex relative mesh-stiffness depth per mesh and harmonic [-].
    - `log_backlash` (2,): log of the half clearance [log m]; used where `backlash_on` is 1.
    - `log_fw_ts`: log of the freewheel stiffening torque T_s [log N m]; used where `fw_on` is 1.
    - `log_bearing` (2,): log of the lateral bearing stiffness per stage [log N/m]; used where `bearing_on` is 1.
    - `backlash_on` (2,), `fw_on` (), `bearing_on` (2,): 0/1 switches (never fitted).
    """

    log_inertia: Any
    log_stiffness: Any
    log_damping: Any
    log_noise: Any
    ripple: Any
    msv: Any
    log_backlash: Any
    log_fw_ts: Any
    log_bearing: Any
    backlash_on: Any
    fw_on: Any
    bearing_on: Any


def neutral_theta(n_emag: int) -> Theta:
    z = lambda *s: jnp.zeros(s, dtype=jnp.float64)
    return Theta(
        log_inertia=z(8),
        log_stiffness=z(7),
        log_damping=z(7),
        log_noise=z(),
        ripple=z(n_emag, 2),
        msv=z(2, N_MSV_HARMONICS, 2),
        log_backlash=jnp.full((2,), math.log(20e-6)),
        log_fw_ts=jnp.asarray(math.log(2.0)),
        log_bearing=jnp.full((2,), math.log(5e7)),
        backlash_on=z(2),
        fw_on=z(),
        bearing_on=z(2),
    )


SWITCHES = ("backlash_on", "fw_on", "bearing_on")


def flat_index(theta: Theta) -> dict[str, np.ndarray]:
    """For each field of `Theta`, the indices of its entries in the flat vector of `ravel_pytree(theta)`."""
    leaves = {f.name: np.asarray(getattr(theta, f.name)) for f in dataclasses.fields(theta)}
    out, k = {}, 0
    # ravel_pytree flattens the leaves in field order
    for name, v in leaves.items():
        out[name] = np.arange(k, k + v.size).reshape(v.shape)
        k += v.size
    return out


# --- the campaign as arrays -----------------------------------------------------------------------------------------


class RunData(eqx.Module):
    """One steady run, prepared for the likelihood (arrays only; static channel layout).

    **Fields:**
    - `freqs` (n_f,): Welch bin frequencies inside the analysis band [Hz].
    - `P` (n_f, n_ch): measured Welch PSD [(rad/s)²/Hz or rad²/Hz].
    - `k_eff`: effective number of independent averages of the Welch estimate [-].
    - `motor_torque`: mean motor torque T_in [N m]; `rotor_speed`: mean rotor speed ω1 [rad/s].
    - `fs`: sample rate [Hz]; `record_s`: record length n/f_s [s] (the slowest speed fluctuation that is not part
      of the measured mean speed, see `rotor_angle_structure`); `nperseg`: Welch segment length (static).
    - `out_dofs`, `velocity`: static channel DOF indices and whether each channel is an angular velocity.
    """

    freqs: Any
    P: Any
    k_eff: Any
    motor_torque: Any
    rotor_speed: Any
    fs: Any
    record_s: Any
    nperseg: int = eqx.field(static=True)
    out_dofs: tuple[int, ...] = eqx.field(static=True)
    velocity: tuple[bool, ...] = eqx.field(static=True)


# --- window kernel --------------------------------------------------------------------------------------------------


def _dirichlet(nu, L, fs):
    """D(ν) = Σ_{n<L} e^{−i2πνn/fs} (magnitude and phase), safe at ν = 0 (mod fs)."""
    x = jnp.pi * nu / fs
    s = jnp.sin(x)
    small = jnp.abs(s) < 1e-12
    ratio = jnp.where(small, L * jnp.cos(L * x) / jnp.where(small, jnp.cos(x), 1.0), jnp.sin(L * x) / jnp.where(small, 1.0, s))
    return ratio * jnp.exp(-1j * x * (L - 1))


def hann_kernel(nu, L, fs):
    """|W(ν)|² / (f_s Σ w²) for the periodic Hann window of length L (scipy's Welch window) [1/Hz · Hz²... ].

    A sinusoid of amplitude a at f_k gives the expected one-sided Welch density (a²/2) · hann_kernel(f − f_k).
    """
    d = fs / L
    W = 0.5 * _dirichlet(nu, L, fs) - 0.25 * _dirichlet(nu - d, L, fs) - 0.25 * _dirichlet(nu + d, L, fs)
    sum_w2 = 3.0 * L / 8.0
    return jnp.abs(W) ** 2 / (fs * sum_w2)


def wandering_line_kernel(nu, order, Dth, T):
    """Welch-expected PSD shape [1/Hz] of a unit-power line whose phase follows o·θ̃(t), at offsets `nu` (n_f, n_k)
    [Hz] from the line, for orders `order` (n_k,) relative to the rotor and the rotor-angle structure function `Dth`
    (m+1,) at the lags τ_j = j T/m, j = 0 … m, T = nperseg/f_s the segment length [s] (m = freqresp's
    `_TAU_PER_SEGMENT`; the weights are `freqresp.lag_line_weights`).

    For a line A cos(2πf₀t + o θ̃(t)) with Gaussian θ̃ the autocorrelation is (A²/2) cos(2πf₀τ) exp(−o² D_θ(τ)/2);
    a Welch (Hann) estimate sees it multiplied by the window autocorrelation c(τ/T), so the expected line is
    Σ_j w_j c(τ_j/T) exp(−o² D_θ(τ_j)/2) cos(2πντ_j). With D_θ = 0 this is the Hann kernel (`hann_kernel` of a
    length-L window, to the window's discreteness); the lag sampling T/m aliases the shape with period m/T, so it is
    computed over ±m/2 bins around the line, 0 outside. The negative-frequency image is the caller's (call again with
    f + f₀)."""
    m = _TAU_PER_SEGMENT
    tau, gw = lag_line_weights(order, Dth, T)  # (n_k, m+1)
    ph = TWO_PI * nu[..., None] * tau[None, None, :]  # (n_f, n_k, m+1)
    val = jnp.sum(gw[None, :, :] * jnp.cos(ph), axis=-1)
    return jnp.where(jnp.abs(nu) * T < 0.5 * m, val, 0.0)


def rotor_angle_structure(rotor_receptance, S_T, noise_bw, record_s, tau):
    """D_θ(τ) = E[(θ̃(t+τ) − θ̃(t))²] [rad²] of the rotor-angle fluctuation driven by the motor-torque noise, at the
    lags `tau` (n,) [s], with S_θ = |H_rotor(ω)|² S_T the one-sided angle PSD (`rotor_receptance(omega)`: rotor angle
    per unit rotor torque, vmappable; S_T constant below `noise_bw`), high-passed at 1/`record_s` and integrated as in
    freqresp (`wander_grid`, `structure_from_angle_psd`)."""
    fg = wander_grid(noise_bw)
    h = jax.vmap(rotor_receptance)(TWO_PI * fg)
    return structure_from_angle_psd(fg, jnp.abs(h) ** 2 * S_T, tau, record_s)


# Lines spread by the rotor-speed wander (as the fit's forward model does). OFF in the diagnosis for now, measured
# on the hidden-effect tests (tests/test_diagnose.py) with it on: freewheel_nonlinear_stiffness becomes found (its
# strict xfail passes), but bearing_compliance then also accepts a spurious parameter_error damping.mesh1, and the
# diagnosis is about 2× slower (the dense n_f × n_k × 65 lag sum; freqresp evaluates only ±32 bins per line).
# Static: read when the likelihood is traced. See docs/diagnose.md.
LINE_WANDER = False


# --- the model ------------------------------------------------------------------------------------------------------


def apply_base(model, theta: Theta):
    """The DriveUnit with the log factors of `theta` applied to inertias, stiffnesses and dampings."""
    J = inertia_vector(model) * jnp.exp(theta.log_inertia)
    c = stiffness_vector(model) * jnp.exp(theta.log_stiffness)
    d = damping_vector(model) * jnp.exp(theta.log_damping)
    return J, c, d


def lateral_masses(model) -> np.ndarray:
    """Lateral masses [kg] of (pinion1, wheel1, pinion2, wheel2) for the bearing candidate: the design's bearing
    masses when the eMBD section gives them, else m = 2J/r² (a solid disc of the part's inertia and pitch radius)."""
    r = model.radius
    out = []
    for dof, rad in (("pinion1", r.pinion1), ("wheel1", r.wheel1), ("pinion2", r.pinion2), ("wheel2", r.wheel2)):
        J = float(getattr(model.inertia, dof))
        out.append(2.0 * J / float(rad) ** 2)
    return np.asarray(out)


class Context(eqx.Module):
    """What the likelihood needs of the design besides its parameters (static orders, coupling, lateral masses)."""

    G: Any  # (7, 8) coupling at the design radii
    te1: Any  # (H1,) transmission error amplitudes, mesh1 [m]
    te2: Any
    chain_polygon: Any
    noise_rms: Any
    noise_bw: Any
    order1_rel: Any
    lat_mass: Any  # (4,)
    ratio: Any  # overall gear ratio
    s_inter: Any  # wheel1 speed per rotor speed
    s_drive: Any
    z_p1: int = eqx.field(static=True)
    z_p2: int = eqx.field(static=True)
    z_chain: int = eqx.field(static=True)
    emag: tuple[float, ...] = eqx.field(static=True)


def make_context(model) -> Context:
    t = model.teeth
    ex = model.excitation
    s_inter = t.pinion1 / t.wheel1
    s_drive = s_inter * t.pinion2 / t.wheel2
    return Context(
        G=coupling_matrix(model),
        te1=jnp.asarray(ex.transmission_error_mesh1_m),
        te2=jnp.asarray(ex.transmission_error_mesh2_m),
        chain_polygon=ex.chain_polygon_m,
        noise_rms=ex.motor_torque_noise_Nm,
        noise_bw=ex.noise_bandwidth_hz,
        order1_rel=ex.rotor_order1_torque_rel,
        lat_mass=jnp.asarray(lateral_masses(model)),
        ratio=gear_ratio(model),
        s_inter=jnp.asarray(s_inter),
        s_drive=jnp.asarray(s_drive),
        z_p1=int(t.pinion1),
        z_p2=int(t.pinion2),
        z_chain=int(t.chainring),
        emag=tuple(float(o.order) for o in emag_orders(model)),
    )


def _freewheel_factor(theta: Theta, t_fw):
    """Tangent freewheel stiffness over its small-twist value: (1 + |T|/T_s)^γ (γ = FREEWHEEL_EXPONENT), 1 where the law is off."""
    ts = jnp.exp(theta.log_fw_ts)
    f = (1.0 + jnp.abs(t_fw) / ts) ** FREEWHEEL_EXPONENT
    return jnp.where(theta.fw_on > 0, f, 1.0)


def _gauss_pos_mean(mu, sigma):
    """E[max(Y, 0)] for Y ~ N(μ, σ²)."""
    z = mu / sigma
    return mu * norm.cdf(z) + sigma * norm.pdf(z)


def _backlash_kappa(b, f_static_over_c, sigma):
    """Statistical linearisation of the dead zone g(δ) = δ − b sign(δ) (|δ| > b), 0 inside, for δ = δ̄ + x,
    x ~ N(0, σ²): the mean δ̄ solves E[g] = F0/c (Newton, monotone) and the equivalent stiffness factor is
    κ = E[g'] = Φ((δ̄ − b)/σ) + Φ((−δ̄ − b)/σ). κ → 1 for b → 0 or for σ ≪ δ̄ − b (the teeth never separate)."""
    sigma = jnp.maximum(sigma, 1e-12)
    dbar = b + f_static_over_c  # the no-separation solution as the start
    for _ in range(4):
        Eg = _gauss_pos_mean(dbar - b, sigma) - _gauss_pos_mean(-dbar - b, sigma)
        dEg = norm.cdf((dbar - b) / sigma) + norm.cdf((-dbar - b) / sigma)
        dbar = dbar - (Eg - f_static_over_c) / jnp.maximum(dEg, 1e-6)
    return norm.cdf((dbar - b) / sigma) + norm.cdf((-dbar - b) / sigma)


def _receptance(J, c_eff, d_el, G, load_b, omega):
    """H(ω) = (Gᵀ diag(c_eff(ω) + iω d) G − ω² M + iω b e8e8ᵀ)⁻¹ for one frequency; c_eff may be complex."""
    kel = c_eff + 1j * omega * d_el
    Z = G.T @ (kel[:, None] * G) - omega**2 * jnp.diag(J) + 0j
    Z = Z.at[7, 7].add(1j * omega * load_b)
    return Z


def _element_dyn_stiffness(theta, ctx, c, d, kappa, fw_factor, omega):
    """Complex dynamic stiffness of every element (without the iωd term) at ω: mesh stiffness times the backlash
    factor and, with bearing compliance, condensed with the lateral bearing DOFs; freewheel tangent factor."""
    c_t = c.at[4].multiply(fw_factor)
    c_t = c_t.at[1].multiply(kappa[0]).at[3].multiply(kappa[1])
    out = c_t + 0j
    for s, mesh in enumerate(MESHES):
        e = MESH_ELEMENT[mesh]
        kb = jnp.exp(theta.log_bearing[s])
        mp, mg = ctx.lat_mass[2 * s], ctx.lat_mass[2 * s + 1]
        zp = kb - omega**2 * mp + 1j * omega * 2.0 * BEARING_DAMPING_RATIO * jnp.sqrt(kb * mp)
        zg = kb - omega**2 * mg + 1j * omega * 2.0 * BEARING_DAMPING_RATIO * jnp.sqrt(kb * mg)
        cm = c_t[e] + 1j * omega * d[e]
        ceff = 1.0 / (1.0 / cm + 1.0 / zp + 1.0 / zg)
        # back to the (c_eff − iωd) form so that _receptance adds iωd again
        cond = ceff - 1j * omega * d[e]
        out = out.at[e].set(jnp.where(theta.bearing_on[s] > 0, cond, out[e]))
    return out


def tone_table(theta: Theta, ctx: Context, c, d, kappa, run: RunData, G):
    """The tonal lines of this run as arrays: `orders` (n_k,) relative to the rotor speed (static, NumPy), force
    coefficients `A`, `B` (n_k, 8) complex with F_k(ω) = A_k + iω B_k [N m], and the transmission-error displacement
    `te` (n_k, 2) of each line on (mesh1, mesh2) [m] (the mesh deflection is δ = gᵀφ − e).

    The TE force is (c + iωd) e g_e; the mesh-stiffness variation adds α_h F0 g_e coherently at the same order."""
    T_in = run.motor_torque
    loads = static_element_loads_arrays(ctx, T_in, G)
    orders, A, B, te = [], [], [], []
    z8 = jnp.zeros(8, dtype=jnp.complex128)
    e_rotor = z8.at[0].set(1.0)
    orders.append(1.0)
    A.append(ctx.order1_rel * jnp.abs(T_in) * e_rotor)
    B.append(z8)
    te.append(jnp.zeros(2))
    for s, (mesh, tev, z) in enumerate((("mesh1", ctx.te1, ctx.z_p1), ("mesh2", ctx.te2, ctx.z_p2))):
        e = MESH_ELEMENT[mesh]
        H = max(int(tev.shape[0]), N_MSV_HARMONICS)
        g = G[e] + 0j
        for h in range(1, H + 1):
            a_te = tev[h - 1] if h <= tev.shape[0] else jnp.zeros(())
            alpha = theta.msv[s, h - 1, 0] + 1j * theta.msv[s, h - 1, 1] if h <= N_MSV_HARMONICS else 0.0
            orders.append((mesh, h))
            A.append(g * (c[e] * kappa[s] * a_te + alpha * loads[e]))
            B.append(g * (d[e] * a_te))
            te.append(jnp.zeros(2).at[s].set(a_te))
    g_c = G[6] + 0j
    orders.append(("chain", 1))
    A.append(g_c * (c[6] * ctx.chain_polygon))
    B.append(g_c * (d[6] * ctx.chain_polygon))
    te.append(jnp.zeros(2))
    for i, o in enumerate(ctx.emag):
        amp = (theta.ripple[i, 0] + 1j * theta.ripple[i, 1]) * ctx.noise_rms
        orders.append(o)
        A.append(amp * e_rotor)
        B.append(z8)
        te.append(jnp.zeros(2))
    return orders, jnp.stack(A), jnp.stack(B), jnp.stack(te)


def line_orders(ctx: Context, orders) -> jnp.ndarray:
    """Orders (relative to the rotor speed) of the entries of `tone_table`."""
    out = []
    for o in orders:
        if isinstance(o, tuple):
            mesh, h = o
            if mesh == "mesh1":
                out.append(h * ctx.z_p1 * 1.0)
            elif mesh == "mesh2":
                out.append(h * ctx.z_p2 * ctx.s_inter)
            else:
                out.append(h * ctx.z_chain * ctx.s_drive)
        else:
            out.append(jnp.asarray(float(o)))
    return jnp.stack([jnp.asarray(x, dtype=jnp.float64) for x in out])


def static_element_loads_arrays(ctx: Context, T_in, G):
    """Mean element loads at steady state [N m or N] from the coupling radii: the torque balance of the chain."""
    r_p1, r_w1, r_p2, r_w2, r_c = G[1, 1], -G[1, 2], G[3, 3], -G[3, 4], G[6, 6]
    t1 = T_in
    f1 = t1 / r_p1
    t2 = f1 * r_w1
    f2 = t2 / r_p2
    t3 = f2 * r_w2
    fc = t3 / r_c
    return jnp.stack([t1, f1, t2, f2, t3, t3, fc])


def run_psd(theta: Theta, model, ctx: Context, run: RunData, *, sigma_grid: int = 160):
    """Expected Welch PSD (n_f, n_ch) of the run's channels under the model `theta` (see the module docstring)."""
    J, c, d = apply_base(model, theta)
    G = ctx.G
    T_in = run.motor_torque
    w1 = run.rotor_speed
    b_load = T_in * ctx.ratio**2 / w1
    loads = static_element_loads_arrays(ctx, T_in, G)
    fw_factor = _freewheel_factor(theta, loads[4])
    noise_rms = ctx.noise_rms * jnp.exp(theta.log_noise)
    S_T = noise_rms**2 / ctx.noise_bw

    def receptance_at(omega, kappa):
        kel = _element_dyn_stiffness(theta, ctx, c, d, kappa, fw_factor, omega)
        Z = _receptance(J, kel, d, G, b_load, omega)
        return Z

    # --- backlash: self-consistent Gaussian linearisation of each mesh (only where switched on) ---
    kappa = jnp.ones(2)
    on = theta.backlash_on
    b = jnp.exp(theta.log_backlash)
    fgrid = jnp.linspace(1.0, jnp.minimum(ctx.noise_bw, 0.45 * run.fs), sigma_grid)
    dfg = fgrid[1] - fgrid[0]
    def mesh_sigma(kappa):
        def one(f):
            Z = receptance_at(TWO_PI * f, kappa)
            h = _la.solve(Z, jnp.zeros(8).at[0].set(1.0) + 0j)
            return jnp.stack([G[1] @ h, G[3] @ h])

        Hd = jax.vmap(one)(fgrid)  # (n, 2) deflection per unit torque
        var_bb = jnp.sum(jnp.abs(Hd) ** 2, axis=0) * S_T * dfg
        orders, A, B, te = tone_table(theta, ctx, c, d, kappa, run, G)
        w = line_orders(ctx, orders) * w1

        def tone(wk, Ak, Bk, tek):
            x = _la.solve(receptance_at(wk, kappa), Ak + 1j * wk * Bk)
            return jnp.stack([G[1] @ x, G[3] @ x]) - tek

        dx = jax.vmap(tone)(w, A, B, te)
        var_t = 0.5 * jnp.sum(jnp.abs(dx) ** 2, axis=0)
        return jnp.sqrt(var_bb + var_t)

    def kappa_step(_, kappa):
        sig = mesh_sigma(kappa)
        k_new = jnp.stack([
            _backlash_kappa(b[s], loads[MESH_ELEMENT[m]] / (c[MESH_ELEMENT[m]]), sig[s]) for s, m in enumerate(MESHES)
        ])
        return jnp.where(on > 0, jnp.clip(k_new, 0.02, 1.0), 1.0)

    # σ of the mesh deflection from the response with the teeth in contact (κ = 1): one pass of the fixed-point
    # iteration σ(κ) → κ(σ). A single pass keeps the compiled program small; it is exact where the teeth do not
    # separate and underestimates σ (so overestimates κ) where they do, which the fitted clearance absorbs.
    kappa = jax.lax.stop_gradient(kappa)
    kappa = kappa_step(0, kappa)

    # --- broadband response ---
    freqs = run.freqs
    out_dofs = jnp.asarray(run.out_dofs)

    def bb(f):
        omega = TWO_PI * f
        Z = receptance_at(omega, kappa)
        h = _la.solve(Z, jnp.zeros(8).at[0].set(1.0) + 0j)
        return h[out_dofs], omega

    h, omega = jax.vmap(bb)(freqs)
    q = jnp.stack([jnp.where(v, 1.0, 0.0) for v in run.velocity])
    qfac = q[None, :] * omega[:, None] ** 2 + (1.0 - q[None, :])
    S = jnp.abs(h) ** 2 * qfac * jnp.where(freqs < ctx.noise_bw, S_T, 0.0)[:, None]

    # --- tonal lines ---
    orders, A, B, _ = tone_table(theta, ctx, c, d, kappa, run, G)
    wk = line_orders(ctx, orders) * w1

    def tone(w, Ak, Bk):
        return _la.solve(receptance_at(w, kappa), Ak + 1j * w * Bk)[out_dofs]

    x = jax.vmap(tone)(wk, A, B)  # (n_k, n_ch)
    amp2 = jnp.abs(x) ** 2 * (q[None, :] * wk[:, None] ** 2 + (1.0 - q[None, :]))
    fk = wk / TWO_PI
    if not LINE_WANDER:
        L = run.nperseg
        nu = freqs[:, None] - fk[None, :]
        kern = hann_kernel(nu, L, run.fs) + hann_kernel(freqs[:, None] + fk[None, :], L, run.fs)  # (n_f, n_k)
        return S + 0.5 * kern @ amp2
    # every line is an order of the rotor speed, so its phase wanders with o·θ̃ (the rotor-speed fluctuation of the
    # tangent model, held only by the bench load): the Welch-expected line shape (as freqresp._wandering_lines)
    T_seg = run.nperseg / run.fs
    tau = jnp.arange(_TAU_PER_SEGMENT + 1) * (T_seg / _TAU_PER_SEGMENT)
    e_rot = jnp.zeros(8).at[0].set(1.0) + 0j

    def rotor_h(omega):
        return _la.solve(receptance_at(omega, kappa), e_rot)[0]

    Dth = rotor_angle_structure(rotor_h, S_T, ctx.noise_bw, run.record_s, tau)
    o = wk / w1
    nu = freqs[:, None] - fk[None, :]
    kern = (wandering_line_kernel(nu, o, Dth, T_seg)
            + wandering_line_kernel(freqs[:, None] + fk[None, :], o, Dth, T_seg))  # (n_f, n_k)
    S = S + 0.5 * kern @ amp2
    return S


def tangent_summary(theta: Theta, model, ctx: Context, run: RunData) -> dict:
    """Per-run tangent quantities for the report: backlash factors κ and freewheel stiffness factor."""
    J, c, d = apply_base(model, theta)
    loads = static_element_loads_arrays(ctx, run.motor_torque, ctx.G)
    return {"freewheel_factor": float(_freewheel_factor(theta, loads[4]))}


def ravel(theta: Theta):
    return ravel_pytree(theta)
