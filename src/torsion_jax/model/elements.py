"""Element laws of the drive unit: shafts, gear meshes (backlash, time-varying stiffness), freewheel, chain.

Every law is a pure JAX function, smooth in its arguments (so adaptive solvers and gradients work), and converges to
its sharp law as its regularisation width goes to zero. The nonlinear elements are switched on per element by optional
design sections (docs/physics.md §2); a design without them gives the linear element of the 8-DOF model:

| section | field of `DriveUnit` | law |
| --- | --- | --- |
| `[backlash]` | `backlash: Backlash` | dead zone of half clearance b per mesh, contact-only damping, no pulling |
| `[mesh_variation]` | `mesh_variation: MeshVariation` | c(φ_p) = c̄ (1 + v(z φ_p)): smoothed rectangle or Fourier |
| `[freewheel_law]` | `freewheel_law: FreewheelLaw` | torque–twist table (PCHIP) or parametric stiffening law |
| `[torque_ripple]` | `torque_ripple: TorqueRipple` | motor torque ripple Σ A_k sin(k φ_rotor + ψ_k) |

The frequency-domain linearisation uses the tangents: `mesh_tangent`, `shaft_tangent` (∂F/∂δ at δ̇ = 0).
The transient uses `mesh_force` and `shaft_torque`.

Sign conventions (unfolded coordinates, docs/physics.md §1): an element's deflection δ is positive when its driving side
leads; its force F > 0 then puts −r_a F on the driving DOF and +r_b F on the driven DOF.

References: Modelica Standard Library `Mechanics.Rotational.Components.ElastoBacklash` and `FreeWheel`;
Kahraman & Singh, J. Sound Vib. 142(1), 1990 (backlash); Fritsch & Carlson, SIAM J. Numer. Anal. 17(2), 1980 (PCHIP).
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..errors import InputError
from ..names import ELEMENTS

_f64 = dict(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))
_f64_opt = dict(converter=lambda x: None if x is None else jnp.asarray(x, dtype=jnp.float64))

MESHES: tuple[str, ...] = ("mesh1", "mesh2")
SHAFTS: tuple[str, ...] = ("rotorshaft", "intermediate_shaft", "freewheel", "driveshaft")
# pinion (driving gear) radius / teeth key of each line-of-action element
PINION: dict[str, str] = {"mesh1": "pinion1", "mesh2": "pinion2", "chain": "chainring"}

DEFAULT_BACKLASH_SMOOTHING_REL = 0.02
DEFAULT_MESH_SMOOTHING = 0.02
DEFAULT_FREEWHEEL_OVERRUN_REL = 1.0e-3


# --- smooth primitives -----------------------------------------------------------------------------------------------


def _softplus(x):
    """log(1 + eˣ), overflow-free."""
    return jnp.logaddexp(x, 0.0)


def _sigmoid(x):
    return jax.nn.sigmoid(x)


def _tangent(fun, x):
    """Elementwise derivative of an elementwise function (forward mode, exact)."""
    x = jnp.asarray(x, dtype=jnp.float64)
    return jax.jvp(fun, (x,), (jnp.ones_like(x),))[1]


# --- backlash ---------------------------------------------------------------------------------------------------------


class Backlash(eqx.Module):
    """Gear backlash per mesh (design section `[backlash]`).

    **Fields:**
    - `mesh1`, `mesh2`: half clearance b along the line of action [m], or `None` for a mesh without backlash.
    - `smoothing_rel`: regularisation width ε relative to b [-] (default 0.02).
    """

    mesh1: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    mesh2: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    smoothing_rel: Float[Array, ""] = eqx.field(default=DEFAULT_BACKLASH_SMOOTHING_REL, **_f64)


def smooth_max0(y, s):
    """½(y + √(y² + s²)): a smooth max(y, 0) of width s (error ≤ s/2, and s²/(4|y|) far from 0). Algebraic, so
    cheaper inside an ODE right-hand side than softplus."""
    return 0.5 * (y + jnp.sqrt(y * y + s * s))


def backlash_force(delta, delta_dot, stiffness, damping, half_clearance, width):
    """Smooth backlash force with contact-only damping and no pulling [N].

    Per flank, with x₊ = δ − b (drive flank) and x₋ = −δ − b (back flank), s = c ε:

        F = σ(x₊/ε) · m_s(c x₊ + d δ̇) − σ(x₋/ε) · m_s(c x₋ − d δ̇),     m_s(y) = ½(y + √(y² + s²))

    σ the logistic function (contact indicator, exponentially small in the gap) and m_s a smooth max(·, 0) (the flank
    never pulls: both factors are ≥ 0). As ε → 0 this is the sharp ElastoBacklash law `backlash_force_sharp`: zero in
    the gap |δ| ≤ b, and in contact the spring–damper force c(δ ∓ b) + d δ̇ clipped so that the flank never pulls.

    **Arguments:**
    - `delta`: mesh deflection δ along the line of action [m]; `delta_dot`: its rate [m/s].
    - `stiffness`: c [N/m]; `damping`: d [N s/m]; `half_clearance`: b [m]; `width`: ε [m].
    """
    s = stiffness * width
    xp = delta - half_clearance
    xm = -delta - half_clearance
    fp = _sigmoid(xp / width) * smooth_max0(stiffness * xp + damping * delta_dot, s)
    fm = _sigmoid(xm / width) * smooth_max0(stiffness * xm - damping * delta_dot, s)
    return fp - fm


def backlash_force_sharp(delta, delta_dot, stiffness, damping, half_clearance):
    """The sharp ElastoBacklash law [N]: F = max(c(δ−b) + dδ̇, 0) for δ > b, min(c(δ+b) + dδ̇, 0) for δ < −b, else 0."""
    fp = jnp.where(
        delta > half_clearance, jnp.maximum(stiffness * (delta - half_clearance) + damping * delta_dot, 0.0), 0.0
    )
    fm = jnp.where(
        delta < -half_clearance, jnp.minimum(stiffness * (delta + half_clearance) + damping * delta_dot, 0.0), 0.0
    )
    return fp + fm


# --- mesh-stiffness variation -----------------------------------------------------------------------------------------


class MeshVariation(eqx.Module):
    """Time-varying tooth-mesh stiffness per mesh (design section `[mesh_variation]`).

    c(φ_p) = c̄ (1 + v(θ)), θ = z_p φ_p the mesh phase (z_p pinion teeth, φ_p pinion angle). Per mesh either
    - a smoothed rectangle: `<mesh>_depth` = (c_max − c_min)/c̄ and `<mesh>_contact_ratio` ε_α ∈ (1, 2): double
      contact over the fraction ε_α − 1 of each mesh cycle, starting at θ = 0; edges smoothed by a tanh of width
      `smoothing` (fraction of a mesh cycle, ≥ 0.005); v has zero mean (to ~1e-11);
    - or a Fourier series: `<mesh>_fourier_cos`, `<mesh>_fourier_sin` (relative amplitudes a_h, b_h of harmonic h),
      v(θ) = Σ a_h cos(hθ) + b_h sin(hθ).
    Absent fields are `None`.
    """

    mesh1_depth: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    mesh1_contact_ratio: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    mesh1_fourier_cos: Float[Array, " H"] | None = eqx.field(default=None, **_f64_opt)
    mesh1_fourier_sin: Float[Array, " H"] | None = eqx.field(default=None, **_f64_opt)
    mesh2_depth: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    mesh2_contact_ratio: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    mesh2_fourier_cos: Float[Array, " H"] | None = eqx.field(default=None, **_f64_opt)
    mesh2_fourier_sin: Float[Array, " H"] | None = eqx.field(default=None, **_f64_opt)
    smoothing: Float[Array, ""] = eqx.field(default=DEFAULT_MESH_SMOOTHING, **_f64)

    def form(self, mesh: str) -> str | None:
        """`"rectangle"`, `"fourier"` or `None` for `mesh` (static: decided by which fields are present)."""
        if getattr(self, f"{mesh}_depth") is not None:
            return "rectangle"
        if getattr(self, f"{mesh}_fourier_cos") is not None or getattr(self, f"{mesh}_fourier_sin") is not None:
            return "fourier"
        return None


MESH_MEAN_QUADRATURE = 512  # points of the trapezoidal mean over a mesh cycle (spectrally exact for smoothing ≥ 0.005)
MIN_MESH_SMOOTHING = 0.005


def smoothed_pulse(cos_theta, sin_theta, duty, width):
    """Periodic smoothed rectangle over the mesh cycle θ ∈ [0, 2π): ≈ 1 on [0, 2π·duty) (double contact), 0 elsewhere.

    w = ½[1 + tanh((cos(θ − π·duty) − cos(π·duty)) / σ)], σ = 2π sin(π·duty) · width: smooth and periodic by
    construction, exactly ½ at both edges, edge width `width` [mesh cycles]; it tends to the sharp rectangle as
    width → 0. Takes cos θ and sin θ (shared with the transmission error inside the vector field).
    """
    ca, sa = jnp.cos(jnp.pi * duty), jnp.sin(jnp.pi * duty)
    arg = cos_theta * ca + sin_theta * sa - ca
    return 0.5 * (1.0 + jnp.tanh(arg / (2.0 * jnp.pi * sa * width)))


def smoothed_pulse_mean(duty, width):
    """Mean of `smoothed_pulse` over a cycle (trapezoidal rule, exact to ~1e-11 for width ≥ 0.005)."""
    th = jnp.arange(MESH_MEAN_QUADRATURE) * (2.0 * jnp.pi / MESH_MEAN_QUADRATURE)
    return jnp.mean(smoothed_pulse(jnp.cos(th), jnp.sin(th), duty, width))


def mesh_variation_means(model):
    """{mesh: mean of its smoothed pulse} for the rectangle forms (parameter-only: computed once per solve)."""
    mv = model.mesh_variation
    if mv is None:
        return {}
    return {
        m: smoothed_pulse_mean(getattr(mv, f"{m}_contact_ratio") - 1.0, mv.smoothing)
        for m in MESHES
        if mv.form(m) == "rectangle"
    }


def _cos_sin_series(theta, a, b):
    """Σ_h a_h cos(hθ) + b_h sin(hθ), h = 1…H, by the angle-addition recurrence (one sin, one cos)."""
    c1, s1 = jnp.cos(theta), jnp.sin(theta)
    ch, sh = c1, s1
    out = jnp.zeros_like(theta)
    for h in range(a.shape[0]):
        out = out + a[h] * ch + b[h] * sh
        ch, sh = ch * c1 - sh * s1, sh * c1 + ch * s1
    return out


def mesh_stiffness_factor(model, mesh: str, pinion_angle, pulse_mean=None):
    """1 + v(θ), θ = z_p φ_p: the instantaneous mesh stiffness over its mean [-] (1 without `[mesh_variation]`).

    Rectangle form: v = depth · (w(θ) − w̄), w = `smoothed_pulse`, w̄ its mean over a cycle (so v has zero mean and the
    mean stiffness is the design value); `pulse_mean` may pass w̄ precomputed (`mesh_variation_means`).
    """
    mv = model.mesh_variation
    if mesh == "chain" or mv is None or mv.form(mesh) is None:
        return jnp.ones_like(jnp.asarray(pinion_angle, dtype=jnp.float64))
    z = getattr(model.teeth, PINION[mesh])
    theta = z * pinion_angle
    if mv.form(mesh) == "rectangle":
        duty = getattr(mv, f"{mesh}_contact_ratio") - 1.0
        w = smoothed_pulse(jnp.cos(theta), jnp.sin(theta), duty, mv.smoothing)
        wbar = smoothed_pulse_mean(duty, mv.smoothing) if pulse_mean is None else pulse_mean
        return 1.0 + getattr(mv, f"{mesh}_depth") * (w - wbar)
    a, b = getattr(mv, f"{mesh}_fourier_cos"), getattr(mv, f"{mesh}_fourier_sin")
    a = jnp.zeros_like(b) if a is None else a
    b = jnp.zeros_like(a) if b is None else b
    return 1.0 + _cos_sin_series(theta, a, b)


def mesh_stiffness_factor_sharp(model, mesh: str, pinion_angle):
    """The sharp rectangle 1 + depth (1[double contact] − (ε_α − 1)) (rectangle form only)."""
    mv = model.mesh_variation
    z = getattr(model.teeth, PINION[mesh])
    u = z * pinion_angle / (2.0 * math.pi)
    u = u - jnp.floor(u)
    duty = getattr(mv, f"{mesh}_contact_ratio") - 1.0
    return 1.0 + getattr(mv, f"{mesh}_depth") * (jnp.where(u < duty, 1.0, 0.0) - duty)


def mesh_stiffness(model, mesh: str, pinion_angle, pulse_mean=None):
    """Instantaneous mesh (or chain) stiffness c(φ_p) [N/m]."""
    return getattr(model.stiffness, mesh) * mesh_stiffness_factor(model, mesh, pinion_angle, pulse_mean)


def mesh_force(model, mesh: str, delta, delta_dot, pinion_angle=0.0, pulse_mean=None):
    """Line-of-action force of `mesh` ∈ {mesh1, mesh2, chain} [N].

    F = c(φ_p) δ + d δ̇ (linear), or `backlash_force(δ, δ̇, c(φ_p), d, b, ε b)` with `[backlash]` for that mesh.

    **Arguments:**
    - `delta`: δ = r_p φ_p − r_g φ_g − e(φ_p) [m]; `delta_dot`: its rate [m/s]; `pinion_angle`: φ_p [rad];
      `pulse_mean`: optional precomputed mean of the mesh-variation pulse (see `mesh_stiffness_factor`).
    """
    c = mesh_stiffness(model, mesh, pinion_angle, pulse_mean)
    d = getattr(model.damping, mesh)
    bl = model.backlash
    b = None if (bl is None or mesh == "chain") else getattr(bl, mesh)
    if b is None:
        return c * delta + d * delta_dot
    return backlash_force(delta, delta_dot, c, d, b, bl.smoothing_rel * b)


def mesh_tangent(model, mesh: str, delta, pinion_angle=0.0):
    """∂F/∂δ of `mesh_force` at δ̇ = 0 [N/m]: the tangent stiffness for a linearisation at the static load."""
    return _tangent(lambda d: mesh_force(model, mesh, d, jnp.zeros_like(d), pinion_angle), delta)


# --- freewheel --------------------------------------------------------------------------------------------------------


class FreewheelLaw(eqx.Module):
    """Load-dependent freewheel characteristic (design section `[freewheel_law]`).

    `kind` (static) is one of
    - `"table"`: drive-side torque–twist points `twist_rad` (0 = θ₀ < θ₁ < …) and `torque_Nm` (0 = T₀ < T₁ < …),
      interpolated by PCHIP (monotone, C¹), extrapolated linearly with the end slope;
    - `"power"`: T(θ) = k0 θ (1 + (θ/θ_ref)^p) for θ ≥ 0 (`k0`, `theta_ref_rad`, `exponent`);
    - `"exponential"`: T(θ) = T_ref (exp(k0 θ / T_ref) − 1), i.e. the tangent stiffness c(T) = k0 (1 + T/T_ref)
      (`k0`, `torque_ref_Nm`).
    With `test_bench.freewheel_locked` the freewheel acts both ways: T(−θ) = −T(θ). Otherwise overrun (θ < 0)
    carries only k_over θ, k_over = `overrun_stiffness_rel` · (small-twist stiffness), and the engagement is smoothed
    over `smoothing_rad`: T = T_drive(ε softplus(θ/ε)) + k_over θ, which tends to T_drive(max(θ, 0)) + k_over θ.
    """

    kind: str = eqx.field(static=True)
    twist_rad: Float[Array, " n"] | None = eqx.field(default=None, **_f64_opt)
    torque_Nm: Float[Array, " n"] | None = eqx.field(default=None, **_f64_opt)
    k0: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    theta_ref_rad: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    exponent: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    torque_ref_Nm: Float[Array, ""] | None = eqx.field(default=None, **_f64_opt)
    overrun_stiffness_rel: Float[Array, ""] = eqx.field(default=DEFAULT_FREEWHEEL_OVERRUN_REL, **_f64)
    smoothing_rad: Float[Array, ""] = eqx.field(default=1.0e-5, **_f64)


def pchip_slopes(x, y):
    """Fritsch–Carlson PCHIP derivatives at the knots (as `scipy.interpolate.PchipInterpolator`)."""
    h = jnp.diff(x)
    m = jnp.diff(y) / h
    if x.shape[0] == 2:
        return jnp.stack([m[0], m[0]])
    h0, h1 = h[:-1], h[1:]
    m0, m1 = m[:-1], m[1:]
    w1 = 2.0 * h1 + h0
    w2 = h1 + 2.0 * h0
    same = (m0 * m1) > 0
    safe0 = jnp.where(same, m0, 1.0)
    safe1 = jnp.where(same, m1, 1.0)
    inner = jnp.where(same, (w1 + w2) / (w1 / safe0 + w2 / safe1), 0.0)

    def edge(h0, h1, m0, m1):
        d = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        d = jnp.where(jnp.sign(d) != jnp.sign(m0), 0.0, d)
        d = jnp.where((jnp.sign(m0) != jnp.sign(m1)) & (jnp.abs(d) > 3.0 * jnp.abs(m0)), 3.0 * m0, d)
        return d

    d0 = edge(h[0], h[1], m[0], m[1])
    dn = edge(h[-1], h[-2], m[-1], m[-2])
    return jnp.concatenate([d0[None], inner, dn[None]])


def pchip_eval(x, y, d, xq):
    """Evaluate the cubic Hermite interpolant with knot slopes `d`; linear extrapolation with the end slopes."""
    xq = jnp.asarray(xq, dtype=jnp.float64)
    n = x.shape[0]
    # segment selection by an unrolled chain of `where` over the (few, static) knots: elementwise only, so XLA fuses
    # it into the ODE right-hand side (a searchsorted loop or a gather each cost a kernel launch per evaluation)
    x0, x1, y0, y1, d0, d1 = x[0], x[1], y[0], y[1], d[0], d[1]
    for j in range(1, n - 1):
        right = xq >= x[j]
        x0, x1 = jnp.where(right, x[j], x0), jnp.where(right, x[j + 1], x1)
        y0, y1 = jnp.where(right, y[j], y0), jnp.where(right, y[j + 1], y1)
        d0, d1 = jnp.where(right, d[j], d0), jnp.where(right, d[j + 1], d1)
    h = x1 - x0
    t = (xq - x0) / h
    t2, t3 = t * t, t * t * t
    inside = (2 * t3 - 3 * t2 + 1) * y0 + (t3 - 2 * t2 + t) * h * d0 + (-2 * t3 + 3 * t2) * y1 + (t3 - t2) * h * d1
    below = y[0] + d[0] * (xq - x[0])
    above = y[-1] + d[-1] * (xq - x[-1])
    return jnp.where(xq < x[0], below, jnp.where(xq > x[-1], above, inside))


def _drive_torque(law: FreewheelLaw, theta, slopes=None):
    """Drive-side characteristic T_drive(θ) for θ ≥ 0 [N m] (continued smoothly/oddly to θ < 0 where used).

    `slopes`: the table's PCHIP knot slopes if already computed (the simulator computes them once per solve)."""
    if law.kind == "table":
        d = pchip_slopes(law.twist_rad, law.torque_Nm) if slopes is None else slopes
        return pchip_eval(law.twist_rad, law.torque_Nm, d, theta)
    if law.kind == "power":
        a = jnp.abs(theta)
        pos = a > 0
        safe = jnp.where(pos, a, 1.0)  # double-where: no NaN gradient at θ = 0
        rel = jnp.where(pos, (safe / law.theta_ref_rad) ** law.exponent, 0.0)
        return law.k0 * theta * (1.0 + rel)
    if law.kind == "exponential":
        return law.torque_ref_Nm * jnp.expm1(law.k0 * theta / law.torque_ref_Nm)
    raise ValueError(f"unknown freewheel law kind {law.kind!r}")


