"""The frequency-domain model of a measurement campaign used by the diagnosis.

For every steady run of a campaign the diagnosis needs the *expected Welch estimate* of each measured channel under a
model: the design model, or the design model extended by candidate causes. It is computed in the frequency domain,
linearised at each run's static load (docs/physics.md §5):

    S_y(f) = |q(ω) H_j1(ω)|² S_T(f)  +  Σ_k  |q(ω_k) H_j(ω_k) F_k|² / 2 · |W(f − f_k)|² / (f_s Σ w²)

with H(ω) = (C_t(ω) − ω² M + iω D_t)⁻¹ the receptance of the tangent model, q = iω for an angular-velocity channel
(1 for an angle), S_T the one-sided PSD of the broadband motor-torque noise with the measurement chain's fitted
edge (`measurement_chain.motor_noise_psd`), F_k the complex force amplitude of the tonal line k (an order of the rotor
speed; the known lines from `freqresp.known_tone_table`) and W the DTFT of the Welch window
(`freqresp.welch_line_kernel`). Lines of the same order add coherently. A white sensor floor per run and channel
(`Theta.log_floor`) is added last.

Every line is an order o of the rotor speed, and the rotor speed wanders (the motor-torque noise drives the
rigid-body mode, held only by the viscous bench load — weakly at light load), so each line is phase-modulated by
o·θ̃(t). Its Welch-expected shape replaces |W|²: Σ_j w_j c(τ_j/T) exp(−o² D_θ(τ_j)/2) cos(2π(f − f_k)τ_j) (+ image),
with c the Hann window autocorrelation, T = nperseg/f_s and D_θ the rotor-angle structure function of the same
tangent model (`freqresp.angle_structure`, high-passed at 1/record length); D_θ = 0 gives |W|²/(f_s Σw²) back, as in
the fit's forward model, which uses the same functions.

All candidate causes of the diagnosis are parameters of one fixed structure (`Theta`), neutral when switched off, so
that one compiled likelihood serves every candidate and every test case of the same shape:

| cause | enters as |
| --- | --- |
| `parameter_error` | log factors on the inertias, stiffnesses, dampings |
| `motor_torque_ripple` | complex torque amplitude on the rotor at each EMAG order [N m] |
| `mesh_stiffness_variation` | a smoothed rectangle c̄(1 + v(θ)) per mesh (depth, contact ratio, edge width, phase): tonal force α_h · F_mesh at every harmonic h·z·f_pinion in the band |
| `gear_backlash` | not here: contact loss and impacts are strongly nonlinear, so this candidate runs the transient simulator with the clearance (`diagnosis.simulated`) and enters as a per-bin factor `RunData.mult` |
| `freewheel_nonlinear_stiffness` | tangent stiffness k(T) = k0 (1 + |T|/T_s) at the run's freewheel torque (the `exponential` law of model.elements) |
| `bearing_compliance` | lateral bearing stiffness k_b per gear of the stage, condensed exactly into the mesh |

The bearing model is the lumped eMBD extension (docs/physics.md §3) reduced to the line of action: pinion and wheel
centres move along n on bearings k_b with lateral masses m = 2J/r² (a disc's mass from its inertia and pitch radius,
or the design's bearing masses); eliminating the two lateral DOFs exactly gives the frequency-dependent mesh stiffness
c_eff(ω) = 1 / (1/(c + iωd) + 1/z_p(ω) + 1/z_g(ω)), z = k_b − ω² m + iω d_b, d_b = 2 ζ_b √(k_b m) (k_b and ζ_b
fitted; ζ_b starts at the eMBD extension's default). With rigid bearings c_eff = c + iωd and
the model is exactly the 8-DOF oscillator.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import linalg as _la
from .. import measurement_chain as _mc
from ..freqresp import (
    angle_structure,
    dynamic_stiffness,
    known_tone_table,
    windowed_line_psd_uniform,
)
from ..model.drive_unit import (
    coupling_matrix,
    damping_vector,
    gear_ratio,
    inertia_vector,
    static_element_loads,
    stiffness_vector,
)
from ..model.orders import emag_orders

TWO_PI = 2.0 * math.pi
MESHES = ("mesh1", "mesh2")
MESH_ELEMENT = {"mesh1": 1, "mesh2": 3}
MESH_DOFS = {"mesh1": (1, 2), "mesh2": (3, 4)}  # (pinion, wheel)
MESH_RADII = {"mesh1": ("pinion1", "wheel1"), "mesh2": ("pinion2", "wheel2")}
# the mesh-stiffness variation of a candidate: a smoothed rectangle (single/double tooth contact alternating over the
# mesh cycle), 4 parameters per mesh: depth (c_max − c_min)/c̄, logit of the double-contact fraction ε_α − 1, log of
# the edge width [mesh cycles], and the phase of the pattern [rad]; all its harmonics inside the band are lines
N_MSV_PARAMS = 4
MAX_MESH_HARMONICS = 48  # a bound on the mesh harmonics modelled per mesh (the band decides, see `make_context`)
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
    - `msv` (2, 4): per mesh the rectangle mesh-stiffness variation (`msv_harmonics`): depth [-], logit of the
      double-contact fraction [-], log edge width [log mesh cycles], phase [rad]; no effect at depth 0.
    - `log_fw_ts`: log of the freewheel stiffening torque T_s [log N m]; used where `fw_on` is 1.
    - `log_bearing` (2,): log of the lateral bearing stiffness per stage [log N/m]; used where `bearing_on` is 1.
    - `log_bearing_zeta` (2,): log of the bearings' damping ratio per stage (d_b = 2ζ√(k_b m)) [-].
    - `fw_on` (), `bearing_on` (2,): 0/1 switches (never fitted).
    - `log_noise_cut`, `log_noise_order`: the motor-noise edge of the measurement chain, ln(f_c/B) and ln n
      (`measurement_chain.noise_shape`; with `log_noise`, a nuisance always fitted) [-].
    - `log_floor` (n_runs, n_ch): ln of the white sensor floor of each run and channel [ln unit²/Hz] (nuisance,
      always fitted; never a cause).
    """

    log_inertia: Any
    log_stiffness: Any
    log_damping: Any
    log_noise: Any
    ripple: Any
    msv: Any
    log_fw_ts: Any
    log_bearing: Any
    log_bearing_zeta: Any
    fw_on: Any
    bearing_on: Any
    log_noise_cut: Any
    log_noise_order: Any
    log_floor: Any


