"""Frequency-domain model of the drive unit: the steady-state response PSD of the linear(ised) model.

For a linear model M q̈ + D q̇ + C q = b T(t), driven by broadband motor-torque noise of one-sided PSD S_T, the
steady-state response is exact in the frequency domain (docs/physics.md §5):

    H(ω) = (C − ω² M + iω D)⁻¹ b,        S_y(f) = |s(ω) H_j(ω)|² S_T(f),

with s = iω for an angular-velocity channel and s = 1 for an angle channel, and S_T = RMS² / bandwidth below the
noise bandwidth (zero above). The known order excitations (`tonal_forcing`) add lines: a force phasor F at f₀ gives
the response phasor Y = s H̃(ω₀) F (H̃ the full receptance), a sinusoid of power |Y|²/2.

**How a Welch estimate sees this.** A Welch PSD with a Hann window of segment length N (bin df = fs/N) is, in
expectation, the true PSD convolved with the window's spectral kernel

    K(u) = (8/3) [½ sinc(u) + ¼ sinc(u − 1) + ¼ sinc(u + 1)]²,      u = (f − ν)/df,   ∫ K du = 1,

(the large-N form of |W(f)|² / (fs Σw²); `sinc` normalised). A tone of power A²/2 therefore shows as the line
(A²/2) K((f − f₀)/df)/df — its bins sum to the tone's power for any f₀ (Poisson summation: K is band-limited), which a
"power/df in the nearest bin" line only does when f₀ sits on a bin. Broadband resonances narrower than a few bins
(2ζf ≲ df) are smoothed by the same kernel: `PsdPlan` integrates S_y against K on a fine grid for those bins, so the
model matches a Welch estimate in expectation — the level of an unresolved peak still carries its damping (its area
scales with 1/ζ). `response_psd(..., df_hz=None)` gives the plain PSD at `freqs_hz` and puts each tone in its
nearest bin (power/spacing).

Linearisation (`linearized`): a model without nonlinear sections uses its M, C, D; with `[freewheel_law]`,
`[backlash]` or `[mesh_variation]` the tangent stiffness and damping of each element are taken at its static load
(freewheel law tangent at the static twist, backlash contact state, mesh stiffness averaged over a mesh cycle) from
the element laws of `model/elements.py`. The bench load damping b (`load_damping`) of the operating point acts on
the sprocket.

Everything here is pure JAX, float64, jit-able and differentiable in every array of the model; frequencies are
batched (no Python loop over frequencies). Works on any model of the protocol (`model_matrices`, `dof_names`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import linalg as _la
from . import measurement_chain as _mc
from .model.drive_unit import (
    DOFS,
    ELEMENTS,
    DriveUnit,
    coupling_matrix,
    dof_names,
    load_damping,
    model_matrices,
    static_element_loads,
)

TWO_PI = 2.0 * math.pi
QUANTITIES = ("angular_velocity", "angle")
# Hann kernel: adjacent-bin correlation of Welch |X|² estimates, ρ_k = |Σ w² e^{-2πikn/N}|² / (Σ w²)²:
# ρ_1 = (1/4 / 3/8)² = 4/9, ρ_2 = (1/16 / 3/8)² = 1/36. Effective bins per independent observation 1 + 2Σρ_k.
HANN_BIN_CORRELATION = 1.0 + 2.0 * (4.0 / 9.0 + 1.0 / 36.0)
# Pinion of each line-of-action element: (DOF index, teeth key) — the mesh order is z_p × pinion speed.
_PINION = {"mesh1": (1, "pinion1"), "mesh2": (3, "pinion2"), "chain": (6, "chainring")}
_N_CYCLE = 32  # samples per mesh cycle for the harmonics of the mesh force (up to harmonic 15)


# --- the Hann kernel -----------------------------------------------------------------------------------------------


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
    ratio = jnp.where(small, L * jnp.cos(L * x) / jnp.where(small, jnp.cos(x), 1.0), jnp.sin(L * x) / jnp.where(small, 1.0, s))
    return ratio * jnp.exp(-1j * x * (L - 1))


def welch_line_kernel(nu, L, fs):
    """|W(ν)|² / (f_s Σ w²) [1/Hz] for the periodic Hann window of length L (scipy's Welch window), exact for finite
    L: a sinusoid of amplitude a at f_k gives the expected one-sided Welch density (a²/2)·kernel(f − f_k) (+ its
    image at f + f_k). `hann_kernel` is its large-L form in bin units (kernel = hann_kernel(ν L/f_s) L/f_s)."""
    d = fs / L
    W = 0.5 * _dirichlet(nu, L, fs) - 0.25 * _dirichlet(nu - d, L, fs) - 0.25 * _dirichlet(nu + d, L, fs)
    sum_w2 = 3.0 * L / 8.0
    return jnp.abs(W) ** 2 / (fs * sum_w2)


def _hann_kernel_np(u):
    u = np.asarray(u, dtype=float)
    w = 0.5 * np.sinc(u) + 0.25 * np.sinc(u - 1.0) + 0.25 * np.sinc(u + 1.0)
    return (8.0 / 3.0) * w * w


# --- linearisation ---------------------------------------------------------------------------------------------------


def _has_nonlinear_sections(model) -> bool:
    return isinstance(model, DriveUnit) and any(
        getattr(model, f, None) is not None for f in ("backlash", "mesh_variation", "freewheel_law")
    )


def _dof_index(model, name: str) -> int:
    if isinstance(model, DriveUnit):
        return DOFS.index(name)
    if hasattr(model, "output_dof_index"):
        return int(model.output_dof_index(name))
    return tuple(dof_names(model)).index(name)


def _cycle_angles(model, mesh: str):
    """Pinion angles spanning one mesh cycle (tooth pitch 2π/z_p) [rad], shape (_N_CYCLE,)."""
    z = getattr(model.teeth, _PINION[mesh][1])
    return jnp.arange(_N_CYCLE, dtype=jnp.float64) * (TWO_PI / z / _N_CYCLE)


def static_deflections(model: DriveUnit, motor_torque_Nm) -> Float[Array, " 7"]:
    """Static deflection of each element under the mean motor torque [rad or m], element order.

    Each element's load follows from the torque balance of the chain (`static_element_loads`); its law is inverted
    (cycle-averaged force for a mesh with `[mesh_variation]`). Linear elements: load / stiffness.
    """
    from .model import elements as el

    loads = static_element_loads(model, motor_torque_Nm)
    out = []
    for k, name in enumerate(ELEMENTS):
        stiff = getattr(model.stiffness, name)
        scale = jnp.abs(loads[k]) / stiff + 1e-12
        if name in _PINION:
            th = _cycle_angles(model, name)

            def fmean(d, name=name, th=th):
                return jnp.mean(el.mesh_force(model, name, d, 0.0, th))

            if model.backlash is None and model.mesh_variation is None:
                out.append(loads[k] / stiff)
            else:
                out.append(el.invert_monotone(fmean, loads[k], scale))
        else:
            if name == "freewheel" and model.freewheel_law is not None:
                out.append(el.invert_monotone(lambda x: el.shaft_torque(model, "freewheel", x, 0.0), loads[k], scale))
            else:
                out.append(loads[k] / stiff)
    return jnp.stack(out)


def element_tangents(model: DriveUnit, motor_torque_Nm) -> tuple[Float[Array, " 7"], Float[Array, " 7"]]:
    """Tangent stiffness ∂F/∂δ and tangent damping ∂F/∂δ̇ of each element at its static load, element order.

    Meshes: averaged over one mesh cycle (mean stiffness of a varying mesh; contact state of a backlash mesh).
    """
    from .model import elements as el

    delta0 = static_deflections(model, motor_torque_Nm)
    ks, ds = [], []
    for k, name in enumerate(ELEMENTS):
        d0 = delta0[k]
        if name in _PINION:
            th = _cycle_angles(model, name)
            kf = jax.grad(lambda d: jnp.mean(el.mesh_force(model, name, d, 0.0, th)))(d0)
            df = jax.grad(lambda v: jnp.mean(el.mesh_force(model, name, d0, v, th)))(jnp.zeros(()))
        else:
            kf = jax.grad(lambda x: el.shaft_torque(model, name, x, 0.0))(d0)
            df = jax.grad(lambda v: el.shaft_torque(model, name, d0, v))(jnp.zeros(()))
        ks.append(kf)
        ds.append(df)
    return jnp.stack(ks), jnp.stack(ds)


def linearized(model, motor_torque_Nm, rotor_speed_rpm=None):
    """Tangent matrices (M, C_t, D_t) of `model` at the static load of the motor torque.

    **Arguments:**
    - `model`: a `DriveUnit` or any model of the protocol (`model_matrices`).
    - `motor_torque_Nm`: mean motor torque T_in [N m].
    - `rotor_speed_rpm`: mean rotor speed [rpm]; when given, the bench load damping b = T_in G²/ω₁ of that operating
      point is added on the sprocket (`load_damping`), so D_t is the damping of the run.

    **Returns:** `(M, C_t, D_t)`, each (N, N) [SI]. Without nonlinear sections these are the model's M, C, D; with
    `[freewheel_law]`, `[backlash]` or `[mesh_variation]`, C_t = Gᵀ diag(∂F/∂δ) G and D_t = Gᵀ diag(∂F/∂δ̇) G at the
    static deflections (docs/physics.md §2). An extended model may define `model.linearized(motor_torque_Nm)`.
    """
    if hasattr(model, "linearized") and not isinstance(model, DriveUnit):
        M, C, D = model.linearized(motor_torque_Nm)
    elif _has_nonlinear_sections(model):
        G = coupling_matrix(model)
        k_t, d_t = element_tangents(model, motor_torque_Nm)
        M = jnp.diag(jnp.diag(model_matrices(model)[0]))
        C = G.T @ (k_t[:, None] * G)
        D = G.T @ (d_t[:, None] * G)
    else:
        M, C, D = model_matrices(model)
    if rotor_speed_rpm is not None:
        omega1 = jnp.asarray(rotor_speed_rpm, dtype=jnp.float64) * (TWO_PI / 60.0)
        b = load_damping(model, motor_torque_Nm, omega1)
        j = _dof_index(model, "sprocket")
        D = D.at[j, j].add(b)
    return M, C, D


# --- known tonal excitations ------------------------------------------------------------------------------------------


def _coupling_vector(model, element: str) -> Float[Array, " N"]:
    """g_e with δ_e = g_eᵀ q (a method `coupling_vector(name)` of an extended model, else the 8-DOF row)."""
    if hasattr(model, "coupling_vector"):
        return model.coupling_vector(element)
    return coupling_matrix(model)[ELEMENTS.index(element)]


def _pinion_speeds(model, rotor_speed) -> dict[str, Float[Array, ""]]:
    t = model.teeth
    s1 = t.pinion1 / t.wheel1
    s2 = s1 * t.pinion2 / t.wheel2
    return {"mesh1": rotor_speed, "mesh2": rotor_speed * s1, "chain": rotor_speed * s2}


def _mesh_force_harmonics(model, mesh: str, delta0, pinion_speed, n_harm: int):
    """Phasors F_h (h = 1..n_harm) of the line-of-action force under rigid rotation at the static deflection.

    F(θ) = mesh_force(δ₀ − e(φ_p), −ė(φ_p), φ_p) over one mesh cycle θ = z φ_p: transmission error (c e + d ė),
    mesh-stiffness variation (Δc(θ) δ₀) and backlash act coherently. Phasor convention x(t) = Re(X e^{iωt}).
    """
    from .model import elements as el
    from .model import excitation as ex

    z = getattr(model.teeth, _PINION[mesh][1])
    phi = jnp.arange(_N_CYCLE, dtype=jnp.float64) * (TWO_PI / z / _N_CYCLE)
    e = ex.transmission_error(model, mesh, phi)
    edot = ex.transmission_error_rate(model, mesh, phi, pinion_speed)
    F = el.mesh_force(model, mesh, delta0 - e, -edot, phi)
    h = jnp.arange(1, n_harm + 1, dtype=jnp.float64)
    theta = z * phi
    basis = jnp.exp(-1j * jnp.multiply.outer(h, theta))  # (H, K)
    return 2.0 * (basis @ F.astype(jnp.complex128)) / _N_CYCLE


def te_line_coefficients(c, d, amps, g):
    """The lines of a linear mesh's static transmission error e = Σ_h a_h sin(h z φ_p), in the A + iωB form of the
    project's tone tables (used by this module and by the diagnosis's extended model).

    The restoring force −g(c δ + d δ̇) with δ = gᵀq − e forces the DOFs with g (c + iωd) E_h, E_h = −i a_h the TE
    phasor (sin convention, x(t) = Re(X e^{iωt})): A_h = c E_h g, B_h = d E_h g.

    **Arguments:** `c` [N/m], `d` [N s/m]: mesh stiffness and damping; `amps` (H,): a_h [m]; `g` (N,): the mesh's
    coupling vector. **Returns:** `(A (H, N), B (H, N), E (H,))` complex.
    """
    E = -1j * jnp.asarray(amps, dtype=jnp.float64)
    g = jnp.asarray(g).astype(jnp.complex128)
    return (c * E)[:, None] * g[None, :], (d * E)[:, None] * g[None, :], E


def order1_forcing(motor_torque_Nm, order1_rel):
    """Phasor of the first rotor order's torque T_in · rel · sin(φ₁) on the rotor [N m] (sin convention: −i T rel)."""
    return -1j * motor_torque_Nm * order1_rel


