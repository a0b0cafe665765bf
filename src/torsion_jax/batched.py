"""Batched modes and eigenfrequency sensitivities of many 8-DOF chains at once (design sweeps, tolerance studies).

The free torsional chain has one rigid-body mode. It is removed exactly, before any eigen-solution, by the
*element-space* form of the eigenproblem: with G the (7, 8) coupling matrix (δ = G φ), K = diag(k) and M = diag(J),

    C v = ω² M v,  C = Gᵀ K G    ⇔    B w = ω² w,  B = K^½ G M⁻¹ Gᵀ K^½  (7×7, symmetric positive definite),

with v = M⁻¹ Gᵀ K^½ w / ω (mass-normalised when ‖w‖ = 1). B is tridiagonal because each element couples only its two
neighbouring DOFs, and it has no zero eigenvalue, so ω = √λ needs no guard. The element-space eigenvector is the
strain-energy distribution itself: k_e (g_eᵀ v)² = ω² w_e², so

    ∂ln f/∂ln k_e = w_e² / 2,        ∂ln f/∂ln J_j = −J_j v_j² / 2          (docs/physics.md §1, Eq. 9 corrected),

and the energy share of element e in the mode is w_e².
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

TWO_PI = 2.0 * math.pi
N_DOF = 8
N_EL = 7


def _element_matrix(inertia, radius, stiffness):
    """Diagonal α (B,7) and off-diagonal β (B,6) of B = K^½ G M⁻¹ Gᵀ K^½, plus the coupling entries.

    Row e of G has g_a at its driving DOF a = e and −g_b at its driven DOF b = e + 1 (the radius for a line-of-action
    element, 1 for a shaft), so B_ee = k_e (g_a²/J_e + g_b²/J_{e+1}) and
    B_e,e+1 = −√(k_e k_{e+1}) g_b,e g_a,e+1 / J_{e+1}.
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



# --- the robust path: Sturm bisection + Laguerre on the tridiagonal form, design axis last ---------------------------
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
# eigenvalues span several decades). This path is the robust one, taken when the faster fixed-schedule QR below
# leaves any design of the batch unconverged. Eigenvectors, on either path, are the best-conditioned column of the
# adjugate of B − λ I (the twist of Dhillon & Parlett, "Orthogonal eigenvectors and relative gaps", SIAM J. Matrix
# Anal. Appl. 25, 2004).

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


# --- the first try: implicit QR sweeps with Wilkinson shifts on a fixed schedule ------------------------------------
#
# Golub & Van Loan, Matrix Computations, Alg. 8.3.2 (implicit symmetric tridiagonal QR step with Wilkinson shift),
# on every design at once. The schedule is static: _QR_SWEEPS[m] sweeps on the leading block 0..m, then its last
# diagonal entry is taken as an eigenvalue (deflation). Wilkinson's shift converges cubically, so three sweeps per
# eigenvalue reach rounding level for almost every design; a design whose deflated off-diagonal is not negligible
# (e² > _QR_TOL · gap · |λ|, i.e. a neglected eigenvalue perturbation above _QR_TOL relative) is flagged, and the
# whole batch then goes through the Sturm/Laguerre path below, which always isolates every eigenvalue.

_QR_SWEEPS = {6: 4, 5: 3, 4: 3, 3: 2, 2: 2, 1: 1}  # block 0..m; a 2×2 block is exact after one sweep
_QR_TOL = 1e-14


