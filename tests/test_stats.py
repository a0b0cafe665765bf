"""Tests of `torsion_jax.stats` against references it did not make: the moments of χ²_{2K}/2K drawn by NumPy, SciPy's
χ² median, closed forms of a moving-average process, and the Diebold–Mariano statistic's null distribution and power
on residuals drawn from the Welch law."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
import scipy.stats

from torsion_jax import stats


@pytest.mark.parametrize("K", [3.0, 9.0, 15.0, 40.0])
def test_log_moments_of_a_welch_estimate_match_a_drawn_chi_square(K):
    """ln(χ²_{2K}/2K): mean β_K and variance ψ₁(K), against 400,000 draws (4 standard errors)."""
    rng = np.random.default_rng(int(K))
    x = np.log(rng.chisquare(2 * K, size=400_000) / (2 * K))
    se_mean = math.sqrt(x.var() / x.size)
    assert abs(x.mean() - stats.log_bias(K)) < 4 * se_mean
    assert x.var() == pytest.approx(stats.log_variance(K), rel=0.02)
    assert float(stats.log_bias_jax(jnp.asarray(K))) == pytest.approx(stats.log_bias(K), rel=1e-12)
    assert float(stats.log_variance_jax(jnp.asarray(K))) == pytest.approx(stats.log_variance(K), rel=1e-12)


def test_median_bias_and_expected_misfit_against_scipy_chi_square():
    for K in (2.0, 9.0, 30.0):
        assert stats.welch_median_bias(K) == pytest.approx(scipy.stats.chi2(2 * K).median() / (2 * K), rel=1e-10)
    # 10/ln 10 · √ψ₁(9), ψ₁(9) = π²/6 − Σ_{j<9} 1/j²
    psi1_9 = math.pi**2 / 6 - sum(1 / j**2 for j in range(1, 9))
    assert stats.expected_misfit_db(9.0) == pytest.approx(10 / math.log(10) * math.sqrt(psi1_9), rel=1e-12)
    assert stats.log_variance(9.0) == pytest.approx(psi1_9, rel=1e-12)


def test_log_residual_and_misfit_in_numpy_and_jax_agree():
    rng = np.random.default_rng(1)
    P, S = rng.uniform(1, 2, (50, 3)), rng.uniform(1, 2, (50, 3))
    fl = np.array([0.1, 0.0, 1.0])
    d_np = stats.log_residual(P, S, fl, -0.05)
    d_jx = np.asarray(stats.log_residual(P, jnp.asarray(S), fl, -0.05, xp=jnp))
    np.testing.assert_allclose(d_np, d_jx, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(d_np, np.log((P + fl) / (S + fl)) + 0.05, atol=1e-14)
    assert stats.rms_db(d_np) == pytest.approx(10 * math.sqrt(np.mean((np.log10((P + fl) / (S + fl)) + 0.05 / math.log(10)) ** 2)), rel=1e-12)


def test_misfit_weights_runs_and_units():
    """`misfit_db`: one RMS over the bins of every run and channel, bins weighted by `weights`; residuals in dB
    (the diagnosis's, `db_per_unit=1`) give the same misfit as the same residuals in nepers (the fit's)."""
    rng = np.random.default_rng(3)
    d = [rng.standard_normal((40, 2)), rng.standard_normal((25, 1))]
    w = [(np.arange(40) % 2).astype(float), np.full(25, 0.5)]
    explicit = math.sqrt((np.sum(w[0][:, None] * d[0] ** 2) + np.sum(w[1][:, None] * d[1] ** 2))
                         / (2 * np.sum(w[0]) + np.sum(w[1])))
    assert stats.misfit_db(d, w) == pytest.approx(stats.DB_PER_NEPER * explicit, rel=1e-14)
    flat = np.concatenate([d[0].reshape(-1), d[1].reshape(-1)])
    assert stats.misfit_db(d) == pytest.approx(stats.rms_db(flat), rel=1e-14)
    in_db = [stats.DB_PER_NEPER * x for x in d]
    assert stats.misfit_db(in_db, w, db_per_unit=1.0) == pytest.approx(stats.misfit_db(d, w), rel=1e-13)
    # a fold that leaves a run out: its bins do not count
    assert stats.misfit_db(d, [w[0], np.zeros(25)]) == pytest.approx(stats.misfit_db([d[0]], [w[0]]), rel=1e-14)


def test_long_run_variance_and_autocorrelation_of_a_moving_average():
    """x_k = e_k + θ e_{k−1}: ρ₁ = θ/(1 + θ²), ρ_m = 0 beyond, long-run variance (1 + θ)² σ²."""
    theta, n = 0.6, 1_000_000
    e = np.random.default_rng(2).standard_normal(n + 1)
    x = e[1:] + theta * e[:-1]
    rho = stats.autocorrelation(x - x.mean(), 3)
    assert rho[0] == pytest.approx(theta / (1 + theta**2), abs=0.004)
    assert abs(rho[1]) < 0.004 and abs(rho[2]) < 0.004
    assert stats.newey_west_lrv(x, int(math.sqrt(n))) == pytest.approx((1 + theta) ** 2, rel=0.03)
    # Bartlett weights 1 − m/(M+1): one lag of ρ = ½ with M = 1 spreads an observation over 1.5 bins
    assert stats.bartlett_factor([0.5], 1) == pytest.approx(1.5)


def _log_chi2_residuals(rng, K, shape):
    from scipy.special import digamma

    return np.log(rng.chisquare(2 * K, size=shape) / (2 * K)) - (digamma(K) - np.log(K))


def test_dm_statistic_is_calibrated_under_equal_loss():
    """Two models that differ by a fixed, smooth log change Δ → 0 in a campaign whose residuals are Welch noise plus
    smooth model error (AR(1), ρ = 0.9, both models share it): z ≈ N(0, 1), the 1 % guard rejects ≈ 1 %."""
    from scipy.special import polygamma

    from torsion_jax.stats import dm_statistic

    rng = np.random.default_rng(5)
    K, n, reps = 15.0, 1200, 300
    psi1 = float(polygamma(1, K))
    f = np.arange(n)
    delta = 1e-3 * np.cos(2 * np.pi * f / 150.0)[:, None] * np.ones((1, 2))
    zs = []
    for _ in range(reps):
        e_cur = []
        for _ in range(3):
            u = rng.standard_normal((n, 2)) * 0.15
            e_cur.append(_log_chi2_residuals(rng, K, (n, 2)) + scipy.signal.lfilter([1.0], [1.0, -0.9], u, axis=0))
        z, _ = dm_statistic(e_cur, [x - delta for x in e_cur], [psi1] * 3, 0, "wald")
        zs.append(z)
    zs = np.asarray(zs)
    assert abs(np.mean(zs)) < 0.25 and 0.8 < np.std(zs) < 1.25, (np.mean(zs), np.std(zs))
    assert np.mean(zs > scipy.stats.norm.ppf(0.99)) < 0.04


def test_dm_statistic_has_power_for_a_gain_at_one_resonance():
    """A true effect that changes the spectrum by 3 dB over 12 bins of each of 6 runs × channels: the candidate
    (the truth) must pass the 1 % guard by far. The differential demeaned over all bins (the former variance) puts
    the gain into its own variance and stays near √6 however large the gain: the cause of a true freewheel effect
    rejected with Λ ≈ 585."""
    from scipy.special import polygamma

    from torsion_jax.stats import dm_statistic

    rng = np.random.default_rng(6)
    K, n = 15.0, 1200
    psi1 = float(polygamma(1, K))
    delta = np.zeros((n, 2))
    delta[400:412] = np.log(10 ** 0.3)
    e_c = [_log_chi2_residuals(rng, K, (n, 2)) for _ in range(3)]
    e_cur = [e + delta for e in e_c]
    z, gain = dm_statistic(e_cur, e_c, [psi1] * 3, 2, "wald")
    assert gain > 100 and z > 8, (z, gain)
    z_dm, _ = dm_statistic(e_cur, e_c, [psi1] * 3, 2, "demeaned")
    # the demeaned-differential form, for the record of the defect it replaces
    var = 0.0
    for a, b in zip(e_cur, e_c):
        r = (a**2 - b**2) / (2 * psi1)
        for c in range(2):
            x = r[:, c] - r[:, c].mean()
            M = int(math.sqrt(n))
            lrv = x @ x / n + 2 * sum((1 - m / (M + 1)) * (x[m:] @ x[:-m]) / n for m in range(1, M + 1))
            var += n * lrv
    assert (gain - 2) / math.sqrt(var) < 3.0
    assert abs(z_dm - (gain - 2) / math.sqrt(var)) < 1e-9
