"""Small dense linear algebra in pure JAX, for the many tiny systems of the frequency-domain model.

Why not `jnp.linalg.solve`: on the CPU backend of jax/jaxlib 0.10.x the LAPACK kernels (`getrf`, `potrf`, `syevd`)
of a *batched* call fan the batch out over the XLA intra-op thread pool (`ParallelBatchMap`) and wait for it on a pool
thread. When two such kernels run at the same time — independent branches of one computation, e.g. the spectra of
several runs in a campaign loss, which the thunk executor schedules concurrently — every pool thread can end up
waiting for work queued behind itself, and the computation never finishes (observed here: `torsion-jax fit` on a
4-run campaign hung in `block_until_ready` with all workers idle; gdb showed both pool threads in
`LuDecomposition::Kernel → ParallelBatchMap`). The systems here are small (N = 8 … a few dozen DOFs) and batched over
thousands of frequencies, which is exactly where an elimination written as vectorised JAX ops is as fast as LAPACK, and
it has no host-side thread pool to deadlock.

`solve(A, b)`: Gaussian elimination with partial pivoting, a `fori_loop` over the pivots, vectorised over
any leading batch dimensions, real or complex. Differentiated implicitly with `lax.custom_linear_solve` (the tangent
and cotangent solves reuse the same factorisation), so gradients cost one extra triangular solve, not a
differentiation through the pivoting.

`solve_tridiagonal(A, b)`: the same for a tridiagonal A (the 8-DOF chain's dynamic stiffness: every element couples
two neighbouring coordinates), by LAPACK `gtsv`'s elimination with partial pivoting (row interchanges, one fill-in
diagonal), unrolled over the rows: O(N) per system instead of O(N³) (its speed against `solve`: docs/performance.md,
"Measurements behind design choices"); the two agree to 1e-14 (tested).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["lu_factor", "lu_solve", "solve", "solve_tridiagonal"]


def lu_factor(A):
    """LU factorisation with partial pivoting of a batch of square matrices A (..., N, N).

    **Returns:** `(LU, perm)`: the packed factors (unit-lower L below the diagonal, U on and above) and the row
    permutation (..., N) with P A = L U, P the rows `perm` of the identity. One `fori_loop` over the pivots with
    full-size masked updates, so the traced graph does not grow with N.
    """
    N = A.shape[-1]
    batch = A.shape[:-2]
    lead = (1,) * len(batch)
    rows = jnp.arange(N).reshape(lead + (N,))  # (1…, N): explicit ranks (works under rank_promotion="raise")
    perm0 = jnp.broadcast_to(rows, batch + (N,))
    tiny = jnp.finfo(jnp.abs(A).dtype).tiny

    def step(k, carry):
        LU, perm = carry
        colk = jnp.take(LU, k, axis=-1)  # (..., N)
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(colk), -1.0), axis=-1)  # (...,)
        sel_p = rows == p[..., None]  # (..., N) one-hot of the pivot row
        sel_k = rows == k  # (1…, N)
        row_k = jnp.take(LU, k, axis=-2)
        row_p = jnp.sum(jnp.where(sel_p[..., :, None], LU, 0), axis=-2)
        LU = jnp.where(sel_p[..., :, None], row_k[..., None, :], LU)
        LU = jnp.where(sel_k[..., :, None], row_p[..., None, :], LU)
        perm_k = jnp.take(perm, k, axis=-1)
        perm_p = jnp.sum(jnp.where(sel_p, perm, 0), axis=-1)
        perm = jnp.where(sel_p, perm_k[..., None], perm)
        perm = jnp.where(sel_k, perm_p[..., None], perm)
        piv = jnp.take(row_p, k, axis=-1)
        piv = jnp.where(piv == 0, tiny, piv)
        below = rows > k  # (1…, N)
        l = jnp.where(below, jnp.take(LU, k, axis=-1) / piv[..., None], 0)  # (..., N) multipliers
        urow = jnp.where(below, row_p, 0)  # (..., N) pivot row right of the pivot
        LU = LU - l[..., :, None] * urow[..., None, :]
        LU = jnp.where(below[..., :, None] & sel_k[..., None, :], l[..., :, None], LU)
        return LU, perm

    LU, perm = jax.lax.fori_loop(0, N - 1, step, (A, perm0))
    return LU, perm


def _apply_perm(perm, b):
    # b (..., N, K): rows perm of b
    return jnp.take_along_axis(b, jnp.broadcast_to(perm[..., None], perm.shape + (b.shape[-1],)), axis=-2)


def _forward(LU, y, unit: bool, lower: bool):
    """Triangular solve with the packed factors: lower (unit diagonal) or upper, rhs y (..., N, K)."""
    N = LU.shape[-1]
    cols = jnp.arange(N).reshape((1,) * (LU.ndim - 2) + (N,))
    rows_k = jnp.arange(N).reshape((1,) * (LU.ndim - 2) + (N, 1))

    def step(t, x):
        i = t if lower else N - 1 - t
        row = jnp.take(LU, i, axis=-2)  # (..., N)
        mask = (cols < i) if lower else (cols > i)
        acc = jnp.take(y, i, axis=-2) - jnp.einsum("...j,...jk->...k", jnp.where(mask, row, 0), x)
        if not unit:
            acc = acc / jnp.take(row, i, axis=-1)[..., None]
        return jnp.where(rows_k == i, acc[..., None, :], x)

    return jax.lax.fori_loop(0, N, step, jnp.zeros_like(y))


def lu_solve(LU, perm, b, *, trans: bool = False):
    """Solve A x = b (or Aᵀ x = b with `trans`) from `lu_factor(A)`; b (..., N) or (..., N, K)."""
    vec = b.ndim == LU.ndim - 1
    B = b[..., None] if vec else b
    dtype = jnp.result_type(LU.dtype, B.dtype)
    LU = LU.astype(dtype)
    B = jnp.broadcast_to(B.astype(dtype), LU.shape[:-2] + B.shape[-2:])
    if not trans:
        y = _forward(LU, _apply_perm(perm, B), unit=True, lower=True)
        x = _forward(LU, y, unit=False, lower=False)
    else:
        # Aᵀ = Uᵀ Lᵀ P  ⇒  Uᵀ z = b, Lᵀ w = z, x = Pᵀ w
        LUt = jnp.swapaxes(LU, -1, -2)
        z = _forward(LUt, B, unit=False, lower=True)
        w = _forward(LUt, z, unit=True, lower=False)
        inv = jnp.argsort(perm, axis=-1)
        x = _apply_perm(inv, w)
    return x[..., 0] if vec else x


def solve(A, b):
    """x = A⁻¹ b for a batch of small square systems A (..., N, N), b (..., N) or (..., N, K) (broadcast over the
    batch), by `lu_factor` / `lu_solve`; differentiable in A and b (implicit, `lax.custom_linear_solve`)."""
    vec = b.ndim == A.ndim - 1
    dtype = jnp.result_type(A.dtype, b.dtype)
    A = A.astype(dtype)
    B = b[..., None] if vec else b
    B = jnp.broadcast_to(B.astype(dtype), A.shape[:-2] + B.shape[-2:])
    LU, perm = lu_factor(jax.lax.stop_gradient(A))

    def matvec(x):
        return A @ x

    def fwd(_, r):
        return lu_solve(LU, perm, r)

    def bwd(_, r):
        return lu_solve(LU, perm, r, trans=True)

    x = jax.lax.custom_linear_solve(matvec, B, fwd, bwd)
    return x[..., 0] if vec else x


def _gtsv(dl, d, du, b):
    """x = A⁻¹ b for one tridiagonal A given by its sub-, main and super-diagonal dl (N−1,), d (N,), du (N−1,), and
    b (N, K): LAPACK `gtsv`'s Gaussian elimination with partial pivoting, unrolled over the N rows (N is static and
    small). Row i is interchanged with row i+1 where |d_i| < |dl_i|; an interchange fills the second super-diagonal
    `du2`. Both branches are computed and selected, so the program has no data-dependent control flow (`vmap`)."""
    N = d.shape[0]
    dl = [dl[i] for i in range(N - 1)]
    d = [d[i] for i in range(N)]
    du = [du[i] for i in range(N - 1)]
    du2 = [jnp.zeros_like(d[0]) for _ in range(max(N - 2, 0))]
    b = [b[i] for i in range(N)]
    for i in range(N - 1):
        swap = jnp.abs(d[i]) < jnp.abs(dl[i])
        f_keep = dl[i] / jnp.where(swap, 1.0, d[i])  # row i stays the pivot row
        f_swap = d[i] / jnp.where(swap, dl[i], 1.0)  # row i+1 becomes the pivot row
        d_next = jnp.where(swap, du[i] - f_swap * d[i + 1], d[i + 1] - f_keep * du[i])
        b_next = jnp.where(swap, b[i] - f_swap * b[i + 1], b[i + 1] - f_keep * b[i])
        d_i = jnp.where(swap, dl[i], d[i])
        du_i = jnp.where(swap, d[i + 1], du[i])
        b_i = jnp.where(swap, b[i + 1], b[i])
        if i < N - 2:
            du2[i] = jnp.where(swap, du[i + 1], 0.0)
            du[i + 1] = jnp.where(swap, -f_swap * du[i + 1], du[i + 1])
        d[i], du[i], b[i] = d_i, du_i, b_i
        d[i + 1], b[i + 1] = d_next, b_next
    x = [None] * N
    x[N - 1] = b[N - 1] / d[N - 1]
    if N > 1:
        x[N - 2] = (b[N - 2] - du[N - 2] * x[N - 1]) / d[N - 2]
    for i in range(N - 3, -1, -1):
        x[i] = (b[i] - du[i] * x[i + 1] - du2[i] * x[i + 2]) / d[i]
    return jnp.stack(x)


def solve_tridiagonal(A, b):
    """x = A⁻¹ b for one tridiagonal square system A (N, N) (entries off its three diagonals are ignored: the caller
    guarantees they are zero), b (N,) or (N, K); `vmap` it over a batch. Differentiable in A and b (implicit,
    `lax.custom_linear_solve`; the transposed solve is the same elimination of Aᵀ)."""
    if A.ndim != 2:
        raise ValueError(f"solve_tridiagonal takes one (N, N) system (vmap over a batch); got shape {A.shape}")
    vec = b.ndim == 1
    dtype = jnp.result_type(A.dtype, b.dtype)
    A = A.astype(dtype)
    B = (b[:, None] if vec else b).astype(dtype)
    dl, d, du = (jax.lax.stop_gradient(jnp.diagonal(A, k)) for k in (-1, 0, 1))

    def matvec(x):
        return A @ x

    def fwd(_, r):
        return _gtsv(dl, d, du, r)

    def bwd(_, r):
        return _gtsv(du, d, dl, r)

    x = jax.lax.custom_linear_solve(matvec, B, fwd, bwd)
    return x[:, 0] if vec else x