def neutral_theta(n_emag: int, log_floor=None, noise=None) -> Theta:
    """The design model (every cause off) with the measurement chain at its start: the floors `log_floor`
    (n_runs, n_ch) (default: none, shape (0, 0)) and the excitation shape `noise` = (ln g, ln(f_c/B), ln n) (default:
    the design's motor-noise level with a 4th-order edge at the noise bandwidth)."""
    z = lambda *s: jnp.zeros(s, dtype=jnp.float64)
    nz = _mc.NOISE_START if noise is None else np.asarray(noise, dtype=float)
    return Theta(
        log_inertia=z(8),
        log_stiffness=z(7),
        log_damping=z(7),
        log_noise=jnp.asarray(0.5 * float(nz[0])),  # ln of the RMS factor: half the PSD's ln g
        ripple=z(n_emag, 2),
        msv=z(2, N_MSV_PARAMS),
        log_fw_ts=jnp.asarray(math.log(2.0)),
        log_bearing=jnp.full((2,), math.log(5e7)),
        log_bearing_zeta=jnp.full((2,), math.log(BEARING_DAMPING_RATIO)),
        fw_on=z(),
        bearing_on=z(2),
        log_noise_cut=jnp.asarray(float(nz[1])),
        log_noise_order=jnp.asarray(float(nz[2])),
        log_floor=z(0, 0) if log_floor is None else jnp.asarray(log_floor, dtype=jnp.float64),
    )


def noise_params(theta: Theta):
    """The measurement chain's excitation shape (ln g, ln(f_c/B), ln n) of `theta` (g on the PSD: 2·log_noise)."""
    return jnp.stack([2.0 * theta.log_noise, theta.log_noise_cut, theta.log_noise_order])




# --- the campaign as arrays -----------------------------------------------------------------------------------------