def freewheel_small_twist_stiffness(model):
    """Stiffness of the freewheel at zero twist [N m/rad]: the law's initial slope, else `stiffness.freewheel`."""
    law = model.freewheel_law
    if law is None:
        return model.stiffness.freewheel
    if law.kind == "table":
        return pchip_slopes(law.twist_rad, law.torque_Nm)[0]
    return law.k0


def freewheel_torque(model, twist, slopes=None):
    """Elastic freewheel torque T(θ) [N m] (damping excluded), θ = φ_wheel2 − φ_driveshaft.

    Locked (`test_bench.freewheel_locked`): T = sign(θ) T_drive(|θ|), or c_FW θ without `[freewheel_law]`.
    Not locked: T = T_drive(ε softplus(θ/ε)) + k_over θ (overrun carries almost nothing).
    """
    law = model.freewheel_law
    locked = model.test_bench.freewheel_locked
    twist = jnp.asarray(twist, dtype=jnp.float64)
    if law is None:
        if locked:
            return model.stiffness.freewheel * twist
        eps = 1.0e-5
        k = model.stiffness.freewheel
        return k * eps * _softplus(twist / eps) + DEFAULT_FREEWHEEL_OVERRUN_REL * k * twist
    if locked:  # odd extension, one evaluation; |θ| by `where` keeps the tangent T'(0) at θ = 0 (d|θ|/dθ = 1 there)
        pos = twist >= 0
        return jnp.where(pos, 1.0, -1.0) * _drive_torque(law, jnp.where(pos, twist, -twist), slopes)
    eps = law.smoothing_rad
    k_over = law.overrun_stiffness_rel * freewheel_small_twist_stiffness(model)
    return _drive_torque(law, eps * _softplus(twist / eps), slopes) + k_over * twist


