"""The linearised run: tangent matrices, the `Extension` of the diagnosis's candidate causes, and the dynamic-stiffness
operator Z(ω) of a run (`run_operator`), all from the model's `Linearisation` at the operating point."""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import linalg as _la
from ..model.drive_unit import disc_lateral_masses
from ..model.embd import DEFAULT_BEARING_DAMPING_RATIO as BEARING_DAMPING_RATIO
from ..model.embd import GEARS

TWO_PI = 2.0 * math.pi


# --- linearisation ---------------------------------------------------------------------------------------------------


def linearized(model, motor_torque_Nm, rotor_speed_rpm=None):
    """Tangent matrices (M, C_t, D_t) of `model` at the static load of the motor torque.

    **Arguments:**
    - `model`: an `AbstractDriveModel` (`DriveUnit`, `ExtendedDriveUnit`).
    - `motor_torque_Nm`: mean motor torque T_in [N m].
    - `rotor_speed_rpm`: mean rotor speed [rpm]; when given, the bench load damping b = T_in G²/ω₁ of that operating
      point is added on the sprocket (`load_damping`), so D_t is the damping of the run.

    **Returns:** `(M, C_t, D_t)`, each (N, N) [SI]. Without nonlinear sections these are the model's M, C, D; with
    `[freewheel_law]`, `[backlash]` or `[mesh_variation]`, C_t = Gᵀ diag(∂F/∂δ) G and D_t = Gᵀ diag(∂F/∂δ̇) G at the
    static deflections (docs/physics.md §2): the model's `Linearisation`.
    """
    w1 = None if rotor_speed_rpm is None else jnp.asarray(rotor_speed_rpm, dtype=jnp.float64) * (TWO_PI / 60.0)
    lin = model.linearisation(motor_torque_Nm, w1)
    return lin.M, lin.C, lin.damping_with_load()


def dynamic_stiffness(M, C, D, omega):
    """Z(ω) = C − ω²M + iωD (complex) for one ω, or for a batch ω (n,) → (n, N, N); C may be complex (an element
    with a frequency-dependent stiffness, e.g. bearings condensed into a mesh)."""
    omega = jnp.asarray(omega)
    if omega.ndim == 0:
        return C - omega**2 * M + 1j * omega * D
    return (C[None] - (omega**2)[:, None, None] * M[None]) + 1j * omega[:, None, None] * D[None]


def tangent_modes(model, motor_torque_Nm=0.0, rotor_speed_rpm=None):
    """Undamped elastic eigenfrequencies [Hz] of the tangent system (M, C_t) at the static load, ascending.

    Cholesky reduction as in `modal.modes`; the rigid-body modes (`n_rigid_modes`) are dropped before the square root.
    """
    lin = model.linearisation(motor_torque_Nm)
    M, C = lin.M, lin.C
    L = jnp.linalg.cholesky(M)
    Li = jax.scipy.linalg.solve_triangular(L, jnp.eye(M.shape[0]), lower=True)
    A = Li @ C @ Li.T
    lam, Y = jnp.linalg.eigh(0.5 * (A + A.T))
    r = lin.n_rigid
    return jnp.sqrt(jnp.maximum(lam[r:], 1e-30)) / TWO_PI, Li.T @ Y[:, r:]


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
# the bearing stiffness [N/m] of a neutral extension's bearings, used once they are switched on
NEUTRAL_BEARING_STIFFNESS = 5e7


class Extension(eqx.Module):
    """Extensions of the linear(ised) model in the frequency domain, each neutral at its default (`neutral_extension`).

    The diagnosis's candidate causes are these fields; the fit and the spectra use the neutral extension (`None`).

    **Fields:**
    - `ripple` (n_e,) complex: motor-torque phasors on the rotor at the orders `ripple_orders` (static) [N m]
      (sin convention as the design's `[torque_ripple]`; 0: no line).
    - `msv` (2, 4): per mesh the rectangle mesh-stiffness variation (`msv_harmonics`): depth [-], logit of the
      double-contact fraction [-], ln edge width [ln mesh cycles], phase [rad]; no effect at depth 0. Its force
      −α_h F₀ g at every mesh harmonic adds coherently to the transmission-error line, and the lines couple through
      the varying stiffness (Hill's harmonic balance, `msv_coupled_forces`).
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
    of the part's inertia and pitch radius, `model.drive_unit.disc_lateral_masses`)."""
    m = disc_lateral_masses(model)
    return np.asarray([m[g] for g in GEARS])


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
        bearing_k=jnp.full((2,), NEUTRAL_BEARING_STIFFNESS),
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


# --- the run operator --------------------------------------------------------------------------------------------

# the elements an `Extension` updates, in the order of `RunOperator.g`
EXTENDED_ELEMENTS = ("freewheel", "mesh1", "mesh2")


class RunOperator(eqx.Module):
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


def linearisation_operator(lin, extension: Extension | None = None, *, matrices=None,
                           with_load: bool = True) -> RunOperator:
    """The `RunOperator` of a model's `Linearisation` `lin`: its tangent matrices (or `matrices`, the bench load
    excluded), with the bench load damping (`with_load`), and the `extension`'s updates of the elements
    `EXTENDED_ELEMENTS` (the freewheel's tangent at its static load)."""
    M, C, D = (lin.M, lin.C, lin.D) if matrices is None else matrices
    if with_load:
        D = lin.damping_with_load(D)
    g = jnp.stack([lin.coupling_vector(n) for n in EXTENDED_ELEMENTS]).astype(jnp.complex128)
    cd = [lin.element_values(n) for n in EXTENDED_ELEMENTS]
    c = jnp.stack([v[0] for v in cd])
    d = jnp.stack([v[1] for v in cd])
    fw = jnp.ones(())
    if extension is not None:
        t_fw = lin.static_load("freewheel")
        fw = (1.0 + jnp.abs(t_fw) / extension.freewheel_ts) ** FREEWHEEL_EXPONENT
    return RunOperator(M=M, C=C, D=D, g=g, c=c, d=d, fw_factor=fw, ext=extension, tridiagonal=lin.tridiagonal)


def run_operator(model, motor_torque_Nm, rotor_speed_rad_s, extension: Extension | None = None, *, matrices=None,
                 with_load: bool = True) -> RunOperator:
    """The dynamic-stiffness operator Z(ω) of a run (callable; `.solve(ω, rhs)`): the model linearised at the motor
    torque [N m] with the bench load damping of the rotor speed [rad/s] (`with_load`; `matrices` replaces the
    model's tangent matrices, load excluded, and must have their structure), and the `extension`'s element updates.
    A model whose `operator_bandwidth()` is 1 gets the tridiagonal solve."""
    T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
    lin = model.linearisation(T, rotor_speed_rad_s)
    return linearisation_operator(lin, extension, matrices=matrices, with_load=with_load)