class RunData(eqx.Module):
    """One steady run, prepared for the likelihood (arrays only; static channel layout).

    **Fields:**
    - `freqs` (n_f,): Welch bin frequencies inside the analysis band [Hz].
    - `P` (n_f, n_ch): measured Welch PSD [(rad/s)²/Hz or rad²/Hz].
    - `k_eff`: effective number of independent averages of the Welch estimate [-].
    - `motor_torque`: mean motor torque T_in [N m]; `rotor_speed`: mean rotor speed ω1 [rad/s].
    - `fs`: sample rate [Hz]; `record_s`: record length n/f_s [s] (the slowest speed fluctuation that is not part
      of the measured mean speed, see `freqresp.angle_structure`); `nperseg`: Welch segment length (static).
    - `mult` (n_f, n_ch): factor on the model PSD from accepted simulated extensions (`diagnosis.simulated`),
      ones otherwise.
    - `index`: the run's row in `Theta.log_floor` (its sensor floors).
    - `out_dofs`, `velocity`: static channel DOF indices and whether each channel is an angular velocity.
    """

    freqs: Any
    P: Any
    k_eff: Any
    motor_torque: Any
    rotor_speed: Any
    fs: Any
    record_s: Any
    mult: Any
    index: Any
    nperseg: int = eqx.field(static=True)
    out_dofs: tuple[int, ...] = eqx.field(static=True)
    velocity: tuple[bool, ...] = eqx.field(static=True)


# Lines are spread by the rotor-speed wander (as the fit's forward model does), each over ±LINE_LAGS/2 bins
# (`freqresp.windowed_line_psd_uniform`); a fixed Hann line misses the freewheel effect (measured), and mesh-harmonic
# lines far above the floor need the skirts.
# lag samples per Welch segment of the diagnosis's line shapes: each line is modelled over ±LINE_LAGS/2 bins (high
# mesh harmonics at light load spread over more than freqresp's ±32)
LINE_LAGS = 128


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
    n_mesh_harmonics: tuple[int, int] = eqx.field(static=True, default=(3, 3))
    floor_shape: tuple[int, int] = eqx.field(static=True, default=(0, 0))  # (runs, channels) of Theta.log_floor


def make_context(model, *, f_max_hz: float | None = None, rotor_speed_min: float | None = None,
                 floor_shape: tuple[int, int] = (0, 0)) -> Context:
    """The static context of `model`. `f_max_hz` (the top of the analysis band) and `rotor_speed_min` (the slowest
    run's rotor speed [rad/s]) set how many harmonics of each mesh frequency are modelled: all that fall in the band
    (at most `MAX_MESH_HARMONICS`); without them 3, or as many as the design lists transmission-error amplitudes."""
    t = model.teeth
    ex = model.excitation
    s_inter = t.pinion1 / t.wheel1
    s_drive = s_inter * t.pinion2 / t.wheel2
    n_te = tuple(int(np.atleast_1d(np.asarray(getattr(ex, f"transmission_error_{m}_m"))).shape[0]) for m in MESHES)
    if f_max_hz is not None and rotor_speed_min is not None:
        f_mesh = (int(t.pinion1) * rotor_speed_min / TWO_PI, int(t.pinion2) * float(s_inter) * rotor_speed_min / TWO_PI)
        n_h = tuple(int(min(MAX_MESH_HARMONICS, max(1, math.ceil(f_max_hz / fm)))) for fm in f_mesh)
    else:
        n_h = (3, 3)
    n_h = tuple(max(a, b) for a, b in zip(n_h, n_te, strict=True))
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
        n_mesh_harmonics=n_h,
        floor_shape=tuple(int(v) for v in floor_shape),
    )