def freewheel_torque_sharp(model, twist):
    """The sharp one-way law T_drive(max(θ, 0)) + k_over θ (not locked), for the convergence test."""
    law = model.freewheel_law
    k_over = law.overrun_stiffness_rel * freewheel_small_twist_stiffness(model)
    return _drive_torque(law, jnp.maximum(twist, 0.0)) + k_over * twist


def freewheel_engagement(model, twist):
    """Fraction of the freewheel damping that acts: 1 when locked, σ(θ/ε) in the one-way case."""
    if model.test_bench.freewheel_locked:
        return jnp.ones_like(jnp.asarray(twist, dtype=jnp.float64))
    eps = 1.0e-5 if model.freewheel_law is None else model.freewheel_law.smoothing_rad
    return _sigmoid(twist / eps)


def freewheel_tangent(model, twist):
    """∂T/∂θ of `freewheel_torque` [N m/rad]: the load-dependent freewheel stiffness."""
    return _tangent(lambda x: freewheel_torque(model, x), twist)


def shaft_torque(model, element: str, twist, twist_rate, fw_slopes=None):
    """Torque of a torsional element ∈ {rotorshaft, intermediate_shaft, freewheel, driveshaft} [N m].

    Shafts: k θ + d θ̇. Freewheel: `freewheel_torque(θ) + d θ̇ · freewheel_engagement(θ)` (`fw_slopes`: optional
    precomputed PCHIP slopes of a `[freewheel_law]` table).
    """
    d = getattr(model.damping, element)
    if element == "freewheel":
        return freewheel_torque(model, twist, fw_slopes) + d * twist_rate * freewheel_engagement(model, twist)
    return getattr(model.stiffness, element) * twist + d * twist_rate


