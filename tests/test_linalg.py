"""The small dense and tridiagonal solvers of `torsion_jax.linalg` against NumPy's LAPACK, values and gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from torsion_jax import freqresp as fr
from torsion_jax import linalg as la


def _tridiagonal(rng, n, batch=(), complex_=True):
    A = rng.normal(size=batch + (n, n))
    if complex_:
        A = A + 1j * rng.normal(size=batch + (n, n))
    band = np.abs(np.subtract.outer(np.arange(n), np.arange(n))) <= 1
    return A * band


@pytest.mark.parametrize("n", [1, 2, 3, 8, 13])
def test_tridiagonal_solve_matches_lapack(n):
    rng = np.random.default_rng(n)
    A = _tridiagonal(rng, n, (50,))
    b = rng.normal(size=(50, n)) + 1j * rng.normal(size=(50, n))
    x = jax.vmap(la.solve_tridiagonal)(jnp.asarray(A), jnp.asarray(b))
    ref = np.linalg.solve(A, b[..., None])[..., 0]
    np.testing.assert_allclose(np.asarray(x), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_tridiagonal_solve_pivots_where_the_diagonal_vanishes():
    """A zero (or tiny) leading diagonal entry: elimination without row interchanges divides by it; gtsv's partial
    pivoting swaps the rows and stays accurate."""
    rng = np.random.default_rng(3)
    A = _tridiagonal(rng, 6, complex_=False)
    A[0, 0] = 0.0
    A[2, 2] = 1e-14
    b = rng.normal(size=(6, 2))
    x = la.solve_tridiagonal(jnp.asarray(A), jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(A, b), rtol=1e-9)
    assert np.all(np.isfinite(np.asarray(x)))


def test_tridiagonal_solve_gradient_matches_dense_solve():
    rng = np.random.default_rng(5)
    A = jnp.asarray(_tridiagonal(rng, 8, (20,)))
    b = jnp.asarray(rng.normal(size=8) + 0j)
    band = jnp.asarray(np.abs(np.subtract.outer(np.arange(8), np.arange(8))) <= 1)[None]

    def loss(solver):
        return lambda A, b: jnp.sum(jnp.abs(jax.vmap(lambda a: solver(a, b))(A)) ** 2)

    gA, gb = jax.grad(loss(la.solve_tridiagonal), argnums=(0, 1))(A, b)
    rA, rb = jax.grad(loss(lambda a, b: jnp.linalg.solve(a, b)), argnums=(0, 1))(A, b)
    np.testing.assert_allclose(np.asarray(gA * band), np.asarray(rA * band), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(rb), rtol=1e-9)


def test_dense_solve_matches_lapack():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(30, 9, 9)) + 1j * rng.normal(size=(30, 9, 9))
    b = rng.normal(size=(30, 9, 3))
    np.testing.assert_allclose(np.asarray(la.solve(jnp.asarray(A), jnp.asarray(b))), np.linalg.solve(A, b),
                               rtol=1e-10, atol=1e-12)


def test_the_chain_operator_is_tridiagonal_and_its_solve_is_exact(rdu1):
    """The 8-DOF chain declares a tridiagonal operator: with every extension switched on (freewheel law, bearings
    on both meshes), Z(ω) has nothing off its three diagonals, and the banded solve equals LAPACK's dense one."""
    assert rdu1.operator_bandwidth() == 1
    ext = fr.neutral_extension(rdu1)
    ext = eqx.tree_at(lambda e: (e.freewheel_on, e.bearing_on), ext, (jnp.asarray(1.0), jnp.ones(2)))
    op = fr.run_operator(rdu1, 2.0, 1680 * 2 * np.pi / 60, ext)
    assert op.tridiagonal
    band = np.abs(np.subtract.outer(np.arange(8), np.arange(8))) <= 1
    b = np.zeros(8, dtype=complex)
    b[0] = 1.0
    for f in (0.5, 37.0, 410.0, 1900.0, 7000.0):
        Z = np.asarray(op(2 * np.pi * f))
        assert np.all(Z[~band] == 0)
        np.testing.assert_allclose(np.asarray(op.solve(2 * np.pi * f, jnp.asarray(b))), np.linalg.solve(Z, b),
                                   rtol=1e-11)
