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
batched (no Python loop over frequencies). Works on any `AbstractDriveModel` (`DriveUnit`, `ExtendedDriveUnit`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import linalg as _la
from . import measurement_chain as _mc
from .model.drive_unit import (
    ELEMENTS,
    dof_names,
    load_damping,
    static_element_loads,
)
from .model.elements import N_CYCLE, element_tangents, static_deflections
from .model.embd import DEFAULT_BEARING_DAMPING_RATIO as BEARING_DAMPING_RATIO

TWO_PI = 2.0 * math.pi
QUANTITIES = ("angular_velocity", "angle")
# Hann kernel: adjacent-bin correlation of Welch |X|² estimates, ρ_k = |Σ w² e^{-2πikn/N}|² / (Σ w²)²:
# ρ_1 = (1/4 / 3/8)² = 4/9, ρ_2 = (1/16 / 3/8)² = 1/36. Effective bins per independent observation 1 + 2Σρ_k.
HANN_BIN_CORRELATION = 1.0 + 2.0 * (4.0 / 9.0 + 1.0 / 36.0)
# Pinion of each line-of-action element: (DOF index, teeth key) — the mesh order is z_p × pinion speed.
_PINION = {"mesh1": (1, "pinion1"), "mesh2": (3, "pinion2"), "chain": (6, "chainring")}
# lag samples per Welch segment of the line shapes (`windowed_line_psd_uniform`): each line is modelled over
# ±LINE_LAGS/2 bins around it (high mesh harmonics at light load spread over more than ±32 bins: measured on the
# calibration units' light-load runs)
LINE_LAGS = 128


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


def _nonlinear_tones(model) -> bool:
    """Whether the tonal lines take the mesh-force harmonics of nonlinear sections at the static deflections. They
    are derived for the 8-DOF chain (its own static deflections); an eMBD model takes the linear tone table."""
    return model.drive is model and model.drive.has_nonlinear_sections()


def _dof_index(model, name: str) -> int:
    return int(model.output_dof_index(name))


def linearized(model, motor_torque_Nm, rotor_speed_rpm=None):
    """Tangent matrices (M, C_t, D_t) of `model` at the static load of the motor torque.

    **Arguments:**
    - `model`: an `AbstractDriveModel` (`DriveUnit`, `ExtendedDriveUnit`).
    - `motor_torque_Nm`: mean motor torque T_in [N m].
    - `rotor_speed_rpm`: mean rotor speed [rpm]; when given, the bench load damping b = T_in G²/ω₁ of that operating
      point is added on the sprocket (`load_damping`), so D_t is the damping of the run.

    **Returns:** `(M, C_t, D_t)`, each (N, N) [SI]. Without nonlinear sections these are the model's M, C, D; with
    `[freewheel_law]`, `[backlash]` or `[mesh_variation]`, C_t = Gᵀ diag(∂F/∂δ) G and D_t = Gᵀ diag(∂F/∂δ̇) G at the
    static deflections (docs/physics.md §2): `model.linearized`.
    """
    M, C, D = model.linearized(motor_torque_Nm)
    if rotor_speed_rpm is not None:
        omega1 = jnp.asarray(rotor_speed_rpm, dtype=jnp.float64) * (TWO_PI / 60.0)
        b = load_damping(model, motor_torque_Nm, omega1)
        j = _dof_index(model, "sprocket")
        D = D.at[j, j].add(b)
    return M, C, D


# --- known tonal excitations ------------------------------------------------------------------------------------------


def _coupling_vector(model, element: str) -> Float[Array, " N"]:
    """g_e with δ_e = g_eᵀ q (`model.coupling_vector`)."""
    return model.coupling_vector(element)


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
    phi = jnp.arange(N_CYCLE, dtype=jnp.float64) * (TWO_PI / z / N_CYCLE)
    e = ex.transmission_error(model, mesh, phi)
    edot = ex.transmission_error_rate(model, mesh, phi, pinion_speed)
    F = el.mesh_force(model, mesh, delta0 - e, -edot, phi)
    h = jnp.arange(1, n_harm + 1, dtype=jnp.float64)
    theta = z * phi
    basis = jnp.exp(-1j * jnp.multiply.outer(h, theta))  # (H, K)
    return 2.0 * (basis @ F.astype(jnp.complex128)) / N_CYCLE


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
    angular frequency ω_k is F_k = A_k + iω_k B_k on the DOFs: the linear model's part of `tone_table` (which adds
    an `Extension`'s lines, the diagnosis's candidates).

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


# --- frequency-domain extensions: the diagnosis's candidate causes ----------------------------------------------------