def shaft_tangent(model, element: str, twist):
    """∂T/∂θ of `shaft_torque` at θ̇ = 0 [N m/rad]."""
    return _tangent(lambda x: shaft_torque(model, element, x, jnp.zeros_like(x)), twist)


# --- motor torque ripple ----------------------------------------------------------------------------------------------


class TorqueRipple(eqx.Module):
    """Motor torque ripple (design section `[torque_ripple]`): T_r(φ) = Σ_k A_k sin(n_k φ_rotor + ψ_k) [N m].

    **Fields:** `orders` n_k [-] (rotor orders), `amplitude_Nm` A_k [N m], `phase_rad` ψ_k [rad]. A table against rotor
    angle is stored in this form too: its trigonometric interpolant (exact at the table points).
    """

    orders: Float[Array, " K"] = eqx.field(**_f64)
    amplitude_Nm: Float[Array, " K"] = eqx.field(**_f64)
    phase_rad: Float[Array, " K"] = eqx.field(**_f64)


def ripple_torque(model, rotor_angle):
    """Motor torque ripple at the rotor angle φ₁ [N m] (0 without `[torque_ripple]`)."""
    tr = model.torque_ripple
    rotor_angle = jnp.asarray(rotor_angle, dtype=jnp.float64)
    if tr is None:
        return jnp.zeros_like(rotor_angle)
    shape = (1,) * rotor_angle.ndim + (-1,)  # explicit ranks (no implicit rank promotion)
    arg = rotor_angle[..., None] * tr.orders.reshape(shape) + tr.phase_rad.reshape(shape)
    return jnp.sum(tr.amplitude_Nm.reshape(shape) * jnp.sin(arg), axis=-1)


