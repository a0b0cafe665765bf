"""`batched_modes`: the Sturm/Laguerre tridiagonal solver against SciPy's generalised `eigh`, finite differences and
the exact sum rules of the normalised sensitivities."""

import numpy as np
import pytest
import scipy.linalg as sl

import torsion_jax as tj
from torsion_jax import batched as tb

# element table written out independently of the package: (driving DOF, driven DOF, radius index or None ×2)
_TOPO = [(0, 1, None, None), (1, 2, 0, 1), (2, 3, None, None), (3, 4, 2, 3), (4, 5, None, None), (5, 6, None, None),
         (6, 7, 4, 5)]


def np_matrices(J, r, k):
    """M and C of one chain by the element rule of PHYSICS.md §1, in NumPy."""
    C = np.zeros((8, 8))
    for (a, b, ia, ib), ke in zip(_TOPO, k, strict=True):
        g = np.zeros(8)
        g[a] = 1.0 if ia is None else r[ia]
        g[b] = -(1.0 if ib is None else r[ib])
        C += ke * np.outer(g, g)
    return np.diag(J), C


def scipy_modes(J, r, k):
    M, C = np_matrices(J, r, k)
    lam, V = sl.eigh(C, M)
    return lam[1:], V[:, 1:]


@pytest.fixture(scope="session")
def rdu1_arrays(rdu1):
    return tuple(np.asarray(x) for x in tb.model_arrays(rdu1))


@pytest.fixture(scope="session")
def random_designs(rdu1_arrays):
    """RDU-1 and 255 designs with every inertia and stiffness ±30 % and every radius ±10 % uniform."""
    J, r, k = rdu1_arrays
    rng = np.random.default_rng(7)
    n = 256
    Jb = J * rng.uniform(0.7, 1.3, (n, 8))
    rb = r * rng.uniform(0.9, 1.1, (n, 6))
    kb = k * rng.uniform(0.7, 1.3, (n, 7))
    Jb[0], rb[0], kb[0] = J, r, k
    return Jb, rb, kb


@pytest.fixture(scope="session")
def batched_result(random_designs):
    f, s, v = tb.batched_modes_with_shapes(*random_designs)
    return np.asarray(f), np.asarray(s), np.asarray(v)


def test_frequencies_against_scipy_eigh(random_designs, batched_result):
    f, _, _ = batched_result
    ref = np.array([np.sqrt(scipy_modes(*d)[0]) / (2 * np.pi) for d in zip(*random_designs, strict=True)])
    assert f.shape == (256, 7)
    np.testing.assert_allclose(f, ref, rtol=1e-10, atol=0)


def test_rdu1_matches_modal(rdu1, batched_result):
    f, s, _ = batched_result
    np.testing.assert_allclose(f[0], np.asarray(tj.frequencies_hz(rdu1)), rtol=1e-10)
    sc = np.asarray(tj.sensitivity_closed_form(rdu1, tj.param_names(rdu1, ("inertia", "stiffness"))))
    np.testing.assert_allclose(s[0], sc, rtol=0, atol=1e-9)


def test_mode_shapes_mass_normalised_and_eigen(random_designs, batched_result):
    f, _, v = batched_result
    for i in range(0, 256, 17):
        J, r, k = (x[i] for x in random_designs)
        M, C = np_matrices(J, r, k)
        V = v[i]
        w2 = (2 * np.pi * f[i]) ** 2
        np.testing.assert_allclose(V.T @ M @ V, np.eye(7), atol=1e-10)
        resid = C @ V - (M @ V) * w2[None, :]
        assert np.max(np.abs(resid) / (np.abs(C) @ np.abs(V))) < 1e-10
        assert np.all(V[np.argmax(np.abs(V), axis=0), np.arange(7)] > 0)  # sign convention