def dynamic_stiffness(M, C, D, omega):
    """Z(ω) = C − ω²M + iωD (complex) for one ω, or for a batch ω (n,) → (n, N, N); C may be complex (an element
    with a frequency-dependent stiffness, e.g. bearings condensed into a mesh)."""
    omega = jnp.asarray(omega)
    if omega.ndim == 0:
        return C - omega**2 * M + 1j * omega * D
    return (C[None] - (omega**2)[:, None, None] * M[None]) + 1j * omega[:, None, None] * D[None]


def known_tone_table(*, g, c, d, te_amps, n_harm, chain_polygon, order1_rel, motor_torque, e_rotor):
    """The design's known order excitations as one tone table in the A + iωB form: the force phasor of line k at its
    angular frequency ω_k is F_k = A_k + iω_k B_k on the DOFs. The one table behind the fit's lines (`tonal_forcing`
    of a linear model) and the diagnosis's (`diagnosis.fdmodel.tone_table`, which adds its candidates' lines).

    Lines, in order: rotor order 1 (`order1_forcing`), the static transmission error of mesh1 and of mesh2 at
    harmonics h = 1 … n_harm[mesh] of its tooth order (`te_line_coefficients`; amplitudes beyond the design's list
    are 0), the chain polygon at the chainring tooth order.

    **Arguments** (keyword-only): `g`, `c`, `d`: dicts over `"mesh1"`, `"mesh2"`, `"chain"` of the coupling vector
    (N,), the stiffness [N/m] and the damping [N s/m]; `te_amps`: dict over the two meshes of the design's TE
    amplitudes (H_design,) [m]; `n_harm`: dict over the two meshes of the harmonics modelled; `chain_polygon` [m];
    `order1_rel` [-]; `motor_torque` T_in [N m]; `e_rotor` (N,): the rotor's unit vector.

    **Returns:** `(keys, A (n_k, N), B (n_k, N), te (n_k, 2))`: `keys` static, `1.0` for rotor order 1 and
    `(mesh, h)` for the mesh and chain lines; `te` the TE phasors on (mesh1, mesh2) [m] (zero for other lines).
    """
    e_rotor = jnp.asarray(e_rotor).astype(jnp.complex128)
    N = e_rotor.shape[0]
    keys = [1.0]
    A = [(order1_forcing(motor_torque, order1_rel) * e_rotor)[None]]
    B = [jnp.zeros((1, N), dtype=jnp.complex128)]
    te = [jnp.zeros((1, 2), dtype=jnp.complex128)]
    for s_, mesh in enumerate(("mesh1", "mesh2")):
        H = int(n_harm[mesh])
        amps = jnp.atleast_1d(jnp.asarray(te_amps[mesh], dtype=jnp.float64))
        a = jnp.zeros(H).at[: min(H, amps.shape[0])].set(amps[:H])
        A_m, B_m, E_m = te_line_coefficients(c[mesh], d[mesh], a, g[mesh])
        keys += [(mesh, h) for h in range(1, H + 1)]
        A.append(A_m)
        B.append(B_m)
        te.append(jnp.zeros((H, 2), dtype=jnp.complex128).at[:, s_].set(E_m))
    A_c, B_c, _ = te_line_coefficients(c["chain"], d["chain"], jnp.atleast_1d(chain_polygon), g["chain"])
    keys.append(("chain", 1))
    A.append(A_c)
    B.append(B_c)
    te.append(jnp.zeros((1, 2), dtype=jnp.complex128))
    return keys, jnp.concatenate(A), jnp.concatenate(B), jnp.concatenate(te)


