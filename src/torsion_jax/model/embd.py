"""The lumped eMBD extension (paper §2.8 steps c–f, §3.3; docs/physics.md §3): gear-centre lateral DOFs on radial bearings,
bearing seats on ground, on a stiff test-rig plate or on a flexible housing (Craig–Bampton bodies).

**Coordinates.** The full coordinate vector is

    z = [φ (8 torsional DOFs, in `DOFS` order) | u (gear-centre lateral DOFs) | q_s (structure: seat and mount
         DOFs, then fixed-interface modal amplitudes)]

The gear centres are `pinion1, wheel1` (stage `mesh1`) and `pinion2, wheel2` (stage `mesh2`). With
`bearings.directions = 1` each centre moves along its stage's line of action n (one DOF `<gear>_loa` [m]); with
`directions = 2` in both in-plane directions of the housing frame (`<gear>_x`, `<gear>_y` [m]).

**Mesh.** δ = hᵀz − e(φ_p), h = g + [n on the pinion's lateral DOFs, −n on the wheel's]: in docs/physics.md §3's form
h = [n_x, n_y, r_p, −n_x, −n_y, −r_g] for q = [x_p, y_p, θ_p, x_g, y_g, θ_g]. The mesh stiffness matrix is c h hᵀ.

**Bearings.** Each gear centre sits on its shaft's bearings, lumped into one radial spring–damper k_b, d_b between
the centre and its seat: F = k_b (u_gear − u_seat) + d_b (u̇_gear − u̇_seat) (linear law); optionally a radial
clearance (dead zone, smoothed) and stiffening with load (Hertzian contact, dF/dδ = k_b (1 + F/F_ref)^n, n = 1/3 for
ball bearings). Rigid bearings (`"rigid"`) tie the centre to its seat exactly (a constraint, not a large spring):
with rigid bearings on ground the model *is* the 8-DOF oscillator.

**Structure.** The seats (`bearings.seats`) are the ground, the test-rig plate or the housing, each a Craig–Bampton
body (`model/bodies.py`, `craig_bampton.py`) held by mounting springs to the ground; structural damping is
stiffness-proportional with ratio ζ at the body's first mode (paper Table 4: 2 %).

**Rigid torsional elements** (`rigid_elements`, used by the model ladder): an element made rigid ties its two DOFs
(φ_b = φ_a); tied DOFs are merged into one coordinate named `"a+b"`.

The model holds the torsional `DriveUnit` (`drive`) and exposes its sections under the same names (`inertia`,
`stiffness`, …), so `get_param(model, "stiffness.mesh1")`, `set_params` and every analysis work unchanged; its own
parameters live under `bearings.*`, `housing.*`, `test_rig.*`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..errors import InputError
from . import elements, excitation
from .base import AbstractDriveModel
from .drive_unit import (
    DOFS,
    ELEMENT_TOPOLOGY,
    ELEMENTS,
    coupling_matrix,
    damping_vector,
    disc_lateral_masses,
    gear_ratio,
    rigid_mode,
    static_element_loads,
    stiffness_vector,
)
from .linearisation import dof_map_of

_f64 = dict(converter=lambda x: jnp.asarray(x, dtype=jnp.float64))

from .bearings import (  # noqa: F401 - re-exported: `model.embd` is where these names are imported from
    BODY_DEFAULTS,
    BODY_KINDS,
    BODY_PARAMS,
    DEFAULT_BEARING_DAMPING_RATIO,
    DEFAULT_BEARING_STIFFNESS,
    DEFAULT_CENTRE_ANGLES_DEG,
    DEFAULT_CLEARANCE_SMOOTHING_REL,
    DEFAULT_PRESSURE_ANGLE_DEG,
    DEFAULT_REFERENCE_LOAD,
    GEAR_SEAT,
    GEAR_STAGE,
    GEARS,
    RIGIDABLE,
    SEAT_KINDS,
    STAGE_GEARS,
    STAGES,
    Bearings,
    Structure,
    bearing_force,
    bearing_tangent,
    build_structure,
    line_of_action,
    stage_geometry,
)

# --- the extended model ---------------------------------------------------------------------------------------------


class _Layout:
    """Static bookkeeping of the full coordinates, the constraints and the reduced coordinates (NumPy)."""

    def __init__(self, m: ExtendedDriveUnit):
        b = m.bearings
        self.names: list[str] = list(DOFS)
        self.lat: dict[str, list[int]] = {}
        self.dirs = 0 if b is None else b.directions
        if b is not None:
            for g in GEARS:
                idx = []
                for d in (("loa",) if b.directions == 1 else ("x", "y")):
                    idx.append(len(self.names))
                    self.names.append(f"{g}_{d}")
                self.lat[g] = idx
        self.structure = m.structure
        self.s0 = len(self.names)
        if self.structure is not None:
            self.names += list(self.structure.dof_names())
        nf = len(self.names)
        self.n_full = nf
        # Constraints: slave coordinates expressed in the others. Torsional ties by union-find over rigid elements.
        parent = list(range(8))

        def find(i):
            while parent[i] != i:
                i = parent[i]
            return i

        for e in m.rigid_elements:
            a, bb, _, _ = ELEMENT_TOPOLOGY[ELEMENTS.index(e)]
            ra, rb = find(a), find(bb)
            parent[max(ra, rb)] = min(ra, rb)
        groups: dict[int, list[int]] = {}
        for i in range(8):
            groups.setdefault(find(i), []).append(i)
        T_rows: dict[int, dict[int, float]] = {}  # full index -> {master full index: coef}
        for root, mem in groups.items():
            for i in mem:
                T_rows[i] = {root: 1.0}
        rigid = () if b is None else b.rigid
        self.n_vec = {}
        if b is not None:
            nvec = line_of_action(b)
            self.n_vec = nvec
            for g in GEARS:
                if g in rigid:
                    # u_gear = u_seat (projected on n in the 1-direction model); 0 on ground.
                    for k, i in enumerate(self.lat[g]):
                        row = {}
                        if self.structure is not None:
                            ix, iy = self.structure.seat_index(GEAR_SEAT[g])
                            if self.dirs == 1:
                                n = nvec[GEAR_STAGE[g]]
                                row = {self.s0 + ix: float(n[0]), self.s0 + iy: float(n[1])}
                            else:
                                row = {self.s0 + (ix if k == 0 else iy): 1.0}
                        T_rows[i] = row
                else:
                    for i in self.lat[g]:
                        T_rows[i] = {i: 1.0}
        for i in range(self.s0, nf):
            T_rows[i] = {i: 1.0}
        masters = [i for i in range(nf) if T_rows[i] == {i: 1.0}]
        col = {j: c for c, j in enumerate(masters)}
        T = np.zeros((nf, len(masters)))
        for i, row in T_rows.items():
            for j, v in row.items():
                T[i, col[j]] += v
        self.T = T
        self.masters = masters
        names = []
        for j in masters:
            if j < 8:
                names.append("+".join(DOFS[i] for i in groups[j]))
            else:
                names.append(self.names[j])
        self.reduced_names = tuple(names)
        self.dof_group = {DOFS[i]: col[find(i)] for i in range(8)}


class ExtendedDriveUnit(AbstractDriveModel):
    """The torsional drive unit with gear-centre lateral DOFs, bearings and a flexible seat structure.

    **Fields:**
    - `drive`: the torsional `DriveUnit` (its sections are exposed as attributes of this model).
    - `bearings`: `Bearings` or None (no lateral DOFs).
    - `housing`, `test_rig`: `Structure` or None; the one named by `bearings.seats` carries the seats.
    - `rigid_elements`: torsional elements treated as rigid (static; the model ladder's variants A, B).

    Implements `AbstractDriveModel` (model/base.py): the linear matrices in reduced coordinates, the element energies,
    and the transient's `internal_forces`, `static_equilibrium` and start state.
    """

    drive: Any
    bearings: Bearings | None = None
    housing: Structure | None = None
    test_rig: Structure | None = None
    rigid_elements: tuple[str, ...] = eqx.field(static=True, default=())

    # -- the torsional sections, under their own names -------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.drive.name

    @property
    def description(self) -> str:
        return self.drive.description

    inertia = property(lambda self: self.drive.inertia)
    radius = property(lambda self: self.drive.radius)
    teeth = property(lambda self: self.drive.teeth)
    stiffness = property(lambda self: self.drive.stiffness)
    damping = property(lambda self: self.drive.damping)
    motor = property(lambda self: self.drive.motor)
    excitation = property(lambda self: self.drive.excitation)
    test_bench = property(lambda self: self.drive.test_bench)
    backlash = property(lambda self: self.drive.backlash)
    mesh_variation = property(lambda self: self.drive.mesh_variation)
    freewheel_law = property(lambda self: self.drive.freewheel_law)
    torque_ripple = property(lambda self: self.drive.torque_ripple)

    def lateral_bearings(self):
        return self.bearings

    def elastic_body(self, kind: str):
        if kind not in BODY_KINDS:
            raise ValueError(f"body kind {kind!r}; expected one of {BODY_KINDS}")
        return getattr(self, kind)

    def __check_init__(self):
        for e in self.rigid_elements:
            if e not in RIGIDABLE:
                raise ValueError(f"rigid element {e!r} must be one of {RIGIDABLE}")
        if self.bearings is not None and self.bearings.seats != "ground":
            if getattr(self, self.bearings.seats) is None:
                raise ValueError(f"bearings.seats = {self.bearings.seats!r} but the model has no such structure")

    @property
    def structure(self) -> Structure | None:
        """The structure carrying the seats (None: ground)."""
        if self.bearings is None or self.bearings.seats == "ground":
            return None
        return getattr(self, self.bearings.seats)

    @property
    def n_rigid(self) -> int:
        return 1

    def _layout(self) -> _Layout:
        return _Layout(self)

    # -- assembly in full coordinates -------------------------------------------------------------------------------
    def _element_rows(self, L: _Layout):
        """H (7, N_full): δ_e = H_e z for the torsional elements (meshes with their lateral terms)."""
        G = coupling_matrix(self.drive)
        H = jnp.zeros((len(ELEMENTS), L.n_full)).at[:, :8].set(G)
        if self.bearings is not None:
            for stage in STAGES:
                e = ELEMENTS.index(stage)
                pin, whl = STAGE_GEARS[stage]
                n = L.n_vec[stage]
                coefs = (1.0,) if L.dirs == 1 else (float(n[0]), float(n[1]))
                for k, c in enumerate(coefs):
                    H = H.at[e, L.lat[pin][k]].add(c).at[e, L.lat[whl][k]].add(-c)
        return H

    def _bearing_rows(self, L: _Layout):
        """[(gear, B (d, N_full))]: relative displacement u_gear − u_seat of each flexible bearing."""
        out = []
        if self.bearings is None:
            return out
        for g in GEARS:
            if g in self.bearings.rigid:
                continue
            B = np.zeros((len(L.lat[g]), L.n_full))
            for k, i in enumerate(L.lat[g]):
                B[k, i] = 1.0
                if L.structure is not None:
                    ix, iy = L.structure.seat_index(GEAR_SEAT[g])
                    if L.dirs == 1:
                        n = L.n_vec[GEAR_STAGE[g]]
                        B[k, L.s0 + ix] -= n[0]
                        B[k, L.s0 + iy] -= n[1]
                    else:
                        B[k, L.s0 + (ix if k == 0 else iy)] -= 1.0
            out.append((g, jnp.asarray(B)))
        return out

    def _full_matrices(self, L: _Layout, bearing_k=None, element_k=None, element_d=None):
        H = self._element_rows(L)
        n = L.n_full
        m_diag = jnp.zeros(n).at[:8].set(jnp.stack([getattr(self.drive.inertia, d) for d in DOFS]))
        if self.bearings is not None:
            for g in GEARS:
                m_diag = m_diag.at[jnp.asarray(L.lat[g])].set(getattr(self.bearings, f"{g}_mass"))
        M = jnp.diag(m_diag)
        ke = stiffness_vector(self.drive) if element_k is None else element_k
        de = damping_vector(self.drive) if element_d is None else element_d
        C = H.T @ (ke[:, None] * H)
        D = H.T @ (de[:, None] * H)
        for g, B in self._bearing_rows(L):
            k = getattr(self.bearings, f"{g}_stiffness") if bearing_k is None else bearing_k[g]
            C = C + k * (B.T @ B)
            D = D + getattr(self.bearings, f"{g}_damping") * (B.T @ B)
        s = L.structure
        if s is not None:
            Ms, Ke, Km, Ds = s.matrices()
            sl = slice(L.s0, n)
            M = M.at[sl, sl].add(Ms)
            C = C.at[sl, sl].add(Ke + Km)
            D = D.at[sl, sl].add(Ds)
        return M, C, D, H

    def matrices(self, bearing_k=None, element_k=None, element_d=None):
        """(M, C, D) in the reduced coordinates [SI] at zero load (load damping excluded).

        **Arguments (optional):** `bearing_k` {gear: k [N/m]} replacing the bearing stiffnesses; `element_k`,
        `element_d` (7,) replacing the torsional element stiffnesses/dampings (tangents at a load).
        """
        L = self._layout()
        M, C, D, _ = self._full_matrices(L, bearing_k, element_k, element_d)
        T = jnp.asarray(L.T)
        sym = lambda A: 0.5 * (A + A.T)  # noqa: E731
        return sym(T.T @ M @ T), sym(T.T @ C @ T), sym(T.T @ D @ T)

    def linearized(self, motor_torque_Nm):
        """Tangent (M, C_t, D_t) at the static load of `motor_torque_Nm` [N m]: the torsional element tangents of the
        nonlinear sections (`elements.element_tangents` on the torsional model, whose static element loads are the
        same) and the bearing tangents `bearing_tangent` at the static bearing loads. Load damping excluded."""
        ek = ed = None
        drv = self.drive
        if drv.has_nonlinear_sections():
            ek, ed = elements.element_tangents(drv, motor_torque_Nm)
        bk = None
        if self.bearings is not None and self.bearings.stiffening:
            loads = self.static_bearing_loads(motor_torque_Nm)
            bk = {g: bearing_tangent(self.bearings, g, loads[g]) for g in GEARS}
        return self.matrices(bk, ek, ed)

    def linearisation(self, motor_torque_Nm, rotor_speed_rad_s=None):
        """The torsional drive's `Linearisation` (its element loads and deflections, bench load damping, pinion speeds
        and element laws) in the reduced coordinates: the tangents of `linearized` (torsional and bearing tangents),
        the coupling vectors with their lateral terms (`coupling_matrix`); the order lines are the linear ones."""
        lin = self.drive.linearisation(motor_torque_Nm, rotor_speed_rad_s)
        M, C, D = self.linearized(lin.motor_torque)
        names = self.dof_names()
        return dataclasses.replace(
            lin, M=M, C=C, D=D, coupling=self.coupling_matrix(), dof_names=names,
            dof_map=dof_map_of(self, DOFS + names), load_dof=self.output_dof_index("sprocket"), n_rigid=self.n_rigid,
            tridiagonal=self.operator_bandwidth() == 1, mesh_force_lines=False,
        )

    def coupling_vector(self, element: str):
        """Row of `coupling_matrix` for a torsional element: δ_e = g_eᵀ q in reduced coordinates (N,)."""
        return self.coupling_matrix()[ELEMENTS.index(element)]

    def coupling_matrix(self):
        """H T (7, N): the deflection of each torsional element, δ_e = (H T)_e q, in reduced coordinates (for tonal
        forcing: a transmission error e of element e acts as the force c_e e (H T)_eᵀ)."""
        L = self._layout()
        return self._element_rows(L) @ jnp.asarray(L.T)

    def transform(self):
        """T (N_full, N): full coordinates z = T q (static, NumPy)."""
        return self._layout().T

    def full_dof_names(self) -> tuple[str, ...]:
        return tuple(self._layout().names)

    # -- AbstractDriveModel -----------------------------------------------------------------------------------------
    def dof_names(self) -> tuple[str, ...]:
        return self._layout().reduced_names

    def element_names(self) -> tuple[str, ...]:
        names = list(ELEMENTS)
        if self.bearings is not None:
            names += [f"bearing_{g}" for g in GEARS]
        s = self.structure
        if s is not None:
            names += [s.kind, f"{s.kind}_mounts"]
        return tuple(names)

    def element_energies(self, V):
        """Twice the strain energy of each element in the shapes V (N, m) → (E, m); their sum is vᵀ C v."""
        L = self._layout()
        Z = jnp.asarray(L.T) @ V
        H = self._element_rows(L)
        rows = [stiffness_vector(self.drive)[:, None] * (H @ Z) ** 2]
        if self.bearings is not None:
            rb = dict(self._bearing_rows(L))
            for g in GEARS:
                if g in rb:
                    k = getattr(self.bearings, f"{g}_stiffness")
                    rows.append((k * jnp.sum((rb[g] @ Z) ** 2, axis=0))[None, :])
                else:
                    rows.append(jnp.zeros((1, Z.shape[1])))
        s = L.structure
        if s is not None:
            _, Ke, Km, _ = s.matrices()
            Zs = Z[L.s0:]
            rows.append(jnp.einsum("im,ij,jm->m", Zs, Ke, Zs)[None, :])
            rows.append(jnp.einsum("im,ij,jm->m", Zs, Km, Zs)[None, :])
        return jnp.concatenate(rows, axis=0)

    # -- the transient hook -----------------------------------------------------------------------------------------
    def output_dof_index(self, name: str) -> int:
        """Index of a DOF in the reduced coordinates (a torsional DOF merged by rigid elements maps to its group)."""
        L = self._layout()
        if name in L.dof_group:
            return int(L.dof_group[name])
        if name in L.reduced_names:
            return L.reduced_names.index(name)
        raise ValueError(f"model has no DOF {name!r}; DOFs: {', '.join(L.reduced_names)}")

    def mass_is_diagonal(self) -> bool:
        return self.structure is None

    def is_8dof_chain(self) -> bool:
        return False  # its reduced coordinates are its own (lateral DOFs, bodies, rigid elements), even with none

    def with_drive(self, drive) -> ExtendedDriveUnit:
        return eqx.tree_at(lambda m: m.drive, self, drive)

    def gear_ratio(self):
        """Rotor speed over sprocket speed, from the rigid rotation of the reduced coordinates."""
        return 1.0 / self.rigid_mode()[self.output_dof_index("sprocket")]

    def start_velocity(self, q0, rotor_speed):
        """ω1 · rigid_mode (lateral and structure DOFs at rest)."""
        return rotor_speed * self.rigid_mode()

    def rigid_mode(self):
        """Rigid rotation (N,): each coordinate's rate per unit rotor speed (lateral and structure DOFs 0)."""
        L = self._layout()
        u = rigid_mode(self.drive)
        out = jnp.zeros(len(L.masters))
        for c, j in enumerate(L.masters):
            if j < 8:
                out = out.at[c].set(u[j])
        return out

    def internal_forces(self, t, q, qd, ctx=None):
        """Generalised internal forces (N,) in reduced coordinates: −(element restoring forces), with the element laws
        of `model/elements.py` on the extended deflections δ = hᵀz − e(φ_p) and the bearing law `bearing_force`."""
        L = self._layout()
        T = jnp.asarray(L.T)
        z = T @ q
        zd = T @ qd
        H = self._element_rows(L)
        dl = H @ z
        dld = H @ zd
        f = jnp.zeros(L.n_full)
        drv = self.drive
        for k, e in enumerate(ELEMENTS):
            if e in self.rigid_elements:
                continue
            if e in ("mesh1", "mesh2", "chain"):
                pin = DOFS.index(elements.PINION[e])
                ee, ed = excitation.transmission_error_and_rate(drv, e, z[pin], zd[pin])
                F = elements.mesh_force(drv, e, dl[k] - ee, dld[k] - ed, z[pin])
            else:
                F = elements.shaft_torque(drv, e, dl[k], dld[k])
            f = f - H[k] * F
        for g, B in self._bearing_rows(L):
            F = bearing_force(self.bearings, g, B @ z, B @ zd)
            f = f - B.T @ F
        s = L.structure
        if s is not None:
            _, Ke, Km, Ds = s.matrices()
            zs, zsd = z[L.s0:], zd[L.s0:]
            f = f.at[L.s0:].add(-(Ke + Km) @ zs - Ds @ zsd)
        return T.T @ f

    def static_bearing_loads(self, motor_torque) -> dict[str, Float[Array, ""]]:
        """Static radial load of each gear centre's bearings under the mean motor torque [N]: the mesh force of its
        stage (the line-of-action force F = T / r_p)."""
        loads = static_element_loads(self.drive, motor_torque)
        return {g: jnp.abs(loads[ELEMENTS.index(GEAR_STAGE[g])]) for g in GEARS}

    def at_load(self, motor_torque) -> ExtendedDriveUnit:
        """The model with its bearing stiffnesses replaced by their tangents at the static load of `motor_torque`
        [N m] (`bearing_tangent`); unchanged for linear bearings."""
        if self.bearings is None or not self.bearings.stiffening:
            return self
        loads = self.static_bearing_loads(motor_torque)
        b = self.bearings
        for g in GEARS:
            b = eqx.tree_at(lambda x, g=g: getattr(x, f"{g}_stiffness"), b, bearing_tangent(b, g, loads[g]))
        b = dataclasses.replace(b, stiffening=False, has_clearance=False)
        return dataclasses.replace(self, bearings=b)

    def static_equilibrium(self, motor_torque_Nm, iters: int = 25):
        """Static deflection q0 (N,) under the mean motor torque with q[rotor] = 0: Newton on `internal_forces`
        (exact in one step for linear laws; the iterations serve clearance and stiffening)."""
        return _static_equilibrium(self, jnp.asarray(motor_torque_Nm, dtype=jnp.float64), iters)