def msv_harmonics(p, n_harm: int):
    """Complex relative amplitudes α_h (h = 1 … n_harm) of the mesh-stiffness variation v(θ) = Re Σ α_h e^{ihθ}, θ
    the mesh phase, of the candidate's smoothed rectangle with parameters `p` (4,) (see `N_MSV_PARAMS`):

        v = depth · (w(θ − θ₀) − ε₁),  w = 1 on the double-contact fraction ε₁ = ε_α − 1 of the cycle, 0 elsewhere,

    with tanh edges of width s [cycles] (the `smoothed_pulse` of model.elements, whose edge is ½(1 + tanh(Δθ/2πs))).
    The sharp rectangle's coefficient 2·depth·(1 − e^{−i2πhε₁})/(i2πh) is multiplied by the tanh edge's transform
    π²hs / sinh(π²hs) and by e^{−ihθ₀}: exact for the sharp rectangle, no aliasing, smooth in every parameter."""
    depth = p[0]
    duty = jax.nn.sigmoid(p[1])
    width = jnp.exp(p[2])
    h = jnp.arange(1, n_harm + 1, dtype=jnp.float64)
    sharp = 2.0 * depth * (1.0 - jnp.exp(-1j * TWO_PI * h * duty)) / (1j * TWO_PI * h)
    x = jnp.pi**2 * h * width
    edge = jnp.where(x < 1e-6, 1.0, x / jnp.sinh(jnp.minimum(x, 700.0)))
    return sharp * edge * jnp.exp(-1j * h * p[3])


def _freewheel_factor(theta: Theta, t_fw):
    """Tangent freewheel stiffness over its small-twist value: (1 + |T|/T_s)^γ (γ = FREEWHEEL_EXPONENT), 1 where the law is off."""
    ts = jnp.exp(theta.log_fw_ts)
    f = (1.0 + jnp.abs(t_fw) / ts) ** FREEWHEEL_EXPONENT
    return jnp.where(theta.fw_on > 0, f, 1.0)


def _receptance(J, c_eff, d_el, G, load_b, omega):
    """The dynamic stiffness Z(ω) = Gᵀ diag(c_eff(ω)) G − ω² M + iω (Gᵀ diag(d) G + b e8e8ᵀ) of one frequency
    (`freqresp.dynamic_stiffness` of the element-space matrices; c_eff may be complex); H(ω) = Z⁻¹."""
    C = G.T @ (c_eff[:, None] * G)
    D = (G.T @ (d_el[:, None] * G)).at[7, 7].add(load_b)
    return dynamic_stiffness(jnp.diag(J) + 0j, C + 0j, D + 0j, omega)


def _element_dyn_stiffness(theta, ctx, c, d, fw_factor, omega):
    """Complex dynamic stiffness of every element (without the iωd term) at ω: the mesh stiffness, with bearing
    compliance condensed with the lateral bearing DOFs; the freewheel times its tangent factor."""
    c_t = c.at[4].multiply(fw_factor)
    out = c_t + 0j
    for s, mesh in enumerate(MESHES):
        e = MESH_ELEMENT[mesh]
        kb = jnp.exp(theta.log_bearing[s])
        mp, mg = ctx.lat_mass[2 * s], ctx.lat_mass[2 * s + 1]
        zeta = jnp.exp(theta.log_bearing_zeta[s])
        zp = kb - omega**2 * mp + 1j * omega * 2.0 * zeta * jnp.sqrt(kb * mp)
        zg = kb - omega**2 * mg + 1j * omega * 2.0 * zeta * jnp.sqrt(kb * mg)
        cm = c_t[e] + 1j * omega * d[e]
        ceff = 1.0 / (1.0 / cm + 1.0 / zp + 1.0 / zg)
        # back to the (c_eff − iωd) form so that _receptance adds iωd again
        cond = ceff - 1j * omega * d[e]
        out = out.at[e].set(jnp.where(theta.bearing_on[s] > 0, cond, out[e]))
    return out