def tonal_forcing(model, motor_torque_Nm, rotor_speed_rad_s, *, n_mesh_harmonics: int | None = None):
    """Known order excitations as complex force phasors on the DOFs (convention f(t) = Re(F e^{i2πft})).

    - rotor order 1: torque T_in · `rotor_order1_torque_rel` on the rotor;
    - per mesh (mesh1, mesh2) and harmonic h of its tooth order: the periodic part of the line-of-action force under
      rigid rotation, F_h, acting as −g F_h along the mesh coupling vector g — the transmission error c·e + d·ė, and,
      with `[mesh_variation]`, Δc(t)·δ_static; with `[backlash]` the contact law itself;
    - chain polygon at the chainring tooth order likewise;
    - `[torque_ripple]`: each ripple order A_k on the rotor.

    **Arguments:**
    - `motor_torque_Nm`: mean motor torque [N m]; `rotor_speed_rad_s`: mean rotor speed ω₁ [rad/s].
    - `n_mesh_harmonics`: harmonics per mesh (default: as many as the design lists transmission-error amplitudes,
      at least 2 with `[mesh_variation]`).

    **Returns:** list of `(name, frequency_hz, F (N,) complex)`; its length is static (jit-safe).
    """
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    N = len(dof_names(model))
    rotor = _dof_index(model, "rotor")
    out = []
    e_rot = jnp.zeros(N, dtype=jnp.complex128).at[rotor].set(1.0)
    speeds = _pinion_speeds(model, w1)
    nonlinear = _has_nonlinear_sections(model)
    if not nonlinear:
        ex = model.excitation
        n_harm = {m: (n_mesh_harmonics if n_mesh_harmonics is not None
                      else getattr(ex, f"transmission_error_{m}_m").shape[0]) for m in ("mesh1", "mesh2")}
        meshes = ("mesh1", "mesh2", "chain")
        keys, A, B, _ = known_tone_table(
            g={m: _coupling_vector(model, m) for m in meshes}, c={m: getattr(model.stiffness, m) for m in meshes},
            d={m: getattr(model.damping, m) for m in meshes},
            te_amps={m: getattr(ex, f"transmission_error_{m}_m") for m in ("mesh1", "mesh2")}, n_harm=n_harm,
            chain_polygon=ex.chain_polygon_m, order1_rel=ex.rotor_order1_torque_rel, motor_torque=T, e_rotor=e_rot,
        )
        for k, key in enumerate(keys):
            if key == 1.0:
                name, w = "rotor order 1", w1
            else:
                mesh, h = key
                name = f"{'chain' if mesh == 'chain' else mesh} x{h}"
                w = h * getattr(model.teeth, _PINION[mesh][1]) * speeds[mesh]
            out.append((name, w / TWO_PI, A[k] + 1j * w * B[k]))
    else:
        out.append(("rotor order 1", w1 / TWO_PI, e_rot * order1_forcing(T, model.excitation.rotor_order1_torque_rel)))
    delta0 = static_deflections(model, T) if nonlinear else None
    for mesh in ("mesh1", "mesh2", "chain") if nonlinear else ():
        z = getattr(model.teeth, _PINION[mesh][1])
        if mesh == "chain":
            n_h = 1
        else:
            n_h = getattr(model.excitation, f"transmission_error_{mesh}_m").shape[0]
            if nonlinear and model.mesh_variation is not None:
                n_h = max(n_h, 2)
        if n_mesh_harmonics is not None and mesh != "chain":
            n_h = n_mesh_harmonics
        g = _coupling_vector(model, mesh).astype(jnp.complex128)
        Fh = -_mesh_force_harmonics(model, mesh, delta0[ELEMENTS.index(mesh)], speeds[mesh], n_h)  # force −g F
        label = "chain x" if mesh == "chain" else f"{mesh} x"
        for h in range(n_h):
            out.append((f"{label}{h + 1}", (h + 1) * z * speeds[mesh] / TWO_PI, g * Fh[h]))
    tr = getattr(model, "torque_ripple", None)
    if tr is not None:
        for k in range(tr.orders.shape[0]):
            amp = tr.amplitude_Nm[k] * jnp.exp(1j * tr.phase_rad[k]) * -1j  # A sin(nφ + ψ)
            out.append((f"ripple order {k}", tr.orders[k] * w1 / TWO_PI, e_rot * amp))
    return out