def test_sensitivity_sum_rules(batched_result):
    """f ∝ √(stiffness/inertia) dimensionally: Σ_k ∂ln f/∂ln k = ½ and Σ_J ∂ln f/∂ln J = −½ for every mode."""
    _, s, _ = batched_result
    np.testing.assert_allclose(s[:, :, 8:].sum(-1), 0.5, atol=1e-12)
    np.testing.assert_allclose(s[:, :, :8].sum(-1), -0.5, atol=1e-12)
    assert np.all(s[:, :, 8:] >= 0) and np.all(s[:, :, :8] <= 0)


def test_sensitivities_against_central_differences(random_designs, batched_result):
    _, s, _ = batched_result
    h = 1e-5
    for i in (0, 3, 101):
        J, r, k = (x[i].copy() for x in random_designs)
        p = np.concatenate([J, k])
        fd = np.empty((7, 15))
        for j in range(15):
            lo = []
            for sgn in (1, -1):
                q = p.copy()
                q[j] *= np.exp(sgn * h)
                lo.append(0.5 * np.log(scipy_modes(q[:8], r, q[8:])[0]))
            fd[:, j] = (lo[0] - lo[1]) / (2 * h)
        np.testing.assert_allclose(s[i], fd, rtol=0, atol=1e-6)


def test_close_pair_of_modes():
    """Two nearly decoupled sub-chains tuned to the same frequency: a relative gap below 1e-4 is resolved."""
    J = np.array([1.5e-4, 4e-6, 4e-5, 6e-6, 6e-5, 1e3, 4e-4, 2e-2])  # a huge driveshaft inertia decouples the halves
    r = np.array([5.2e-3, 26.8e-3, 5.5e-3, 26.5e-3, 72.9e-3, 36.6e-3])
    k = np.array([1500.0, 8e6, 1200.0, 1e8, 1000.0, 5000.0, 1e6])
    M, C = np_matrices(J, r, k)
    left, right = [0, 1, 2, 3, 4], [6, 7]  # the two halves with the driveshaft DOF held
    f_left = sl.eigh(C[np.ix_(left, left)], M[np.ix_(left, left)], eigvals_only=True)
    f_right = sl.eigh(C[np.ix_(right, right)], M[np.ix_(right, right)], eigvals_only=True)
    k2 = k.copy()
    k2[5:] *= f_left[1] / f_right[0]  # the right half's first mode onto the left half's second
    ref_lam = scipy_modes(J, r, k2)[0]
    gaps = np.diff(np.sqrt(ref_lam)) / np.sqrt(ref_lam[1:])
    assert gaps.min() < 1e-4  # the construction really made a close pair
    f, s = tb.batched_modes(J[None], r[None], k2[None])
    np.testing.assert_allclose(np.asarray(f[0]), np.sqrt(ref_lam) / (2 * np.pi), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(s[0, :, 8:]).sum(-1), 0.5, atol=1e-10)


def test_agrees_with_eigh_reference_and_no_retrace(random_designs):
    Jb, rb, kb = random_designs
    f1, s1 = tb.batched_modes(Jb, rb, kb)
    fe, se, _ = tb.batched_modes_eigh(Jb, rb, kb)
    np.testing.assert_allclose(np.asarray(f1), np.asarray(fe), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(s1), np.asarray(se), atol=1e-9)
    n0 = tb._batched_modes_aos_fs._cache_size()
    tb.batched_modes(Jb * 1.01, rb, kb * 0.99)  # new values, same shapes: no new compilation
    assert tb._batched_modes_aos_fs._cache_size() == n0


def test_shape_errors():
    with pytest.raises(ValueError, match="inertia must have shape"):
        tb.batched_modes(np.ones((3, 7)), np.ones((3, 6)), np.ones((3, 7)))
    with pytest.raises(ValueError, match="same batch size"):
        tb.batched_modes(np.ones((3, 8)), np.ones((2, 6)), np.ones((3, 7)))


