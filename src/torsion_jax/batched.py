"""Batched modes and eigenfrequency sensitivities of many 8-DOF chains at once (design sweeps, tolerance studies).

The free torsional chain has one rigid-body mode. It is removed exactly, before any eigen-solution, by the
*element-space* form of the eigenproblem: with G the (7, 8) coupling matrix (δ = G φ), K = diag(k) and M = diag(J),

    C v = ω² M v,  C = Gᵀ K G    ⇔    B w = ω² w,  B = K^½ G M⁻¹ Gᵀ K^½  (7×7, symmetric positive definite),

with v = M⁻¹ Gᵀ K^½ w / ω (mass-normalised when ‖w‖ = 1). B is tridiagonal because each element couples only its two
neighbouring DOFs, and it has no zero eigenvalue, so ω = √λ needs no guard. The element-space eigenvector is the
strain-energy distribution itself: k_e (g_eᵀ v)² = ω² w_e², so

    ∂ln f/∂ln k_e = w_e² / 2,        ∂ln f/∂ln J_j = −J_j v_j² / 2          (PHYSICS.md §1, Eq. 9 corrected),

and the energy share of element e in the mode is w_e².
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

TWO_PI = 2.0 * math.pi
N_DOF = 8
N_EL = 7


def _element_matrix(inertia, radius, stiffness):
    """Diagonal α (B,7) and off-diagonal β (B,6) of B = K^½ G M⁻¹ Gᵀ K^½, plus the coupling entries.

    Row e of G has g_a at its driving DOF a = e and −g_b at its driven DOF b = e + 1 (the radius for a line-of-action
    element, 1 for a shaft), so B_ee = k_e (g_a²/J_e + g_b²/J_{e+1}) and B_e,e+1 = −√(k_e k_{e+1}) g_b,e g_a,e+1 / J_{e+1}.
    """
    one = jnp.ones_like(radius[:, 0])
    r = radius
    # coupling coefficient at the driving (ga) and driven (gb) DOF of each element, element order
    ga = jnp.stack([one, r[:, 0], one, r[:, 2], one, one, r[:, 4]], axis=-1)
    gb = jnp.stack([one, r[:, 1], one, r[:, 3], one, one, r[:, 5]], axis=-1)
    Ja = inertia[:, :-1]
    Jb = inertia[:, 1:]
    alpha = stiffness * (ga**2 / Ja + gb**2 / Jb)
    sk = jnp.sqrt(stiffness)
    beta = -sk[:, :-1] * sk[:, 1:] * gb[:, :-1] * ga[:, 1:] / inertia[:, 1:-1]
    return alpha, beta, ga, gb


def _shapes_from_w(inertia, stiffness, ga, gb, w, omega):
    """Mass-normalised DOF mode shapes v = M⁻¹ Gᵀ K^½ w / ω, shape (B, 8, 7), from element vectors w (B, 7, 7)."""
    s = jnp.sqrt(stiffness)[:, :, None] * w  # (B, e, m)
    top = jnp.concatenate([ga[:, :, None] * s, jnp.zeros_like(s[:, :1])], axis=1)
    bot = jnp.concatenate([jnp.zeros_like(s[:, :1]), -gb[:, :, None] * s], axis=1)
    return (top + bot) / inertia[:, :, None] / omega[:, None, :]


@jax.jit
def batched_modes_eigh(
    inertia: Float[Array, "B 8"], radius: Float[Array, "B 6"], stiffness: Float[Array, "B 7"]
) -> tuple[Float[Array, "B 7"], Float[Array, "B 7 15"], Float[Array, "B 8 7"]]:
    """Reference implementation of `batched_modes` with a dense batched `jnp.linalg.eigh` of the 7×7 form."""
    alpha, beta, ga, gb = _element_matrix(inertia, radius, stiffness)
    Bm = jax.vmap(jnp.diag)(alpha) + jax.vmap(lambda b: jnp.diag(b, 1) + jnp.diag(b, -1))(beta)
    lam, w = jnp.linalg.eigh(Bm)
    omega = jnp.sqrt(lam)
    v = _shapes_from_w(inertia, stiffness, ga, gb, w, omega)
    # sign convention (as `modal.modes`): the largest-magnitude DOF entry of each mode is positive
    imax = jnp.argmax(jnp.abs(v), axis=1)
    sign = jnp.sign(jnp.take_along_axis(v, imax[:, None, :], axis=1))
    sign = jnp.where(sign == 0, 1.0, sign)
    v, w = v * sign, w * sign
    sens = _sensitivities(inertia, w, v)
    return omega / TWO_PI, sens, v


def _sensitivities(inertia, w, v):
    s_inertia = -0.5 * inertia[:, :, None] * v**2  # (B, 8, m)
    s_stiff = 0.5 * w**2  # (B, 7, m)
    return jnp.swapaxes(jnp.concatenate([s_inertia, s_stiff], axis=1), 1, 2)



# --- the fast path: Sturm bisection + Laguerre on the tridiagonal form, design axis last ------------------------------
#
# Layout: every array is (row, design) or (row, mode, design) with the design axis last and contiguous, so each step of
# the 7-term recurrences is one vector operation over all modes of all designs (structure of arrays). The recurrences
# are the characteristic polynomials of the leading minors of B − x I,
#     p_0 = 1,  p_1 = α_1 − x,  p_i = (α_i − x) p_{i−1} − β_{i−1}² p_{i−2},
# whose sign changes count the eigenvalues below x (Sturm; backward stable, Wilkinson 1965 §5.39), with p′, p″ by the
# same recurrence for Laguerre's iteration — cubically convergent to a simple root and globally convergent for a
# polynomial with real roots. B is scaled by its Gershgorin bound, so |p_i| ≤ 2^7: no overflow, no division in the
# loop. Each eigenvalue keeps a bracket [lo, hi] with the Sturm counts at its ends; Laguerre steps are accepted only
# in a bracket that isolates exactly that eigenvalue, otherwise the bracket is bisected (geometric mid-point, the
# eigenvalues span several decades). Eigenvectors come from the twisted factorisation of B − λ I at the converged λ
# (Dhillon & Parlett, "Orthogonal eigenvectors and relative gaps", SIAM J. Matrix Anal. Appl. 25, 2004), which also
# gives the Rayleigh-quotient correction of λ.

_N_BISECT = 8  # plain bisections before Laguerre (a bracket factor of e^(30/256) ≈ 1.12)
_MAX_ITER = 64  # Laguerre/bisection iterations at most; exact degeneracies end here and fall back to eigh
_STEP_TOL = 1e-11  # relative Laguerre step below which the next (cubic) iterate is at machine precision
_BRACKET_TOL = 1e-12  # relative bracket width at which an isolated eigenvalue counts as converged
_LO = 1e-14  # lower end of the first bracket, relative to the Gershgorin bound


def _sturm_count(a, b2, x):
    """Number of eigenvalues of the tridiagonal (a, b2) below each x: sign changes of p_0 … p_n. x: (m, B)."""
    pm = jnp.ones_like(x)
    p = a[0] - x
    cnt = (p < 0).astype(x.dtype)
    for i in range(1, a.shape[0]):
        pn = (a[i] - x) * p - b2[i - 1] * pm
        cnt = cnt + ((pn < 0) != (p < 0)).astype(x.dtype)
        pm, p = p, pn
    return cnt


def _laguerre_terms(a, b2, x):
    """Sturm count, G = p′/p and H = G² − p″/p of p = det(B − x I)."""
    one = jnp.ones_like(x)
    zero = jnp.zeros_like(x)
    pm, dpm, ddpm = one, zero, zero
    p, dp, ddp = a[0] - x, -one, zero
    cnt = (p < 0).astype(x.dtype)
    for i in range(1, a.shape[0]):
        ax = a[i] - x
        pn = ax * p - b2[i - 1] * pm
        dpn = ax * dp - p - b2[i - 1] * dpm
        ddpn = ax * ddp - 2.0 * dp - b2[i - 1] * ddpm
        cnt = cnt + ((pn < 0) != (p < 0)).astype(x.dtype)
        pm, dpm, ddpm, p, dp, ddp = p, dp, ddp, pn, dpn, ddpn
    G = dp / p
    return cnt, G, G * G - ddp / p


def _eigenvalues_soa(a, b2):
    """All eigenvalues of a batch of scaled tridiagonals: a (n, B) in (0, 1], b2 (n−1, B) → x (n, B), converged (B,)."""
    n, nb = a.shape
    dt = a.dtype
    idx = jnp.arange(n, dtype=dt)[:, None]
    a3, b3 = a[:, None, :], b2[:, None, :]  # broadcast over the mode axis
    lo = jnp.full((n, nb), _LO, dt)
    hi = jnp.ones((n, nb), dt)
    clo = jnp.zeros((n, nb), dt)
    chi = jnp.full((n, nb), float(n), dt)

    def bisect(_, c):
        lo, hi, clo, chi = c
        mid = jnp.sqrt(lo * hi)  # geometric: the eigenvalues span decades
        cnt = jax.lax.optimization_barrier(_sturm_count(a3, b3, mid))  # one decision per bracket
        up = cnt > idx
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi), jnp.where(up, clo, cnt), jnp.where(up, cnt, chi)

    lo, hi, clo, chi = jax.lax.fori_loop(0, _N_BISECT, bisect, (lo, hi, clo, chi))
    x = jnp.sqrt(lo * hi)
    done = jnp.zeros((n, nb), bool)

    def cond(c):
        it, x, lo, hi, clo, chi, done = c
        return (it < _MAX_ITER) & ~jnp.all(done)

    def body(c):
        it, x, lo, hi, clo, chi, done = c
        cnt, G, H = jax.lax.optimization_barrier(_laguerre_terms(a3, b3, x))  # one decision per bracket
        up = cnt > idx
        lo2, hi2 = jnp.where(up, lo, x), jnp.where(up, x, hi)
        clo2, chi2 = jnp.where(up, clo, cnt), jnp.where(up, cnt, chi)
        sq = jnp.sqrt(jnp.maximum((n - 1) * (n * H - G * G), 0.0))
        den = jnp.where(G >= 0, G + sq, G - sq)
        xl = x - n / den
        isolated = (clo2 == idx) & (chi2 == idx + 1)
        finite = jnp.isfinite(xl)
        accept = isolated & (xl >= lo2) & (xl <= hi2) & finite
        xn = jnp.where(accept, xl, jnp.sqrt(lo2 * hi2))
        # Converged: p(x) = 0 exactly; or a Laguerre step below _STEP_TOL (cubic convergence: x was already that
        # close, so its clipped successor is at rounding level, also when rounding noise puts it just outside the
        # bracket); or a bracket shrunk to _BRACKET_TOL.
        exact = isolated & ~jnp.isfinite(G)
        small = isolated & finite & (jnp.abs(xl - x) <= _STEP_TOL * x)
        tight = isolated & (hi2 - lo2 <= _BRACKET_TOL * x)
        xn = jnp.where(exact, x, jnp.where(small, jnp.clip(xl, lo2, hi2), xn))
        conv = exact | small | tight
        keep = done  # converged eigenvalues stay where they are
        return (
            it + 1,
            jnp.where(keep, x, xn),
            jnp.where(keep, lo, lo2),
            jnp.where(keep, hi, hi2),
            jnp.where(keep, clo, clo2),
            jnp.where(keep, chi, chi2),
            done | conv,
        )

    it0 = jnp.zeros((), jnp.int32)
    _, x, lo, hi, _, _, done = jax.lax.while_loop(cond, body, (it0, x, lo, hi, clo, chi, done))
    return x, lo, hi, jnp.all(done, axis=0)


def _twisted_vectors(a, b, x, lo, hi):
    """Eigenvectors of the scaled tridiagonals (a (n,B), b (n−1,B)) at eigenvalues x (m,B), by the twisted
    factorisation; returns unit vectors w (n, m, B) and the Rayleigh-quotient-corrected eigenvalues (m, B)."""
    n = a.shape[0]
    tiny = jnp.finfo(x.dtype).tiny
    a, b = a[:, None, :], b[:, None, :]  # (row, 1, B): broadcast over the mode axis
    b2 = b * b

    def recip(d):  # 1/d with an exactly singular pivot nudged to the smallest normal number
        return 1.0 / jnp.where(jnp.abs(d) < tiny, tiny, d)

    ax = [a[i] - x for i in range(n)]
    dp = [ax[0]]  # D⁺_i, top-down LDLᵀ pivots of B − x I, and their reciprocals
    rp = [recip(dp[0])]
    for i in range(1, n):
        dp.append(ax[i] - b2[i - 1] * rp[-1])
        rp.append(recip(dp[-1]))
    rm = [None] * n  # 1/D⁻_i, bottom-up UDUᵀ pivots
    rm[n - 1] = recip(ax[n - 1])
    for i in range(n - 2, -1, -1):
        rm[i] = recip(ax[i] - b2[i] * rm[i + 1])
    # twist index k = argmin |γ_k|, γ_k = D⁺_k + D⁻_k − (α_k − x) = D⁺_k − β_k² / D⁻_{k+1}, kept as a running minimum
    gk = dp[n - 1]
    k = jnp.full(x.shape, n - 1, jnp.int32)
    for i in range(n - 2, -1, -1):
        g = dp[i] - b2[i] * rm[i + 1]
        better = jnp.abs(g) < jnp.abs(gk)
        gk = jnp.where(better, g, gk)
        k = jnp.where(better, i, k)
    # Near-ties of |γ| are common (any k with a small γ gives the same vector up to scale). XLA may recompute k in
    # several fusions with different FMA contraction and so pick different k for z and for its norm: materialise it.
    k, gk = jax.lax.optimization_barrier((k, gk))
    z = [jnp.where(k == i, 1.0, 0.0).astype(x.dtype) for i in range(n)]
    for i in range(n - 2, -1, -1):  # above the twist: z_i = −β_i z_{i+1} / D⁺_i
        z[i] = jnp.where(i < k, -b[i] * rp[i] * z[i + 1], z[i])
    for i in range(1, n):  # below the twist: z_i = −β_{i−1} z_{i−1} / D⁻_i
        z[i] = jnp.where(i > k, -b[i - 1] * rm[i] * z[i - 1], z[i])
    z = jnp.stack(z)
    nrm2 = jnp.sum(z * z, axis=0)
    x_rq = jnp.clip(x + gk / nrm2, lo, hi)
    return z / jnp.sqrt(nrm2)[None], x_rq


def _batched_fast_soa(inertia, radius, stiffness):
    """The fast path on (·, B) arrays: returns freq_hz (m, B), w (n, m, B), v (8, m, B), converged (B,)."""
    one = jnp.ones_like(radius[0])
    r = radius
    ga = jnp.stack([one, r[0], one, r[2], one, one, r[4]])
    gb = jnp.stack([one, r[1], one, r[3], one, one, r[5]])
    alpha = stiffness * (ga**2 / inertia[:-1] + gb**2 / inertia[1:])
    sk = jnp.sqrt(stiffness)
    beta = -sk[:-1] * sk[1:] * gb[:-1] * ga[1:] / inertia[1:-1]
    ab = jnp.abs(beta)
    zero = jnp.zeros_like(ab[:1])
    scale = jnp.max(alpha + jnp.concatenate([zero, ab]) + jnp.concatenate([ab, zero]), axis=0)
    a = alpha / scale[None]
    b = beta / scale[None]
    x, lo, hi, converged = _eigenvalues_soa(a, b * b)
    w, x = _twisted_vectors(a, b, x, lo, hi)  # w: (e, m, B)
    lam = x * scale[None]
    omega = jnp.sqrt(lam)
    s = sk[:, None, :] * w
    zrow = jnp.zeros_like(s[:1])
    gtks = jnp.concatenate([ga[:, None, :] * s, zrow]) - jnp.concatenate([zrow, gb[:, None, :] * s])
    v = gtks / inertia[:, None, :] / omega[None]
    # sign convention (as `modal.modes`): the largest-magnitude DOF entry of each mode is positive
    big = v[0]
    for j in range(1, v.shape[0]):  # running arg-max of |v| (a gather is slow on CPU)
        big = jnp.where(jnp.abs(v[j]) > jnp.abs(big), v[j], big)
    sign = jax.lax.optimization_barrier(jnp.where(big < 0, -1.0, 1.0))  # the same sign for w and v
    return omega / TWO_PI, w * sign[None], v * sign[None], converged


@jax.jit
def batched_modes_soa(inertia, radius, stiffness):
    """`batched_modes` in structure-of-arrays layout, design axis last: inertia (8, B), radius (6, B),
    stiffness (7, B) → freq_hz (7, B), sens (15, 7, B), shapes (8, 7, B), converged (B,).

    Designs whose iteration did not converge (exactly repeated eigenvalues) are solved again with `eigh`.
    """
    f, w, v, conv = _batched_fast_soa(inertia, radius, stiffness)

    def fallback(_):
        fe, se, ve = batched_modes_eigh(inertia.T, radius.T, stiffness.T)
        c = conv[None]
        return (
            jnp.where(c, f, fe.T),
            jnp.where(c[None], _sens_soa(inertia, w, v), jnp.transpose(se, (2, 1, 0))),
            jnp.where(c[None], v, jnp.transpose(ve, (1, 2, 0))),
        )

    def fast(_):
        return f, _sens_soa(inertia, w, v), v

    f, s, v = jax.lax.cond(jnp.all(conv), fast, fallback, None)
    return f, s, v, conv


def _sens_soa(inertia, w, v):
    return jnp.concatenate([-0.5 * inertia[:, None, :] * v**2, 0.5 * w**2])


@jax.jit
def _batched_modes_aos(inertia, radius, stiffness):
    f, s, v, _ = batched_modes_soa(inertia.T, radius.T, stiffness.T)
    return f.T, jnp.transpose(s, (2, 1, 0)), jnp.transpose(v, (2, 0, 1))


def batched_modes(
    inertia: Float[Array, "B 8"], radius: Float[Array, "B 6"], stiffness: Float[Array, "B 7"]
) -> tuple[Float[Array, "B 7"], Float[Array, "B 7 15"]]:
    """Elastic eigenfrequencies and normalised sensitivities of a batch of 8-DOF chains.

    **Arguments:**
    - `inertia`: J of the 8 DOFs in DOF order [kg m²], shape (B, 8).
    - `radius`: radii `pinion1, wheel1, pinion2, wheel2, chainring, sprocket` [m], shape (B, 6).
    - `stiffness`: element stiffnesses in element order [N m/rad; N/m for mesh1, mesh2, chain], shape (B, 7).

    **Returns:** `(freq_hz, sens)`: the 7 elastic eigenfrequencies [Hz] ascending, shape (B, 7), and
    sens[b, i, p] = ∂ln f_i/∂ln p over the 8 inertias then the 7 stiffnesses (the order of
    `param_names(model, ("inertia", "stiffness"))`), shape (B, 7, 15).
    """
    f, s, _ = _batched_modes_aos(*_as_batch(inertia, radius, stiffness))
    return f, s


def batched_modes_with_shapes(inertia, radius, stiffness):
    """`batched_modes` plus the mass-normalised DOF mode shapes, shape (B, 8, 7) (largest entry of each positive)."""
    return _batched_modes_aos(*_as_batch(inertia, radius, stiffness))


def _as_batch(inertia, radius, stiffness):
    inertia = jnp.asarray(inertia, dtype=jnp.float64)
    radius = jnp.asarray(radius, dtype=jnp.float64)
    stiffness = jnp.asarray(stiffness, dtype=jnp.float64)
    if inertia.ndim != 2 or inertia.shape[1] != N_DOF:
        raise ValueError(f"inertia must have shape (B, 8), got {inertia.shape}")
    if radius.ndim != 2 or radius.shape[1] != 6:
        raise ValueError(f"radius must have shape (B, 6), got {radius.shape}")
    if stiffness.ndim != 2 or stiffness.shape[1] != N_EL:
        raise ValueError(f"stiffness must have shape (B, 7), got {stiffness.shape}")
    if not (inertia.shape[0] == radius.shape[0] == stiffness.shape[0]):
        raise ValueError("inertia, radius and stiffness must have the same batch size")
    return inertia, radius, stiffness


def model_arrays(model) -> tuple[Float[Array, " 8"], Float[Array, " 6"], Float[Array, " 7"]]:
    """(inertia (8,), radius (6,), stiffness (7,)) of a `DriveUnit`, in the orders `batched_modes` expects."""
    from .model.drive_unit import RADII, inertia_vector, stiffness_vector

    return inertia_vector(model), jnp.stack([getattr(model.radius, k) for k in RADII]), stiffness_vector(model)