MESHES = ("mesh1", "mesh2")
# the mesh-stiffness variation of an extension: a smoothed rectangle (single/double tooth contact alternating over the
# mesh cycle), 4 parameters per mesh: depth (c_max − c_min)/c̄, logit of the double-contact fraction ε_α − 1, log of
# the edge width [mesh cycles], and the phase of the pattern [rad]; all its harmonics inside the band are lines
N_MSV_PARAMS = 4
# the tangent law of the freewheel extension: k(T) = k0 (1 + |T|/T_s)^FREEWHEEL_EXPONENT
FREEWHEEL_EXPONENT = 1.0
# the damping ratio of condensed lateral bearing DOFs starts at the eMBD extension's generic value (rolling-element
# bearings are lightly damped; not fitted to any data): BEARING_DAMPING_RATIO, imported from model.embd


class Extension(eqx.Module):
    """Extensions of the linear(ised) model in the frequency domain, each neutral at its default (`neutral_extension`).

    The diagnosis's candidate causes are these fields; the fit and the spectra use the neutral extension (`None`).

    **Fields:**
    - `ripple` (n_e,) complex: motor-torque phasors on the rotor at the orders `ripple_orders` (static) [N m]
      (sin convention as the design's `[torque_ripple]`; 0: no line).
    - `msv` (2, 4): per mesh the rectangle mesh-stiffness variation (`msv_harmonics`): depth [-], logit of the
      double-contact fraction [-], ln edge width [ln mesh cycles], phase [rad]; no effect at depth 0. Its force
      −α_h F₀ g at every mesh harmonic adds coherently to the transmission-error line, and the lines couple through
      the varying stiffness (Hill's harmonic balance, `_msv_coupled_forces`).
    - `freewheel_ts` [N m], `freewheel_on` (0/1): tangent freewheel stiffness k(T) = k₀ (1 + |T|/T_s) at the run's
      static freewheel torque.
    - `bearing_k` (2,) [N/m], `bearing_zeta` (2,) [-], `bearing_on` (2,) (0/1): lateral bearing stiffness and damping
      ratio per stage, condensed exactly into the mesh (`_bearing_condensed`); `lateral_mass` (4,) [kg] of
      (pinion1, wheel1, pinion2, wheel2).
    - `n_mesh_harmonics` (static): mesh harmonics modelled per mesh (at least the design's TE list).
    """

    ripple: Any
    msv: Any
    freewheel_ts: Any
    freewheel_on: Any
    bearing_k: Any
    bearing_zeta: Any
    bearing_on: Any
    lateral_mass: Any
    ripple_orders: tuple[float, ...] = eqx.field(static=True, default=())
    n_mesh_harmonics: tuple[int, int] = eqx.field(static=True, default=(3, 3))


def lateral_masses(model) -> np.ndarray:
    """Lateral masses [kg] of (pinion1, wheel1, pinion2, wheel2) for the bearing extension: m = 2J/r² (a solid disc
    of the part's inertia and pitch radius)."""
    r = model.radius
    return np.asarray([2.0 * float(getattr(model.inertia, g)) / float(getattr(r, g)) ** 2
                       for g in ("pinion1", "wheel1", "pinion2", "wheel2")])


def neutral_extension(model, ripple_orders=(), n_mesh_harmonics=None) -> Extension:
    """The neutral `Extension` of `model` (no effect): ripple lines at `ripple_orders` of amplitude 0, depth-0 mesh
    variation, freewheel and bearings off (bearings at 5e7 N/m, ζ = `BEARING_DAMPING_RATIO` when switched on)."""
    n_te = tuple(int(jnp.atleast_1d(getattr(model.excitation, f"transmission_error_{m}_m")).shape[0])
                 for m in MESHES)
    n_h = (3, 3) if n_mesh_harmonics is None else tuple(int(v) for v in n_mesh_harmonics)
    z = lambda *s: jnp.zeros(s, dtype=jnp.float64)  # noqa: E731
    return Extension(
        ripple=jnp.zeros(len(ripple_orders), dtype=jnp.complex128),
        msv=z(2, N_MSV_PARAMS),
        freewheel_ts=jnp.asarray(2.0),
        freewheel_on=z(),
        bearing_k=jnp.full((2,), 5e7),
        bearing_zeta=jnp.full((2,), BEARING_DAMPING_RATIO),
        bearing_on=z(2),
        lateral_mass=jnp.asarray(lateral_masses(model)),
        ripple_orders=tuple(float(o) for o in ripple_orders),
        n_mesh_harmonics=tuple(max(a, b) for a, b in zip(n_h, n_te, strict=True)),
    )


