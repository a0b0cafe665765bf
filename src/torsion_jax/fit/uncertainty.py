"""The fit's uncertainty: Gauss–Newton (Laplace) covariance at the optimum and the identifiability of each parameter.

Cov(θ) = σ² c (JᵀJ)⁻¹ with J the Jacobian of the residual vector, σ² estimated from the residuals and c = 1 + 2Σρ_k
the Hann correlation of neighbouring bins. A parameter is `identifiable: false` when its relative standard error
exceeds `rel_se_max` (default 0.2) or its correlation with another exceeds `corr_max` (0.95; the partner is named).
The prior is left out of this judgement: identifiability is a statement about the data.
"""

from __future__ import annotations

import numpy as np

from .. import freqresp as fr
from ..problem import FitOptions


def laplace_covariance(r, J):
    """Gauss–Newton (Laplace) uncertainty of θ = ln p from the residuals `r` (n,) and their Jacobian `J` (n, P) at the
    optimum (data only, no prior).

    **Returns:** `(se_log (P,), corr (P, P), sigma2)`: standard errors of ln p (≈ relative errors), the correlation
    matrix and the residual variance σ² = Σr²/(n − P). Directions without information get a standard error of
    ~1e6 (log units) through an eigenvalue floor, rather than an inverse of a singular matrix.
    """
    r, J = np.asarray(r), np.asarray(J)
    n, P = J.shape
    sigma2 = float(np.sum(r**2) / max(n - P, 1))
    F = (J.T @ J) / (sigma2 * fr.HANN_BIN_CORRELATION)
    lam, U = np.linalg.eigh(0.5 * (F + F.T))
    lam = np.maximum(lam, max(lam.max(), 1.0) * 1e-14 + 1e-12)
    cov = (U / lam) @ U.T
    se = np.sqrt(np.diag(cov))
    corr = cov / np.outer(se, se)
    return se, corr, sigma2


def identifiability(se_all, corr_all, all_names, P: int, options: FitOptions):
    """Per unit parameter: identifiable (relative standard error ≤ `rel_se_max` and no correlation above
    `corr_max`), and the parameter it is most correlated with when that correlation is too high."""
    ident, partner = [], []
    for i in range(P):
        c = np.abs(corr_all[i]).copy()
        c[i] = 0.0
        j = int(np.argmax(c)) if len(all_names) > 1 else i
        corr_bad = len(all_names) > 1 and c[j] > options.corr_max
        ident.append(bool(se_all[i] <= options.rel_se_max and not corr_bad))
        partner.append(all_names[j] if corr_bad else None)
    return ident, partner