# --- the response PSD -------------------------------------------------------------------------------------------------


def _receptance(M, C, D, omega, rhs):
    """X(ω) = (C − ω²M + iωD)⁻¹ rhs for a batch of ω (n,) and rhs (n, N) or (N,): returns (n, N) complex."""
    A = dynamic_stiffness(M.astype(jnp.complex128), C.astype(jnp.complex128), D.astype(jnp.complex128), omega)
    rhs = jnp.broadcast_to(rhs.astype(jnp.complex128), (omega.shape[0], A.shape[-1]))
    return _la.solve(A, rhs)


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


def _noise_psd(model, f, noise=None):
    """One-sided motor-torque noise PSD S_T(f) [N² m²/Hz]: RMS²/bandwidth below the bandwidth and 0 above, or with
    `noise` = (ln g, ln(f_c/B), ln n) the fitted excitation shape of the measurement chain
    (`measurement_chain.motor_noise_psd`)."""
    ex = model.excitation
    return _mc.motor_noise_psd(ex.motor_torque_noise_Nm, ex.noise_bandwidth_hz, f, noise)


@dataclass(frozen=True)
class PsdPlan:
    """Static evaluation plan of a Welch-consistent model PSD on a grid of bins (built once, outside jit).

    **Fields:**
    - `freqs_hz` (n_b,): bin frequencies; `df_hz`: Welch bin width fs/nperseg (None: no window smoothing).
    - `nodes_hz` (n_n,): frequencies where H is evaluated (all > 0).
    - `index` (n_b, J), `weight` (n_b, J): bin b is Σ_j weight[b, j] S(nodes[index[b, j]]) (weights sum to 1).
    - `line_shape`: `"hann"` (Welch leakage of a tone) or `"bin"` (power/df in the nearest bin).
    - `phase_noise`, `record_s`: with a record length [s] (and `line_shape="hann"`), the order lines are spread as the
      rotor-speed fluctuation of the linearised model spreads them (`_wandering_lines`); None: fixed-frequency
      lines.
    """

    freqs_hz: np.ndarray
    df_hz: float | None
    nodes_hz: np.ndarray
    index: np.ndarray
    weight: np.ndarray
    line_shape: str = "hann"
    phase_noise: bool = True
    record_s: float | None = None


