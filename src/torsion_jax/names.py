"""The names of the torsional model's degrees of freedom and elements (paper Eqs. 1–9), in the order of its vectors.

Plain tuples with no JAX, so that reading a measurement file (`measurement`) needs no array library; the model
(`model.drive_unit`) builds on the same tuples.
"""

DOFS: tuple[str, ...] = (
    "rotor",
    "pinion1",
    "wheel1",
    "pinion2",
    "wheel2",
    "driveshaft",
    "chainring",
    "sprocket",
)
ELEMENTS: tuple[str, ...] = (
    "rotorshaft",
    "mesh1",
    "intermediate_shaft",
    "mesh2",
    "freewheel",
    "driveshaft",
    "chain",
)
