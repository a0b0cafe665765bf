"""The 8-DOF torsional oscillator of the paper (§3.1, Eqs. 1–6) as an equinox pytree.

DOFs, in this order (angles counted positive in each part's own drive direction, "unfolded" coordinates):
`rotor, pinion1, wheel1, pinion2, wheel2, driveshaft, chainring, sprocket` (φ1…φ8).
The state of a transient is `y = (φ, ω)`, φ and ω each of shape (8,) [rad, rad/s].

Every element acts between two neighbouring DOFs with a deflection that is linear in φ,
`δ_e = g_eᵀ φ`, where `g_e` is the element's coupling vector:

| element | between | g_e |
| --- | --- | --- |
| rotorshaft | 1–2 | e1 − e2 |
| mesh1 | 2–3 | r2 e2 − r3 e3 |
| intermediate_shaft | 3–4 | e3 − e4 |
| mesh2 | 4–5 | r4 e4 − r5 e5 |
| freewheel | 5–6 | e5 − e6 |
| driveshaft | 6–7 | e6 − e7 |
| chain | 7–8 | r7 e7 − r8 e8 |

With G the (7, 8) matrix of the rows g_e: `C = Gᵀ diag(c) G`, `D = Gᵀ diag(d) G`, `M = diag(J)`. This is the element
rule of docs/physics.md §1; it replaces the printed Eqs. 4–5, whose typos it corrects by construction.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import InputError
from ..names import DOFS, ELEMENTS
from . import chain, elements
from .base import AbstractDriveModel
from .elements import static_element_loads  # noqa: F401 - public here too (the chain's torque balance)
from .linearisation import Linearisation, dof_map_of

# (driving DOF, driven DOF, radius key of the driving DOF or None, radius key of the driven DOF or None)
ELEMENT_TOPOLOGY: tuple[tuple[int, int, str | None, str | None], ...] = (
    (0, 1, None, None),
    (1, 2, "pinion1", "wheel1"),
    (2, 3, None, None),
    (3, 4, "pinion2", "wheel2"),
    (4, 5, None, None),
    (5, 6, None, None),
    (6, 7, "chainring", "sprocket"),
)
LINE_OF_ACTION: frozenset[str] = frozenset({"mesh1", "mesh2", "chain"})
RADII: tuple[str, ...] = ("pinion1", "wheel1", "pinion2", "wheel2", "chainring", "sprocket")

_f64 = dict(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))


class Inertia(eqx.Module):
    """Mass moments of inertia of the 8 DOFs [kg m²]."""

    rotor: Float[Array, ""] = eqx.field(**_f64)
    pinion1: Float[Array, ""] = eqx.field(**_f64)
    wheel1: Float[Array, ""] = eqx.field(**_f64)
    pinion2: Float[Array, ""] = eqx.field(**_f64)
    wheel2: Float[Array, ""] = eqx.field(**_f64)
    driveshaft: Float[Array, ""] = eqx.field(**_f64)
    chainring: Float[Array, ""] = eqx.field(**_f64)
    sprocket: Float[Array, ""] = eqx.field(**_f64)


class Radius(eqx.Module):
    """Pitch radii of the gears and chain wheels [m]."""

    pinion1: Float[Array, ""] = eqx.field(**_f64)
    wheel1: Float[Array, ""] = eqx.field(**_f64)
    pinion2: Float[Array, ""] = eqx.field(**_f64)
    wheel2: Float[Array, ""] = eqx.field(**_f64)
    chainring: Float[Array, ""] = eqx.field(**_f64)
    sprocket: Float[Array, ""] = eqx.field(**_f64)


class Teeth(eqx.Module):
    """Tooth numbers (topology: static integers)."""

    pinion1: int = eqx.field(static=True)
    wheel1: int = eqx.field(static=True)
    pinion2: int = eqx.field(static=True)
    wheel2: int = eqx.field(static=True)
    chainring: int = eqx.field(static=True)
    sprocket: int = eqx.field(static=True)


class _ElementValues(eqx.Module):
    """One value per element of `ELEMENTS`, in its order (the fields of `Stiffness` and `Damping`)."""

    rotorshaft: Float[Array, ""] = eqx.field(**_f64)
    mesh1: Float[Array, ""] = eqx.field(**_f64)
    intermediate_shaft: Float[Array, ""] = eqx.field(**_f64)
    mesh2: Float[Array, ""] = eqx.field(**_f64)
    freewheel: Float[Array, ""] = eqx.field(**_f64)
    driveshaft: Float[Array, ""] = eqx.field(**_f64)
    chain: Float[Array, ""] = eqx.field(**_f64)


class Stiffness(_ElementValues):
    """Element stiffnesses: shafts and freewheel [N m/rad]; mesh1, mesh2, chain along the line of action [N/m]."""


class Damping(_ElementValues):
    """Element dampings: shafts and freewheel [N m s/rad]; mesh1, mesh2, chain [N s/m]."""


class Motor(eqx.Module):
    """Electric machine topology."""

    pole_pairs: int = eqx.field(static=True)
    slots: int = eqx.field(static=True)


class Excitation(eqx.Module):
    """Known excitations from component measurements (design file section `[excitation]`).

    **Arguments:**
    - `motor_torque_noise_Nm`: RMS of the broadband motor torque noise [N m], flat up to `noise_bandwidth_hz`.
    - `noise_bandwidth_hz`: bandwidth of that noise [Hz].
    - `rotor_order1_torque_rel`: first rotor order torque amplitude relative to the mean motor torque [-].
    - `transmission_error_mesh1_m`, `transmission_error_mesh2_m`: static transmission error amplitude per mesh
      harmonic [m], shape (H,).
    - `chain_polygon_m`: polygon effect amplitude at the chainring tooth order [m].
    """

    motor_torque_noise_Nm: Float[Array, ""] = eqx.field(**_f64)
    noise_bandwidth_hz: Float[Array, ""] = eqx.field(**_f64)
    rotor_order1_torque_rel: Float[Array, ""] = eqx.field(**_f64)
    transmission_error_mesh1_m: Float[Array, " H1"] = eqx.field(**_f64)
    transmission_error_mesh2_m: Float[Array, " H2"] = eqx.field(**_f64)
    chain_polygon_m: Float[Array, ""] = eqx.field(**_f64)


class TestBench(eqx.Module):
    """Test-bench arrangement (static): `load` kind and whether the engine freewheel is locked against overrun."""

    __test__ = False  # not a pytest test class

    load: str = eqx.field(static=True, default="viscous")
    freewheel_locked: bool = eqx.field(static=True, default=True)


class DriveUnit(AbstractDriveModel):
    """The 8-DOF torsional drive unit: parameters as float64 arrays, topology static.

    Optional extensions (`backlash`, `mesh_variation`, `freewheel_law`, `torque_ripple`) are `None` when the design
    file has no section for them; the transient simulator then uses the linear element. They never enter the linear
    matrices M, D, C, which describe the design model linearised at zero load.
    """

    name: str = eqx.field(static=True)
    inertia: Inertia
    radius: Radius
    teeth: Teeth
    stiffness: Stiffness
    damping: Damping
    motor: Motor
    excitation: Excitation
    test_bench: TestBench = TestBench()
    backlash: Any = None
    mesh_variation: Any = None
    freewheel_law: Any = None
    torque_ripple: Any = None
    description: str = eqx.field(static=True, default="")

    @property
    def n_dof(self) -> int:
        return len(DOFS)

    # -- AbstractDriveModel -----------------------------------------------------------------------------------------
    def dof_names(self) -> tuple[str, ...]:
        return DOFS

    def output_dof_index(self, name: str) -> int:
        if name not in DOFS:
            raise ValueError(f"unknown DOF {name!r}; expected one of {', '.join(DOFS)}")
        return DOFS.index(name)

    def element_names(self) -> tuple[str, ...]:
        return ELEMENTS

    @property
    def n_rigid(self) -> int:
        return 1

    @property
    def drive(self) -> DriveUnit:
        return self

    def with_drive(self, drive) -> DriveUnit:
        return drive

    def matrices(self):
        return mass_matrix(self), stiffness_matrix(self), damping_matrix(self)

    def has_nonlinear_sections(self) -> bool:
        """Whether a `[backlash]`, `[mesh_variation]` or `[freewheel_law]` section makes the tangent load dependent."""
        return any(getattr(self, f) is not None for f in ("backlash", "mesh_variation", "freewheel_law"))

    def linearized(self, motor_torque_Nm):
        """M, and C_t = Gᵀ diag(∂F/∂δ) G, D_t = Gᵀ diag(∂F/∂δ̇) G at the static deflections (the zero-load C, D
        without nonlinear sections)."""
        return self._tangent_matrices(motor_torque_Nm)

    def _tangent_matrices(self, motor_torque_Nm, delta0=None):
        """`linearized`, with the static deflections `delta0` (7,) if computed already."""
        if not self.has_nonlinear_sections():
            return self.matrices()
        G = coupling_matrix(self)
        k_t, d_t = elements.element_tangents(self, motor_torque_Nm, delta0)
        return jnp.diag(jnp.diag(mass_matrix(self))), G.T @ (k_t[:, None] * G), G.T @ (d_t[:, None] * G)

    def linearisation(self, motor_torque_Nm, rotor_speed_rad_s=None) -> Linearisation:
        """The `Linearisation` at the static load of the motor torque T_in [N m] and, when given, the rotor speed ω₁
        [rad/s] (the bench load damping b = T_in G²/ω₁ on the sprocket, `load_damping`). With nonlinear sections
        (`has_nonlinear_sections`) the tangent of each element at its static deflection, and the order lines of the
        meshes and the chain are the harmonics of the mesh force over a cycle."""
        T = jnp.asarray(motor_torque_Nm, dtype=jnp.float64)
        delta0 = elements.static_deflections(self, T)
        M, C, D = self._tangent_matrices(T, delta0)
        w1 = None if rotor_speed_rad_s is None else jnp.asarray(rotor_speed_rad_s, dtype=jnp.float64)
        return Linearisation(
            M=M, C=C, D=D, motor_torque=T, rotor_speed=w1,
            load_damping=None if w1 is None else load_damping(self, T, w1), coupling=coupling_matrix(self),
            stiffness=stiffness_vector(self), damping=damping_vector(self),
            static_loads=static_element_loads(self, T), static_deflections=delta0, drive=self, elements=ELEMENTS,
            dof_names=DOFS, dof_map=dof_map_of(self, DOFS), load_dof=self.output_dof_index("sprocket"),
            n_rigid=self.n_rigid, tridiagonal=self.operator_bandwidth() == 1,
            mesh_force_lines=self.has_nonlinear_sections(),
        )

    def element_energies(self, V):
        """2·U_e = k_e (g_eᵀ v)² of each element for shapes V (8, m) → (7, m)."""
        return stiffness_vector(self)[:, None] * (coupling_matrix(self) @ V) ** 2

    def coupling_vector(self, element: str):
        return coupling_matrix(self)[ELEMENTS.index(element)]

    def mass_is_diagonal(self) -> bool:
        return True

    def is_8dof_chain(self) -> bool:
        return True

    def operator_bandwidth(self) -> int:
        """1: M is diagonal and every element of the chain couples two neighbouring coordinates."""
        return max(abs(a - b) for a, b, _, _ in ELEMENT_TOPOLOGY)

    def rigid_mode(self):
        return rigid_mode(self)

    def gear_ratio(self):
        return gear_ratio(self)

    def static_equilibrium(self, motor_torque_Nm):
        return chain.static_equilibrium(self, jnp.asarray(motor_torque_Nm, dtype=jnp.float64))

    def start_velocity(self, q0, rotor_speed):
        """The rigid rotation with every element rate zero, the transmission-error rate at q0 included."""
        return chain.rigid_rotation(self, q0, rotor_speed)

    def internal_forces(self, t, q, qd, ctx=None):
        return chain.forces(self, t, q, qd, getattr(ctx, "fw_slopes", None), getattr(ctx, "mv_means", None))

    def mesh_variation_means(self):
        return elements.mesh_variation_means(self) if self.mesh_variation is not None else None

    def lateral_bearings(self):
        return None  # torsional only

    def elastic_body(self, kind: str):
        return None


# --- parameter access by `section.key` -------------------------------------------------------------------------------

PARAM_SECTIONS: tuple[str, ...] = ("inertia", "radius", "stiffness", "damping", "excitation")


def param_names(model, sections: tuple[str, ...] = ("inertia", "stiffness", "damping")) -> list[str]:
    """The `section.key` names of the scalar parameters of `model` in the given sections, in file order.

    Extension sections (e.g. `backlash`, `bearings`) are included when named in `sections` and present on the model.
    """
    names = []
    for sec in sections:
        obj = getattr(model, sec, None)
        if obj is None or not dataclasses.is_dataclass(obj):
            continue
        for f in dataclasses.fields(obj):
            if f.metadata.get("static", False):
                continue
            v = getattr(obj, f.name)
            if hasattr(v, "shape") and v.shape == ():
                names.append(f"{sec}.{f.name}")
    return names


def _split(name: str) -> tuple[str, str]:
    if name.count(".") != 1:
        raise ValueError(f"parameter name {name!r} is not of the form section.key")
    sec, key = name.split(".")
    return sec, key


def get_param(model, name: str) -> Float[Array, ""]:
    """Value of the parameter `section.key` of `model`."""
    sec, key = _split(name)
    obj = getattr(model, sec, None)
    if obj is None or not hasattr(obj, key):
        raise ValueError(f"model has no parameter {name!r}")
    return getattr(obj, key)


# Value rules of the design loader (design.py) that a single parameter can break on its own.
_POSITIVE_SECTIONS = ("inertia", "radius", "stiffness")
_NONNEGATIVE_SECTIONS = ("damping",)


def _check_param_value(model, name: str, sec: str, value: Any) -> None:
    """Concrete values follow the design file's rules (finite; inertia, radius, stiffness > 0; damping ≥ 0).

    Traced values (inside jit, grad or vmap) are not checked: a fit moves them in unconstrained coordinates.
    """
    if isinstance(value, jax.core.Tracer):
        return
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"set_params: parameter '{name}' has value {value!r}; expected a number.") from None
    if arr.shape != ():
        raise InputError(f"set_params: parameter '{name}' has shape {arr.shape}; expected a scalar.")
    v = float(arr)
    if not math.isfinite(v):
        raise InputError(f"set_params: parameter '{name}' has value {v!r}; expected a finite number.")
    if sec in _POSITIVE_SECTIONS and not v > 0:
        raise InputError(f"set_params: parameter '{name}' has value {v!r}; expected a positive number.")
    if sec in _NONNEGATIVE_SECTIONS and v < 0:
        raise InputError(f"set_params: parameter '{name}' has value {v!r}; expected a non-negative number.")


def unknown_param(model, name: str) -> InputError:
    valid = param_names(model, tuple(_sections_of(model)))
    close = difflib.get_close_matches(name, valid, n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return InputError(f"model has no parameter '{name}'{hint}; expected one of: {', '.join(valid)}.")


def _sections_of(model) -> list[str]:
    """The parameter sections of `model`: the design file's, then an extended model's own (its fields)."""
    cands = ["inertia", "radius", "stiffness", "damping", "excitation"] + [f.name for f in dataclasses.fields(model)]
    out = []
    for sec in cands:
        if sec not in out and dataclasses.is_dataclass(getattr(model, sec, None)):
            out.append(sec)
    return out


def set_params(model, values: dict[str, Any]):
    """A copy of `model` with the parameters `{section.key: value}` replaced (via `eqx.tree_at`).

    **Raises:** `InputError` (a `ValueError`) for a name the model does not have — the sentence lists the valid
    names — and, for concrete values, a value the design loader would refuse: non-finite, a non-positive inertia,
    radius or stiffness, a negative damping.
    """
    for name, value in values.items():
        if not isinstance(name, str) or name.count(".") != 1:
            raise unknown_param(model, str(name))
        sec, key = name.split(".")
        obj = getattr(model, sec, None)
        if obj is None or not dataclasses.is_dataclass(obj) or not hasattr(obj, key):
            raise unknown_param(model, name)
        _check_param_value(model, name, sec, value)
        model = eqx.tree_at(
            lambda m, s=sec, k=key: getattr(getattr(m, s), k), model, jnp.asarray(value, dtype=jnp.float64)
        )
    return model


# --- assembly --------------------------------------------------------------------------------------------------------


def inertia_vector(model: DriveUnit) -> Float[Array, " 8"]:
    """The diagonal of M [kg m²], in DOF order."""
    return jnp.stack([getattr(model.inertia, d) for d in DOFS])


def stiffness_vector(model: DriveUnit) -> Float[Array, " 7"]:
    """Element stiffnesses in element order [N m/rad or N/m]."""
    return jnp.stack([getattr(model.stiffness, e) for e in ELEMENTS])


def damping_vector(model: DriveUnit) -> Float[Array, " 7"]:
    """Element dampings in element order [N m s/rad or N s/m]."""
    return jnp.stack([getattr(model.damping, e) for e in ELEMENTS])


def coupling_matrix(model: DriveUnit) -> Float[Array, "7 8"]:
    """G: row e is the coupling vector g_e of element e, so that δ = G φ [rad or m]."""
    rows = []
    for a, b, ra, rb in ELEMENT_TOPOLOGY:
        ca = 1.0 if ra is None else getattr(model.radius, ra)
        cb = 1.0 if rb is None else getattr(model.radius, rb)
        row = jnp.zeros(len(DOFS)).at[a].set(ca).at[b].set(-cb)
        rows.append(row)
    return jnp.stack(rows)


def mass_matrix(model: DriveUnit) -> Float[Array, "8 8"]:
    """M = diag(J1…J8) [kg m²] (Eq. 3)."""
    return jnp.diag(inertia_vector(model))


def stiffness_matrix(model: DriveUnit) -> Float[Array, "8 8"]:
    """C = Gᵀ diag(c) G [N m/rad] (Eq. 5, corrected)."""
    G = coupling_matrix(model)
    C = G.T @ (stiffness_vector(model)[:, None] * G)
    return 0.5 * (C + C.T)  # exactly symmetric (the matmul's rounding is not)


def damping_matrix(model: DriveUnit, load_damping: Float[Array, ""] | float = 0.0) -> Float[Array, "8 8"]:
    """D = Gᵀ diag(d) G [N m s/rad] (Eq. 4, corrected), plus an optional viscous load `b` on the sprocket.

    **Arguments:**
    - `load_damping`: the bench load coefficient b [N m s/rad] acting as T_out = −b ω8.
    """
    G = coupling_matrix(model)
    D = G.T @ (damping_vector(model)[:, None] * G)
    D = 0.5 * (D + D.T)  # exactly symmetric
    return D.at[7, 7].add(load_damping)


def gear_ratio(model: DriveUnit) -> Float[Array, ""]:
    """Overall ratio G = (r3/r2)(r5/r4)(r8/r7): rotor speed over sprocket speed."""
    r = model.radius
    return (r.wheel1 / r.pinion1) * (r.wheel2 / r.pinion2) * (r.sprocket / r.chainring)


def rigid_mode(model: DriveUnit) -> Float[Array, " 8"]:
    """The rigid-body motion u (G u = 0) with u_rotor = 1: each DOF's speed per unit rotor speed."""
    r = model.radius
    s1 = r.pinion1 / r.wheel1
    s2 = s1 * r.pinion2 / r.wheel2
    s3 = s2 * r.chainring / r.sprocket
    one = jnp.ones(())
    return jnp.stack([one, one, s1, s1, s2, s2, s2, s3])