# --- order lines under speed fluctuation ----------------------------------------------------------------------------

_TAU_PER_SEGMENT = 64  # lag samples per Welch segment length: the line shape is exact to ±32 bins around the line
_N_WANDER_GRID = 600  # log-spaced frequencies for the rotor-angle structure function


def _hann_autocorrelation(m: int) -> np.ndarray:
    """Normalised autocorrelation c(s) of a Hann window at the lags s = j/m of its length, j = 0 … m (c(0) = 1):
    the lag-domain form of `hann_kernel` (K(u) = ∫ c(s) e^{−2πius} ds)."""
    n = 256 * m
    w = np.sin(np.pi * (np.arange(n) + 0.5) / n) ** 2
    c = np.asarray([np.dot(w[: n - j * 256], w[j * 256 :]) for j in range(m + 1)])
    return c / c[0]


_HANN_AC = _hann_autocorrelation(_TAU_PER_SEGMENT)


def wander_grid(noise_bandwidth_hz):
    """Log-spaced frequencies 10⁻⁵ B … B [Hz] on which the rotor-angle structure function is integrated."""
    B = noise_bandwidth_hz
    return jnp.exp(jnp.linspace(jnp.log(1e-5 * B), jnp.log(B), _N_WANDER_GRID))


def structure_from_angle_psd(fg, S, tau, record_s=None):
    """D_θ(τ) = ∫ S_θ(f) · 2(1 − cos 2πfτ) df [rad²] at the lags `tau` (n,) [s] from a one-sided angle PSD `S` on the
    grid `fg` (`wander_grid`), trapezoid. Speed components slower than the record (`record_s`) are part of the
    measured mean speed, which places the lines, so S_θ is high-passed at 1/record_s (first order,
    (f/f_r)²/(1 + (f/f_r)²)); this also stands for a record that starts from a steady speed."""
    if record_s is not None:
        x2 = (fg * record_s) ** 2
        S = S * x2 / (1.0 + x2)
    wg = TWO_PI * fg
    integrand = S[None, :] * 2.0 * (1.0 - jnp.cos(wg[None, :] * tau[:, None]))  # (n, n_g)
    dfg = jnp.diff(fg)
    return jnp.sum(0.5 * (integrand[:, 1:] + integrand[:, :-1]) * dfg[None, :], axis=1)