def _qr_sweep(d, e, m):
    """One implicit Wilkinson-shifted QR sweep on the block 0..m of the tridiagonals (d, e) (lists of (B,) arrays)."""
    d, e = list(d), list(e)
    dl = 0.5 * (d[m - 1] - d[m])
    em2 = e[m - 1] * e[m - 1]
    den = dl + jnp.where(dl >= 0, 1.0, -1.0) * jnp.sqrt(dl * dl + em2)
    mu = d[m] - em2 / jnp.where(den == 0, jnp.finfo(den.dtype).tiny, den)
    x, z = d[0] - mu, e[0]
    for k in range(m):
        r = jnp.sqrt(x * x + z * z)  # Givens rotation in the plane (k, k+1) that zeroes z
        inv = 1.0 / jnp.where(r == 0, 1.0, r)
        c = jnp.where(r == 0, 1.0, x * inv)
        s = -z * inv
        if k > 0:
            e[k - 1] = r
        a_, b_, c_ = d[k], e[k], d[k + 1]
        cs, c2, s2 = c * s, c * c, s * s
        d[k] = c2 * a_ - 2.0 * cs * b_ + s2 * c_
        d[k + 1] = s2 * a_ + 2.0 * cs * b_ + c2 * c_
        e[k] = cs * (a_ - c_) + (c2 - s2) * b_
        if k + 1 < m:
            z = -s * e[k + 1]  # the bulge chased down the band
            e[k + 1] = c * e[k + 1]
            x = e[k]
        # Materialise the rotation's results as one (5, B) array: XLA:CPU gives every separate output its own fusion,
        # each re-reading the whole chain of cheap producers since the last materialised value (≈30 arrays per
        # output, measured in the optimised HLO); stacked, a rotation is one kernel that reads 6 arrays.
        st = jax.lax.optimization_barrier(jnp.stack([d[k], d[k + 1], e[k], x, z]))
        d[k], d[k + 1], e[k], x, z = st[0], st[1], st[2], st[3], st[4]
    return d, e


# Knuth's optimal 16-comparator sorting network for 7 keys (TAOCP vol. 3, §5.3.4): elementwise min/max over the
# designs, no data-dependent control flow; XLA's generic sort of a (7, B) array costs ~4x the whole QR sweep schedule.
_SORT7 = ((0, 6), (2, 3), (4, 5), (0, 2), (1, 4), (3, 6), (0, 1), (2, 5), (3, 4), (1, 2), (4, 6), (2, 3), (4, 5),
          (1, 2), (3, 4), (5, 6))


def _sort_rows(xs):
    """Ascending sort of a list of n ≤ 7 (B,) arrays, row-wise per design, by the network `_SORT7`."""
    xs = list(xs)
    if len(xs) != 7:
        return list(jnp.sort(jnp.stack(xs), axis=0))
    for i, j in _SORT7:
        xs[i], xs[j] = jnp.minimum(xs[i], xs[j]), jnp.maximum(xs[i], xs[j])
    return xs


def _eigenvalues_qr(a, b):
    """Eigenvalues (n, B), ascending, of scaled tridiagonals a (n, B), b (n−1, B) and a converged flag (B,)."""
    n = a.shape[0]
    d = [a[i] for i in range(n)]
    e = [b[i] for i in range(n - 1)]
    ok = jnp.ones(a.shape[1:], bool)
    for m in range(n - 1, 0, -1):

        def body(_, c, m=m):
            dd, ee = _qr_sweep(c[0], c[1], m)
            return tuple(dd), tuple(ee)

        dd, ee = jax.lax.fori_loop(0, _QR_SWEEPS.get(m, 3), body, (tuple(d[: m + 1]), tuple(e[:m])))
        d[: m + 1], e[:m] = list(dd), list(ee)
        ok = ok & (e[m - 1] * e[m - 1] <= _QR_TOL * jnp.abs(d[m - 1] - d[m]) * jnp.abs(d[m]))
    x = jnp.stack(_sort_rows(d))
    return x, ok & jnp.all(x > 0, axis=0)


