"""The 8-DOF torsional chain's dynamics: element forces on the DOFs, static equilibrium, kinematic start speeds.

Functions of a `DriveUnit` (read through its attributes; this module does not import the class): the methods
`DriveUnit.internal_forces`, `DriveUnit.static_equilibrium` and `DriveUnit.start_velocity` call them. The element
laws are those of model/elements.py, the transmission errors those of model/excitation.py.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from . import elements, excitation
from .elements import static_element_loads


def forces(model, t, q, qd, fw_slopes=None, mv_means=None):
    """The 8-DOF element chain: generalised forces on the DOFs [N m] (M q̈ = this + external torques)."""
    r = model.radius
    T_rs = elements.shaft_torque(model, "rotorshaft", q[0] - q[1], qd[0] - qd[1])
    e1, de1 = excitation.transmission_error_and_rate(model, "mesh1", q[1], qd[1])
    d1 = r.pinion1 * q[1] - r.wheel1 * q[2] - e1
    dd1 = r.pinion1 * qd[1] - r.wheel1 * qd[2] - de1
    mv = mv_means or {}
    F1 = elements.mesh_force(model, "mesh1", d1, dd1, q[1], mv.get("mesh1"))
    T_is = elements.shaft_torque(model, "intermediate_shaft", q[2] - q[3], qd[2] - qd[3])
    e2, de2 = excitation.transmission_error_and_rate(model, "mesh2", q[3], qd[3])
    d2 = r.pinion2 * q[3] - r.wheel2 * q[4] - e2
    dd2 = r.pinion2 * qd[3] - r.wheel2 * qd[4] - de2
    F2 = elements.mesh_force(model, "mesh2", d2, dd2, q[3], mv.get("mesh2"))
    T_fw = elements.shaft_torque(model, "freewheel", q[4] - q[5], qd[4] - qd[5], fw_slopes)
    T_ds = elements.shaft_torque(model, "driveshaft", q[5] - q[6], qd[5] - qd[6])
    ec, dec = excitation.transmission_error_and_rate(model, "chain", q[6], qd[6])
    dc = r.chainring * q[6] - r.sprocket * q[7] - ec
    ddc = r.chainring * qd[6] - r.sprocket * qd[7] - dec
    Fc = elements.mesh_force(model, "chain", dc, ddc, q[6])
    return jnp.stack(
        [
            -T_rs,
            T_rs - r.pinion1 * F1,
            r.wheel1 * F1 - T_is,
            T_is - r.pinion2 * F2,
            r.wheel2 * F2 - T_fw,
            T_fw - T_ds,
            T_ds - r.chainring * Fc,
            r.sprocket * Fc,
        ]
    )


def _invert_shaft(model, element, torque):
    k = getattr(model.stiffness, element)
    if element == "freewheel" and (model.freewheel_law is not None or not model.test_bench.freewheel_locked):
        return elements.invert_monotone(
            lambda x: elements.freewheel_torque(model, x), torque, jnp.abs(torque) / k + 1e-9
        )
    return torque / k


def _invert_mesh(model, mesh, force, pinion_angle):
    c = elements.mesh_stiffness(model, mesh, pinion_angle)
    bl = model.backlash
    b = None if (bl is None or mesh == "chain") else getattr(bl, mesh)
    if b is None:
        return force / c
    fun = lambda d: elements.mesh_force(model, mesh, d, jnp.zeros_like(d), pinion_angle)  # noqa: E731
    return elements.invert_monotone(fun, force, jnp.abs(force) / c + 2.0 * b)


@eqx.filter_jit
def static_equilibrium(model, motor_torque):
    """Static equilibrium q0 of the 8-DOF chain, q0[rotor] = 0 [rad]: every element's load follows from the torque
    balance (`static_element_loads`), so each law is inverted on its own along the chain (exact for linear elements,
    bisection + Newton for nonlinear laws); the angles include the transmission error at the starting position."""
    r = model.radius
    t1, f1, t2, f2, t3, _, fc = static_element_loads(model, motor_torque)
    q1 = jnp.zeros(())
    q2 = q1 - _invert_shaft(model, "rotorshaft", t1)
    d1 = _invert_mesh(model, "mesh1", f1, q2)
    q3 = (r.pinion1 * q2 - excitation.transmission_error(model, "mesh1", q2) - d1) / r.wheel1
    q4 = q3 - _invert_shaft(model, "intermediate_shaft", t2)
    d2 = _invert_mesh(model, "mesh2", f2, q4)
    q5 = (r.pinion2 * q4 - excitation.transmission_error(model, "mesh2", q4) - d2) / r.wheel2
    q6 = q5 - _invert_shaft(model, "freewheel", t3)
    q7 = q6 - _invert_shaft(model, "driveshaft", t3)
    dc = _invert_mesh(model, "chain", fc, q7)
    q8 = (r.chainring * q7 - excitation.transmission_error(model, "chain", q7) - dc) / r.sprocket
    return jnp.stack([q1, q2, q3, q4, q5, q6, q7, q8])


@eqx.filter_jit
def rigid_rotation(model, q0, w1):
    """Speeds with every element rate zero, δ̇ = 0, the transmission-error rate included: ω2 = ω1,
    ω3 = (r2 ω2 − ė1)/r3, ω4 = ω3, ω5 = (r4 ω4 − ė2)/r5, ω6 = ω7 = ω5, ω8 = (r7 ω7 − ėc)/r8."""
    r = model.radius
    w2 = w1
    w3 = (r.pinion1 * w2 - excitation.transmission_error_rate(model, "mesh1", q0[1], w2)) / r.wheel1
    w4 = w3
    w5 = (r.pinion2 * w4 - excitation.transmission_error_rate(model, "mesh2", q0[3], w4)) / r.wheel2
    w6 = w7 = w5
    w8 = (r.chainring * w7 - excitation.transmission_error_rate(model, "chain", q0[6], w7)) / r.sprocket
    return jnp.stack([w1, w2, w3, w4, w5, w6, w7, w8])