# --- static inversion -------------------------------------------------------------------------------------------------


def invert_monotone(fun, target, scale, iters: int = 80):
    """Solve fun(x) = target for an increasing scalar `fun` [bisection on an expanding bracket, then Newton polish].

    **Arguments:**
    - `fun`: increasing scalar function; `target`: value to reach; `scale`: a positive size of the expected root.
    """
    target = jnp.asarray(target, dtype=jnp.float64)
    scale = jnp.asarray(scale, dtype=jnp.float64)

    def expand(_, w):
        ok = (fun(-w) < target) & (fun(w) > target)
        return jnp.where(ok, w, 2.0 * w)

    w = jax.lax.fori_loop(0, 200, expand, scale)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = fun(mid) > target
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, bisect, (-w, w))
    x = 0.5 * (lo + hi)
    for _ in range(2):
        f, df = jax.jvp(fun, (x,), (jnp.ones_like(x),))
        step = jnp.where(df > 0, (f - target) / jnp.where(df > 0, df, 1.0), 0.0)
        x = jnp.clip(x - step, lo, hi)
    return x



# --- tangents at the static load (the frequency-domain linearisation) ---------------------------------------------

N_CYCLE = 32  # samples per mesh cycle for cycle averages and the harmonics of the mesh force (up to harmonic 15)


