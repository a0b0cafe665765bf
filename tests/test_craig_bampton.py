"""Craig–Bampton reduction against the full FE model, Guyan static condensation, rigid-body modes, and the FE beam
element against Euler–Bernoulli's closed form."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from torsion_jax.craig_bampton import (
    choose_n_modes,
    craig_bampton,
    fixed_interface_frequencies_hz,
    reduced_frequencies_hz,
)
from torsion_jax.model import bodies

SEATS = bodies.shaft_centres(0.032, 0.032, 0.0, 60.0)
BAND_HZ = 2500.0  # analysis band of these checks; accuracy is asked below twice the band


def _mounted(fe, k_mount):
    K = fe.stiffness.copy()
    j = np.array(fe.interface[-2 * fe.n_mounts:])
    K[j, j] += k_mount
    return fe.mass, K


@pytest.fixture(scope="module", params=[("housing", 5e7), ("test_rig", 1e10)], ids=["housing", "test_rig"])
def body(request):
    kind, km = request.param
    fe = bodies.BODY_BUILDERS[kind](SEATS)
    M, K = _mounted(fe, km)
    return fe, M, K


def test_reduced_eigenfrequencies_match_full_fe_below_twice_the_band(body):
    fe, M, K = body
    n = choose_n_modes(M, K, fe.interface, 2 * BAND_HZ)
    red = craig_bampton(M, K, tuple(fe.interface), n)
    f_red = np.asarray(reduced_frequencies_hz(red))
    f_full = np.sqrt(scipy.linalg.eigh(K, M, eigvals_only=True)) / (2 * math.pi)  # independent: full SciPy solve
    sel = f_full < 2 * BAND_HZ
    assert sel.sum() >= 1
    rel = np.abs(f_red[: sel.sum()] / f_full[sel] - 1.0)
    assert np.max(rel) < 1e-3, rel
    # a genuine reduction: far fewer coordinates than the FE model
    assert red.mass.shape[0] < 0.7 * M.shape[0]


def test_reduction_is_rayleigh_ritz_upper_bound_converging_with_modes(body):
    fe, M, K = body
    f_full = np.sqrt(scipy.linalg.eigh(K, M, eigvals_only=True)) / (2 * math.pi)
    errs = []
    for n in (0, 6, 24):
        f = np.asarray(reduced_frequencies_hz(craig_bampton(M, K, tuple(fe.interface), n)))[:4]
        assert np.all(f >= f_full[:4] * (1 - 1e-10))  # a Ritz basis never undershoots
        errs.append(np.max(f / f_full[:4] - 1))
    assert all(b <= a * (1 + 1e-9) for a, b in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.1 * errs[0]


def test_guyan_is_static_condensation(body):
    fe, M, K = body
    b = np.array(fe.interface)
    i = np.setdiff1d(np.arange(M.shape[0]), b)
    schur = K[np.ix_(b, b)] - K[np.ix_(b, i)] @ np.linalg.solve(K[np.ix_(i, i)], K[np.ix_(i, b)])
    red = craig_bampton(M, K, tuple(fe.interface), 0)
    np.testing.assert_allclose(np.asarray(red.stiffness), schur, rtol=1e-9, atol=1e-9 * np.abs(schur).max())


def test_constraint_modes_reproduce_rigid_translation_and_total_mass():
    fe = bodies.housing_fe(SEATS)  # free body (no mounts): constraint modes carry its rigid motion exactly
    red = craig_bampton(fe.mass, fe.stiffness, tuple(fe.interface), 5)
    nb = len(fe.interface)
    ex = np.zeros(red.mass.shape[0])
    ex[[j for j, n in enumerate(fe.interface_names) if n.endswith("_x")]] = 1.0
    u = np.asarray(red.transform) @ ex
    np.testing.assert_allclose(u[0::3], 1.0, atol=1e-9)  # every node moves by 1 in x
    np.testing.assert_allclose(u[1::3], 0.0, atol=1e-9)
    total = fe.mass[0::3, 0::3].sum()
    np.testing.assert_allclose(ex @ np.asarray(red.mass) @ ex, total, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(red.stiffness) @ ex, 0.0, atol=1e-6 * np.abs(np.asarray(red.stiffness)).max())
    assert nb == 2 * len(SEATS) + 2 * fe.n_mounts


def test_fixed_interface_frequencies_are_those_of_the_clamped_interior():
    fe = bodies.test_rig_fe(SEATS)
    M, K = _mounted(fe, 1e10)
    f = np.asarray(fixed_interface_frequencies_hz(M, K, fe.interface))
    i = np.setdiff1d(np.arange(M.shape[0]), fe.interface)
    ref = np.sqrt(scipy.linalg.eigh(K[np.ix_(i, i)], M[np.ix_(i, i)], eigvals_only=True)) / (2 * math.pi)
    np.testing.assert_allclose(f, ref, rtol=1e-9)


def test_frame_element_cantilever_against_euler_bernoulli():
    E, rho, b, h, L, ne = 70e9, 2700.0, 0.04, 0.006, 0.3, 20
    A, I = b * h, b * h**3 / 12
    nodes = np.array([[L * j / ne, 0.0] for j in range(ne + 1)])
    K, M = bodies._assemble(nodes, [(j, j + 1, A, I) for j in range(ne)], E, rho)
    free = np.arange(3, K.shape[0])
    f = np.sqrt(scipy.linalg.eigh(K[np.ix_(free, free)], M[np.ix_(free, free)], eigvals_only=True)) / (2 * math.pi)
    f1 = 1.8751040687**2 * math.sqrt(E * I / (rho * A * L**4)) / (2 * math.pi)
    f_axial = math.sqrt(E / rho) / (4 * L)
    assert abs(f[0] / f1 - 1) < 1e-5
    assert np.min(np.abs(f / f_axial - 1)) < 1e-3  # the first axial mode is there too


def test_bad_arguments_raise():
    fe = bodies.housing_fe(SEATS)
    with pytest.raises(ValueError, match="duplicates"):
        craig_bampton(fe.mass, fe.stiffness, (0, 0), 1)
    with pytest.raises(ValueError, match="n_modes"):
        craig_bampton(fe.mass, fe.stiffness, tuple(fe.interface), 10_000)
    with pytest.raises(ValueError, match="square"):
        craig_bampton(jnp.zeros((3, 4)), jnp.zeros((3, 4)), (0,), 0)