def msv_harmonics(p, n_harm: int):
    """Complex relative amplitudes α_h (h = 1 … n_harm) of the mesh-stiffness variation v(θ) = Re Σ α_h e^{ihθ}, θ
    the mesh phase, of the smoothed rectangle with parameters `p` (4,) (see `N_MSV_PARAMS`):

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


def _bearing_condensed(ext: Extension, s: int, c, d, omega):
    """Mesh stiffness of stage `s` with its pinion and wheel centres on bearings, the two lateral DOFs eliminated
    exactly: c_eff(ω) = 1 / (1/(c + iωd) + 1/z_p + 1/z_g), z = k_b − ω²m + iω 2ζ√(k_b m)."""
    kb = ext.bearing_k[s]
    zeta = ext.bearing_zeta[s]
    mp, mg = ext.lateral_mass[2 * s], ext.lateral_mass[2 * s + 1]
    zp = kb - omega**2 * mp + 1j * omega * 2.0 * zeta * jnp.sqrt(kb * mp)
    zg = kb - omega**2 * mg + 1j * omega * 2.0 * zeta * jnp.sqrt(kb * mg)
    return 1.0 / (1.0 / (c + 1j * omega * d) + 1.0 / zp + 1.0 / zg)


class _Operator(eqx.Module):
    """Z(ω) = C − ω²M + iωD + Σ_e Δk_e(ω) g_e g_eᵀ of one run: the model's tangent matrices with the bench load, and
    the extension's element updates (rank one each, on the element's coupling vector g_e)."""

    M: Any
    C: Any
    D: Any
    g: Any  # (3, N): freewheel, mesh1, mesh2 coupling vectors
    c: Any  # (3,) their stiffnesses [SI]
    d: Any
    fw_factor: Any
    ext: Any
    tridiagonal: bool = eqx.field(static=True, default=False)  # the model's `operator_bandwidth() == 1`

    def __call__(self, omega):
        Z = dynamic_stiffness(self.M + 0j, self.C + 0j, self.D + 0j, omega)
        if self.ext is None:
            return Z
        dk_fw = jnp.where(self.ext.freewheel_on > 0, self.c[0] * (self.fw_factor - 1.0), 0.0) + 0j
        Z = Z + dk_fw * jnp.outer(self.g[0], self.g[0])
        for s, dk in enumerate(self.bearing_updates(omega)):
            Z = Z + dk * jnp.outer(self.g[s + 1], self.g[s + 1])
        return Z

    def solve(self, omega, rhs):
        """Z(ω)⁻¹ rhs: the O(N) banded elimination for a tridiagonal operator, the dense LU otherwise."""
        if self.tridiagonal:
            return _la.solve_tridiagonal(self(omega), rhs)
        return _la.solve(self(omega), rhs)

    def bearing_updates(self, omega):
        """Δk_s(ω) = c_eff(ω) − (c + iωd) of mesh1, mesh2 (0 where the stage's bearings are off)."""
        out = []
        for s in range(2):
            c, d = self.c[s + 1], self.d[s + 1]
            dk = _bearing_condensed(self.ext, s, c, d, omega) - (c + 1j * omega * d)
            out.append(jnp.where(self.ext.bearing_on[s] > 0, dk, 0.0))
        return out

    def te_force_update(self, omega, te):
        """The change of a line's force by the extension at ω: a transmission error E (phasors `te` (2,) on mesh1,
        mesh2) drives a mesh with condensed bearings through c_eff(ω), not c + iωd: ΔF = Σ_s Δk_s(ω) E_s g_s."""
        out = jnp.zeros(self.M.shape[0], dtype=jnp.complex128)
        if self.ext is None:
            return out
        for s, dk in enumerate(self.bearing_updates(omega)):
            out = out + dk * te[s] * self.g[s + 1]
        return out


def _element_values(model, name):
    return getattr(model.stiffness, name), getattr(model.damping, name)


def _run_matrices(model, motor_torque_Nm, rotor_speed_rad_s, matrices=None):
    """(M, C_t, D_t) of the run: `linearized` at its load, the bench load damping of its speed on the sprocket."""
    M, C, D = linearized(model, motor_torque_Nm, None) if matrices is None else matrices
    b = load_damping(model, motor_torque_Nm, rotor_speed_rad_s)
    j = _dof_index(model, "sprocket")
    return M, C, D.at[j, j].add(b)


def run_operator(model, motor_torque_Nm, rotor_speed_rad_s, extension: Extension | None = None, *, matrices=None,
                 with_load: bool = True) -> _Operator:
    """The dynamic-stiffness operator Z(ω) of a run (callable; `.solve(ω, rhs)`): the model linearised at the motor
    torque [N m] with the bench load damping of the rotor speed [rad/s] (`with_load`; `matrices` replaces the
    model's tangent matrices, load excluded, and must have their structure), and the `extension`'s element updates.
    A model whose `operator_bandwidth()` is 1 gets the tridiagonal solve."""
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    if with_load:
        M, C, D = _run_matrices(model, T, rotor_speed_rad_s, matrices)
    else:
        M, C, D = linearized(model, T, None) if matrices is None else matrices
    names = ("freewheel", "mesh1", "mesh2")
    g = jnp.stack([_coupling_vector(model, n) for n in names]).astype(jnp.complex128)
    cd = [_element_values(model, n) for n in names]
    c = jnp.stack([v[0] for v in cd])
    d = jnp.stack([v[1] for v in cd])
    fw = jnp.ones(())
    if extension is not None:
        t_fw = static_element_loads(model, T)[ELEMENTS.index("freewheel")]
        fw = (1.0 + jnp.abs(t_fw) / extension.freewheel_ts) ** FREEWHEEL_EXPONENT
    return _Operator(M=M, C=C, D=D, g=g, c=c, d=d, fw_factor=fw, ext=extension,
                     tridiagonal=model.operator_bandwidth() == 1)


class ToneTable(eqx.Module):
    """The order lines of a run as arrays: line k has the angular frequency ω_k = `orders[k]` · ω₁ (ω₁ the rotor
    speed) and the force phasor F_k = A_k + iω_k B_k on the DOFs [N m]; `te` (n_k, 2) is its transmission-error
    phasor on (mesh1, mesh2) [m] (the mesh deflection is δ = gᵀq − e). `keys` (static) name the lines:
    `("order", 1)`, `(mesh, h)` for mesh1, mesh2 and the chain, `("ripple", k)` for the design's `[torque_ripple]`,
    `("emag", o)` for an extension's ripple line."""

    A: Any
    B: Any
    te: Any
    keys: tuple = eqx.field(static=True)
    orders: tuple[float, ...] = eqx.field(static=True)

    def rows(self, kind: str) -> np.ndarray:
        """Indices of the lines whose key starts with `kind`."""
        return np.asarray([k for k, key in enumerate(self.keys) if key[0] == kind], dtype=int)


def _line_order(model, key) -> float:
    t = model.teeth
    s1 = t.pinion1 / t.wheel1
    s2 = s1 * t.pinion2 / t.wheel2
    kind, n = key
    if kind == "mesh1":
        return float(n * t.pinion1)
    if kind == "mesh2":
        return float(n * t.pinion2 * s1)
    if kind == "chain":
        return float(n * t.chainring * s2)
    if kind == "order":
        return float(n)
    raise ValueError(key)


def tone_table(model, motor_torque_Nm, rotor_speed_rad_s, extension: Extension | None = None, *,
               n_mesh_harmonics: int | None = None) -> ToneTable:
    """The known order excitations of a run, with the `extension`'s lines, as one `ToneTable`.

    - rotor order 1: torque T_in · `rotor_order1_torque_rel` on the rotor (`order1_forcing`);
    - per mesh (mesh1, mesh2) and harmonic h of its tooth order, and the chain polygon at the chainring tooth order:
      for a linear model the static transmission error (`known_tone_table`); with `[backlash]`, `[mesh_variation]`
      or `[freewheel_law]` the periodic part of the line-of-action force under rigid rotation at the static
      deflection (`_mesh_force_harmonics`: TE, stiffness variation and contact law act coherently);
    - `[torque_ripple]`: each ripple order on the rotor;
    - the extension: its mesh-stiffness variation −α_h F₀ g at each harmonic of its mesh (coherent with the TE line)
      and its ripple lines.

    `n_mesh_harmonics`: harmonics per mesh (default: the extension's, else as many as the design lists TE amplitudes,
    at least 2 with `[mesh_variation]`). Pure JAX in the arrays; the line set is static.

    Long by nature: one block per source of lines above, in that order, each appending to the same table.
    """
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    N = len(dof_names(model))
    e_rot = jnp.zeros(N, dtype=jnp.complex128).at[_dof_index(model, "rotor")].set(1.0)
    ex = model.excitation
    speeds = _pinion_speeds(model, w1)
    g = {m: _coupling_vector(model, m) for m in ("mesh1", "mesh2", "chain")}
    n_te = {m: int(jnp.atleast_1d(getattr(ex, f"transmission_error_{m}_m")).shape[0]) for m in MESHES}
    if not _nonlinear_tones(model):
        if n_mesh_harmonics is not None:
            n_harm = {m: int(n_mesh_harmonics) for m in MESHES}
        elif extension is not None:
            n_harm = {m: int(extension.n_mesh_harmonics[s]) for s, m in enumerate(MESHES)}
        else:
            n_harm = n_te
        meshes = ("mesh1", "mesh2", "chain")
        keys, A0, B0, te0 = known_tone_table(
            g=g, c={m: getattr(model.stiffness, m) for m in meshes}, d={m: getattr(model.damping, m) for m in meshes},
            te_amps={m: getattr(ex, f"transmission_error_{m}_m") for m in MESHES}, n_harm=n_harm,
            chain_polygon=ex.chain_polygon_m, order1_rel=ex.rotor_order1_torque_rel, motor_torque=T, e_rotor=e_rot,
        )
        keys = [("order", 1) if k == 1.0 else k for k in keys]
        A, B, te = [A0], [B0], [te0]
    else:
        keys = [("order", 1)]
        A = [(e_rot * order1_forcing(T, ex.rotor_order1_torque_rel))[None]]
        delta0 = static_deflections(model, T)
        for mesh in ("mesh1", "mesh2", "chain"):
            if mesh == "chain":
                n_h = 1
            else:
                n_h = n_te[mesh]
                if model.mesh_variation is not None:
                    n_h = max(n_h, 2)
                if n_mesh_harmonics is not None:
                    n_h = int(n_mesh_harmonics)
                elif extension is not None:
                    n_h = max(n_h, int(extension.n_mesh_harmonics[MESHES.index(mesh)]))
            Fh = -_mesh_force_harmonics(model, mesh, delta0[ELEMENTS.index(mesh)], speeds[mesh], n_h)  # force −g F
            A.append(g[mesh].astype(jnp.complex128)[None, :] * Fh[:, None])
            keys += [(mesh, h) for h in range(1, n_h + 1)]
        B = [jnp.zeros((len(keys), N), dtype=jnp.complex128)]
        te = [jnp.zeros((len(keys), 2), dtype=jnp.complex128)]
        A = [jnp.concatenate(A)]
    orders = [_line_order(model, k) for k in keys]
    tr = model.torque_ripple
    if tr is not None:
        n_r = int(tr.orders.shape[0])
        amp = tr.amplitude_Nm * jnp.exp(1j * tr.phase_rad) * -1j  # A sin(nφ + ψ)
        A.append(amp[:, None] * e_rot[None, :])
        B.append(jnp.zeros((n_r, N), dtype=jnp.complex128))
        te.append(jnp.zeros((n_r, 2), dtype=jnp.complex128))
        keys += [("ripple", k) for k in range(n_r)]
        orders += [float(o) for o in np.asarray(tr.orders)]
    A, B, te = jnp.concatenate(A), jnp.concatenate(B), jnp.concatenate(te)
    if extension is not None:
        loads = static_element_loads(model, T)
        for s, mesh in enumerate(MESHES):
            rows = np.asarray([k for k, key in enumerate(keys) if key[0] == mesh], dtype=int)
            alphas = msv_harmonics(extension.msv[s], rows.size)
            F0 = loads[ELEMENTS.index(mesh)]
            A = A.at[rows].add(-(g[mesh] + 0j)[None, :] * (alphas * F0)[:, None])
        n_e = len(extension.ripple_orders)
        if n_e:
            A = jnp.concatenate([A, extension.ripple[:, None] * e_rot[None, :]])
            B = jnp.concatenate([B, jnp.zeros((n_e, N), dtype=jnp.complex128)])
            te = jnp.concatenate([te, jnp.zeros((n_e, 2), dtype=jnp.complex128)])
            keys += [("emag", o) for o in extension.ripple_orders]
            orders += list(extension.ripple_orders)
    return ToneTable(A=A, B=B, te=te, keys=tuple(keys), orders=tuple(orders))


def _line_name(key) -> str:
    kind, n = key
    if kind == "order":
        return "rotor order 1"
    if kind == "ripple":
        return f"ripple order {n}"
    if kind == "emag":
        return f"EMAG order {n:g}"
    return f"{kind} x{n}"


def tonal_forcing(model, motor_torque_Nm, rotor_speed_rad_s, *, n_mesh_harmonics: int | None = None,
                  extension: Extension | None = None):
    """The lines of `tone_table` as a list of `(name, frequency_hz, F (N,) complex)` (convention
    f(t) = Re(F e^{i2πft})); its length is static (jit-safe)."""
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    tab = tone_table(model, motor_torque_Nm, w1, extension, n_mesh_harmonics=n_mesh_harmonics)
    out = []
    for k, key in enumerate(tab.keys):
        w = tab.orders[k] * w1
        out.append((_line_name(key), w / TWO_PI, tab.A[k] + 1j * w * tab.B[k]))
    return out


def _msv_coupled_forces(ext: Extension, tab: ToneTable, op: _Operator, w1):
    """The mesh-harmonic line forces A with the coupling through the extension's varying mesh stiffness (Hill's
    harmonic balance of the linear periodic system, truncated to the modelled harmonics).

    With v(θ) = Σ_n α̂_n e^{inθ} (α̂_n = α_n/2, α̂_₋n = ᾱ_n/2) and the mesh deflection δ = δ₀ + Re Σ_h D_h e^{ihΩt},
    the force −g c̄ v δ has at harmonic h the phasor −g c̄ P_h, P_h = α_h δ₀ + Σ_{m≠h} (α̂_{h−m} D_m + α̂_{h+m} D̄_m):
    the first term is in `tone_table`'s forces A; the rest couples the lines. With the receptance H_h at hΩ,
    r_h = gᵀH_h g and the uncoupled deflections d_h = gᵀH_h F_h − e_h (e the transmission error), the deflections
    solve D_h + c̄ r_h Σ_{m≠h} (α̂_{h−m} D_m + α̂_{h+m} D̄_m) = d_h — real-linear in D (the conjugates), solved as a
    2H × 2H real system per mesh; the forces become F_h − g c̄ P'_h. Exact at depth 0 (no coupling)."""
    A = tab.A
    wk = jnp.asarray(tab.orders) * w1
    for s, mesh in enumerate(MESHES):
        idx = tab.rows(mesh)
        H = int(idx.size)
        if H < 2:
            continue
        g = op.g[s + 1]
        cbar = op.c[s + 1]
        ix = jnp.asarray(idx)
        alpha = msv_harmonics(ext.msv[s], 2 * H)  # α_1 … α_2H
        ahat = jnp.concatenate([jnp.conj(alpha[::-1]), jnp.zeros(1, dtype=alpha.dtype), alpha]) / 2.0  # n = −2H … 2H

        def solves(w, Fk, Bk, g=g):
            X = op.solve(w, jnp.stack([Fk + 1j * w * Bk, g], axis=-1))
            return g @ X[:, 0], g @ X[:, 1]

        gHF, r = jax.vmap(solves)(wk[ix], A[ix], tab.B[ix])
        d_h = gHF - tab.te[ix, s]
        hh = jnp.arange(1, H + 1)
        diff = hh[:, None] - hh[None, :]  # h − m
        summ = hh[:, None] + hh[None, :]
        Am = jnp.where(diff == 0, 0.0, ahat[diff + 2 * H]) * (cbar * r)[:, None]
        Bm = ahat[summ + 2 * H] * (cbar * r)[:, None]
        I = jnp.eye(H)
        Mh = jnp.block([[I + Am.real + Bm.real, -Am.imag + Bm.imag], [Am.imag + Bm.imag, I + Am.real - Bm.real]])

        def coupled(Mh, d_h, H=H):
            ab = _la.solve(Mh, jnp.concatenate([d_h.real, d_h.imag]))
            return ab[:H] + 1j * ab[H:]

        # at depth 0 the system is the identity (D = d), and the lines couple only through α̂ ∝ depth, so D = d
        # gives the same value and the same derivative in every parameter (dP = dα̂ D + α̂ dD, α̂ = 0): the
        # 2H × 2H elimination (a loop over 2H pivots, most of a run's model PSD) runs only where the mesh varies.
        # The depth is a parameter of the model, not of a run, so under the vmap over runs this stays a branch.
        D = jax.lax.cond(ext.msv[s, 0] == 0.0, lambda Mh, d_h: d_h, coupled, Mh, d_h)
        Pc = jnp.where(diff == 0, 0.0, ahat[diff + 2 * H]) @ D + ahat[summ + 2 * H] @ jnp.conj(D)
        A = A.at[ix].add(-(cbar * Pc)[:, None] * g[None, :])
    return A


# --- the response PSD -------------------------------------------------------------------------------------------------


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


class _Response(eqx.Module):
    """The parts of a run's expected spectrum before the line shapes: the operator, the broadband PSD at the nodes
    (n_n, n_ch), and the lines (frequencies f₀ [Hz], orders, mean squares (L, n_ch)) or None."""

    op: Any
    broadband: Any
    f0: Any
    orders: Any
    power: Any


def _response(model, T, w1, nodes, dofs, quantities, *, noise, extension, include_tones, matrices) -> _Response:
    op = run_operator(model, T, w1, extension, matrices=matrices)
    idx = jnp.asarray([d if isinstance(d, int) else _dof_index(model, d) for d in dofs])
    N = op.M.shape[0]
    b = jnp.zeros(N, dtype=jnp.complex128).at[_dof_index(model, "rotor")].set(1.0)
    wn = TWO_PI * nodes
    X = jax.vmap(lambda w: op.solve(w, b))(wn)[:, idx] * _quantity_factor(quantities, wn)
    S = jnp.abs(X) ** 2 * _noise_psd(model, nodes, noise)[:, None]
    if not include_tones:
        return _Response(op, S, None, None, None)
    tab = tone_table(model, T, w1, extension)
    A = tab.A if extension is None else _msv_coupled_forces(extension, tab, op, w1)
    order = jnp.asarray(tab.orders)
    wk = order * w1
    Y = jax.vmap(lambda w, a, bb, e: op.solve(w, a + 1j * w * bb + op.te_force_update(w, e)))(
        wk, A, tab.B, tab.te)[:, idx] * _quantity_factor(quantities, wk)
    return _Response(op, S, wk / TWO_PI, order, 0.5 * jnp.abs(Y) ** 2)


def _line_lags(segment_s, m: int = LINE_LAGS):
    """The lags j·T/m, j = 0 … m [s], of a Welch segment T = `segment_s` [s] long."""
    return jnp.arange(m + 1) * (segment_s / m)


def wander_cosines(noise_bandwidth_hz, segment_s, m: int = LINE_LAGS):
    """(m+1, n_g) cos 2πf_g τ_j of `structure_from_angle_psd` on `wander_grid(noise_bandwidth_hz)` at the lags
    j·T/m of a segment T = `segment_s` [s]: they depend on the run and the design's motor-noise bandwidth only, so a
    run prepared for many evaluations of its model PSD computes them once (`welch_psd_model`'s `wander_cos`); in a
    model PSD they are most of the line-wander integral (77,400 float64 cosines per run at m = 128)."""
    return _wander_cos_table(wander_grid(noise_bandwidth_hz), _line_lags(segment_s, m))


def _wander_cos_table(fg, tau):
    """(n, n_g) cos 2πf_g τ_j: the one expression of the prepared (`wander_cosines`) and the computed cosines."""
    return jnp.cos((TWO_PI * fg)[None, :] * tau[:, None])


def _line_structure(model, op: _Operator, segment_s, record_s, noise, m: int = LINE_LAGS, cosines=None):
    """D_θ (m+1,) of the run's rotor angle at the lags j·T/m (`angle_structure` of the operator's rotor receptance);
    `cosines`: `wander_cosines(model.excitation.noise_bandwidth_hz, segment_s, m)`, or None to compute them."""
    r = _dof_index(model, "rotor")
    b = jnp.zeros(op.M.shape[0], dtype=jnp.complex128).at[r].set(1.0)
    return angle_structure(lambda w: op.solve(w, b)[r], lambda f: _noise_psd(model, f, noise),
                           model.excitation.noise_bandwidth_hz, _line_lags(segment_s, m), record_s, cosines)


def welch_psd_model(model, motor_torque_Nm, rotor_speed_rad_s, freqs, *, dofs, quantities, segment_s, record_s,
                    noise=None, floor=None, extension: Extension | None = None, include_tones: bool = True,
                    matrices=None, wander_cos=None):
    """Expected Welch PSD (n_b, n_ch) of a run on the uniform bin grid `freqs` (f_k = f₀ + k/T, may be traced):
    broadband response at the bin frequencies plus the wandering order lines of a Hann segment T = `segment_s` [s]
    over a record `record_s` [s] long, plus the sensor floors `floor` (n_ch,) [unit²/Hz]. The same model as
    `psd_from_plan` (whose plan fixes the bins statically); `dofs` names or indices, `quantities` one per DOF.
    `wander_cos`: the run's `wander_cosines(model.excitation.noise_bandwidth_hz, segment_s)`, computed once where the
    model PSD of one run is evaluated many times (the same values; None computes them here)."""
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    w1 = jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
    res = _response(model, T, w1, freqs, dofs, tuple(quantities), noise=noise, extension=extension,
                    include_tones=include_tones, matrices=matrices)
    S = res.broadband
    if include_tones:
        Dth = _line_structure(model, res.op, segment_s, record_s, noise, cosines=wander_cos)
        S = S + windowed_line_psd_uniform(freqs[0], freqs.shape[0], res.f0, res.orders, Dth=Dth, T=segment_s,
                                           power=res.power)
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
    op = run_operator(model, T, w1, extension)
    B = model.excitation.noise_bandwidth_hz
    fgrid = jnp.linspace(1.0, jnp.minimum(2.0 * B, 0.5 * sample_rate_hz), n_grid)
    g = op.g[1:]  # (2, N)
    b = jnp.zeros(op.M.shape[0], dtype=jnp.complex128).at[_dof_index(model, "rotor")].set(1.0)
    Hd = jax.vmap(lambda f: g @ op.solve(TWO_PI * f, b))(fgrid)
    y = jnp.abs(Hd) ** 2 * _noise_psd(model, fgrid, noise)[:, None]  # (n, 2)
    var_bb = jnp.sum(0.5 * (y[1:] + y[:-1]) * jnp.diff(fgrid)[:, None], axis=0)
    tab = tone_table(model, T, w1, extension)
    wk = jnp.asarray(tab.orders) * w1
    dx = jax.vmap(lambda w, a, bb, e: g @ op.solve(w, a + 1j * w * bb) - e)(wk, tab.A, tab.B, tab.te)
    var_t = 0.5 * jnp.sum(jnp.abs(dx) ** 2, axis=0)
    loads = static_element_loads(model, T)
    e1, e2 = ELEMENTS.index("mesh1"), ELEMENTS.index("mesh2")
    return jnp.stack([loads[e1], loads[e2]]), op.c[1:] * jnp.sqrt(var_bb + var_t)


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

_N_WANDER_GRID = 600  # log-spaced frequencies for the rotor-angle structure function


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


def lag_line_weights(order, Dth, T):
    """Lags τ_j = j T/m (j = 0 … m, T the Welch segment length [s]) and the (L, m+1) weights of the Welch-expected
    wandering line, w_j c(τ_j/T) exp(−o² D_θ(τ_j)/2) (trapezoid: τ = 0 once, ±τ_j twice), so that the line shape at
    an offset ν is Σ_j weight_j cos(2πντ_j). `Dth` (m+1,) is D_θ at those lags (m = len(Dth) − 1, by default
    `LINE_LAGS`), `order` (L,) the line orders."""
    m = Dth.shape[0] - 1
    tau = _line_lags(T, m)  # the lags of D_θ (`_line_structure`)
    wts = jnp.full(m + 1, 2.0).at[0].set(1.0) * (T / m)
    g = jnp.asarray(hann_autocorrelation(m))[None, :] * jnp.exp(-0.5 * (order[:, None] ** 2) * Dth[None, :])  # (L, m+1)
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


def windowed_line_psd(f, f0, order, Dth, T, power):
    """(n_b, n_ch) sum over the L lines at `f0` (L,) [Hz], of orders `order` (L,) and mean-square `power` (L, n_ch),
    of their Welch-expected wandering shapes (`lag_line_weights` with the structure function `Dth` (m+1,) at the
    lags j T/m, T the segment length [s]) on the sorted bin frequencies `f` (n_b,). Each line (and its
    negative-frequency image) is evaluated only on the bins within ±m/2 bins of it (the lag sampling makes the
    shape periodic beyond), found by `searchsorted`, and scattered into the bins: O(L m²) whatever n_b."""
    m = Dth.shape[0] - 1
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
        S = S + _plan_lines(model, plan, res, noise)
    if floor is not None:
        S = S + jnp.asarray(floor)[None, :]
    return S


def _uniform_positions(f: np.ndarray, df: float) -> np.ndarray | None:
    """Bin numbers k with f = f[0] + k·df when every frequency sits on that grid (Welch bins, any band mask)."""
    k = np.rint((f - f[0]) / df)
    if np.all(np.abs(f[0] + k * df - f) <= 1e-9 * max(df, 1.0)) and np.all(np.diff(k) > 0):
        return k.astype(int)
    return None


def _plan_lines(model, plan: PsdPlan, res: _Response, noise=None):
    """(n_b, n_ch) PSD of the lines of `res` on the plan's bins: wandering Welch lines (`plan.record_s` given), fixed
    Hann-leakage lines, or power/df in the nearest bin (`line_shape="bin"` or no `df_hz`)."""
    f = jnp.asarray(plan.freqs_hz)
    df = plan.df_hz if plan.df_hz is not None else (
        float(np.median(np.diff(plan.freqs_hz))) if plan.freqs_hz.size > 1 else 1.0)
    f0, power = res.f0, res.power
    if plan.line_shape == "hann" and plan.df_hz is not None:
        if plan.phase_noise and plan.record_s is not None:
            Dth = _line_structure(model, res.op, 1.0 / df, plan.record_s, noise)
            pos = _uniform_positions(plan.freqs_hz, df)
            if pos is None:
                return windowed_line_psd(f, f0, res.orders, Dth, 1.0 / df, power)
            full = windowed_line_psd_uniform(f[0], int(pos[-1]) + 1, f0, res.orders, Dth=Dth, T=1.0 / df, power=power)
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
    `fine_below_hz` smoothed by the kernel (module docstring). Without `df_hz`: plain S_y at `freqs_hz`, tones as
    power/spacing in the nearest bin.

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
    "Extension",
    "HANN_BIN_CORRELATION",
    "LINE_LAGS",
    "ToneTable",
    "mesh_force_statistics",
    "msv_harmonics",
    "neutral_extension",
    "run_operator",
    "tone_table",
    "welch_psd_model",
    "windowed_line_psd_uniform",
    "wander_cosines",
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