def tone_table(theta: Theta, ctx: Context, c, d, run: RunData, G, loads):
    """The tonal lines of this run as arrays: `orders` (n_k,) relative to the rotor speed (static, NumPy), force
    coefficients `A`, `B` (n_k, 8) complex with F_k(ω) = A_k + iω B_k [N m], and the transmission-error displacement
    `te` (n_k, 2) of each line on (mesh1, mesh2) [m] (the mesh deflection is δ = gᵀφ − e).

    The TE force is (c + iωd) e g_e; the mesh-stiffness variation adds −α_h F0 g_e (its stiffness variation times
    the static deflection) coherently at the same order; `run_psd` adds the coupling of the lines through the
    varying stiffness (`_msv_coupled_forces`)."""
    T_in = run.motor_torque
    e_rotor = jnp.zeros(8, dtype=jnp.complex128).at[0].set(1.0)
    el = {"mesh1": MESH_ELEMENT["mesh1"], "mesh2": MESH_ELEMENT["mesh2"], "chain": 6}
    n_harm = {m: max(int(tev.shape[0]), ctx.n_mesh_harmonics[s]) for s, (m, tev) in
              enumerate((("mesh1", ctx.te1), ("mesh2", ctx.te2)))}
    keys, A0, B0, te0 = known_tone_table(
        g={m: G[e] for m, e in el.items()}, c={m: c[e] for m, e in el.items()}, d={m: d[e] for m, e in el.items()},
        te_amps={"mesh1": ctx.te1, "mesh2": ctx.te2}, n_harm=n_harm, chain_polygon=ctx.chain_polygon,
        order1_rel=ctx.order1_rel, motor_torque=T_in, e_rotor=e_rotor,
    )
    # the candidate mesh-stiffness variation: −α_h F0 g at each harmonic of its mesh, coherent with the TE line
    for s, mesh in enumerate(MESHES):
        e = MESH_ELEMENT[mesh]
        rows = np.asarray([k for k, key in enumerate(keys) if isinstance(key, tuple) and key[0] == mesh])
        alphas = msv_harmonics(theta.msv[s], rows.size)
        A0 = A0.at[rows].add(-(G[e] + 0j)[None, :] * (alphas * loads[e])[:, None])
    orders, A, B, te = list(keys), [A0], [B0], [te0]
    n_e = len(ctx.emag)
    if n_e:
        amp = (theta.ripple[:, 0] + 1j * theta.ripple[:, 1]) * ctx.noise_rms
        orders += list(ctx.emag)
        A.append(amp[:, None] * e_rotor[None, :])
        B.append(jnp.zeros((n_e, 8), dtype=jnp.complex128))
        te.append(jnp.zeros((n_e, 2), dtype=jnp.complex128))
    return orders, jnp.concatenate(A), jnp.concatenate(B), jnp.concatenate(te)


def line_orders(ctx: Context, orders) -> jnp.ndarray:
    """Orders (relative to the rotor speed) of the entries of `tone_table`."""
    base = np.zeros(len(orders))
    kind = np.zeros(len(orders), dtype=int)  # 0 rotor orders, 1 mesh1, 2 mesh2, 3 chain
    for k, o in enumerate(orders):
        if isinstance(o, tuple):
            mesh, h = o
            kind[k] = {"mesh1": 1, "mesh2": 2}.get(mesh, 3)
            base[k] = h * {"mesh1": ctx.z_p1, "mesh2": ctx.z_p2}.get(mesh, ctx.z_chain)
        else:
            base[k] = float(o)
    scale = jnp.stack([jnp.ones(()), jnp.ones(()), jnp.asarray(ctx.s_inter, dtype=jnp.float64),
                       jnp.asarray(ctx.s_drive, dtype=jnp.float64)])
    return jnp.asarray(base) * scale[jnp.asarray(kind)]