_HANN_AC_BY_M = {_TAU_PER_SEGMENT: _HANN_AC}


def hann_autocorrelation(m: int) -> np.ndarray:
    """`_hann_autocorrelation(m)`, cached per m."""
    if m not in _HANN_AC_BY_M:
        _HANN_AC_BY_M[m] = _hann_autocorrelation(m)
    return _HANN_AC_BY_M[m]


def lag_line_weights(order, Dth, T):
    """Lags τ_j = j T/m (j = 0 … m, T the Welch segment length [s]) and the (L, m+1) weights of the Welch-expected
    wandering line, w_j c(τ_j/T) exp(−o² D_θ(τ_j)/2) (trapezoid: τ = 0 once, ±τ_j twice), so that the line shape at
    an offset ν is Σ_j weight_j cos(2πντ_j). `Dth` (m+1,) is D_θ at those lags (m = len(Dth) − 1, by default
    `_TAU_PER_SEGMENT`), `order` (L,) the line orders."""
    m = Dth.shape[0] - 1
    tau = jnp.arange(m + 1) * (T / m)
    wts = jnp.full(m + 1, 2.0).at[0].set(1.0) * (T / m)
    g = jnp.asarray(hann_autocorrelation(m))[None, :] * jnp.exp(-0.5 * (order[:, None] ** 2) * Dth[None, :])  # (L, m+1)
    return tau, g * wts[None, :]


def angle_structure(rotor_receptance, S_T_of, noise_bandwidth_hz, tau, record_s=None):
    """D_θ(τ) [rad²] at the lags `tau` (n,) [s] of the rotor angle driven by the motor-torque noise, from any model's
    rotor receptance: `rotor_receptance(ω)` the rotor angle per unit rotor torque (vmappable), `S_T_of(f)` the
    motor-noise PSD [N² m²/Hz]; integrated on `wander_grid` by `structure_from_angle_psd` (high-passed at
    1/`record_s`). The one implementation behind the fit's and the diagnosis's line wander."""
    fg = wander_grid(noise_bandwidth_hz)
    h = jax.vmap(rotor_receptance)(TWO_PI * fg)
    return structure_from_angle_psd(fg, jnp.abs(h) ** 2 * S_T_of(fg), tau, record_s)


def rotor_angle_structure(model, M, C, D, tau, *, record_s=None, noise=None):
    """Structure function D_θ(τ) = E[(θ̃(t+τ) − θ̃(t))²] of the rotor-angle fluctuation θ̃ driven by the motor-torque
    noise [rad²], for lags `tau` (n,) [s], with S_θ = |H_rotor(ω)|² S_T the one-sided angle PSD of the linearised
    model (H the rotor angle per unit rotor torque; the rigid-body mode held by the bench load makes S_θ ∝ 1/f² at
    low frequency: the speed wanders and the phase of every order line diffuses). See `structure_from_angle_psd`."""
    N = M.shape[0]
    r = _dof_index(model, "rotor")
    b = jnp.zeros(N).at[r].set(1.0)

    def rotor_h(omega):  # angle per unit torque
        return _receptance(M, C, D, omega[None], b)[0, r]

    return angle_structure(rotor_h, lambda f: _noise_psd(model, f, noise), model.excitation.noise_bandwidth_hz, tau,
                           record_s)


def _wandering_lines(model, M, C, D, f, f0, order, df, power, record_s=None, noise=None):
    """(n_b, n_ch) Welch-expected PSD of order lines of mean-square `power` (L, n_ch) whose phase follows o·θ̃(t).

    For a line A cos(2πf₀t + o θ̃(t)) with Gaussian θ̃ the autocorrelation is (A²/2) cos(2πf₀τ) exp(−o² D_θ(τ)/2);
    a Welch (Hann) estimate sees it multiplied by the window autocorrelation c(τ/T), T = 1/df, so the expected line is
    (A²/2) ∫ c(τ/T) exp(−o² D_θ(τ)/2) cos(2π(f − f₀)τ) dτ (+ its negative-frequency image). Without speed
    fluctuation (D_θ = 0) this is exactly the Hann kernel K((f − f₀)/df)/df; with it, the line keeps its power and
    spreads into skirts whose width grows with the order and with the speed wander (light bench load).

    The lags are sampled at T/m, which makes the computed shape periodic in m·df: it is evaluated only on the bins
    within ±m/2 bins of each line (and of its image), found by `searchsorted`, and scattered into the bins.
    """
    m = _TAU_PER_SEGMENT
    T = 1.0 / df
    tau = jnp.arange(m + 1) * (T / m)  # 0 … T
    Dth = rotor_angle_structure(model, M, C, D, tau[1:], record_s=record_s, noise=noise)
    Dth = jnp.concatenate([jnp.zeros(1), Dth])
    return windowed_line_psd(f, f0, order, Dth, T, power)


