"""Craig–Bampton reduction of a finite-element body, in JAX (Craig & Bampton, AIAA J. 6(7), 1968).

A body with FE mass and stiffness matrices M, K [SI] and a set of *boundary* (interface) DOFs b is reduced to the
boundary DOFs themselves plus the amplitudes η of a few *fixed-interface* modes of the interior i:

    u = [u_b; u_i] = T [u_b; η],     T = [[I, 0], [Φ_c, Φ_n]],
    Φ_c = −K_ii⁻¹ K_ib                 (static constraint modes),
    K_ii Φ_n = M_ii Φ_n Ω²,  Φ_nᵀ M_ii Φ_n = I   (fixed-interface normal modes, the lowest n_modes),
    M_r = Tᵀ M T,  K_r = Tᵀ K T.

The boundary DOFs keep their physical meaning in the reduced body, so other components (bearings, mounts) attach
to them directly. The reduced eigenfrequencies converge to the full model's from above as modes are added; keeping
the fixed-interface modes up to a few times the highest frequency of interest makes the error small there
(`cutoff_for_band`).

Everything here is pure JAX (float64) and differentiable in M and K; the number of kept modes is static.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

TWO_PI = 2.0 * math.pi


class CraigBamptonBody(eqx.Module):
    """A body reduced by Craig–Bampton.

    **Fields:**
    - `mass`, `stiffness`: reduced matrices M_r, K_r of shape (n_b + n_m, n_b + n_m) [SI]; coordinates are
      `[u_b (boundary DOFs, in the order given), η (modal amplitudes)]`.
    - `transform`: T, shape (n_full, n_b + n_m), in the *original* DOF order of the FE model, so that
      u_full = T [u_b; η] (recover interior displacements, e.g. for an accelerometer node).
    - `modal_frequency_hz`: frequencies of the kept fixed-interface modes [Hz], shape (n_m,).
    - `boundary`: the boundary DOF indices of the FE model (static).
    """

    mass: Float[Array, "r r"]
    stiffness: Float[Array, "r r"]
    transform: Float[Array, "n r"]
    modal_frequency_hz: Float[Array, " m"]
    boundary: tuple[int, ...] = eqx.field(static=True)

    @property
    def n_boundary(self) -> int:
        return len(self.boundary)

    @property
    def n_modes(self) -> int:
        return self.mass.shape[0] - len(self.boundary)


def _interior(n: int, boundary: tuple[int, ...]) -> np.ndarray:
    b = np.asarray(boundary, dtype=int)
    if b.size != len(set(boundary)):
        raise ValueError(f"boundary DOFs {boundary} contain duplicates")
    if b.size and (b.min() < 0 or b.max() >= n):
        raise ValueError(f"boundary DOFs {boundary} out of range for a model with {n} DOFs")
    mask = np.ones(n, bool)
    mask[b] = False
    return np.nonzero(mask)[0]


def _generalised_eigh(K, M):
    """Eigenpairs of K φ = λ M φ (M positive definite) via the Cholesky reduction; φᵀ M φ = I, λ ascending."""
    L = jnp.linalg.cholesky(M)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(M.shape[0], dtype=M.dtype), lower=True)
    A = Linv @ K @ Linv.T
    lam, Y = jnp.linalg.eigh(0.5 * (A + A.T))
    return lam, Linv.T @ Y


def fixed_interface_frequencies_hz(M, K, boundary) -> Float[Array, " n_i"]:
    """All fixed-interface eigenfrequencies [Hz] of the interior (boundary DOFs clamped), ascending."""
    M = jnp.asarray(M, jnp.float64)
    K = jnp.asarray(K, jnp.float64)
    i = _interior(M.shape[0], tuple(int(x) for x in boundary))
    lam, _ = _generalised_eigh(K[np.ix_(i, i)], M[np.ix_(i, i)])
    return jnp.sqrt(jnp.maximum(lam, 0.0)) / TWO_PI


def cutoff_for_band(analysis_band_hz: float, factor: float = 4.0) -> float:
    """A first cut-off of the kept fixed-interface modes [Hz]: `factor` × 2 × band (the classical rule of thumb
    keeps modes to 1.5–2 × the highest frequency of interest; `choose_n_modes` then verifies and grows it)."""
    return factor * 2.0 * float(analysis_band_hz)


def choose_n_modes(M, K, boundary, accurate_below_hz: float, rel_tol: float = 2e-4, start_factor: float = 2.0) -> int:
    """Smallest number of fixed-interface modes, starting from those below `start_factor` × `accurate_below_hz` and
    growing, for which every eigenfrequency of the reduced body below `accurate_below_hz` is within `rel_tol` of the
    full FE model's (the body on its own, boundary free).

    Evaluated eagerly in NumPy/SciPy, once, when a body is built: the FE models here are small (10² DOFs), so the
    full eigen-solution is cheap and the reduction is certified rather than trusted.

    **Returns:** the static `n_modes` for `craig_bampton`.
    """
    import scipy.linalg

    M = np.asarray(M, np.float64)
    K = np.asarray(K, np.float64)
    b = np.asarray(boundary, dtype=int)
    i = _interior(M.shape[0], tuple(int(x) for x in boundary))
    f_full = np.sqrt(np.maximum(scipy.linalg.eigh(K, M, eigvals_only=True), 0.0)) / TWO_PI
    f_ref = f_full[f_full < accurate_below_hz]
    if f_ref.size == 0:
        return 0
    Phi_c = -np.linalg.solve(K[np.ix_(i, i)], K[np.ix_(i, b)])
    lam, Phi = scipy.linalg.eigh(K[np.ix_(i, i)], M[np.ix_(i, i)])
    f_fi = np.sqrt(np.maximum(lam, 0.0)) / TWO_PI
    n_int = len(i)
    n = min(int(np.sum(f_fi <= start_factor * accurate_below_hz)), n_int)
    while True:
        T = np.zeros((M.shape[0], len(b) + n))
        T[b, : len(b)] = np.eye(len(b))
        T[np.ix_(i, np.arange(len(b)))] = Phi_c
        T[np.ix_(i, np.arange(len(b), len(b) + n))] = Phi[:, :n]
        fr = np.sqrt(np.maximum(scipy.linalg.eigh(T.T @ K @ T, T.T @ M @ T, eigvals_only=True), 0.0)) / TWO_PI
        err = np.max(np.abs(fr[: f_ref.size] / f_ref - 1.0))
        if err <= rel_tol or n >= n_int:
            return n
        n = min(n_int, max(n + 1, int(np.ceil(n * 1.2))))


@eqx.filter_jit
def craig_bampton(M, K, boundary: tuple[int, ...], n_modes: int) -> CraigBamptonBody:
    """Reduce the FE body (M, K) to its boundary DOFs plus `n_modes` fixed-interface modes.

    **Arguments:**
    - `M`, `K`: FE mass and stiffness matrices, symmetric, shape (n, n) [kg, N/m, …]. K_ii must be positive
      definite (the body is held, e.g. by mounting springs or by the boundary itself).
    - `boundary`: indices of the interface DOFs (kept physically, in this order).
    - `n_modes`: number of fixed-interface modes kept (static), 0 ≤ n_modes ≤ n − n_b (Guyan reduction for 0).

    **Returns:** a `CraigBamptonBody`.
    """
    M = jnp.asarray(M, jnp.float64)
    K = jnp.asarray(K, jnp.float64)
    n = M.shape[0]
    if M.shape != (n, n) or K.shape != (n, n):
        raise ValueError(f"M and K must be square and of equal shape, got {M.shape} and {K.shape}")
    i = _interior(n, boundary)
    b = np.asarray(boundary, dtype=int)
    if not 0 <= n_modes <= len(i):
        raise ValueError(f"n_modes = {n_modes} outside 0…{len(i)} (interior DOFs)")
    Kii = K[np.ix_(i, i)]
    Kib = K[np.ix_(i, b)]
    Mii = M[np.ix_(i, i)]
    # Constraint modes by a Cholesky solve (K_ii is SPD for a held body).
    cf = jax.scipy.linalg.cho_factor(Kii, lower=True)
    Phi_c = -jax.scipy.linalg.cho_solve(cf, Kib)
    lam, Phi = _generalised_eigh(Kii, Mii)
    Phi_n = Phi[:, :n_modes]
    nb = len(b)
    # T in the original DOF order: rows b are [I, 0], rows i are [Φ_c, Φ_n].
    T = jnp.zeros((n, nb + n_modes), jnp.float64)
    T = T.at[b, :nb].set(jnp.eye(nb, dtype=jnp.float64))
    T = T.at[i, :nb].set(Phi_c)
    T = T.at[i, nb:].set(Phi_n)
    Mr = T.T @ M @ T
    Kr = T.T @ K @ T
    return CraigBamptonBody(
        mass=0.5 * (Mr + Mr.T),
        stiffness=0.5 * (Kr + Kr.T),
        transform=T,
        modal_frequency_hz=jnp.sqrt(jnp.maximum(lam[:n_modes], 0.0)) / TWO_PI,
        boundary=boundary,
    )


def reduced_frequencies_hz(body: CraigBamptonBody) -> Float[Array, " r"]:
    """Eigenfrequencies [Hz] of the reduced body on its own (boundary free), ascending."""
    lam, _ = _generalised_eigh(body.stiffness, body.mass)
    return jnp.sqrt(jnp.maximum(lam, 0.0)) / TWO_PI