def test_robust_path_when_qr_schedule_falls_short(random_designs, monkeypatch):
    """With no QR sweeps at all every design is flagged, and the Sturm/Laguerre path must give the same answers."""
    import jax

    monkeypatch.setattr(tb, "_QR_SWEEPS", {m: 0 for m in range(1, 7)})
    Jb, rb, kb = (np.ascontiguousarray(x[:64].T) for x in random_designs)
    f, w, v, conv = jax.jit(lambda *z: tb._batched_fast_soa(*z))(Jb, rb, kb)  # a fresh trace sees the schedule
    assert bool(np.all(np.asarray(conv)))
    ref = np.array([np.sqrt(scipy_modes(*d)[0]) / (2 * np.pi) for d in zip(Jb.T, rb.T, kb.T, strict=True)])
    np.testing.assert_allclose(np.asarray(f).T, ref, rtol=1e-10)
    xq, ok = tb._eigenvalues_qr(*tb._element_matrix_soa_scaled(Jb, rb, kb))
    assert not bool(np.any(np.asarray(ok)))  # the flag really fired


def _reference_frequencies_60_digits(J, r, k):
    """Eigenfrequencies of the element-space tridiagonal by Sturm bisection in 60-digit decimal arithmetic."""
    from decimal import Decimal, getcontext

    getcontext().prec = 60
    Jd, rd, kd = ([Decimal(float(x)) for x in v] for v in (J, r, k))
    return np.sqrt(np.array([float(x) for x in _eigenvalues_decimal(Jd, rd, kd, 120)])) / (2 * np.pi)


def _reference_sensitivities_60_digits(J, r, k):
    """∂ln f_i/∂ln p (7, 15) by central differences of ln λ_i/2 in 60-digit arithmetic: step h = 1e-20 in ln p
    (truncation ~h² = 1e-40), eigenvalues bisected to 2⁻¹⁷⁰ of the largest (an error of ≤ 1e-30 in the quotient for
    eigenvalue ratios down to 1e-11). Independent of both float64 paths."""
    from decimal import Decimal, getcontext

    getcontext().prec = 60
    Jd, rd, kd = ([Decimal(float(x)) for x in v] for v in (J, r, k))
    h = Decimal("1e-20")
    out = np.zeros((7, 15))
    for p in range(15):
        lam = []
        for sign in (1, -1):
            J2, k2 = list(Jd), list(kd)
            if p < 8:
                J2[p] *= (sign * h).exp()
            else:
                k2[p - 8] *= (sign * h).exp()
            lam.append(_eigenvalues_decimal(J2, rd, k2, 170))
        for i in range(7):
            out[i, p] = float((lam[0][i].ln() - lam[1][i].ln()) / (4 * h))
    return out


def _eigenvalues_decimal(Jd, rd, kd, iterations):
    """The 7 elastic eigenvalues λ = ω² (Decimal) of the chain by Sturm bisection of its element-space tridiagonal,
    `iterations` halvings of [0, 3 max A], each the midpoint of its last bracket."""
    from decimal import Decimal

    one = Decimal(1)
    ga = [one, rd[0], one, rd[2], one, one, rd[4]]
    gb = [one, rd[1], one, rd[3], one, one, rd[5]]
    A = [kd[e] * (ga[e] ** 2 / Jd[e] + gb[e] ** 2 / Jd[e + 1]) for e in range(7)]
    B2 = [kd[e] * kd[e + 1] * gb[e] ** 2 * ga[e + 1] ** 2 / Jd[e + 1] ** 2 for e in range(6)]

    def count(x):
        d = A[0] - x
        c = int(d < 0)
        for i in range(1, 7):
            d = A[i] - x - B2[i - 1] / (d if d != 0 else Decimal("1e-300"))
            c += int(d < 0)
        return c

    out = []
    for i in range(7):
        lo, hi = Decimal(0), 3 * max(A)
        for _ in range(iterations):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if count(mid) > i else (mid, hi)
        out.append((lo + hi) / 2)
    return out