def windowed_line_psd(f, f0, order, Dth, T, power):
    """(n_b, n_ch) sum over the L lines at `f0` (L,) [Hz], of orders `order` (L,) and mean-square `power` (L, n_ch),
    of their Welch-expected wandering shapes (`lag_line_weights` with the structure function `Dth` (m+1,) at the
    lags j T/m, T the segment length [s]) on the sorted bin frequencies `f` (n_b,). Each line (and its
    negative-frequency image) is evaluated only on the bins within ±m/2 bins of it (the lag sampling makes the
    shape periodic beyond), found by `searchsorted`, and scattered into the bins: O(L m²) whatever n_b."""
    m = _TAU_PER_SEGMENT
    tau, gw = lag_line_weights(order, Dth, T)  # (L, m+1)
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


def windowed_line_psd_uniform(f_first, n_b, f0, order, Dth, T, power):
    """`windowed_line_psd` on the uniform grid f_k = f_first + k/T, k = 0 … n_b − 1 (Welch bins of a segment T
    long): the lag sum becomes two matrix products. With the line at bin position p = (f₀ − f_first)T, the m+1 bins
    k = k₀ + i around it (k₀ = ⌈p − m/2⌉) sit at ν_i = (i − δ)/T, δ = p − k₀, and 2πν_iτ_j = 2π(i − δ)j/m, so
    Σ_j w_j cos(2πν_iτ_j) = Σ_j (w_j cos 2πδj/m) cos 2πij/m + (w_j sin 2πδj/m) sin 2πij/m: O(L m) transcendental
    functions instead of O(L m²). `Dth` (m+1,) fixes m (any even m; the support is ±m/2 bins)."""
    m = Dth.shape[0] - 1
    tau, gw = lag_line_weights(order, Dth, T)  # (L, m+1)
    j = jnp.arange(m + 1, dtype=jnp.float64)
    ii = jnp.arange(m + 1)
    Cm = jnp.cos(TWO_PI * jnp.outer(j, j) / m)  # (i, j)
    Sm = jnp.sin(TWO_PI * jnp.outer(j, j) / m)
    out = jnp.zeros((n_b, power.shape[1]), dtype=power.dtype)
    for centre in (f0, -f0):  # the line and its negative-frequency image
        p = (centre - f_first) * T
        k0 = jax.lax.stop_gradient(jnp.ceil(p - 0.5 * m))
        delta = p - k0  # (L,)
        ph = TWO_PI * delta[:, None] * j[None, :] / m
        val = (gw * jnp.cos(ph)) @ Cm.T + (gw * jnp.sin(ph)) @ Sm.T  # (L, m+1) over i
        ib = k0.astype(jnp.int32)[:, None] + ii[None, :]
        ok = (ib >= 0) & (ib < n_b) & (jnp.abs(ii[None, :] - delta[:, None]) < 0.5 * m)
        ibc = jnp.clip(ib, 0, n_b - 1)
        val = jnp.where(ok, val, 0.0)
        contrib = val[:, :, None] * power[:, None, :]
        out = out.at[ibc.reshape(-1)].add(contrib.reshape(-1, power.shape[1]))
    return out


def make_plan(
    freqs_hz,
    df_hz: float | None = None,
    *,
    fine_below_hz: float = 0.0,
    oversample: int = 8,
    half_width_bins: int = 4,
    line_shape: str = "hann",
    record_s: float | None = None,
) -> PsdPlan:
    """Build a `PsdPlan`: bins below `fine_below_hz` integrate S against the Hann kernel K on a grid of spacing
    df/`oversample` over ±`half_width_bins` bins (for resonances narrower than a few bins); other bins take S at the
    bin frequency (S smooth on the bin scale: the kernel's effect is second order).

    **Arguments:**
    - `freqs_hz`: bin frequencies (Welch grid, k·df) [Hz], concrete; `df_hz`: Welch bin width [Hz] or None.
    - `fine_below_hz` [Hz], `oversample` [-], `half_width_bins` [-]: the smoothing quadrature.
    - `line_shape`: `"hann"` or `"bin"`.
    """
    f = np.asarray(freqs_hz, dtype=float)
    if f.ndim != 1 or f.size == 0:
        raise ValueError("freqs_hz must be a non-empty 1-D array")
    if line_shape not in ("hann", "bin"):
        raise ValueError(f"line_shape {line_shape!r}; expected 'hann' or 'bin'")
    if df_hz is None or fine_below_hz <= 0.0:
        return PsdPlan(f, df_hz, f.copy(), np.arange(f.size)[:, None], np.ones((f.size, 1)), line_shape,
                       record_s=record_s)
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
            w = _hann_kernel_np(u) * (grid[ks - k0] > 0.0)
            index[b] = base + ks - k0
            weight[b] = w / w.sum()
    return PsdPlan(f, df_hz, np.concatenate(nodes), index, weight, line_shape, record_s=record_s)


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
):
    """Model PSD on the bins of `plan` (see `response_psd`), shape (n_b, n_ch) [(rad/s)²/Hz or rad²/Hz].

    `matrices`: optional `(M, C_t, D_t)` of the run (default `linearized(model, T, rpm)`), for per-run linearisations.
    `noise`: the measurement chain's excitation shape (ln g, ln(f_c/B), ln n) or None (the design's flat noise up to
    B); `floor`: (n_ch,) white sensor floors added to each channel [unit²/Hz] or None (see `measurement_chain`).
    """
    quantities = (quantity,) * len(dofs) if isinstance(quantity, str) else tuple(quantity)
    if len(quantities) != len(dofs):
        raise ValueError("quantity must be one string or one per DOF")
    idx = jnp.asarray([_dof_index(model, d) for d in dofs])
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    rpm = jnp.asarray(rotor_speed_rpm, dtype=jnp.float64)
    M, C, D = linearized(model, T, rpm) if matrices is None else matrices
    N = M.shape[0]
    b = jnp.zeros(N).at[_dof_index(model, "rotor")].set(1.0)
    fn = jnp.asarray(plan.nodes_hz)
    wn = TWO_PI * fn
    X = _receptance(M, C, D, wn, b)[:, idx] * _quantity_factor(quantities, wn)  # (n_n, n_ch)
    Sn = (jnp.abs(X) ** 2) * _noise_psd(model, fn, noise)[:, None]
    S = jnp.einsum("bj,bjc->bc", jnp.asarray(plan.weight), Sn[jnp.asarray(plan.index)])
    if include_tones:
        S = S + _tone_psd(model, T, rpm, plan, idx, quantities, M, C, D, noise)
    if floor is not None:
        S = S + jnp.asarray(floor)[None, :]
    return S


