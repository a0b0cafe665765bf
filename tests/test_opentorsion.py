"""Independent reference: the same 8-DOF chain built in OpenTorsion 0.3.2 (elastic gears), eigenfrequencies to 1e-6.

How OpenTorsion models gear elasticity (read from `opentorsion/elements/elastic_gear_element.py`): a child
`ElasticGear` with torsional stiffness k [N m/rad] couples its own node to its parent's node with the block
k·[[1, R], [R, R²]], R = R_child/R_parent, i.e. a mesh spring referred to the *parent* (driving) gear, with the child's
angle counted in its own (opposite) direction. A line-of-action mesh stiffness c [N/m] at pinion radius r_p is therefore
the torsional stiffness k = c r_p² referred to the pinion, which is what we give it. The chain drive is represented the
same way (chainring as parent): the sign convention of the driven angle does not change the eigenvalues.
Inertias go on `Disk` elements only (a `Shaft` given k and I would add I to both its nodes).
"""

import numpy as np
import pytest

import torsion_jax as tj
from torsion_jax.model.drive_unit import DOFS, ELEMENTS, RADII

ot = pytest.importorskip("opentorsion")


def opentorsion_assembly(model):
    J = {d: float(getattr(model.inertia, d)) for d in DOFS}
    r = {k: float(getattr(model.radius, k)) for k in RADII}
    k = {e: float(getattr(model.stiffness, e)) for e in ELEMENTS}
    node = {d: i for i, d in enumerate(DOFS)}
    disks = [ot.Disk(node[d], I=J[d]) for d in DOFS]
    shafts = [
        ot.Shaft(node["rotor"], node["pinion1"], k=k["rotorshaft"], I=0.0),
        ot.Shaft(node["wheel1"], node["pinion2"], k=k["intermediate_shaft"], I=0.0),
        ot.Shaft(node["wheel2"], node["driveshaft"], k=k["freewheel"], I=0.0),
        ot.Shaft(node["driveshaft"], node["chainring"], k=k["driveshaft"], I=0.0),
    ]
    gears = []
    for drv, drn, mesh in (("pinion1", "wheel1", "mesh1"), ("pinion2", "wheel2", "mesh2"),
                           ("chainring", "sprocket", "chain")):
        parent = ot.ElasticGear(node[drv], I=0.0, R=r[drv])
        child = ot.ElasticGear(node[drn], I=0.0, R=r[drn], k=k[mesh] * r[drv] ** 2, c=0.0, parent=parent)
        gears += [parent, child]
    return ot.Assembly(shaft_elements=shafts, disk_elements=disks, elastic_gear_elements=gears)


def ot_frequencies(asm):
    lam, _ = asm.undamped_modal_analysis()
    lam = np.sort(np.real(lam))
    assert abs(lam[0]) < 1e-6 * lam[-1]  # one rigid-body mode
    return np.sqrt(lam[1:]) / (2 * np.pi)


def test_rdu1_against_opentorsion(rdu1):
    asm = opentorsion_assembly(rdu1)
    assert asm.dofs == 8
    np.testing.assert_allclose(np.asarray(tj.frequencies_hz(rdu1)), ot_frequencies(asm), rtol=1e-6)


def test_stiffness_matrix_equivalent_up_to_gear_signs(rdu1):
    """OpenTorsion's K equals ours after flipping the sign of each gear-driven DOF (wheel1.. and sprocket)."""
    asm = opentorsion_assembly(rdu1)
    # our unfolded angles vs OpenTorsion's: each external gear mesh reverses the direction; the chain does not,
    # but OpenTorsion's elastic gear always couples with +R, so the chain's driven DOF flips too
    s = np.array([1, 1, -1, -1, 1, 1, 1, -1], dtype=float)
    C = np.asarray(tj.stiffness_matrix(rdu1))
    np.testing.assert_allclose(asm.K, s[:, None] * C * s[None, :], rtol=1e-12, atol=1e-9 * np.abs(C).max())
    np.testing.assert_allclose(asm.M, np.asarray(tj.mass_matrix(rdu1)), rtol=1e-15)


def test_perturbed_designs_against_opentorsion(rdu1):
    rng = np.random.default_rng(3)
    names = tj.param_names(rdu1, ("inertia", "stiffness"))
    for _ in range(4):
        vals = {n: float(tj.get_param(rdu1, n)) * rng.uniform(0.7, 1.3) for n in names}
        m = tj.set_params(rdu1, vals)
        np.testing.assert_allclose(np.asarray(tj.frequencies_hz(m)), ot_frequencies(opentorsion_assembly(m)),
                                   rtol=1e-6)