@eqx.filter_jit
def _static_equilibrium(model: ExtendedDriveUnit, motor_torque, iters: int):
    N = len(model.dof_names())
    i_m = model.output_dof_index("rotor")
    i_l = model.output_dof_index("sprocket")
    fs = jnp.zeros(N).at[i_m].add(motor_torque).at[i_l].add(-motor_torque * gear_ratio(model.drive))
    keep = np.array([i for i in range(N) if i != i_m])
    zero = jnp.zeros(N)

    def res(x):
        q = jnp.zeros(N).at[keep].set(x)
        return (model.internal_forces(0.0, q, zero) + fs)[keep]

    def step(_, x):
        return x - jnp.linalg.solve(jax.jacfwd(res)(x), res(x))

    x = jax.lax.fori_loop(0, iters, step, jnp.zeros(N - 1))
    return jnp.zeros(N).at[keep].set(x)


# --- design data ----------------------------------------------------------------------------------------------------

BEARING_KEYS = tuple(f"{g}_{p}" for p in ("stiffness", "damping", "mass") for g in GEARS) + (
    "directions", "seats", "pressure_angle_deg", "mesh1_centre_angle_deg", "mesh2_centre_angle_deg", "clearance",
    "stiffening_exponent", "reference_load",
)
BODY_KEYS = {
    "housing": ("youngs_modulus", "density", "mount_stiffness", "damping_ratio", "wall_thickness", "depth",
                "rib_thickness", "margin", "seat_mass", "analysis_band_hz"),
    "test_rig": ("youngs_modulus", "density", "mount_stiffness", "damping_ratio", "plate_thickness", "margin",
                 "seat_mass", "analysis_band_hz"),
}
BODY_POSITIVE = {"youngs_modulus", "density", "mount_stiffness", "wall_thickness", "depth", "rib_thickness",
                 "plate_thickness", "margin", "analysis_band_hz"}


