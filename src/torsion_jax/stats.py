"""Statistics of Welch log-periodograms and of the tests built on them: the one place the fit, the diagnosis and the
measurement chain take them from.

A Welch estimate of K effective averages (`spectra.window_statistics`) is P̂ = S · χ²_{2K}/(2K) around its
expectation S. Its logarithm is the quantity every misfit and likelihood of the package is written in:

    log P̂ − log S  has mean β_K = ψ(K) − ln K  and variance ψ₁(K)        (digamma, trigamma)

and its median is S · m_K with m_K = Γ⁻¹(K, ½)/K (`welch_median_bias`). From these:

- the **bias-corrected log residual** d = ln(P̂ + P_f) − ln(S + P_f) − β_K of a model S against an estimate P̂, with
  the floor P_f added to both (`log_residual`);
- the **misfit** [dB], the weighted RMS of log residuals over bins and channels (`misfit_db`; `rms_db` its
  unweighted form on one array), and the misfit a right model reaches on a record, Welch noise alone,
  (10/ln 10) · √ψ₁(K) (`expected_misfit_db`);
- the **Whittle terms** ln S + P̂/S of the exact χ² likelihood (`whittle_terms`);
- the **Diebold–Mariano test** of equal held-out loss between two models with a Newey–West (Bartlett) long-run
  variance (`dm_statistic`, `newey_west_lrv`), and the Bartlett-weighted autocorrelation factor of a residual
  sequence (`autocorrelation`, `bartlett_factor`) by which the diagnosis deflates its likelihood ratio.

**One misfit, two residuals, on purpose.** Both strategies report `misfit_db`, on different residuals. The fit's
are bias-corrected, d = ln(P̂ + P_f) − ln(S + P_f) − β_K in nepers (`problem.misfit_db`). The diagnosis reports,
and measures the size of a cause (`diagnosis.search.MIN_SIZE_DB2`) in, the residuals 10 log10((P̂ + P_f)/(S +
P_f)) without β_K, in dB (`diagnosis.likelihood.misfit_db`): its gains are differences of two misfits on the same
bins, where β_K cancels to first order, and the threshold was checked in it. Making the two
residuals one would change numbers the users have in their reports.

Each function exists in the form its callers need: floats through SciPy for the statistics computed on NumPy
arrays, and `_jax` forms for traced values inside the compiled likelihoods. Pure functions on arrays; imports no
module of the package.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax.numpy as jnp
import jax.scipy.special as _jsps
import numpy as np
import scipy.special as _sps

DB_PER_NEPER = 10.0 / math.log(10.0)  # 10 log10(x) = DB_PER_NEPER · ln(x)


def log_bias(k_eff: float) -> float:
    """β_K = ψ(K) − ln K: the mean of ln P̂ − ln S for a Welch estimate of K effective averages (negative)."""
    return float(_sps.digamma(k_eff)) - math.log(k_eff)


def log_variance(k_eff: float) -> float:
    """ψ₁(K): the variance of ln P̂ for a Welch estimate of K effective averages."""
    return float(_sps.polygamma(1, float(k_eff)))


def log_bias_jax(k_eff):
    """`log_bias` of a traced K (any shape)."""
    return _jsps.digamma(k_eff) - jnp.log(k_eff)


def log_variance_jax(k_eff):
    """`log_variance` of a traced K (any shape)."""
    return _jsps.polygamma(1, k_eff)


def log_residual(P, S, floor, beta, xp=np):
    """d = ln(P̂ + P_f) − ln(S + P_f) − β_K for P̂, S of shape (…, n, c) and floors P_f (…, c) (one per channel;
    leading axes: runs stacked); `xp` = `np` or `jnp` (inside a traced function). The one residual of the spectral
    problem: the fit's least squares and the diagnosis's log-likelihood are functions of it."""
    fl = xp.asarray(floor)[..., None, :]
    return xp.log(xp.asarray(P) + fl) - xp.log(S + fl) - beta


def whittle_terms(P, S):
    """ln S + P̂/S per bin (jnp): the Whittle negative log-likelihood of an estimate P̂ under the model S, up to the
    constant ln P̂ + 1 and the factor K."""
    return jnp.log(S) + P / S


def misfit_db(d, weights=None, *, db_per_unit: float = DB_PER_NEPER) -> float:
    """The misfit [dB] of log residuals: the RMS over the (weighted) bins and all channels,

        misfit = db_per_unit · √(Σ_runs Σ_k w_k Σ_c d_kc² / Σ_runs n_ch Σ_k w_k),

    the one misfit of the package (the fit's and the diagnosis's).

    **Arguments:**
    - `d`: log residuals — one array (n,) or (n, n_ch), or a sequence of (n_f, n_ch) arrays (one per run).
    - `weights`: None (every bin 1) or, per array of `d`, bin weights (n_f,) (the diagnosis's folds).
    - `db_per_unit`: dB per unit of `d`: `DB_PER_NEPER` for residuals in nepers (`log_residual`, the fit), 1 for
      residuals already in dB (the diagnosis's 10 log10 of the ratio).
    """
    arrays = list(d) if isinstance(d, (list, tuple)) else [d]
    num, den = 0.0, 0.0
    for i, x in enumerate(arrays):
        x = np.asarray(x)
        if x.ndim == 1:
            x = x[:, None]
        if weights is None:
            num += float(np.sum(x**2))
            den += float(x.shape[0] * x.shape[1])
        else:
            w = np.asarray(weights[i])
            num += float(np.sum(w[:, None] * x**2))
            den += float(np.sum(w) * x.shape[1])
    return db_per_unit * math.sqrt(num / max(den, 1.0))


def rms_db(d) -> float:
    """The misfit [dB] of log residuals d in nepers (any shape): (10/ln 10) · √mean(d²) (`misfit_db`)."""
    return misfit_db(np.reshape(np.asarray(d), (-1,)))


def expected_misfit_db(k_eff: float) -> float:
    """RMS of the bias-corrected log residual of a K_eff-average Welch estimate against its expectation [dB]:
    (10/ln 10)·√ψ₁(K_eff) — the misfit a model that is right reaches on that record (Welch noise alone)."""
    return DB_PER_NEPER * math.sqrt(float(_sps.polygamma(1, max(float(k_eff), 1.0))))


def welch_median_bias(k_eff: float) -> float:
    """Median of a Welch estimate over its mean, for K_eff effective averages (χ²_{2K}/2K): ~1 − 2/(9·2K)·…"""
    k = max(float(k_eff), 1.0)
    return float(_sps.gammaincinv(k, 0.5) / k)


def autocorrelation(x: np.ndarray, max_lag: int) -> list[float]:
    """ρ_m = Σ x_{k+m} x_k / Σ x_k², m = 1 … `max_lag`, of a demeaned sequence x."""
    g0 = float(np.dot(x, x))
    return [float(np.dot(x[m:], x[:-m])) / g0 for m in range(1, max_lag + 1)]


def bartlett_factor(rho: Sequence[float], max_lag: int) -> float:
    """1 + 2 Σ_m (1 − m/(M+1)) ρ_m over the given ρ_1, ρ_2, … with M = `max_lag` (Bartlett weights): how many bins
    one independent observation is spread over."""
    return 1.0 + 2.0 * sum((1 - m / (max_lag + 1)) * rh for m, rh in zip(range(1, max_lag + 1), rho))


def newey_west_lrv(x: np.ndarray, max_lag: int) -> float:
    """Newey–West long-run variance of x (n,): γ₀ + 2 Σ_{m≤M} (1 − m/(M+1)) γ_m, γ_m = Σ x_{k+m} x_k / n."""
    n = len(x)
    g0 = float(np.dot(x, x) / n)
    return g0 + 2.0 * sum((1.0 - m / (max_lag + 1)) * float(np.dot(x[m:], x[:-m]) / n)
                          for m in range(1, max_lag + 1))


def dm_statistic(e_cur, e_c, psi1, n_params: int, form: str = "wald") -> tuple[float, float]:
    """Diebold–Mariano statistic of equal held-out loss of two models from their residuals: `e_cur`, `e_c` sequences
    of (n_f, n_ch) (or (n_f,)) arrays of log residuals d (current model, candidate) in frequency order, `psi1` the
    ψ₁(K) of each; `n_params` the candidate's added parameters (an AIC penalty).

    Per bin the loss differential is r = (e_cur² − e_c²)/(2ψ₁) = Δ²/(2ψ₁) + a with Δ = e_cur − e_c and the
    fluctuating part a = e_c Δ/ψ₁. The statistic is (Σ r − p)/√(Σ_{sequences} n · σ²_HAC) with σ²_HAC the
    Newey–West variance (M = ⌊√n⌋ bins) of
    - `form="wald"`: a — the candidate's residuals carry the noise;
    - `form="demeaned"`: r demeaned over all bins (classical Diebold–Mariano; its variance contains the gain itself
      when the gain is concentrated at a few resonances, which caps z near √(sequences)).

    Under equal loss it is ≈ N(0, 1) (tested in `tests/test_stats.py` and `tests/test_diagnose.py`).

    **Returns:** (z statistic, held-out gain Σ r [nats]).
    """
    total, var = 0.0, 0.0
    for ecur, ec, p1 in zip(e_cur, e_c, psi1):
        ecur, ec = np.asarray(ecur, dtype=np.float64), np.asarray(ec, dtype=np.float64)
        if ecur.ndim == 1:
            ecur, ec = ecur[:, None], ec[:, None]
        r = (ecur**2 - ec**2) / (2.0 * p1)
        a = ec * (ecur - ec) / p1
        for c in range(r.shape[1]):
            x = a[:, c] if form == "wald" else r[:, c] - r[:, c].mean()
            n = len(x)
            total += float(np.sum(r[:, c]))
            lrv = newey_west_lrv(x, int(math.sqrt(n)))
            var += n * max(lrv, float(np.dot(x, x) / n) / n)
    return (total - n_params) / math.sqrt(max(var, 1e-300)), total


__all__ = [
    "DB_PER_NEPER",
    "autocorrelation",
    "bartlett_factor",
    "dm_statistic",
    "expected_misfit_db",
    "log_bias",
    "log_bias_jax",
    "log_residual",
    "log_variance",
    "log_variance_jax",
    "misfit_db",
    "newey_west_lrv",
    "rms_db",
    "welch_median_bias",
    "whittle_terms",
]
