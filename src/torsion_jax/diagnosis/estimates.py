"""Estimates with standard errors of the accepted causes: each cause's size in physical units, its standard error
and a 95 % interval (`estimates` of a finding in docs/formats.md).

**The covariance** of the fitted entries of `Theta` at the final model is the quasi-likelihood Laplace covariance of
the log-periodogram likelihood (`likelihood.nll`):

    Σ = c_bins · φ · (Jᵀ W J)⁻¹,   J = ∂d/∂z / √ψ₁(K)   (d the bias-corrected log residual of every bin and channel),

the Gauss–Newton form of the Hessian of Σ w d²/(2ψ₁), over every entry the final model frees — the accepted causes'
own parameters and the measurement chain's nuisances together, so that a cause's standard error carries what the
sensor floors and the motor-noise shape could trade with it. Two factors make it honest where the bins are not
independent χ² draws: c_bins, the correlation of neighbouring Welch bins (the Hann window at 50 % overlap, the same
factor the likelihood-ratio test uses), and φ ≥ 1, the dispersion of the final model's residuals (`search.
dispersion`: mean d²/ψ₁ with the residuals' own correlation across bins), which widens every interval by what the
model still gets wrong. J is taken by central differences of the one compiled model PSD (`likelihood.psd_all`) with
step `FD_STEP` (`likelihood.jacobian`, the fits' Gauss–Newton polish uses the same): no further program is compiled.

**A cause's size** is a function of those entries (the delta method gives its standard error): a parameter's
ratio exp(θ); a ripple order's amplitude |(re, im)| (listed only where it is resolved from zero: |a|²/σ_a² above the
χ²₂ quantile at `RESOLVED_ALPHA`); the stiffness variation's ± relative variation about the mean (half the
single/double-contact step, the rectangle's `depth`, with the shape's uncertainty `MSV_SHAPE_SD` added); the bearing
stiffness (with the lumped law's uncertainty `BEARING_MODEL_SD` added) and the freewheel law's k0 and T_ref
(exp of their log entries). The 95 % interval is taken where the entry is fitted — in log space for positive sizes
(so it stays positive), directly for ripple amplitudes.

**Gear backlash** is simulated, not an entry of `Theta`: once accepted, its clearance is refined on the likelihood
profile (`refine_clearance`): bounded Brent in ln b between the best grid point's neighbours, each evaluation a
transient simulation of the runs where the teeth separate, and Var(ln b) = c_bins · φ / (the profile's curvature
there) + `CLEARANCE_MODEL_SD`² (what the impact model leaves open). At a grid edge, or where the profile is not
convex there, the clearance is bounded by the grid only: the estimate is the best point and its standard error is
None (not resolved).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.optimize
import scipy.stats

from ..model.drive_unit import ELEMENTS, get_param
from . import likelihood as lk
from . import parameters as dp

FD_STEP = lk.FD_STEP  # central-difference step of the Jacobian (`likelihood.jacobian`)
RESOLVED_ALPHA = 1e-3  # a ripple order is resolved from zero when |a|²/σ_a² exceeds the χ²₂ quantile at 1 − α
Z95 = float(scipy.stats.norm.ppf(0.975))
# the clearance's refinement on its likelihood profile: Brent's tolerance in ln b (3 %: a tenth of the narrowest
# interval the calibration unit gave, and each evaluation is a transient simulation of the separating runs), and the
# half-width in ln b of the points whose parabola gives the profile's curvature (±0.5: a factor 1.65 either side,
# inside the grid's spacing of a factor √10)
CLEARANCE_XATOL = 0.03
CURVATURE_WINDOW = 0.5
# the lattice in ln b on which the refinement evaluates (1 %, a third of Brent's tolerance and a fortieth of the
# clearance's standard error): the rattle of a clearance is a chaotic transient, so a clearance 1e-12 away simulates
# other impacts and another excess spectrum (RDU-1: 70 nats apart at step 2, and the freewheel law fitted after it
# moved 27 %); evaluated on the lattice, a start perturbed by 1e-9 reaches the same clearances and the same spectra
CLEARANCE_LATTICE = 0.01
# the simulator's own uncertainty in ln b, added in quadrature to the profile's statistical one: the rattle power a
# clearance makes depends on the impact model (contact stiffness and damping, the dead zone's smoothing), which the
# record does not determine, so the profile's curvature (a few per cent) says how well the data fix b *under this
# simulator* only. Set on the one labelled clearance, calibration unit C3 (half clearance about 30 µm): its profile's
# minimum is at 20 µm with a statistical standard error of 0.3 µm, ln(30/20) = 0.41. Not fitted to any other unit.
CLEARANCE_MODEL_SD = 0.4
# the stiffness variation's shape uncertainty in ln(depth), added in quadrature to the statistical one: the mesh
# lines fix the variation's harmonics, and the step of a tanh-edged rectangle that reproduces them depends on the true
# shape (contact ratio, the transitions' form). Set on the synthetic campaigns whose generator law differs from the
# candidate's (a trapezoid with linear ramps, studies/bench_diagnose_accuracy.py, seeds 1–3, six campaigns, three
# independent shapes): the RMS of ln(estimate / truth) was 0.33 (0.65–1.43 × the truth) where the statistical
# standard errors were 2–7 %. Checked, not set, on the calibration unit C4 (11.3 % for "about ±10 %", ln 0.12).
MSV_SHAPE_SD = 0.33
# the bearing law's own uncertainty in ln k_b, added in quadrature to the statistical one: the candidate condenses the
# stage's bearings into one lumped direction along the line of action (gear mass 2J/r², no housing compliance in
# series, no second radial direction), so the mesh lines fix k_b *under that law*; a bench's seats share the load
# otherwise. Set on the one labelled bearing unit, calibration unit C6 ("about 5e7 N/m"): its estimate is 9 % off
# (ln 1.094 = 0.090) with a statistical standard error of 0.3 %; its label states the size to ±15 % only, so the unit
# bounds this uncertainty no tighter than ln 1.15 = 0.14, and 0.15 is taken (the unit's 95 % interval covers the
# label from 0.046 up: not at its threshold). Its coverage is by construction; another labelled bearing would test it.
BEARING_MODEL_SD = 0.15


def covariance(z: dp.Theta, mask: dp.Theta, prob: lk.Problem, weights: tuple, *, c_bins: float, phi: float):
    """The quasi-likelihood Laplace covariance of the entries of `z` where `mask` is 1 (module docstring).

    **Returns:** `(index, cov)`: the positions of those entries in the raveled `Theta` and their covariance (n, n),
    a pseudo-inverse where the information is singular (directions the data do not determine get no information,
    so their variance is left as the pseudo-inverse's zero: see `std_errors`, which marks them)."""
    like = dp.host(z)
    z0 = np.asarray(dp.ravel(like), dtype=np.float64)
    index = np.flatnonzero(np.asarray(dp.ravel(dp.host(mask))) > 0)
    J = lk.jacobian(z0, index, prob, like, weights)
    info = J.T @ J
    cov = c_bins * phi * np.linalg.pinv(info, rcond=1e-10, hermitian=True)
    return index, cov


def _entry_position(like: dp.Theta, entry) -> int:
    """The position of `entry` (field, index) in the raveled `Theta`."""
    probe = dp.mask(dp.host(like), [entry])
    return int(np.flatnonzero(np.asarray(dp.ravel(probe)) > 0)[0])


def _log_estimate(name, unit, scale, theta_value, var):
    """{name, value, std_error, unit, interval_95} of scale·exp(θ) with Var θ = `var` (delta method; the interval
    in log space)."""
    v = scale * math.exp(theta_value)
    s = math.sqrt(max(var, 0.0))
    return {"name": name, "value": v, "std_error": v * s, "unit": unit,
            "interval_95": [scale * math.exp(theta_value - Z95 * s), scale * math.exp(theta_value + Z95 * s)]}


def _linear_estimate(name, unit, value, se):
    return {"name": name, "value": value, "std_error": se, "unit": unit,
            "interval_95": [value - Z95 * se, value + Z95 * se]}


def cause_estimates(cand, z: dp.Theta, index, cov, design_model, emag_orders) -> list[dict]:
    """The estimates of one accepted Theta candidate `cand` at the final model `z`, from the covariance (`index`,
    `cov`) of `covariance`."""
    pos = {int(j): k for k, j in enumerate(index)}

    def var(entry):
        k = pos.get(_entry_position(z, entry))
        return float("nan") if k is None else float(cov[k, k])

    def cov_of(entries):
        ks = [pos[_entry_position(z, e)] for e in entries]
        return cov[np.ix_(ks, ks)]

    if cand.cause == "parameter_error":
        e = cand.free[0]
        return [_log_estimate("ratio", "1", 1.0, dp.get(z, e), var(e))]
    if cand.cause == "motor_torque_ripple":
        rip = np.asarray(z.ripple, dtype=np.float64)
        law = float(z.ripple_law) > 0.5
        unit_scale = dp.RIPPLE_REL_UNIT if law else float(design_model.excitation.motor_torque_noise_Nm)
        out = []
        q = float(scipy.stats.chi2.ppf(1.0 - RESOLVED_ALPHA, 2))
        for k, o in enumerate(emag_orders):
            re, im = float(rip[k, 0]), float(rip[k, 1])
            a = math.hypot(re, im)
            C = cov_of([("ripple", (k, 0)), ("ripple", (k, 1))])
            # resolved from zero: the Wald statistic of (re, im) = 0, two degrees of freedom
            wald = float(np.array([re, im]) @ np.linalg.pinv(C, hermitian=True) @ np.array([re, im]))
            if not wald > q or a == 0.0:
                continue
            g = np.array([re, im]) / a
            se = math.sqrt(max(float(g @ C @ g), 0.0))
            name = f"order_{o:g}_rel" if law else f"order_{o:g}_Nm"
            out.append(_linear_estimate(name, "1" if law else "N m", unit_scale * a, unit_scale * se))
        return out
    if cand.cause == "mesh_stiffness_variation":
        s = 0 if cand.location == "mesh1" else 1
        e = ("msv", (s, 0))
        # ± relative variation about the mean: half the single/double-contact step `depth` of the rectangle, in log
        # space with the shape's uncertainty added (`MSV_SHAPE_SD`)
        p0 = abs(dp.get(z, e))
        var_log = max(var(e), 0.0) / p0**2 + MSV_SHAPE_SD**2
        return [_log_estimate("depth", "1", 0.5, math.log(p0), var_log)]
    if cand.cause == "bearing_compliance":
        s = 0 if cand.location == "mesh1" else 1
        e = ("log_bearing", (s,))
        return [_log_estimate("bearing_stiffness_N_per_m", "N/m", 1.0, dp.get(z, e), var(e) + BEARING_MODEL_SD**2)]
    if cand.cause == "freewheel_nonlinear_stiffness":
        ek = ("log_stiffness", (ELEMENTS.index("freewheel"),))
        et = ("log_fw_ts", ())
        k0_design = float(get_param(design_model, "stiffness.freewheel"))
        return [_log_estimate("k0_Nm_per_rad", "N m/rad", k0_design, dp.get(z, ek), var(ek)),
                _log_estimate("torque_ref_Nm", "N m", 1.0, dp.get(z, et), var(et))]
    return []


def _grid_only(b, k) -> dict:
    return {"name": "half_clearance_m", "value": float(b[k]), "std_error": None, "unit": "m",
            "interval_95": [float(b[max(k - 1, 0)]), float(b[min(k + 1, len(b) - 1)])]}


def refine_clearance(nll_at, grid, *, c_bins: float, phi: float) -> tuple[dict, float]:
    """The half clearance from its likelihood profile (module docstring): `nll_at(b)` is the whole-campaign negative
    log-likelihood with the clearance b simulated (inf where a simulation failed), `grid` the clearances of the
    start grid [m] (ascending).

    The profile is minimised in x = ln b by bounded Brent (`scipy.optimize.minimize_scalar`, tolerance
    `CLEARANCE_XATOL`) between the best grid point's neighbours, each trial point rounded to the lattice
    `CLEARANCE_LATTICE` in x (the simulated rattle is chaotic in b); its curvature is that of the parabola fitted by
    least squares to the evaluated points within `CURVATURE_WINDOW` of the minimum (the grid neighbours included
    where fewer than three lie there), and Var(ln b) = c_bins · φ / (2a) + `CLEARANCE_MODEL_SD`². At the grid's
    edge, or where the fitted parabola is not convex, the clearance is bounded by the grid only (`std_error` None).

    **Returns:** (the estimate, the clearance [m] of the lowest evaluated point)."""
    b_grid = [float(b) for b in grid]
    x = np.log(np.asarray(b_grid))
    evals: dict[float, float] = {}
    clearance: dict[float, float] = {}  # x ↦ the clearance evaluated there (the grid's own values at its points)

    def f(xx, b=None):
        xx = float(xx) if b is not None else round(float(xx) / CLEARANCE_LATTICE) * CLEARANCE_LATTICE
        if xx not in evals:
            clearance[xx] = math.exp(xx) if b is None else b
            evals[xx] = float(nll_at(clearance[xx]))
        return evals[xx]

    vals = [f(xx, b) for xx, b in zip(x, b_grid, strict=True)]
    k = int(np.argmin(vals))
    if k == 0 or k == len(x) - 1 or not np.isfinite(vals[k]):
        return _grid_only(np.asarray(b_grid), k), b_grid[k]
    scipy.optimize.minimize_scalar(f, bounds=(x[k - 1], x[k + 1]), method="bounded",
                                   options={"xatol": CLEARANCE_XATOL})
    pts = sorted((xx, v) for xx, v in evals.items() if np.isfinite(v))
    x_best = min(pts, key=lambda t: t[1])[0]
    val = clearance[x_best]
    near = [(xx, v) for xx, v in pts if abs(xx - x_best) <= CURVATURE_WINDOW]
    if len(near) < 3:
        near = [(xx, v) for xx, v in pts if x[k - 1] <= xx <= x[k + 1]]
    xs, vs = np.array([t[0] for t in near]), np.array([t[1] for t in near])
    a2 = float(np.polyfit(xs - x_best, vs, 2)[0]) if len(near) >= 3 else float("nan")
    if not a2 > 0:
        return _grid_only(np.asarray(b_grid), k) | {"value": val}, val
    s = math.sqrt(c_bins * phi / (2.0 * a2) + CLEARANCE_MODEL_SD**2)
    return ({"name": "half_clearance_m", "value": val, "std_error": val * s, "unit": "m",
             "interval_95": [math.exp(x_best - Z95 * s), math.exp(x_best + Z95 * s)]}, val)


def other_optimum_threshold(n_params: int) -> float:
    """The χ²_p quantile at 0.95: another optimum of an accepted cause's likelihood whose quasi-likelihood ratio
    against the best, 2 Δnll / (c_bins φ), lies below it is not rejected by the data at 95 % (first principles: the
    region a 95 % profile-likelihood interval covers)."""
    return float(scipy.stats.chi2.ppf(0.95, max(int(n_params), 1)))


# another optimum's value within this many of the estimate's (curvature) standard errors is the same optimum reached
# again: the polish converges to 10⁻³ nats, so two runs into one optimum differ by a few per cent of an SE in a stiff
# direction and more along a flat one (RDU-1's freewheel law: k0 1005.1 and 1002.3 N m/rad, SE 39, the same nll)
SAME_OPTIMUM_SE = 0.5


def cover_other_optima(estimates: list[dict], others: list[list[dict]], rel_tol: float = 1e-3) -> None:
    """Widen `estimates` (in place) to cover the values at other optima the data do not reject (`others`: the
    estimates at each such optimum): the curvature at the best optimum says nothing about a second one, so the
    95 % interval is extended to hold every such value, the standard error raised to (largest distance)/1.96 where
    that is larger, and the values listed as `other_optima`. An optimum whose every value lies within
    `SAME_OPTIMUM_SE` standard errors of the estimate (within `rel_tol` where there is none) is the same optimum
    reached twice."""

    def same(a: dict) -> bool:
        e = next((x for x in estimates if x["name"] == a["name"]), None)
        if e is None:
            return True
        tol = SAME_OPTIMUM_SE * e["std_error"] if e.get("std_error") else rel_tol * max(abs(e["value"]), 1e-300)
        return abs(a["value"] - e["value"]) <= tol

    others = [o for o in others if not all(same(a) for a in o)]
    for e in estimates:
        alts = [a["value"] for o in others for a in o if a["name"] == e["name"]]
        if not alts:
            continue
        e["other_optima"] = alts
        far = max(abs(a - e["value"]) for a in alts)
        if e.get("std_error") is not None:
            e["std_error"] = max(float(e["std_error"]), far / Z95)
        if e.get("interval_95"):
            lo, hi = e["interval_95"]
            e["interval_95"] = [min([lo, *alts]), max([hi, *alts])]


# --- in words -------------------------------------------------------------------------------------------------

ESTIMATE_LABELS = {"ratio": "ratio", "half_clearance_m": "half clearance", "depth": "± variation",
                   "bearing_stiffness_N_per_m": "bearing stiffness", "k0_Nm_per_rad": "k0", "torque_ref_Nm": "T_ref"}


def estimate_text(e: dict) -> str:
    """One estimate in words: `name value ± standard error unit (95 % interval lo – hi)`."""
    name = e["name"]
    label = ESTIMATE_LABELS.get(name, name.replace("_rel", "").replace("_Nm", "").replace("_", " "))
    scale, unit = 1.0, e["unit"]
    if name == "half_clearance_m":
        scale, unit = 1e6, "µm"
    elif name.endswith("_rel") or name == "depth":
        scale, unit = 100.0, "%"
    elif unit == "1":
        unit = ""
    fmt = ".3g"
    v = f"{e['value'] * scale:{fmt}}"
    lo, hi = (x * scale for x in e["interval_95"])
    if e["std_error"] is None:
        return f"{label} {v}{(' ' + unit) if unit else ''} (not resolved: between {lo:{fmt}} and {hi:{fmt}})"
    return (f"{label} {v} ± {e['std_error'] * scale:{fmt}}{(' ' + unit) if unit else ''} "
            f"(95 % interval {lo:{fmt}} – {hi:{fmt}})")


def estimates_text(estimates: list) -> str:
    """The estimates of one cause, in words (`estimate_text` each)."""
    return "; ".join(estimate_text(e) for e in estimates)