def default_bearing_values(drive) -> dict[str, float]:
    """Package defaults of the bearing parameters for `drive` (see the constants above)."""
    out = {}
    masses = disc_lateral_masses(drive)
    for g in GEARS:
        m = masses[g]
        k = DEFAULT_BEARING_STIFFNESS
        out[f"{g}_mass"] = m
        out[f"{g}_stiffness"] = k
        out[f"{g}_damping"] = 2.0 * DEFAULT_BEARING_DAMPING_RATIO * math.sqrt(k * m)
    return out


def make_bearings(drive, values: dict[str, Any] | None = None, **static) -> Bearings:
    """`Bearings` for `drive` from {key: value} (missing keys: package defaults; `"rigid"` stiffness allowed)."""
    vals = default_bearing_values(drive)
    vals.update(dict(clearance=0.0, stiffening_exponent=0.0, reference_load=DEFAULT_REFERENCE_LOAD))
    rigid = list(static.pop("rigid", ()))
    for k, v in (values or {}).items():
        if isinstance(v, str) and v == "rigid":
            rigid.append(k.removesuffix("_stiffness"))
            vals[k] = math.inf
        else:
            vals[k] = v
    for g in rigid:  # a rigid bearing's stiffness is never used; keep it finite for the pytree
        vals[f"{g}_stiffness"] = 0.0 if not math.isfinite(float(vals[f"{g}_stiffness"])) else vals[f"{g}_stiffness"]
    fields = {f.name for f in dataclasses.fields(Bearings) if not f.metadata.get("static", False)}
    arrays = {k: v for k, v in vals.items() if k in fields}
    st = dict(has_clearance=float(vals["clearance"]) > 0, stiffening=float(vals["stiffening_exponent"]) > 0)
    st.update(static)
    return Bearings(**arrays, rigid=tuple(sorted(set(rigid))), **st)


