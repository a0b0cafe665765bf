"""Excitation orders of the drive unit, relative to the rotor speed (docs/physics.md §1–2).

An order k means a line at k · f_rotor, f_rotor = rotor speed [rev/s]. Speeds follow the tooth numbers exactly:
pinion1 turns with the rotor, wheel1/pinion2 at z_p1/z_w1, wheel2/driveshaft/chainring at (z_p1/z_w1)(z_p2/z_w2).
`shaft_speed_ratios` is the one definition of these ratios (the frequency-domain model's pinion speeds and line orders
use it through `pinion_speed_ratios` and `tooth_order`); the model's kinematics from the radii (`drive_unit.rigid_mode`,
`drive_unit.gear_ratio`, the bench load damping) are a separate, radius-based definition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .elements import PINION

# the shaft (a key of `shaft_speed_ratios`) that carries the pinion (driving wheel) of each line-of-action element
PINION_SHAFT: dict[str, str] = {"mesh1": "rotor", "mesh2": "intermediate", "chain": "driveshaft"}


@dataclass(frozen=True)
class Order:
    """One excitation order: `order` × rotor speed; `family` groups them (rotor, mesh1, mesh2, chain, emag, shaft)."""

    name: str
    order: float
    family: str
    harmonic: int = 1


def shaft_speed_ratios(model) -> dict[str, float]:
    """Speed of each shaft per unit rotor speed (from the tooth numbers)."""
    t = model.teeth
    s1 = t.pinion1 / t.wheel1
    s2 = s1 * t.pinion2 / t.wheel2
    s3 = s2 * t.chainring / t.sprocket
    return {"rotor": 1.0, "intermediate": s1, "driveshaft": s2, "sprocket": s3}


# the shaft each torsional DOF turns with (rotor, intermediate, drive shaft, sprocket)
DOF_SHAFT = {
    "rotor": "rotor",
    "pinion1": "rotor",
    "wheel1": "intermediate",
    "pinion2": "intermediate",
    "wheel2": "driveshaft",
    "driveshaft": "driveshaft",
    "chainring": "driveshaft",
    "sprocket": "sprocket",
}


def dof_speed_ratios(model) -> dict[str, float]:
    """Speed of each torsional DOF per unit rotor speed: its shaft's `shaft_speed_ratios` (the tooth numbers)."""
    sp = shaft_speed_ratios(model)
    return {dof: sp[shaft] for dof, shaft in DOF_SHAFT.items()}


def pinion_speed_ratios(model) -> dict[str, float]:
    """Speed of the pinion of each line-of-action element (mesh1, mesh2, chain) per unit rotor speed."""
    sp = shaft_speed_ratios(model)
    return {mesh: sp[shaft] for mesh, shaft in PINION_SHAFT.items()}


def tooth_order(model, mesh: str, harmonic: int = 1) -> float:
    """Order of harmonic h of the tooth frequency of `mesh` (mesh1, mesh2, chain): h · z_p · pinion speed ratio."""
    return harmonic * getattr(model.teeth, PINION[mesh]) * pinion_speed_ratios(model)[mesh]


def emag_orders(model, n_harmonics: int = 2) -> list[Order]:
    """Electromagnetic orders: pole_pairs and 2·pole_pairs (current measurement errors), 6·pole_pairs multiples
    (current-harmonic ripple), lcm(slots, 2·pole_pairs) multiples (cogging)."""
    p, s = model.motor.pole_pairs, model.motor.slots
    out = [Order(f"EMAG order {p}", float(p), "emag"), Order(f"EMAG order {2 * p}", float(2 * p), "emag")]
    cog = math.lcm(s, 2 * p)
    for h in range(1, n_harmonics + 1):
        out.append(Order(f"EMAG order {6 * p * h}", float(6 * p * h), "emag", h))
        if cog * h != 6 * p * h:
            out.append(Order(f"cogging order {cog * h}", float(cog * h), "emag", h))
    # merge duplicates, keep the first name
    seen, uniq = set(), []
    for o in out:
        if o.order not in seen:
            seen.add(o.order)
            uniq.append(o)
    return uniq


def excitation_orders(model, n_rotor: int = 3, n_mesh_harmonics: int = 3, n_emag_harmonics: int = 2) -> list[Order]:
    """All known excitation orders of `model`: rotor orders, mesh orders and harmonics, chain tooth order, shaft
    orders, EMAG orders. Sorted by order."""
    sp = shaft_speed_ratios(model)
    out = [Order(f"rotor order {k}", float(k), "rotor", k) for k in range(1, n_rotor + 1)]
    for h in range(1, n_mesh_harmonics + 1):
        for mesh in ("mesh1", "mesh2", "chain"):
            out.append(Order(f"{mesh} x{h}", tooth_order(model, mesh, h), mesh, h))
    out.append(Order("intermediate shaft order 1", sp["intermediate"], "shaft"))
    out.append(Order("driveshaft order 1", sp["driveshaft"], "shaft"))
    out += emag_orders(model, n_emag_harmonics)
    return sorted(out, key=lambda o: o.order)