def test_ill_conditioned_designs_against_high_precision(rdu1_arrays):
    """Parameters spread ×/÷ 10–100: the lowest mode is 1e-4…1e-6 of the highest. Against a 60-digit reference the
    element-space solver stays within 1e-9 relative (a generalised 8×8 eigh loses up to 1e-5 here)."""
    J, r, k = rdu1_arrays
    rng = np.random.default_rng(11)
    designs = []
    for spread in (10.0, 100.0):
        Jb = J * np.exp(rng.uniform(-1, 1, (40, 8)) * np.log(spread))
        kb = k * np.exp(rng.uniform(-1, 1, (40, 7)) * np.log(spread))
        rb = r * np.exp(rng.uniform(-1, 1, (40, 6)) * np.log(2.0))
        f = np.asarray(tb.batched_modes(Jb, rb, kb)[0])
        worst = np.argsort(f[:, 0] / f[:, 6])[:2]  # the worst-conditioned designs of the draw
        designs += [(Jb[i], rb[i], kb[i], f[i]) for i in worst]
    assert min(d[3][0] / d[3][6] for d in designs) < 1e-5
    for Ji, ri, ki, fi in designs:
        np.testing.assert_allclose(fi, _reference_frequencies_60_digits(Ji, ri, ki), rtol=1e-9)


def test_sensitivities_without_eigenvectors_equal_the_vector_path(rdu1_arrays, random_designs, batched_result):
    """`batched_modes` forms no eigenvectors (squared components from the adjugate); it must give the numbers of the
    eigenvector path (`batched_modes_with_shapes`), also on designs spread ×/÷ 100, and keep both sum rules.

    On the spread designs the eigenvector path itself loses accuracy where the modes are ill-conditioned (measured on
    an AMD EPYC machine: 2.7e-9 off the 60-digit reference on design 53, f₁/f₇ = 4.7e-6, where the adjugate path is
    within 1.6e-13). So the two designs where the paths differ most are judged against the 60-digit reference
    instead, and every other design against the vector path."""
    f, s = (np.asarray(x) for x in tb.batched_modes(*random_designs))
    fv, sv, _ = batched_result
    np.testing.assert_allclose(f, fv, rtol=1e-14)
    np.testing.assert_allclose(s, sv, rtol=0, atol=1e-11)
    np.testing.assert_allclose(s[:, :, 8:].sum(-1), 0.5, atol=1e-13)
    np.testing.assert_allclose(s[:, :, :8].sum(-1), -0.5, atol=1e-13)
    J, r, k = rdu1_arrays
    rng = np.random.default_rng(5)
    Jb = J * np.exp(rng.uniform(-1, 1, (256, 8)) * np.log(100.0))  # 256: the compiled shapes of the fixtures
    kb = k * np.exp(rng.uniform(-1, 1, (256, 7)) * np.log(100.0))
    rb = r * np.exp(rng.uniform(-1, 1, (256, 6)) * np.log(2.0))
    f, s = (np.asarray(x) for x in tb.batched_modes(Jb, rb, kb))
    fv, sv, _ = (np.asarray(x) for x in tb.batched_modes_with_shapes(Jb, rb, kb))
    np.testing.assert_allclose(f, fv, rtol=1e-14)
    apart = np.argsort(np.abs(s - sv).max(axis=(1, 2)))[-2:]
    for i in apart:
        ref = _reference_sensitivities_60_digits(Jb[i], rb[i], kb[i])
        np.testing.assert_allclose(s[i], ref, rtol=0, atol=1e-11)
    rest = np.setdiff1d(np.arange(len(s)), apart)
    np.testing.assert_allclose(s[rest], sv[rest], rtol=0, atol=1e-9)
    assert np.all(s[:, :, 8:] >= 0) and np.all(s[:, :, :8] <= 0)
    np.testing.assert_allclose(s[:, :, :8].sum(-1), -0.5, atol=1e-13)


def test_frequencies_alone_equal_batched_modes(random_designs, batched_result):
    np.testing.assert_allclose(np.asarray(tj.batched_frequencies(*random_designs)), batched_result[0], rtol=1e-14)