def _sections(ctx) -> dict:
    return ctx.__dict__.setdefault("_embd_sections", {})


def _parse_bearings(table: dict, ctx, model):
    ctx.check_keys(table, "bearings", (), BEARING_KEYS)
    out: dict[str, Any] = {}
    for g in GEARS:
        for p in ("stiffness", "damping", "mass"):
            key = f"{g}_{p}"
            if key not in table:
                continue
            v = table[key]
            if p == "stiffness" and isinstance(v, str):
                if v != "rigid":
                    raise ctx.fail(f"bearings.{key}", v, 'a positive number [N/m], a list of them, or "rigid"')
                out[key] = "rigid"
                continue
            if p == "stiffness" and isinstance(v, list):
                ks = ctx.number_list(table, "bearings", key)
                if any(k <= 0 for k in ks):
                    raise ctx.fail(f"bearings.{key}", v, "a list of positive bearing stiffnesses [N/m]")
                out[key] = float(sum(ks))  # the bearings of one shaft act in parallel at the gear centre
                continue
            out[key] = ctx.number(table, "bearings", key, positive=(p != "damping"), nonneg=(p == "damping"))
    static: dict[str, Any] = {}
    if "directions" in table:
        d = ctx.integer(table, "bearings", "directions")
        if d not in (1, 2):
            raise ctx.fail("bearings.directions", d, "1 (along the line of action) or 2 (both in-plane directions)")
        static["directions"] = d
    if "seats" in table:
        s = table["seats"]
        if s not in SEAT_KINDS:
            raise ctx.fail("bearings.seats", s, "one of " + ", ".join(f'"{k}"' for k in SEAT_KINDS))
        static["seats"] = s
    if "pressure_angle_deg" in table:
        a = ctx.number(table, "bearings", "pressure_angle_deg")
        if not -45.0 <= a <= 45.0:
            raise ctx.fail("bearings.pressure_angle_deg", a, "a pressure angle between -45 and 45 degrees")
        static["pressure_angle_deg"] = a
    angles = list(DEFAULT_CENTRE_ANGLES_DEG)
    for j, st in enumerate(STAGES):
        key = f"{st}_centre_angle_deg"
        if key in table:
            angles[j] = ctx.number(table, "bearings", key)
    static["centre_angle_deg"] = tuple(angles)
    if "clearance" in table:
        out["clearance"] = ctx.number(table, "bearings", "clearance", nonneg=True)
    if "stiffening_exponent" in table:
        out["stiffening_exponent"] = ctx.number(table, "bearings", "stiffening_exponent", nonneg=True, below=1.0,
                                                expected="a number in [0, 1) (1/3 for ball bearings)")
    if "reference_load" in table:
        out["reference_load"] = ctx.number(table, "bearings", "reference_load", positive=True)
    _sections(ctx)["bearings"] = (out, static)
    return "__embd__", _builder(ctx)