def cycle_angles(model, mesh: str):
    """Pinion angles spanning one mesh cycle (tooth pitch 2π/z_p) [rad], shape (N_CYCLE,)."""
    z = getattr(model.teeth, PINION[mesh])
    return jnp.arange(N_CYCLE, dtype=jnp.float64) * (2.0 * math.pi / z / N_CYCLE)


def static_element_loads(model, motor_torque) -> Float[Array, " 7"]:
    """Mean element loads transmitted at steady state under motor torque T_in: torque [N m] in shafts and the
    freewheel, force [N] along the line of action in meshes and chain."""
    r = model.radius
    t1 = motor_torque
    f1 = t1 / r.pinion1
    t2 = f1 * r.wheel1
    f2 = t2 / r.pinion2
    t3 = f2 * r.wheel2
    fc = t3 / r.chainring
    return jnp.stack([t1, f1, t2, f2, t3, t3, fc])


def static_deflections(model, motor_torque_Nm) -> Float[Array, " 7"]:
    """Static deflection of each element under the mean motor torque [rad or m], element order.

    Each element's load follows from the torque balance of the chain (`static_element_loads`); its law is inverted
    (cycle-averaged force for a mesh with `[mesh_variation]`). Linear elements: load / stiffness.
    """
    loads = static_element_loads(model, motor_torque_Nm)
    out = []
    for k, name in enumerate(ELEMENTS):
        stiff = getattr(model.stiffness, name)
        scale = jnp.abs(loads[k]) / stiff + 1e-12
        if name in PINION:
            th = cycle_angles(model, name)

            def fmean(d, name=name, th=th):
                return jnp.mean(mesh_force(model, name, d, 0.0, th))

            if model.backlash is None and model.mesh_variation is None:
                out.append(loads[k] / stiff)
            else:
                out.append(invert_monotone(fmean, loads[k], scale))
        else:
            if name == "freewheel" and model.freewheel_law is not None:
                out.append(invert_monotone(lambda x: shaft_torque(model, "freewheel", x, 0.0), loads[k], scale))
            else:
                out.append(loads[k] / stiff)
    return jnp.stack(out)


def element_tangents(model, motor_torque_Nm, delta0=None) -> tuple[Float[Array, " 7"], Float[Array, " 7"]]:
    """Tangent stiffness ∂F/∂δ and tangent damping ∂F/∂δ̇ of each element at its static load, element order.

    Meshes: averaged over one mesh cycle (mean stiffness of a varying mesh; contact state of a backlash mesh).
    `delta0`: the `static_deflections` of the motor torque, if computed already.
    """
    if delta0 is None:
        delta0 = static_deflections(model, motor_torque_Nm)
    ks, ds = [], []
    for k, name in enumerate(ELEMENTS):
        d0 = delta0[k]
        if name in PINION:
            th = cycle_angles(model, name)
            kf = jax.grad(lambda d: jnp.mean(mesh_force(model, name, d, 0.0, th)))(d0)
            df = jax.grad(lambda v: jnp.mean(mesh_force(model, name, d0, v, th)))(jnp.zeros(()))
        else:
            kf = jax.grad(lambda x: shaft_torque(model, name, x, 0.0))(d0)
            df = jax.grad(lambda v: shaft_torque(model, name, d0, v))(jnp.zeros(()))
        ks.append(kf)
        ds.append(df)
    return jnp.stack(ks), jnp.stack(ds)


# --- design-file section parsers --------------------------------------------------------------------------------------


def _parse_backlash(table: dict, ctx, model) -> tuple[str, Any]:
    ctx.check_keys(table, "backlash", (), ("mesh1", "mesh2", "smoothing_rel"))
    vals = {}
    for m in MESHES:
        if m in table:
            vals[m] = ctx.number(table, "backlash", m, positive=True)
    if not vals:
        raise InputError(
            f"{ctx.path}: section [backlash] names no mesh; expected 'mesh1' and/or 'mesh2' = half clearance [m]."
        )
    for m, b in vals.items():
        if b > 1e-3:
            raise ctx.fail(f"backlash.{m}", b, "a half clearance in metres below 1e-3 (typical 1e-5 to 4e-5)")
    sm = DEFAULT_BACKLASH_SMOOTHING_REL
    if "smoothing_rel" in table:
        sm = ctx.number(table, "backlash", "smoothing_rel", positive=True)
        if sm > 0.5:
            raise ctx.fail("backlash.smoothing_rel", sm, "a relative regularisation width in (0, 0.5]")
    return "backlash", Backlash(mesh1=vals.get("mesh1"), mesh2=vals.get("mesh2"), smoothing_rel=sm)


