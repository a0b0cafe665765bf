"""The 8-DOF model: matrix structure, the rigid mode, static torque balance through the ratios, closed forms."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import torsion_jax as tj
from torsion_jax.model import drive_unit as du
from torsion_jax.model.elements import PINION


@pytest.fixture(scope="session")
def mats(rdu1):
    M, C, D = (np.asarray(x) for x in tj.model_matrices(rdu1))
    return M, C, D


def test_symmetric(mats):
    for A in mats:
        assert A.shape == (8, 8)
        np.testing.assert_array_equal(A, A.T)


def test_psd_with_exactly_one_zero_eigenvalue(mats):
    M, C, D = mats
    assert np.all(np.diag(M) > 0) and np.count_nonzero(M - np.diag(np.diag(M))) == 0
    for A in (C, D):
        lam = sl.eigh(A, M, eigvals_only=True)  # generalised, so units do not mix across DOFs
        tol = 1e-12 * lam[-1]
        assert lam[0] > -tol and abs(lam[0]) < tol  # one zero eigenvalue (the rigid-body motion)
        assert lam[1] > 1e3 * tol  # and only one
    # the bench load makes D definite
    Db = np.asarray(tj.damping_matrix(tj.load_design("rdu1"), 0.01))
    assert sl.eigh(Db, M, eigvals_only=True)[0] > 0


def test_rigid_mode_is_the_null_space(rdu1, mats):
    M, C, D = mats
    u = np.asarray(du.rigid_mode(rdu1))
    G = np.asarray(du.coupling_matrix(rdu1))
    np.testing.assert_allclose(G @ u, 0.0, atol=1e-15)  # no element deflects
    np.testing.assert_allclose(C @ u, 0.0, atol=1e-12 * np.abs(C).max())
    np.testing.assert_allclose(D @ u, 0.0, atol=1e-12 * np.abs(D).max())
    r = {k: float(getattr(rdu1.radius, k)) for k in du.RADII}
    # speeds through the ratios: wheel1 turns at r_pinion1 / r_wheel1 of the rotor speed, …
    assert u[2] == pytest.approx(r["pinion1"] / r["wheel1"], rel=1e-15)
    assert 1.0 / u[7] == pytest.approx(float(tj.gear_ratio(rdu1)), rel=1e-14)


def test_element_rule_blocks(rdu1, mats):
    """Each line-of-action element contributes c [r_a², −r_a r_b; −r_a r_b, r_b²] (PHYSICS.md §1)."""
    _, C, _ = mats
    c = {e: float(getattr(rdu1.stiffness, e)) for e in du.ELEMENTS}
    r = {k: float(getattr(rdu1.radius, k)) for k in du.RADII}
    assert C[2, 2] == pytest.approx(c["mesh1"] * r["wheel1"] ** 2 + c["intermediate_shaft"], rel=1e-14)  # Eq. 5 row 3
    assert C[2, 3] == pytest.approx(-c["intermediate_shaft"], rel=1e-14)  # Eq. 5 row 4: −c_T2, not −r_T2
    assert C[6, 6] == pytest.approx(c["driveshaft"] + c["chain"] * r["chainring"] ** 2, rel=1e-14)
    assert C[6, 7] == pytest.approx(-c["chain"] * r["chainring"] * r["sprocket"], rel=1e-14)
    assert C[7, 7] == pytest.approx(c["chain"] * r["sprocket"] ** 2, rel=1e-14)
    assert C[0, 2] == 0.0 and C[1, 3] == 0.0  # only neighbours couple


def test_static_torque_balance_through_the_ratios(rdu1, mats):
    """C φ = f with f = T_in at the rotor and −T_in·G at the sprocket: each element carries the torque or force that
    the ratios give, computed here by hand, and f does no work on the rigid mode (it is balanced)."""
    _, C, _ = mats
    T = 4.0
    Gr = float(tj.gear_ratio(rdu1))
    f = np.zeros(8)
    f[0], f[7] = T, -T * Gr
    u = np.asarray(du.rigid_mode(rdu1))
    assert abs(u @ f) < 1e-13 * T
    phi = np.linalg.lstsq(C, f, rcond=None)[0]
    np.testing.assert_allclose(C @ phi, f, atol=1e-10 * T * Gr)
    r = {k: float(getattr(rdu1.radius, k)) for k in du.RADII}
    F1 = T / r["pinion1"]
    T2 = F1 * r["wheel1"]
    F2 = T2 / r["pinion2"]
    T3 = F2 * r["wheel2"]
    Fc = T3 / r["chainring"]
    expected = np.array([T, F1, T2, F2, T3, T3, Fc])
    G = np.asarray(du.coupling_matrix(rdu1))
    k = np.asarray(du.stiffness_vector(rdu1))
    np.testing.assert_allclose(k * (G @ phi), expected, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(du.static_element_loads(rdu1, T)), expected, rtol=1e-14)
    assert Fc * r["sprocket"] == pytest.approx(T * Gr, rel=1e-12)  # sprocket torque = T_in G


def test_load_damping_holds_the_operating_point(rdu1):
    """b = T_in G / ω8: the load absorbs the motor power, b ω8² = T_in ω1."""
    T, w1 = 4.0, 1680.0 * 2 * np.pi / 60
    b = float(tj.load_damping(rdu1, T, w1))
    w8 = w1 / float(tj.gear_ratio(rdu1))
    assert b * w8**2 == pytest.approx(T * w1, rel=1e-13)


def test_two_inertia_limit_of_the_drive_unit(rdu1):
    """All elements but the freewheel 1e6× stiffer: the first mode tends to √(k(J1+J2)/(J1 J2)) with J1, J2 the
    inertias on either side of the freewheel, reflected to its speed."""
    stiff = {f"stiffness.{e}": float(getattr(rdu1.stiffness, e)) * 1e6 for e in du.ELEMENTS if e != "freewheel"}
    m = tj.set_params(rdu1, stiff)
    J = np.asarray(du.inertia_vector(rdu1))
    u = np.asarray(du.rigid_mode(rdu1))
    J1 = np.sum(J[:5] * u[:5] ** 2) / u[4] ** 2
    J2 = np.sum(J[5:] * u[5:] ** 2) / u[5] ** 2
    k = float(rdu1.stiffness.freewheel)
    f_closed = np.sqrt(k * (J1 + J2) / (J1 * J2)) / (2 * np.pi)
    assert float(tj.frequencies_hz(m)[0]) == pytest.approx(f_closed, rel=1e-5)


class TwoInertia(eqx.Module):
    """A 2-DOF model of the model protocol: J1 –k– J2."""

    J: jnp.ndarray
    k: jnp.ndarray
    n_rigid: int = eqx.field(static=True, default=1)

    def matrices(self):
        M = jnp.diag(self.J)
        C = self.k * jnp.array([[1.0, -1.0], [-1.0, 1.0]])
        return M, C, jnp.zeros((2, 2))

    def element_energies(self, v):
        return self.k * (v[0:1] - v[1:2]) ** 2

    def element_names(self):
        return ("spring",)

    def dof_names(self):
        return ("a", "b")


def test_two_inertia_closed_form_through_the_protocol():
    J1, J2, k = 2.0e-4, 7.0e-5, 1.3e3
    m = TwoInertia(J=jnp.array([J1, J2]), k=jnp.asarray(k))
    md = tj.modes(m)
    w = np.sqrt(k * (J1 + J2) / (J1 * J2))
    assert float(md.frequency_hz[0]) == pytest.approx(w / (2 * np.pi), rel=1e-13)
    v = np.asarray(md.shapes[:, 0])
    assert v[0] / v[1] == pytest.approx(-J2 / J1, rel=1e-12)  # the node divides the spring in the inertia ratio
    np.testing.assert_allclose(np.asarray(tj.energy_fractions(m)), [[1.0]], rtol=1e-14)
    assert abs(float(md.rigid_omega2[0])) < 1e-9 * w**2


def test_param_names_and_set_params(rdu1):
    names = tj.param_names(rdu1, ("inertia", "stiffness"))
    assert names == [f"inertia.{d}" for d in du.DOFS] + [f"stiffness.{e}" for e in du.ELEMENTS]
    m = tj.set_params(rdu1, {"stiffness.chain": 1.21e6, "inertia.rotor": 2e-4})
    assert float(tj.get_param(m, "stiffness.chain")) == 1.21e6 and float(tj.get_param(m, "inertia.rotor")) == 2e-4
    assert float(tj.get_param(rdu1, "stiffness.chain")) == 1.0e6  # the original is unchanged
    with pytest.raises(ValueError, match="no parameter"):
        tj.get_param(rdu1, "stiffness.bogus")


# --- the model at an operating point: `Linearisation` -------------------------------------------------------------


def test_linearisation_is_the_model_at_the_operating_point(rdu1):
    """The 8-DOF model's `Linearisation`: its matrices and coupling vectors, the bench load b = T_in G²/ω₁ on the
    sprocket only, the static loads through the ratios, the DOF indices, and the pinion speeds from the teeth."""
    T, w1 = 4.0, 1680.0 * 2 * np.pi / 60
    lin = rdu1.linearisation(T, w1)
    for a, b in zip((lin.M, lin.C, lin.D), tj.model_matrices(rdu1), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    b = float(tj.load_damping(rdu1, T, w1))
    dD = np.asarray(lin.damping_with_load()) - np.asarray(lin.D)
    expect = np.zeros((8, 8))
    expect[7, 7] = b
    np.testing.assert_allclose(dD, expect, rtol=1e-15, atol=0.0)
    assert rdu1.linearisation(T).load_damping is None  # no speed, no load
    for e in du.ELEMENTS:
        np.testing.assert_array_equal(np.asarray(lin.coupling_vector(e)), np.asarray(rdu1.coupling_vector(e)))
    assert float(lin.static_load("mesh1")) * float(rdu1.radius.pinion1) == pytest.approx(T, rel=1e-15)
    assert [lin.dof_index(d) for d in du.DOFS] == list(range(8))
    with pytest.raises(ValueError, match="unknown DOF 'crank'"):
        lin.dof_index("crank")
    t = rdu1.teeth
    assert float(lin.pinion_speed("mesh2")) == pytest.approx(w1 * t.pinion1 / t.wheel1, rel=1e-15)
    assert float(lin.pinion_speed("chain")) == pytest.approx(w1 * t.pinion1 * t.pinion2 / (t.wheel1 * t.wheel2),
                                                            rel=1e-15)
    # the line orders are the excitation orders of the same names (one definition of the speed ratios)
    orders = {o.name: o.order for o in tj.excitation_orders(rdu1)}
    for mesh in ("mesh1", "mesh2", "chain"):
        assert lin.line_order(mesh, 2) == orders[f"{mesh} x2"]
    assert not lin.mesh_force_lines


def test_mesh_force_over_a_cycle_averages_to_the_static_load(rdu1):
    """A linear mesh under rigid rotation at its static deflection: F = c(δ₀ − e) − d ė, the TE harmonics average
    out over a mesh cycle, so the mean force is the static load; its first harmonic is c a₁ (sin convention)."""
    lin = rdu1.linearisation(4.0, 1680.0 * 2 * np.pi / 60)
    for mesh in ("mesh1", "mesh2"):
        theta, F = lin.mesh_force_over_cycle(mesh)
        F0 = float(lin.static_load(mesh))
        assert abs(float(np.mean(F)) - F0) < 1e-12 * F0
        c, d = (float(v) for v in lin.element_values(mesh))
        a1 = float(getattr(rdu1.excitation, f"transmission_error_{mesh}_m")[0])
        F1 = 2.0 * np.mean(np.asarray(F) * np.exp(-1j * np.asarray(theta)))
        w_mesh = float(lin.pinion_speed(mesh)) * getattr(rdu1.teeth, PINION[mesh])
        # −c e − d ė with e = a₁ sin θ: phasor −c(−i a₁) − d (a₁ ω) = i c a₁ − d ω a₁
        assert F1 == pytest.approx(1j * c * a1 - d * w_mesh * a1, rel=1e-10)