def _parse_body(kind: str):
    def parse(table: dict, ctx, model):
        ctx.check_keys(table, kind, (), BODY_KEYS[kind])
        vals = {}
        for k in table:
            v = ctx.number(table, kind, k, positive=k in BODY_POSITIVE, nonneg=True)
            if k == "damping_ratio" and v >= 1.0:
                raise ctx.fail(f"{kind}.damping_ratio", v, "a damping ratio in [0, 1)")
            vals[k] = v
        _sections(ctx)[kind] = vals
        return "__embd__", _builder(ctx)

    return parse


def _builder(ctx):
    def build(drive):
        secs = _sections(ctx)
        if "bearings" not in secs:
            present = ", ".join(f"[{k}]" for k in secs)
            raise InputError(f"{ctx.path}: section {present} needs a [bearings] section (the gear centres and their "
                             "bearing seats); expected [bearings] with the bearing stiffnesses.")
        values, static = secs["bearings"]
        if "seats" not in static:
            static = dict(static, seats="housing" if "housing" in secs else
                          ("test_rig" if "test_rig" in secs else "ground"))
        if static["seats"] != "ground" and static["seats"] not in secs:
            s = static["seats"]
            raise InputError(f"{ctx.path}: key 'bearings.seats' has value {s!r} but the file has no [{s}] section; "
                             f"expected a [{s}] section or seats = \"ground\".")
        return build_extended(drive, values, static, {k: v for k, v in secs.items() if k in BODY_KINDS})

    return build


