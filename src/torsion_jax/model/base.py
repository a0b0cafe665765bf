"""`AbstractDriveModel`: the interface every drive-unit model implements.

Modes, sensitivities, frequency responses, transients, fits, sweeps and the diagnosis work on any model through these
methods and nothing else: the 8-DOF torsional `DriveUnit` (model/drive_unit.py) and the eMBD `ExtendedDriveUnit`
(model/embd.py) implement them. A new model (another topology, a different reduction) implements them too; no analysis
asks which class it has.

The torsional parameter sections (`inertia`, `radius`, `teeth`, `stiffness`, `damping`, `motor`, `excitation`,
`test_bench` and the optional `backlash`, `mesh_variation`, `freewheel_law`, `torque_ripple`) are attributes of every
model: the element laws of model/elements.py and model/excitation.py read them.
"""


import abc
from typing import Any

import equinox as eqx


class AbstractDriveModel(eqx.Module):
    """A drive-unit model: linear matrices, its DOFs and elements, the transient vector field's internal forces."""

    # -- structure --------------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def dof_names(self) -> tuple[str, ...]:
        """Names of the coordinates q, in order."""

    @abc.abstractmethod
    def output_dof_index(self, name: str) -> int:
        """Index in q of the DOF `name` (static int); a `ValueError` naming the DOFs for an unknown name."""

    @abc.abstractmethod
    def element_names(self) -> tuple[str, ...]:
        """Names of the elements whose strain energy `element_energies` reports."""

    @property
    @abc.abstractmethod
    def n_rigid(self) -> int:
        """Number of rigid-body modes (static)."""

    # the design's name (design file `[meta] name`), for reports
    name: eqx.AbstractVar[str]

    # the torsional `DriveUnit` inside the model: a field of the eMBD model, the model itself for the 8-DOF model
    # (no `from __future__ import annotations` in this module: equinox must see the AbstractVar itself)
    drive: eqx.AbstractVar[Any]

    @abc.abstractmethod
    def with_drive(self, drive) -> "AbstractDriveModel":
        """The model with its torsional `DriveUnit` replaced by `drive`."""

    # -- linear matrices --------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def matrices(self):
        """(M, C, D) at zero load [SI], the bench load damping excluded."""

    @abc.abstractmethod
    def linearized(self, motor_torque_Nm):
        """Tangent (M, C_t, D_t) at the static load of the motor torque [N m], the bench load damping excluded."""

    @abc.abstractmethod
    def linearisation(self, motor_torque_Nm, rotor_speed_rad_s=None) -> "Linearisation":  # noqa: F821
        """The model at one operating point for the frequency-domain analysis (`model.linearisation.Linearisation`):
        tangent matrices at the static load of the motor torque [N m], the bench load damping of the rotor speed
        [rad/s] (None: no load), coupling vectors, element loads and deflections, DOF indices, pinion speeds and the
        element laws over a mesh cycle."""

    @abc.abstractmethod
    def element_energies(self, V):
        """Twice the strain energy of each element in the shapes V (N, m) → (E, m); their sum is vᵀ C v."""

    @abc.abstractmethod
    def coupling_vector(self, element: str):
        """g_e (N,) with δ_e = g_eᵀ q for the torsional element `element`."""

    @abc.abstractmethod
    def mass_is_diagonal(self) -> bool:
        """Whether M is diagonal (static): the transient then divides by its diagonal."""

    @abc.abstractmethod
    def is_8dof_chain(self) -> bool:
        """Whether (M, C) are the 8-DOF chain's (static): M = diag(inertia), C = Gᵀ diag(stiffness) G with G built
        from the radii (model/drive_unit.py), so batched analyses may assemble them from the `inertia`, `radius` and
        `stiffness` sections alone (batched.py, the sweeps' "8dof" path)."""

    # -- kinematics and statics -------------------------------------------------------------------------------------
    @abc.abstractmethod
    def rigid_mode(self):
        """Speed of each coordinate per unit rotor speed, shape (N,)."""

    @abc.abstractmethod
    def gear_ratio(self):
        """Rotor speed over sprocket speed."""

    @abc.abstractmethod
    def static_equilibrium(self, motor_torque_Nm):
        """Static deflection q0 (N,) under the mean motor torque, nonlinear elements included, q0[rotor] = 0."""

    @abc.abstractmethod
    def start_velocity(self, q0, rotor_speed):
        """Velocities (N,) of the start state at the rotor speed [rad/s] from the static state q0."""

    # -- lateral structure ------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def lateral_bearings(self):
        """The model's bearings (`model.embd.Bearings`: gear-centre lateral DOFs and their seats), or None for a
        model without lateral DOFs."""

    @abc.abstractmethod
    def elastic_body(self, kind: str):
        """The model's Craig–Bampton body of `kind` (`"housing"`, `"test_rig"`; `model.embd.Structure`), or None when
        it has none."""

    # -- transient --------------------------------------------------------------------------------------------------
    @abc.abstractmethod
    def internal_forces(self, t, q, qd, ctx=None):
        """Generalised element forces (N,): M q̈ = internal_forces + external torques. `ctx` is the transient
        context (simulate.TransientContext) with the tables computed once per solve, or None."""

    def operator_bandwidth(self) -> int | None:
        """Half-bandwidth of the dynamic stiffness Z(ω) = C − ω²M + iωD and of every element's g gᵀ (static), or None
        for a dense one. 1 (tridiagonal) lets the frequency response use the O(N) banded solve."""
        return None

    def mesh_variation_means(self):
        """Means of the mesh-variation pulses that `internal_forces` reads from the context (None: not used)."""
        return None
