"""`Linearisation`: what a drive-unit model gives the frequency-domain analysis at one operating point.

A model linearised at the static load of a mean motor torque T_in, run at a mean rotor speed ω₁: the tangent
matrices (M, C_t, D_t), the bench load damping b of the operating point and the DOF it acts on, the coupling vector
g_e (δ_e = g_eᵀ q), the design stiffness and damping and the static load and deflection of every torsional element,
the index of each output DOF, the pinion speeds, and the element laws over a mesh cycle (the order lines of nonlinear
sections). Every model builds it (`AbstractDriveModel.linearisation`: `DriveUnit`, `ExtendedDriveUnit`); `freqresp`
takes everything it needs about the model from it, so a new topology or element changes the model layer only.

Speed ratios of the order lines come from the tooth numbers (`orders.pinion_speed_ratios`, the one definition); the
bench load damping from the radii (`drive_unit.load_damping`, the model's kinematics).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import elements, excitation, orders


class Linearisation(eqx.Module):
    """One operating point of a model, linearised (built by `AbstractDriveModel.linearisation`).

    **Fields:**
    - `M`, `C`, `D` (N, N): tangent mass, stiffness and damping at the static load [SI], the bench load excluded
      (without nonlinear sections the model's zero-load matrices).
    - `motor_torque`: T_in [N m], the mean motor torque of the operating point.
    - `load_damping`: the bench load coefficient b = T_in G²/ω₁ [N m s/rad] on the DOF `load_dof`, or None when no
      rotor speed was given.
    - `rotor_speed`: ω₁ [rad/s] or None.
    - `coupling` (E, N): row e is the coupling vector g_e of the torsional element `elements[e]`, δ_e = g_eᵀ q.
    - `stiffness`, `damping` (E,): the design's element stiffness [N m/rad or N/m] and damping [N m s/rad or N s/m].
    - `static_loads` (E,): mean element loads [N m or N] (`elements.static_element_loads`); `static_deflections`
      (E,): the element deflections under them [rad or m] (`elements.static_deflections`).
    - `drive`: the torsional `DriveUnit` whose element laws and known excitations the model uses.
    - static: `elements` (element names), `dof_names` (the coordinates q), `dof_map` ((name, index) pairs: every
      name `dof_index` accepts), `load_dof`, `n_rigid` (rigid-body modes), `tridiagonal` (the model's
      `operator_bandwidth() == 1`), `mesh_force_lines` (whether the order lines of the line-of-action elements are
      the harmonics of `mesh_force_over_cycle`: a torsional chain with nonlinear sections; else the linear
      transmission-error lines).
    """

    M: Float[Array, "N N"]
    C: Float[Array, "N N"]
    D: Float[Array, "N N"]
    motor_torque: Float[Array, ""]
    load_damping: Any
    rotor_speed: Any
    coupling: Float[Array, "E N"]
    stiffness: Float[Array, " E"]
    damping: Float[Array, " E"]
    static_loads: Float[Array, " E"]
    static_deflections: Float[Array, " E"]
    drive: Any
    elements: tuple[str, ...] = eqx.field(static=True)
    dof_names: tuple[str, ...] = eqx.field(static=True)
    dof_map: tuple[tuple[str, int], ...] = eqx.field(static=True)
    load_dof: int = eqx.field(static=True)
    n_rigid: int = eqx.field(static=True)
    tridiagonal: bool = eqx.field(static=True, default=False)
    mesh_force_lines: bool = eqx.field(static=True, default=False)

    # -- coordinates and elements -----------------------------------------------------------------------------------
    @property
    def n_dof(self) -> int:
        return len(self.dof_names)

    def dof_index(self, name: str) -> int:
        """Index in q of the DOF `name` (static int); a `ValueError` naming the DOFs for an unknown name."""
        for n, i in self.dof_map:
            if n == name:
                return i
        raise ValueError(f"unknown DOF {name!r}; expected one of {', '.join(self.dof_names)}")

    def unit_vector(self, name: str):
        """e_j (N,) complex: a unit force on the DOF `name` (the rotor: the motor-torque input)."""
        return jnp.zeros(self.n_dof, dtype=jnp.complex128).at[self.dof_index(name)].set(1.0)

    def element_index(self, element: str) -> int:
        return self.elements.index(element)

    def coupling_vector(self, element: str):
        """g_e (N,) of the torsional element `element`, δ_e = g_eᵀ q."""
        return self.coupling[self.element_index(element)]

    def element_values(self, element: str):
        """(stiffness, damping) of the element `element` (design values) [SI]."""
        k = self.element_index(element)
        return self.stiffness[k], self.damping[k]

    def static_load(self, element: str):
        """Mean load of the element `element` [N m or N]."""
        return self.static_loads[self.element_index(element)]

    def damping_with_load(self, D=None):
        """D (or the given tangent damping `D`) with the bench load damping b on `load_dof` (unchanged without a rotor
        speed)."""
        D = self.D if D is None else D
        if self.load_damping is None:
            return D
        return D.at[self.load_dof, self.load_dof].add(self.load_damping)

    # -- known excitations ------------------------------------------------------------------------------------------
    @property
    def excitation(self):
        """The design's known excitations (`drive_unit.Excitation`)."""
        return self.drive.excitation

    @property
    def torque_ripple(self):
        """The design's `[torque_ripple]` (`elements.TorqueRipple`) or None."""
        return self.drive.torque_ripple

    @property
    def mesh_varies(self) -> bool:
        """Whether a `[mesh_variation]` makes the mesh stiffness vary over a mesh cycle (static)."""
        return self.drive.mesh_variation is not None

    # -- speeds and the mesh cycle ----------------------------------------------------------------------------------
    def pinion_speed(self, mesh: str):
        """Speed of the pinion (driving wheel) of the line-of-action element `mesh` [rad/s] at the rotor speed."""
        return self.rotor_speed * orders.pinion_speed_ratios(self.drive)[mesh]

    def line_order(self, mesh: str, harmonic: int) -> float:
        """Order (per rotor revolution) of harmonic h of `mesh`'s tooth frequency (`orders.tooth_order`, static)."""
        return float(orders.tooth_order(self.drive, mesh, harmonic))

    def cycle_angles(self, mesh: str):
        """Pinion angles over one mesh cycle [rad], (N_CYCLE,) (`elements.cycle_angles`)."""
        return elements.cycle_angles(self.drive, mesh)

    def mesh_phase(self, mesh: str, pinion_angle):
        """Mesh phase θ = z_p φ_p [rad] of the pinion angle φ_p."""
        return getattr(self.drive.teeth, elements.PINION[mesh]) * pinion_angle

    def transmission_error(self, mesh: str, pinion_angle):
        """Static transmission error e(φ_p) [m] (`excitation.transmission_error`)."""
        return excitation.transmission_error(self.drive, mesh, pinion_angle)

    def transmission_error_rate(self, mesh: str, pinion_angle):
        """ė(φ_p) = e′(φ_p) ω_p [m/s] at the operating point's pinion speed (`excitation.transmission_error_rate`)."""
        return excitation.transmission_error_rate(self.drive, mesh, pinion_angle, self.pinion_speed(mesh))

    def mesh_force(self, mesh: str, delta, delta_dot, pinion_angle):
        """Line-of-action force F(δ, δ̇, φ_p) [N] of the element law (`elements.mesh_force`)."""
        return elements.mesh_force(self.drive, mesh, delta, delta_dot, pinion_angle)

    def mesh_force_over_cycle(self, mesh: str):
        """(θ, F) over one mesh cycle, each (N_CYCLE,): the force F(θ) = F(δ₀ − e(φ_p), −ė(φ_p), φ_p) [N] under rigid
        rotation at the static deflection δ₀, θ = z_p φ_p the mesh phase [rad]: transmission error, stiffness
        variation and backlash act coherently."""
        phi = self.cycle_angles(mesh)
        e = self.transmission_error(mesh, phi)
        edot = self.transmission_error_rate(mesh, phi)
        delta0 = self.static_deflections[self.element_index(mesh)]
        return self.mesh_phase(mesh, phi), self.mesh_force(mesh, delta0 - e, -edot, phi)


def dof_map_of(model, names) -> tuple[tuple[str, int], ...]:
    """The (name, index) pairs of `model.output_dof_index` for the DOF names `names` (static)."""
    return tuple((n, int(model.output_dof_index(n))) for n in dict.fromkeys(names))