def _adjugate_vectors(a, b, x):
    """Unit eigenvectors (n, m, B) of the scaled tridiagonals (a (n,B), b (n−1,B)) at eigenvalues x (m, B), without
    a division: a column of adj(B − x I), which for a simple eigenvalue is a multiple of its eigenvector.

    With p_j the leading and q_j the trailing principal minors of B − x I (p_0 = q_{n+1} = 1), column k of the adjugate
    is z_j = (−1)^{j+k} β_j…β_{k−1} p_{j−1} q_{k+1} for j ≤ k and (−1)^{j+k} β_k…β_{j−1} p_{k−1} q_{j+1} for j ≥ k.
    The column with the largest diagonal |p_{k−1} q_{k+1}| is taken — the choice of the twisted factorisation
    (Dhillon & Parlett 2004: it minimises |γ_k| = |det/adj_kk|), which keeps every component accurate.
    """
    n = a.shape[0]
    a, b = a[:, None, :], b[:, None, :]
    b2 = b * b
    one = jnp.ones_like(x)
    p = [one, a[0] - x]  # p[j] = det of the leading j×j block of B − x I
    for i in range(1, n):
        p.append((a[i] - x) * p[-1] - b2[i - 1] * p[-2])
    q = [None] * (n + 2)  # q[j] (1-based j) = det of the trailing block from row j
    q[n + 1], q[n] = one, a[n - 1] - x
    for j in range(n - 1, 0, -1):
        q[j] = (a[j - 1] - x) * q[j + 1] - b2[j - 1] * q[j + 2]
    # twist k (0-based row) = argmax |p_k q_{k+2}|, with the selected minors, as a running maximum
    best = jnp.abs(p[0] * q[2])
    k = jnp.zeros(x.shape, jnp.int32)
    pk, qk = p[0], q[2]
    for i in range(1, n):
        cand = jnp.abs(p[i] * q[i + 2])
        better = cand > best
        best = jnp.where(better, cand, best)
        k = jnp.where(better, i, k)
        pk = jnp.where(better, p[i], pk)
        qk = jnp.where(better, q[i + 2], qk)
    k, pk, qk = jax.lax.optimization_barrier((k, pk, qk))  # one twist for every component
    t = [None] * n  # (−1)^{k−j} β_j…β_{k−1} above the twist, (−1)^{j−k} β_k…β_{j−1} below
    t[n - 1] = jnp.where(k == n - 1, 1.0, 0.0)
    for j in range(n - 2, -1, -1):
        t[j] = jnp.where(j < k, -b[j] * t[j + 1], jnp.where(j == k, 1.0, 0.0))
    for j in range(1, n):
        t[j] = jnp.where(j > k, -b[j - 1] * t[j - 1], t[j])
    z = jnp.stack([t[j] * jnp.where(j <= k, p[j] * qk, pk * q[j + 2]) for j in range(n)])
    return z / jnp.sqrt(jnp.sum(z * z, axis=0))[None]


def _element_matrix_soa(inertia, radius, stiffness):
    """B's diagonal a (7, B) and off-diagonal b (6, B) scaled by their Gershgorin bound `scale` (B,), plus the
    coupling coefficients ga, gb (7, B) and √k (7, B); inputs in (·, B) layout."""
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
    return alpha / scale[None], beta / scale[None], scale, ga, gb, sk


def _element_matrix_soa_scaled(inertia, radius, stiffness):
    a, b, *_ = _element_matrix_soa(inertia, radius, stiffness)
    return a, b


def _eigenvalues_fast_soa(inertia, radius, stiffness):
    """Scaled element-space tridiagonal and its eigenvalues: (a, b, scale, ga, gb, sk) of `_element_matrix_soa`, the
    eigenvalues x (m, B) of the scaled form, ascending, and the converged flag (B,)."""
    a, b, scale, ga, gb, sk = _element_matrix_soa(inertia, radius, stiffness)
    xq, ok = _eigenvalues_qr(a, b)

    def robust(_):  # some design's QR schedule fell short: bisection/Laguerre, which isolates every eigenvalue
        x, _, _, conv = _eigenvalues_soa(a, b * b)
        return x, conv

    x, converged = jax.lax.cond(jnp.all(ok), lambda _: (xq, ok), robust, None)
    return (a, b, scale, ga, gb, sk), x, converged


