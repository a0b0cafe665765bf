"""The eMBD model's bearings and seat structure (docs/physics.md §3): the gear centres, stages and seats, the
`[bearings]` parameters (`Bearings`) and the Craig–Bampton seat structure (`Structure`, `build_structure`), the
stage geometry (line of action, centre positions) and the radial bearing law (linear, clearance, Hertzian
stiffening) with its tangent. `model.embd` builds the extended model on them and re-exports every name.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

_f64 = dict(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))

STAGES: tuple[str, ...] = ("mesh1", "mesh2")
STAGE_GEARS: dict[str, tuple[str, str]] = {"mesh1": ("pinion1", "wheel1"), "mesh2": ("pinion2", "wheel2")}
GEARS: tuple[str, ...] = ("pinion1", "wheel1", "pinion2", "wheel2")
GEAR_STAGE: dict[str, str] = {"pinion1": "mesh1", "wheel1": "mesh1", "pinion2": "mesh2", "wheel2": "mesh2"}
GEAR_SEAT: dict[str, str] = {
    "pinion1": "rotor_shaft",
    "wheel1": "intermediate_shaft",
    "pinion2": "intermediate_shaft",
    "wheel2": "output_shaft",
}
SEAT_KINDS: tuple[str, ...] = ("ground", "test_rig", "housing")
BODY_KINDS: tuple[str, ...] = ("test_rig", "housing")
RIGIDABLE: tuple[str, ...] = ("rotorshaft", "intermediate_shaft", "freewheel", "driveshaft")

# Package defaults for a design without a [bearings] section (used by the model ladder, flagged in its output):
# a ball bearing's radial stiffness is 1e7–1e8 N/m (docs/physics.md §3); the geometric middle is taken. The lateral mass of
# a gear centre defaults to that of a solid disc of the gear's inertia and pitch radius, m = 2 J / r².
DEFAULT_BEARING_STIFFNESS = 3.0e7
DEFAULT_BEARING_DAMPING_RATIO = 0.02
DEFAULT_PRESSURE_ANGLE_DEG = 20.0
DEFAULT_CENTRE_ANGLES_DEG = (0.0, 60.0)
DEFAULT_REFERENCE_LOAD = 100.0
DEFAULT_CLEARANCE_SMOOTHING_REL = 0.02


# --- parameter sections ---------------------------------------------------------------------------------------------


class Bearings(eqx.Module):
    """Radial bearings of the gear centres (design section `[bearings]`).

    **Parameters** (arrays, names `bearings.<key>`): `<gear>_stiffness` k_b [N/m] (all bearings of that gear's shaft
    seen at the gear centre, in parallel), `<gear>_damping` d_b [N s/m], `<gear>_mass` lateral mass of the gear centre
    [kg], for `<gear>` in pinion1, wheel1, pinion2, wheel2; `clearance` radial clearance c [m];
    `stiffening_exponent` n [-] and `reference_load` F_ref [N] of the law dF/dδ = k_b (1 + F/F_ref)^n.

    **Topology** (static): `directions` (1: along the line of action, 2: both in-plane directions), `seats`
    (`ground`, `test_rig`, `housing`), `rigid` (gears whose bearings are rigid), `pressure_angle_deg`,
    `centre_angle_deg` (direction pinion → wheel centre of each stage in the housing plane [deg]), `has_clearance`,
    `stiffening`, `defaults` (True when these are the package defaults, not the design's).
    """

    pinion1_stiffness: Float[Array, ""] = eqx.field(**_f64)
    wheel1_stiffness: Float[Array, ""] = eqx.field(**_f64)
    pinion2_stiffness: Float[Array, ""] = eqx.field(**_f64)
    wheel2_stiffness: Float[Array, ""] = eqx.field(**_f64)
    pinion1_damping: Float[Array, ""] = eqx.field(**_f64)
    wheel1_damping: Float[Array, ""] = eqx.field(**_f64)
    pinion2_damping: Float[Array, ""] = eqx.field(**_f64)
    wheel2_damping: Float[Array, ""] = eqx.field(**_f64)
    pinion1_mass: Float[Array, ""] = eqx.field(**_f64)
    wheel1_mass: Float[Array, ""] = eqx.field(**_f64)
    pinion2_mass: Float[Array, ""] = eqx.field(**_f64)
    wheel2_mass: Float[Array, ""] = eqx.field(**_f64)
    clearance: Float[Array, ""] = eqx.field(**_f64)
    stiffening_exponent: Float[Array, ""] = eqx.field(**_f64)
    reference_load: Float[Array, ""] = eqx.field(**_f64)
    directions: int = eqx.field(static=True, default=1)
    seats: str = eqx.field(static=True, default="ground")
    rigid: tuple[str, ...] = eqx.field(static=True, default=())
    pressure_angle_deg: float = eqx.field(static=True, default=DEFAULT_PRESSURE_ANGLE_DEG)
    centre_angle_deg: tuple[float, float] = eqx.field(static=True, default=DEFAULT_CENTRE_ANGLES_DEG)
    has_clearance: bool = eqx.field(static=True, default=False)
    stiffening: bool = eqx.field(static=True, default=False)
    defaults: bool = eqx.field(static=True, default=False)


class Structure(eqx.Module):
    """A flexible structure carrying the bearing seats (design section `[housing]` or `[test_rig]`), reduced by
    Craig–Bampton at the reference material values.

    **Parameters** (names `<kind>.<key>`): `youngs_modulus` E [Pa], `density` ρ [kg/m³], `mount_stiffness` k_m [N/m]
    (each mounting point to ground, both directions), `damping_ratio` ζ [-] (stiffness-proportional, at the first
    mode). Reduced matrices scale exactly with them: K = (E/E₀) K₀ (+ mounts), M = (ρ/ρ₀) M₀, because a uniform
    change of E or ρ leaves the constraint and fixed-interface mode shapes unchanged.

    **Fields:** `mass0`, `stiffness0` reduced at E₀, ρ₀; static `kind`, `interface_names`, `seat_names`,
    `n_mounts`, `omega_ref` (first mode of the mounted body at the reference values [rad/s]), `e0`, `rho0`,
    `mount_ref`, `modal_frequency_hz` (kept fixed-interface modes, for reports), `defaults`.
    """

    youngs_modulus: Float[Array, ""] = eqx.field(**_f64)
    density: Float[Array, ""] = eqx.field(**_f64)
    mount_stiffness: Float[Array, ""] = eqx.field(**_f64)
    damping_ratio: Float[Array, ""] = eqx.field(**_f64)
    mass0: Float[Array, "r r"] = eqx.field(**_f64)
    stiffness0: Float[Array, "r r"] = eqx.field(**_f64)
    kind: str = eqx.field(static=True)
    interface_names: tuple[str, ...] = eqx.field(static=True)
    seat_names: tuple[str, ...] = eqx.field(static=True)
    n_mounts: int = eqx.field(static=True)
    omega_ref: float = eqx.field(static=True)
    e0: float = eqx.field(static=True)
    rho0: float = eqx.field(static=True)
    mount_ref: float = eqx.field(static=True)
    modal_frequency_hz: tuple[float, ...] = eqx.field(static=True, default=())
    defaults: bool = eqx.field(static=True, default=False)

    @property
    def n_coords(self) -> int:
        return self.mass0.shape[0]

    def dof_names(self) -> tuple[str, ...]:
        nm = self.n_coords - len(self.interface_names)
        return tuple(f"{self.kind}_{n}" for n in self.interface_names) + tuple(
            f"{self.kind}_mode{j + 1}" for j in range(nm)
        )

    def seat_index(self, seat: str) -> tuple[int, int]:
        i = self.interface_names.index(f"seat_{seat}_x")
        return i, i + 1

    def mount_indices(self) -> np.ndarray:
        return np.array([j for j, n in enumerate(self.interface_names) if n.startswith("mount")], dtype=int)

    def matrices(self):
        """(M, K_elastic, K_mounts, D) of the reduced body [SI]."""
        M = (self.density / self.rho0) * self.mass0
        Ke = (self.youngs_modulus / self.e0) * self.stiffness0
        sel = np.zeros(self.n_coords)
        sel[self.mount_indices()] = 1.0
        Km = self.mount_stiffness * jnp.diag(jnp.asarray(sel))
        beta = 2.0 * self.damping_ratio / self.omega_ref
        return M, Ke, Km, beta * Ke


# Shipped body parameters (see model/bodies.py for the FE models). Defaults of the [housing] / [test_rig] keys.
BODY_DEFAULTS: dict[str, dict[str, float]] = {
    "housing": dict(
        youngs_modulus=70e9, density=2700.0, mount_stiffness=5e7, damping_ratio=0.02, wall_thickness=6e-3,
        depth=40e-3, rib_thickness=10e-3, margin=40e-3, seat_mass=0.05,
    ),
    "test_rig": dict(
        youngs_modulus=210e9, density=7850.0, mount_stiffness=1e10, damping_ratio=0.02, plate_thickness=25e-3,
        margin=40e-3, seat_mass=0.2,
    ),
}
BODY_PARAMS = ("youngs_modulus", "density", "mount_stiffness", "damping_ratio")


def build_structure(kind: str, seats: dict[str, np.ndarray], params: dict[str, Any], analysis_band_hz: float,
                    defaults: bool = False) -> Structure:
    """FE model of `kind` (housing | test_rig) around the seats, reduced by Craig–Bampton so that its eigenfrequencies
    below twice `analysis_band_hz` match the full FE model (certified by `craig_bampton.choose_n_modes`)."""
    from ..craig_bampton import choose_n_modes, craig_bampton
    from .bodies import BODY_BUILDERS

    p = dict(BODY_DEFAULTS[kind])
    p.update(params)
    geo = {k: v for k, v in p.items() if k not in ("mount_stiffness", "damping_ratio")}
    fe = BODY_BUILDERS[kind](seats, **geo)
    K = fe.stiffness.copy()
    mounts = np.array(fe.interface[-2 * fe.n_mounts:])
    K[mounts, mounts] += p["mount_stiffness"]
    n_modes = choose_n_modes(fe.mass, K, fe.interface, 2.0 * analysis_band_hz)
    body = craig_bampton(fe.mass, fe.stiffness, tuple(fe.interface), n_modes)
    # First mode of the mounted body (reference of the stiffness-proportional damping), eagerly in SciPy.
    import scipy.linalg

    Mr, Kr = np.asarray(body.mass), np.asarray(body.stiffness).copy()
    nb = len(fe.interface)
    j = np.arange(nb - 2 * fe.n_mounts, nb)
    Kr[j, j] += p["mount_stiffness"]
    lam1 = scipy.linalg.eigh(Kr, Mr, eigvals_only=True, subset_by_index=[0, 0])[0]
    f1 = float(np.sqrt(max(lam1, 0.0)) / (2 * math.pi))
    return Structure(
        youngs_modulus=p["youngs_modulus"], density=p["density"], mount_stiffness=p["mount_stiffness"],
        damping_ratio=p["damping_ratio"], mass0=body.mass, stiffness0=body.stiffness, kind=kind,
        interface_names=fe.interface_names, seat_names=fe.seat_names, n_mounts=fe.n_mounts,
        omega_ref=2.0 * math.pi * f1, e0=fe.youngs_modulus, rho0=fe.density, mount_ref=float(p["mount_stiffness"]),
        modal_frequency_hz=tuple(float(x) for x in np.asarray(body.modal_frequency_hz)), defaults=defaults,
    )


# --- geometry -------------------------------------------------------------------------------------------------------


def line_of_action(bearings: Bearings) -> dict[str, np.ndarray]:
    """Line-of-action unit vector n of each stage in the housing plane (static).

    With e the unit vector pinion → wheel centre (`centre_angle_deg`) and t = e rotated by +90°,
    n = cos α t + sin α e (α the pressure angle): the sign of α chooses the loaded flank.
    """
    alpha = math.radians(bearings.pressure_angle_deg)
    n = {}
    for stage, g in zip(STAGES, bearings.centre_angle_deg, strict=True):
        e = np.array([math.cos(math.radians(g)), math.sin(math.radians(g))])
        t = np.array([-e[1], e[0]])
        n[stage] = math.cos(alpha) * t + math.sin(alpha) * e
    return n


def stage_geometry(drive, bearings: Bearings) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Shaft centres [m] (centre distance of a stage r_p + r_g, design radii; evaluated eagerly, for building the
    structures) and the line-of-action vectors (`line_of_action`)."""
    from .bodies import shaft_centres

    r = drive.radius
    a1 = float(r.pinion1) + float(r.wheel1)
    a2 = float(r.pinion2) + float(r.wheel2)
    g1, g2 = bearings.centre_angle_deg
    return shaft_centres(a1, a2, g1, g2), line_of_action(bearings)


# --- the laws -------------------------------------------------------------------------------------------------------


def _stiffening_ratio(x, a, p):
    """R(x) = ((1 + a x)^p − 1) / (a p x), R(0) = 1, for x ≥ 0 (safe at 0 for values and gradients)."""
    small = a * x < 1e-8
    xs = jnp.where(small, 1.0, x)
    r = jnp.expm1(p * jnp.log1p(a * xs)) / (a * p * xs)
    return jnp.where(small, 1.0 + 0.5 * (p - 1.0) * a * x, r)


def bearing_force(bearings: Bearings, gear: str, delta, delta_dot):
    """Radial bearing force of `gear` [N] for the relative displacement δ = u_gear − u_seat [m] (shape (d,), d the
    number of directions) and its rate.

    Linear: F = k δ + d δ̇. With a clearance c (`has_clearance`): the spring acts on the smoothed radial overlap
    g = ½[(ρ − c) + √((ρ − c)² + ε²)], ε = 0.02 c, ρ = |δ|, along δ/ρ. With stiffening (`stiffening`):
    F_el = F_ref [(1 + (1 − n) k g / F_ref)^{1/(1−n)} − 1], so that dF/dg = k (1 + F/F_ref)^n.
    """
    k = getattr(bearings, f"{gear}_stiffness")
    d = getattr(bearings, f"{gear}_damping")
    damp = d * delta_dot
    if not bearings.has_clearance and not bearings.stiffening:
        return k * delta + damp
    n = bearings.stiffening_exponent
    a = (1.0 - n) * k / bearings.reference_load
    p = 1.0 / (1.0 - n)
    if not bearings.has_clearance:
        r2 = jnp.sum(delta**2)
        pos = r2 > 0
        rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)  # |δ| with a finite gradient at δ = 0
        ratio = _stiffening_ratio(rho, a, p) if bearings.stiffening else 1.0
        return k * ratio * delta + damp
    c = bearings.clearance
    eps = DEFAULT_CLEARANCE_SMOOTHING_REL * c
    rho = jnp.sqrt(jnp.sum(delta**2) + (1e-3 * eps) ** 2)
    g = 0.5 * ((rho - c) + jnp.sqrt((rho - c) ** 2 + eps**2))
    ratio = _stiffening_ratio(g, a, p) if bearings.stiffening else 1.0
    contact = g / jnp.maximum(rho, 1e-30)
    return k * ratio * contact * delta + contact * damp


def bearing_tangent(bearings: Bearings, gear: str, load):
    """Tangent radial stiffness k_b (1 + F/F_ref)^n [N/m] of `gear`'s bearings under the static load F [N]
    (the clearance is closed under load)."""
    k = getattr(bearings, f"{gear}_stiffness")
    if not bearings.stiffening:
        return k
    return k * (1.0 + jnp.abs(load) / bearings.reference_load) ** bearings.stiffening_exponent