def _msv_coupled_forces(theta: Theta, ctx: Context, c, orders, A, B, te, wk, receptance_at, G):
    """The mesh-harmonic line forces with the coupling through the varying mesh stiffness (Hill's harmonic balance
    of the linear periodic system, truncated to the modelled harmonics).

    With v(θ) = Σ_n α̂_n e^{inθ} (α̂_n = α_n/2, α̂_₋n = ᾱ_n/2) and the mesh deflection δ = δ₀ + Re Σ_h D_h e^{ihΩt},
    the force −g c̄ v δ has at harmonic h the phasor −g c̄ P_h, P_h = α_h δ₀ + Σ_{m≠h} (α̂_{h−m} D_m + α̂_{h+m} D̄_m):
    the first term is in `tone_table`'s forces A; the rest couples the lines. With the receptance H_h at hΩ,
    r_h = gᵀH_h g and the uncoupled deflections d_h = gᵀH_h F_h − e_h (e the transmission error), the deflections
    solve D_h + c̄ r_h Σ_{m≠h} (α̂_{h−m} D_m + α̂_{h+m} D̄_m) = d_h — real-linear in D (the conjugates), solved as a
    2H × 2H real system per mesh; the forces become F_h − g c̄ P'_h. Exact at depth 0 (no coupling)."""
    for s, mesh in enumerate(MESHES):
        idx = [k for k, o in enumerate(orders) if isinstance(o, tuple) and o[0] == mesh]
        H = len(idx)
        if H < 2:
            continue
        e = MESH_ELEMENT[mesh]
        g = G[e] + 0j
        cbar = c[e]
        ix = jnp.asarray(idx)
        alpha = msv_harmonics(theta.msv[s], 2 * H)  # α_1 … α_2H
        ahat = jnp.concatenate([jnp.conj(alpha[::-1]), jnp.zeros(1, dtype=alpha.dtype), alpha]) / 2.0  # n = −2H … 2H

        def solves(w, Fk, Bk, g=g):
            Z = receptance_at(w)
            X = _la.solve(Z, jnp.stack([Fk + 1j * w * Bk, g], axis=-1))
            return g @ X[:, 0], g @ X[:, 1]

        gHF, r = jax.vmap(solves)(wk[ix], A[ix], B[ix])
        d_h = gHF - te[ix, s]
        hh = jnp.arange(1, H + 1)
        diff = hh[:, None] - hh[None, :]  # h − m
        summ = hh[:, None] + hh[None, :]
        Am = jnp.where(diff == 0, 0.0, ahat[diff + 2 * H]) * (cbar * r)[:, None]
        Bm = ahat[summ + 2 * H] * (cbar * r)[:, None]
        I = jnp.eye(H)
        M = jnp.block([[I + Am.real + Bm.real, -Am.imag + Bm.imag], [Am.imag + Bm.imag, I + Am.real - Bm.real]])
        ab = _la.solve(M, jnp.concatenate([d_h.real, d_h.imag]))
        D = ab[:H] + 1j * ab[H:]
        Pc = jnp.where(diff == 0, 0.0, ahat[diff + 2 * H]) @ D + ahat[summ + 2 * H] @ jnp.conj(D)
        A = A.at[ix].add(-(cbar * Pc)[:, None] * g[None, :])
    return A


def _run_setup(theta: Theta, model, ctx: Context, run: RunData):
    """Shared set-up of a run: base parameters, static loads, noise PSD and the dynamic-stiffness matrix at ω."""
    J, c, d = apply_base(model, theta)
    G = ctx.G
    T_in = run.motor_torque
    w1 = run.rotor_speed
    b_load = T_in * ctx.ratio**2 / w1
    loads = static_element_loads(model, T_in)
    fw_factor = _freewheel_factor(theta, loads[4])
    nz = noise_params(theta)

    def S_T(f):
        return _mc.motor_noise_psd(ctx.noise_rms, ctx.noise_bw, f, nz)

    def receptance_at(omega):
        kel = _element_dyn_stiffness(theta, ctx, c, d, fw_factor, omega)
        return _receptance(J, kel, d, G, b_load, omega)

    return J, c, d, G, w1, loads, S_T, receptance_at