def _batched_fast_soa(inertia, radius, stiffness):
    """The fast path on (·, B) arrays: returns freq_hz (m, B), w (n, m, B), v (8, m, B), converged (B,)."""
    (a, b, scale, ga, gb, sk), x, converged = _eigenvalues_fast_soa(inertia, radius, stiffness)
    w = _adjugate_vectors(a, b, x)  # w: (element, mode, B)
    omega = jnp.sqrt(x * scale[None])
    s = sk[:, None, :] * w  # K^½ w
    inv_w = 1.0 / omega
    rows = [ga[0][None] * s[0]]  # (Gᵀ K^½ w)_j: DOF j drives element j and is driven by element j − 1
    rows += [ga[j][None] * s[j] - gb[j - 1][None] * s[j - 1] for j in range(1, s.shape[0])]
    rows.append(-gb[-1][None] * s[-1])
    v = jnp.stack([rj * (inv_w / inertia[j][None]) for j, rj in enumerate(rows)])
    # sign convention (as `modal.modes`): the largest-magnitude DOF entry of each mode is positive
    big = v[0]
    for j in range(1, v.shape[0]):  # running arg-max of |v| (a gather is slow on CPU)
        big = jnp.where(jnp.abs(v[j]) > jnp.abs(big), v[j], big)
    sign = jax.lax.optimization_barrier(jnp.where(big < 0, -1.0, 1.0))  # the same sign for w and v
    return omega / TWO_PI, w * sign[None], v * sign[None], converged


def _sens_from_adjugate(inertia, a, b, x, scale, ga, gb, sk, rows=False):
    """Eigenfrequencies (m, B) [Hz] and sensitivities (15, m, B) without eigenvectors: from the diagonal and first
    off-diagonal of adj(T − λ I) (T the scaled tridiagonal), which for a simple eigenvalue λ is c · w wᵀ with
    c = Π_{i≠k}(λ_i − λ) = trace adj:

        w_i² = p_i q_{i+2} / c,        w_i w_{i+1} = −β_i p_i q_{i+3} / c,

    (p, q the leading and trailing minors of `_adjugate_vectors`). The sensitivities need only these products:
    ∂ln f/∂ln k_e = w_e²/2 and ∂ln f/∂ln J_j = −J_j v_j²/2 with J_j v_j² ∝ (Gᵀ K^½ w)_j² / J_j, normalised so that
    Σ_j J_j v_j² = vᵀ M v = 1 (the Rayleigh quotient wᵀ B w in place of ω², equal for an exact eigenpair). The square
    (g_a √k_j w_j − g_b √k_{j−1} w_{j−1})² is formed as w_j² (g_a √k_j − g_b √k_{j−1} ρ)², ρ = w_{j−1}/w_j from the
    adjugate, on the side of the larger of w_j², w_{j−1}², so a node of the mode (v_j ≈ 0) costs no cancellation of
    squares. Everything is elementwise over (mode, design): no twist selection, no signs, no square root but ω's.
    """
    n = a.shape[0]
    a3, b3 = a[:, None, :], b[:, None, :]
    b2 = b3 * b3
    one = jnp.ones_like(x)
    p = [one, a3[0] - x]
    for i in range(1, n):
        p.append((a3[i] - x) * p[-1] - b2[i - 1] * p[-2])
    q = [None] * (n + 2)
    q[n + 1], q[n] = one, a3[n - 1] - x
    for j in range(n - 1, 0, -1):
        q[j] = (a3[j - 1] - x) * q[j + 1] - b2[j - 1] * q[j + 2]
    diag = [p[i] * q[i + 2] for i in range(n)]  # c w_i²
    off = [-b3[i] * p[i] * q[i + 3] for i in range(n - 1)]  # c w_i w_{i+1}
    c = diag[0]
    for i in range(1, n):
        c = c + diag[i]
    w2 = [jnp.maximum(d_ / c, 0.0) for d_ in diag]  # ≥ 0 as squares are: rounding leaves −1e-18 at a node
    ka = [(ga[j] * sk[j])[None] for j in range(n)]  # g_a √k of element j at its driving DOF j
    kb = [(gb[j] * sk[j])[None] for j in range(n)]  # g_b √k of element j at its driven DOF j + 1
    g = [ka[0] ** 2 * w2[0]]  # (Gᵀ K^½ w)_j², DOF by DOF
    for j in range(1, n):
        right = jnp.abs(diag[j]) >= jnp.abs(diag[j - 1])  # w_j the larger: ρ = w_{j−1}/w_j
        den = jnp.where(right, diag[j], diag[j - 1])
        rho = off[j - 1] / jnp.where(den == 0, 1.0, den)  # w_{j−1}/w_j or w_j/w_{j−1}
        big = jnp.where(right, w2[j], w2[j - 1])
        diff = jnp.where(right, ka[j] - kb[j - 1] * rho, ka[j] * rho - kb[j - 1])
        g.append(big * diff * diff)
    g.append(kb[n - 1] ** 2 * w2[n - 1])
    g = [gj / inertia[j][None] for j, gj in enumerate(g)]  # J_j v_j² ω²
    tot = g[0]
    for j in range(1, n + 1):
        tot = tot + g[j]
    h = -0.5 / tot
    sens = [gj * h for gj in g] + [0.5 * w for w in w2]  # the 15 rows, each (m, B)
    return jnp.sqrt(x * scale[None]) / TWO_PI, (sens if rows else jnp.stack(sens))