def _tone_psd(model, T, rpm, plan: PsdPlan, idx, quantities, M, C, D, noise=None):
    f = jnp.asarray(plan.freqs_hz)
    lines = tonal_forcing(model, T, rpm * (TWO_PI / 60.0))
    if not lines:
        return jnp.zeros((f.shape[0], idx.shape[0]))
    f0 = jnp.stack([jnp.asarray(fl, dtype=jnp.float64) for _, fl, _ in lines])  # (L,)
    F = jnp.stack([Fl for _, _, Fl in lines])  # (L, N)
    w0 = TWO_PI * f0
    A = dynamic_stiffness(M.astype(jnp.complex128), C.astype(jnp.complex128), D.astype(jnp.complex128), w0)
    Y = _la.solve(A, F.astype(jnp.complex128))[:, idx] * _quantity_factor(quantities, w0)  # (L, n_ch)
    power = 0.5 * jnp.abs(Y) ** 2  # mean square of each sinusoid
    if plan.df_hz is not None:
        df = plan.df_hz
    else:
        df = float(np.median(np.diff(plan.freqs_hz))) if plan.freqs_hz.size > 1 else 1.0
    if plan.line_shape == "hann" and plan.df_hz is not None:
        if plan.phase_noise and plan.record_s is not None:
            order = f0 / (rpm / 60.0)  # every known line is an order of the rotor speed
            return _wandering_lines(model, M, C, D, f, f0, order, df, power, plan.record_s, noise)
        else:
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
    `fine_below_hz` smoothed by the kernel (module docstring). Without `df_hz`: plain S_y at `freqs_hz`, tones as
    power/spacing in the nearest bin.

    **Arguments:**
    - `model`: a `DriveUnit` or any model of the protocol.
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
    return psd_from_plan(model, motor_torque_Nm, rotor_speed_rpm, plan, tuple(dofs), quantity, include_tones)


def tone_frequencies_hz(model, rotor_speed_rpm) -> np.ndarray:
    """Frequencies of the known order lines at a rotor speed [Hz] (concrete), in `tonal_forcing` order."""
    lines = tonal_forcing(model, 0.0, float(rotor_speed_rpm) * TWO_PI / 60.0)
    return np.asarray([float(fl) for _, fl, _ in lines])


def tangent_modes(model, motor_torque_Nm=0.0, rotor_speed_rpm=None):
    """Undamped elastic eigenfrequencies [Hz] of the tangent system (M, C_t) at the static load, ascending.

    Cholesky reduction as in `modal.modes`; the rigid-body modes (`n_rigid_modes`) are dropped before the square root.
    """
    from .model.drive_unit import n_rigid_modes

    M, C, _ = linearized(model, motor_torque_Nm, None)
    L = jnp.linalg.cholesky(M)
    Li = jax.scipy.linalg.solve_triangular(L, jnp.eye(M.shape[0]), lower=True)
    A = Li @ C @ Li.T
    lam, Y = jnp.linalg.eigh(0.5 * (A + A.T))
    r = n_rigid_modes(model)
    return jnp.sqrt(jnp.maximum(lam[r:], 1e-30)) / TWO_PI, Li.T @ Y[:, r:]


__all__ = [
    "HANN_BIN_CORRELATION",
    "PsdPlan",
    "element_tangents",
    "hann_kernel",
    "linearized",
    "make_plan",
    "psd_from_plan",
    "response_psd",
    "static_deflections",
    "tangent_modes",
    "dynamic_stiffness",
    "known_tone_table",
    "order1_forcing",
    "te_line_coefficients",
    "tonal_forcing",
    "tone_frequencies_hz",
    "welch_line_kernel",
]