def mesh_force_statistics(theta: Theta, model, ctx: Context, run: RunData, *, n_grid: int = 400):
    """(2,) static mesh forces F₀ and (2,) standard deviations σ_F of the dynamic mesh forces c·δ̃ of mesh1, mesh2
    [N] in this run under the linear model `theta`: the broadband part ∫ |c gᵀH e_rotor|² S_T df over the noise band
    (trapezoid on `n_grid` points) plus the tonal lines' mean squares. The teeth lose contact where the dynamic
    force exceeds the static one; for a Gaussian force that happens a fraction Φ(−F₀/σ_F) of the time."""
    J, c, d, G, w1, loads, S_T, receptance_at = _run_setup(theta, model, ctx, run)
    fgrid = jnp.linspace(1.0, jnp.minimum(2.0 * ctx.noise_bw, 0.5 * run.fs), n_grid)
    e1, e2 = MESH_ELEMENT["mesh1"], MESH_ELEMENT["mesh2"]

    def one(f):
        h = _la.solve(receptance_at(TWO_PI * f), jnp.zeros(8).at[0].set(1.0) + 0j)
        return jnp.stack([G[e1] @ h, G[e2] @ h])

    Hd = jax.vmap(one)(fgrid)
    y = jnp.abs(Hd) ** 2  # (n, 2)
    y = y * S_T(fgrid)[:, None]
    var_bb = jnp.sum(0.5 * (y[1:] + y[:-1]) * jnp.diff(fgrid)[:, None], axis=0)
    orders, A, B, te = tone_table(theta, ctx, c, d, run, G, loads)
    wk = line_orders(ctx, orders) * w1

    def tone(w, Ak, Bk, tek):
        x = _la.solve(receptance_at(w), Ak + 1j * w * Bk)
        return jnp.stack([G[e1] @ x, G[e2] @ x]) - tek

    dx = jax.vmap(tone)(wk, A, B, te)
    var_t = 0.5 * jnp.sum(jnp.abs(dx) ** 2, axis=0)
    cm = jnp.stack([c[e1], c[e2]])
    return jnp.stack([loads[e1], loads[e2]]), cm * jnp.sqrt(var_bb + var_t)


def run_psd(theta: Theta, model, ctx: Context, run: RunData):
    """Expected Welch PSD (n_f, n_ch) of the run's channels under the model `theta` (see the module docstring),
    times the run's correction `run.mult` (ones unless a simulated extension was accepted)."""
    J, c, d, G, w1, loads, S_T, receptance_at = _run_setup(theta, model, ctx, run)

    # --- broadband response ---
    freqs = run.freqs
    out_dofs = jnp.asarray(run.out_dofs)

    def bb(f):
        omega = TWO_PI * f
        Z = receptance_at(omega)
        h = _la.solve(Z, jnp.zeros(8).at[0].set(1.0) + 0j)
        return h[out_dofs], omega

    h, omega = jax.vmap(bb)(freqs)
    q = jnp.stack([jnp.where(v, 1.0, 0.0) for v in run.velocity])
    qfac = q[None, :] * omega[:, None] ** 2 + (1.0 - q[None, :])
    S = jnp.abs(h) ** 2 * qfac * S_T(freqs)[:, None]

    # --- tonal lines ---
    orders, A, B, te = tone_table(theta, ctx, c, d, run, G, loads)
    wk = line_orders(ctx, orders) * w1

    A = _msv_coupled_forces(theta, ctx, c, orders, A, B, te, wk, receptance_at, G)

    def tone(w, Ak, Bk):
        return _la.solve(receptance_at(w), Ak + 1j * w * Bk)[out_dofs]

    x = jax.vmap(tone)(wk, A, B)  # (n_k, n_ch)
    amp2 = jnp.abs(x) ** 2 * (q[None, :] * wk[:, None] ** 2 + (1.0 - q[None, :]))
    fk = wk / TWO_PI
    # every line is an order of the rotor speed, so its phase wanders with o·θ̃ (the rotor-speed fluctuation of the
    # tangent model, held only by the bench load): the Welch-expected line shape (as freqresp._wandering_lines)
    T_seg = run.nperseg / run.fs
    tau = jnp.arange(LINE_LAGS + 1) * (T_seg / LINE_LAGS)
    e_rot = jnp.zeros(8).at[0].set(1.0) + 0j

    def rotor_h(omega):
        return _la.solve(receptance_at(omega), e_rot)[0]

    Dth = angle_structure(rotor_h, S_T, ctx.noise_bw, tau, run.record_s)
    S = S + windowed_line_psd_uniform(freqs[0], freqs.shape[0], fk, wk / w1, Dth, T_seg, 0.5 * amp2)
    return S * run.mult + _floor(theta, run)


def _floor(theta: Theta, run: RunData):
    """(1, n_ch) white sensor floors of the run (the measurement chain; added after the unit's model)."""
    n_ch = len(run.out_dofs)
    if theta.log_floor.size == 0:
        return jnp.zeros((1, n_ch))
    return jnp.exp(theta.log_floor[run.index, :n_ch])[None, :]