def _fallback_eigh(inertia, radius, stiffness, conv, f, s):
    """Designs not `conv`erged (exactly repeated eigenvalues) solved again with the dense `eigh`."""
    fe, se, ve = batched_modes_eigh(inertia.T, radius.T, stiffness.T)
    c = conv[None]
    return jnp.where(c, f, fe.T), jnp.where(c[None], s, jnp.transpose(se, (2, 1, 0))), ve


@jax.jit
def batched_modes_soa_fs(inertia, radius, stiffness):
    """`batched_modes_soa` without mode shapes: freq_hz (7, B), sens (15, 7, B), converged (B,), from
    `_sens_from_adjugate` (no eigenvectors formed); same layout and the same numbers to rounding."""
    (a, b, scale, ga, gb, sk), x, conv = _eigenvalues_fast_soa(inertia, radius, stiffness)
    f, s = _sens_from_adjugate(inertia, a, b, x, scale=scale, ga=ga, gb=gb, sk=sk)
    f, s = jax.lax.cond(
        jnp.all(conv), lambda _: (f, s), lambda _: _fallback_eigh(inertia, radius, stiffness, conv, f, s)[:2], None
    )
    return f, s, conv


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


@jax.jit
def _batched_modes_aos_fs(inertia, radius, stiffness):  # no mode shapes out: no eigenvectors formed at all
    J, r, k = inertia.T, radius.T, stiffness.T
    (a, b, scale, ga, gb, sk), x, conv = _eigenvalues_fast_soa(J, r, k)
    f, rows = _sens_from_adjugate(J, a, b, x, scale=scale, ga=ga, gb=gb, sk=sk, rows=True)
    # stacked straight into the (B, m, 15) layout: one pass, no (15, m, B) copy to transpose afterwards
    s = jnp.stack([jnp.transpose(rw) for rw in rows], axis=-1)

    def fallback(_):
        fe, se, _ = batched_modes_eigh(inertia, radius, stiffness)
        return jnp.where(conv[:, None], f.T, fe), jnp.where(conv[:, None, None], s, se)

    return jax.lax.cond(jnp.all(conv), lambda _: (f.T, s), fallback, None)


@jax.jit
def _batched_frequencies_aos(inertia, radius, stiffness):
    (_, _, scale, *_), x, conv = _eigenvalues_fast_soa(inertia.T, radius.T, stiffness.T)
    f = jnp.sqrt(x * scale[None]) / TWO_PI
    def fallback(_):
        return jnp.where(conv[None], f, batched_modes_eigh(inertia, radius, stiffness)[0].T)

    f = jax.lax.cond(jnp.all(conv), lambda _: f, fallback, None)
    return f.T


def batched_frequencies(
    inertia: Float[Array, "B 8"], radius: Float[Array, "B 6"], stiffness: Float[Array, "B 7"]
) -> Float[Array, "B 7"]:
    """The elastic eigenfrequencies [Hz] of `batched_modes` alone, shape (B, 7), ascending (same arguments)."""
    return _batched_frequencies_aos(*_as_batch(inertia, radius, stiffness))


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
    return _batched_modes_aos_fs(*_as_batch(inertia, radius, stiffness))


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