def disc_lateral_masses(model: DriveUnit) -> dict[str, float]:
    """Lateral mass of each gear centre (pinion1, wheel1, pinion2, wheel2) [kg]: m = 2J/r², a solid disc of the gear's
    inertia and pitch radius (the eMBD's default `bearings.<gear>_mass`, the frequency-domain bearing extension's)."""
    return {g: 2.0 * float(getattr(model.inertia, g)) / float(getattr(model.radius, g)) ** 2
            for g in ("pinion1", "wheel1", "pinion2", "wheel2")}


def load_damping(model: DriveUnit, motor_torque: float, rotor_speed: float) -> Float[Array, ""]:
    """Bench load coefficient b [N m s/rad] that holds the operating point: b = T_in G / ω8, ω8 = ω1 / G.

    **Arguments:**
    - `motor_torque`: mean motor torque T_in [N m].
    - `rotor_speed`: mean rotor speed ω1 [rad/s].
    """
    ratio = gear_ratio(model)
    return motor_torque * ratio**2 / rotor_speed


# --- the model interface as functions ----------------------------------------------------------------------------
# Every model implements `AbstractDriveModel` (model/base.py); these keep the analyses' call sites short.


def element_names(model) -> tuple[str, ...]:
    """Names of the elements whose strain energy `element_energies` reports."""
    return model.element_names()


def model_matrices(model):
    """(M, C, D) of the model at zero load [SI], the load damping excluded."""
    return model.matrices()


def element_energies(model, v):
    """Twice the strain energy of each element in the mode shapes `v` (N, m) → (E, m)."""
    return model.element_energies(v)


def n_rigid_modes(model) -> int:
    """Number of rigid-body modes (static: 1 for the free torsional chain)."""
    return model.n_rigid


def dof_names(model) -> tuple[str, ...]:
    return model.dof_names()