def build_extended(drive, bearing_values: dict | None = None, bearing_static: dict | None = None,
                   bodies: dict[str, dict] | None = None) -> ExtendedDriveUnit:
    """Build an `ExtendedDriveUnit` from plain values (what the design parser read; missing values: defaults).

    **Arguments:** `drive` the torsional DriveUnit; `bearing_values` {`bearings` key: value}; `bearing_static`
    {directions, seats, pressure_angle_deg, centre_angle_deg}; `bodies` {kind: {key: value}} of the structures to
    build (housing, test_rig).
    """
    bearings = make_bearings(drive, bearing_values, **(bearing_static or {}))
    centres, _ = stage_geometry(drive, bearings)
    structs = {}
    for kind, vals in (bodies or {}).items():
        vals = dict(vals)
        band = vals.pop("analysis_band_hz", float(drive.excitation.noise_bandwidth_hz))
        structs[kind] = build_structure(kind, centres, vals, band)
    return ExtendedDriveUnit(drive=drive, bearings=bearings, housing=structs.get("housing"),
                             test_rig=structs.get("test_rig"))


SECTION_PARSERS = {
    "bearings": _parse_bearings,
    "housing": _parse_body("housing"),
    "test_rig": _parse_body("test_rig"),
}


def bearing_compliance_model(model, stage: str, stiffness: float | None = None, *, directions: int = 1):
    """The model with flexible bearings at one gear stage only (the other stage's bearings rigid, seats on ground):
    the candidate model of the diagnosis cause `bearing_compliance` at `stage` (docs/formats.md §4).

    **Arguments:**
    - `model`: a `DriveUnit` or an `ExtendedDriveUnit` (its bearing values are used where present).
    - `stage`: `"mesh1"` or `"mesh2"`.
    - `stiffness`: radial stiffness of both gear centres of the stage [N/m] (default: the design's or the package
      default); fit it by name afterwards (`bearings.pinion1_stiffness`, …).
    - `directions`: 1 (along the line of action) or 2.
    """
    if stage not in STAGES:
        raise ValueError(f"stage {stage!r}; expected one of {STAGES}")
    drive = model.drive
    other = tuple(g for g in GEARS if GEAR_STAGE[g] != stage)
    if isinstance(model, ExtendedDriveUnit) and model.bearings is not None:
        b = dataclasses.replace(model.bearings, rigid=tuple(sorted(set(other))), seats="ground", directions=directions)
    else:
        b = make_bearings(drive, rigid=other, directions=directions, seats="ground", defaults=True)
    if stiffness is not None:
        for g in STAGE_GEARS[stage]:
            b = eqx.tree_at(lambda x, g=g: getattr(x, f"{g}_stiffness"), b, jnp.asarray(stiffness, jnp.float64))
    return ExtendedDriveUnit(drive=drive, bearings=b)