def _parse_mesh_variation(table: dict, ctx, model) -> tuple[str, Any]:
    keys = tuple(f"{m}_{k}" for m in MESHES for k in ("depth", "contact_ratio", "fourier_cos", "fourier_sin"))
    ctx.check_keys(table, "mesh_variation", (), keys + ("smoothing",))
    vals: dict[str, Any] = {}
    for m in MESHES:
        rect = [k for k in ("depth", "contact_ratio") if f"{m}_{k}" in table]
        four = [k for k in ("fourier_cos", "fourier_sin") if f"{m}_{k}" in table]
        if rect and four:
            raise InputError(
                f"{ctx.path}: [mesh_variation] gives both {m}_depth/{m}_contact_ratio and {m}_fourier_*; "
                "expected one form per mesh."
            )
        if rect:
            for k in ("depth", "contact_ratio"):
                if f"{m}_{k}" not in table:
                    raise InputError(
                        f"{ctx.path}: key 'mesh_variation.{m}_{k}' is missing; expected a number with {m}_{rect[0]}."
                    )
            depth = ctx.number(table, "mesh_variation", f"{m}_depth", positive=True)
            if depth >= 1.0:
                raise ctx.fail(f"mesh_variation.{m}_depth", depth, "a relative depth in (0, 1) (typical 0.05 to 0.3)")
            eps = ctx.number(table, "mesh_variation", f"{m}_contact_ratio", positive=True)
            if not 1.0 < eps < 2.0:
                raise ctx.fail(f"mesh_variation.{m}_contact_ratio", eps, "a contact ratio between 1 and 2 (exclusive)")
            if depth * max(eps - 1.0, 2.0 - eps) >= 1.0:  # pragma: no cover - excluded by the bounds above
                raise ctx.fail(f"mesh_variation.{m}_depth", depth, "a depth that keeps the stiffness positive")
            vals[f"{m}_depth"], vals[f"{m}_contact_ratio"] = depth, eps
        if four:
            a = (
                ctx.number_list(table, "mesh_variation", f"{m}_fourier_cos", nonneg=False)
                if f"{m}_fourier_cos" in table
                else None
            )
            b = (
                ctx.number_list(table, "mesh_variation", f"{m}_fourier_sin", nonneg=False)
                if f"{m}_fourier_sin" in table
                else None
            )
            a = a if a is not None else [0.0] * len(b)
            b = b if b is not None else [0.0] * len(a)
            if len(a) != len(b):
                raise ctx.fail(f"mesh_variation.{m}_fourier_sin", b, f"as many harmonics as {m}_fourier_cos ({len(a)})")
            if sum(math.hypot(x, y) for x, y in zip(a, b, strict=True)) >= 1.0:
                raise ctx.fail(
                    f"mesh_variation.{m}_fourier_cos",
                    a,
                    "relative amplitudes whose sum stays below 1 (stiffness positive)",
                )
            vals[f"{m}_fourier_cos"], vals[f"{m}_fourier_sin"] = a, b
    if not vals:
        raise InputError(
            f"{ctx.path}: section [mesh_variation] names no mesh; expected mesh1_depth and mesh1_contact_ratio, "
            "or mesh1_fourier_cos/sin (and the same for mesh2)."
        )
    sm = DEFAULT_MESH_SMOOTHING
    if "smoothing" in table:
        sm = ctx.number(table, "mesh_variation", "smoothing", positive=True)
        if not MIN_MESH_SMOOTHING <= sm <= 0.2:
            raise ctx.fail("mesh_variation.smoothing", sm, f"an edge width in [{MIN_MESH_SMOOTHING}, 0.2] mesh cycles")
    return "mesh_variation", MeshVariation(**vals, smoothing=sm)


def _parse_freewheel_law(table: dict, ctx, model) -> tuple[str, Any]:
    common = ("overrun_stiffness_rel", "smoothing_rad")
    if not isinstance(table, dict):
        ctx.check_keys(table, "freewheel_law", ())
    kind = table.get("law", "table")
    forms = {
        "table": (("twist_rad", "torque_Nm"), ()),
        "power": (("theta_ref_rad", "exponent"), ("k0",)),
        "exponential": (("torque_ref_Nm",), ("k0",)),
    }
    if kind not in forms:
        raise ctx.fail("freewheel_law.law", kind, '"table", "power" or "exponential"')
    req, opt = forms[kind]
    ctx.check_keys(table, "freewheel_law", req, opt + common + ("law",))
    kw: dict[str, Any] = {}
    if "overrun_stiffness_rel" in table:
        kw["overrun_stiffness_rel"] = ctx.number(table, "freewheel_law", "overrun_stiffness_rel", nonneg=True,
                                                 below=1.0, expected="a relative overrun stiffness in [0, 1)")
    if "smoothing_rad" in table:
        kw["smoothing_rad"] = ctx.number(table, "freewheel_law", "smoothing_rad", positive=True)
    if kind == "table":
        x = ctx.number_list(table, "freewheel_law", "twist_rad")
        y = ctx.number_list(table, "freewheel_law", "torque_Nm")
        if len(x) != len(y):
            raise ctx.fail("freewheel_law.torque_Nm", y, f"as many points as twist_rad ({len(x)})")
        if len(x) < 3:
            raise ctx.fail("freewheel_law.twist_rad", x, "at least 3 points")
        if x[0] != 0.0 or y[0] != 0.0:
            raise ctx.fail("freewheel_law.twist_rad", x, "a table starting at twist 0 with torque 0")
        if any(b <= a for a, b in zip(x[:-1], x[1:], strict=True)):
            raise ctx.fail("freewheel_law.twist_rad", x, "strictly increasing twists")
        if any(b <= a for a, b in zip(y[:-1], y[1:], strict=True)):
            raise ctx.fail("freewheel_law.torque_Nm", y, "strictly increasing torques (a monotone characteristic)")
        kw.update(twist_rad=x, torque_Nm=y)
        if "smoothing_rad" not in kw:
            kw["smoothing_rad"] = 0.01 * x[1]
    else:
        k0 = (
            ctx.number(table, "freewheel_law", "k0", positive=True)
            if "k0" in table
            else float(model.stiffness.freewheel)
        )
        kw["k0"] = k0
        if kind == "power":
            kw["theta_ref_rad"] = ctx.number(table, "freewheel_law", "theta_ref_rad", positive=True)
            p = ctx.number(table, "freewheel_law", "exponent", positive=True)
            if p > 10:
                raise ctx.fail("freewheel_law.exponent", p, "an exponent in (0, 10]")
            kw["exponent"] = p
            sm = 0.01 * kw["theta_ref_rad"]
        else:
            kw["torque_ref_Nm"] = ctx.number(table, "freewheel_law", "torque_ref_Nm", positive=True)
            sm = 0.01 * kw["torque_ref_Nm"] / k0
        kw.setdefault("smoothing_rad", sm)
    return "freewheel_law", FreewheelLaw(kind=kind, **kw)


def _parse_torque_ripple(table: dict, ctx, model) -> tuple[str, Any]:
    if isinstance(table, dict) and ("angle_rad" in table or "torque_Nm" in table):
        ctx.check_keys(table, "torque_ripple", ("angle_rad", "torque_Nm"), ("period_rad",))
        ang = ctx.number_list(table, "torque_ripple", "angle_rad", nonneg=True)
        tq = ctx.number_list(table, "torque_ripple", "torque_Nm", nonneg=False)
        period = (
            ctx.number(table, "torque_ripple", "period_rad", positive=True) if "period_rad" in table else 2 * math.pi
        )
        n = len(ang)
        if len(tq) != n:
            raise ctx.fail("torque_ripple.torque_Nm", tq, f"as many values as angle_rad ({n})")
        if n < 4:
            raise ctx.fail("torque_ripple.angle_rad", ang, "at least 4 equidistant angles over one period")
        step = period / n
        for i, a in enumerate(ang):
            if abs(a - i * step) > 1e-6 * period:
                raise ctx.fail(
                    "torque_ripple.angle_rad",
                    ang,
                    f"equidistant angles 0, {step:.6g}, … covering one period of {period:.6g} rad (end point excluded)",
                )
        import numpy as np

        spec = np.fft.rfft(np.asarray(tq) - np.mean(tq)) / n
        orders, amps, phases = [], [], []
        for k in range(1, len(spec)):
            c = spec[k] * (1.0 if (n % 2 == 1 or k < n // 2) else 0.5)
            amp = 2.0 * abs(c)
            if amp == 0.0:
                continue
            # 2|c| cos(kx + arg c) = 2|c| sin(kx + arg c + π/2)
            orders.append(k * 2 * math.pi / period)
            amps.append(amp)
            phases.append(float(np.angle(c)) + math.pi / 2)
        if not orders:
            raise ctx.fail("torque_ripple.torque_Nm", tq, "a table that is not constant")
        return "torque_ripple", TorqueRipple(orders=orders, amplitude_Nm=amps, phase_rad=phases)
    ctx.check_keys(table, "torque_ripple", ("orders", "amplitude_Nm"), ("phase_rad",))
    orders = ctx.number_list(table, "torque_ripple", "orders", nonneg=True)
    if any(o <= 0 for o in orders):
        raise ctx.fail("torque_ripple.orders", orders, "positive rotor orders")
    amps = ctx.number_list(table, "torque_ripple", "amplitude_Nm", nonneg=True)
    phases = (
        ctx.number_list(table, "torque_ripple", "phase_rad", nonneg=False)
        if "phase_rad" in table
        else [0.0] * len(orders)
    )
    if len(amps) != len(orders):
        raise ctx.fail("torque_ripple.amplitude_Nm", amps, f"one amplitude per order ({len(orders)})")
    if len(phases) != len(orders):
        raise ctx.fail("torque_ripple.phase_rad", phases, f"one phase per order ({len(orders)})")
    return "torque_ripple", TorqueRipple(orders=orders, amplitude_Nm=amps, phase_rad=phases)


SECTION_PARSERS = {
    "backlash": _parse_backlash,
    "mesh_variation": _parse_mesh_variation,
    "freewheel_law": _parse_freewheel_law,
    "torque_ripple": _parse_torque_ripple,
}
