"""Fit model parameters to measured spectra (issue 4): the fit's strategy on the spectral problem (`problem`).

**Forward model.** For every steady run and channel the model PSD is the frequency-domain response of the
linear(ised) model at the run's operating point (`problem.expected_psd`, `freqresp.psd_from_plan`): motor-noise
response plus the known order lines, shaped as a Hann-window Welch estimate sees them (Hann leakage of the lines,
kernel smoothing of resonances narrower than a few bins). The measured PSD is the Welch estimate of the record
(`spectra.welch`, Hann, 50 % overlap, an explicit segment length), prepared once per campaign
(`problem.prepare_runs`).

**Loss.** With a per-channel noise floor P_f (default 40 dB below the channel's median over the band) the log
residual of bin k is

    r_k = ln(P̂_k + P_f) − ln(S_k + P_f) − β_K,       β_K = ψ(K_eff) − ln K_eff,

where β_K is the known bias of the log of a K_eff-average Welch estimate (χ²_{2K}/2K statistics). The default loss is
mean r_k² over all bands, channels and runs (a campaign shares one parameter set); `loss="whittle"` uses the Whittle
(Gamma) likelihood mean[ln S + P̂/S] instead. The misfit is reported in dB: RMS of 10·log10 of the ratio over the band
(`stats.misfit_db`).

**The package.** `objective` (the parameters, θ = ln p, with the measurement chain a `FitParameters` pytree, and
the `Objective` over it and its raveled form x = [θ, measurement chain], its compiled programs), `optimise` (the robust start, adam, L-BFGS, the Gauss–Newton finish), `uncertainty` (Laplace
covariance, identifiability), `result` (`FitResult`); the prepared runs, the expected spectrum, the residuals, the
misfit, the nuisance-only fit of the measurement chain and `FitOptions` are the problem's (`torsion_jax.problem`),
re-exported here.

**Compiled programs.** A fit compiles three programs of its objective: the loss with its gradient, (x, w) ↦ (L, ∇L)
with the robust-start terms at weight w (the adam phase, w annealed to 0), the L-BFGS loop, and the residuals with
their Jacobian (the misfits before and after, and the uncertainty). They take the fit's numbers as arguments — the
model's arrays, each run's measured PSD, floors, Welch bias, operating point and evaluation plan
(`problem.RunArrays`), the prior's mean — and are kept by the structure of the model and runs (`problem.structure`:
the design's form, the channels, the band's bins, the array shapes; `problem.program`, `eqx.filter_jit`). A second fit of the same
structure — another unit on the same bench, another start model, or the same campaign again — compiles nothing in
the process, and across processes JAX's persistent compilation cache (on for the command line) serves the same
programs. All three call one traced residual function per structure (`objective.shared_residuals`), so the
frequency-domain model is traced once. A Levenberg–Marquardt solver on the same Jacobian was measured on the RDU-1
campaign and not adopted: it stops at a higher optimum than the adam multi-start and L-BFGS; the campaign's loss has
several basins and the robust start is what finds the lower one (the figures: docs/performance.md, "Measurements
behind design choices").
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..model.drive_unit import dof_names, get_param, param_names, set_params
from ..problem import (
    FitOptions,
    RunSpectra,
    default_nperseg,
    expected_psd,
    choose_measurement_chain,
    fit_measurement_chain,
    log_residuals,
    misfit_db,
    misfit_from_residuals,
    model_psd,
    prepare_runs,
    release_programs,
)
from .objective import (
    DEFAULT_PARAMS,
    FitParameters,
    Objective,
    chain_names,
    expand_params,
    jacobian_program,
    log_parameters,
    model_with,
    parameter_sections,
)
from .optimise import (
    adam_multistart,
    gauss_newton_finish,
    lbfgs_phase,
    match_modes_to_peaks,
    peak_levenberg,
    pick_peaks,
    start_points,
    value_and_grad_program,
)
from .result import FitResult, expected_misfit_of
from .uncertainty import identifiability, laplace_covariance

# the names of the module before it was a package, which tests and studies use
_theta0 = log_parameters
_jacobian_program = jacobian_program
_misfit_from_residuals = misfit_from_residuals


def fit(
    model,
    measurements,
    params: Sequence[str] | None = None,
    options: FitOptions | None = None,
    *,
    forward: Callable | None = None,
    runs: Sequence[RunSpectra] | None = None,
) -> FitResult:
    """Fit the parameters `params` of `model` to the spectra of `measurements` (one shared parameter set).

    **Arguments:**
    - `model`: initial model (an `AbstractDriveModel`: `DriveUnit`, `ExtendedDriveUnit`); its values are the start and the prior mean.
    - `measurements`: `Measurement`s (steady runs are used, ramps are skipped with a reason).
    - `params`: names or shell patterns (`stiffness.*`, `damping.mesh1`, `freewheel_law.*`); default
      `stiffness.*`, `damping.*`.
    - `options`: `FitOptions`.
    - `forward`: optional model PSD `forward(model, run: RunSpectra) -> (n_b, n_ch)` replacing the frequency-domain
      model (e.g. per-run linearisations of an extended model); must be a pure JAX function of the model.
    - `runs`: already prepared `RunSpectra` (then `measurements` is not read).

    **Returns:** `FitResult`.

    **Raises:** `InputError` for unknown parameter names or patterns, no steady run, unusable channels.

    Long by nature: the stages (0)–(5) in order, one call each, and the `FitResult`'s thirty fields; splitting it
    further would thread its intermediate values through parameters.
    """
    options = options or FitOptions()
    if options.loss not in ("log", "whittle"):
        raise InputError(f"fit option 'loss' is {options.loss!r}; expected 'log' or 'whittle'.")
    t_start = time.perf_counter()
    phases: dict[str, float] = {}

    def mark(name):
        phases[name] = time.perf_counter() - t_start - sum(phases.values())

    names = expand_params(model, params, source="params")
    skipped: list[str] = []
    if runs is None:
        runs, skipped = prepare_runs(model, measurements, options)
    runs = list(runs)
    if options.measurement_chain:  # the declared floor forms (white, encoder, both; a low-pass); undeclared: white
        runs = choose_measurement_chain(model, runs, options, forward, undeclared="white")
    theta0 = log_parameters(model, names)
    obj = Objective(model, names, runs, theta0, options, forward)
    n_evals = 0

    # (0) the measurement chain at the design (nuisance-only fit): the "before" misfit is the design model's with
    # its best measurement chain, so the gain of the fit is the unit's, not the sensor floor's
    chain0 = fit_measurement_chain(model, runs, options, forward) if options.measurement_chain else None
    x0 = obj.join(theta0, chain0)
    P_unit = len(names)
    # the residuals come from the Jacobian's program (needed for the uncertainty anyway): a separate residual
    # program would cost more to compile (~6 s) than its two calls save (~0.4 s each)
    rj = jacobian_program(obj)
    before_total, before_runs = misfit_from_residuals(runs, rj(jnp.asarray(x0))[0])

    # (1)–(2) peak matching and Levenberg–Marquardt on the eigenfrequencies
    T0 = runs[0].motor_torque_Nm
    targets, visibility = match_modes_to_peaks(model, runs, options)
    mark("prepare")
    theta_pk, n_pk = peak_levenberg(model, names, theta0, targets, T0)
    mark("peaks")

    # (3) adam from each start (the unit parameters perturbed; the measurement chain starts at its design fit)
    starts = start_points(obj, theta_pk, theta0, chain0, options)
    value_and_grad = value_and_grad_program(obj, targets, T0)
    theta, history, n_adam_evals, adam_best = adam_multistart(obj, starts, value_and_grad, options)
    n_evals += n_adam_evals
    mark("adam")
    loss_trace = [(time.perf_counter() - t_start, adam_best)]

    # (4) L-BFGS on the spectral loss (+ prior)
    theta, lbfgs_history, n_lbfgs_evals, converged = lbfgs_phase(obj, theta, options, loss_trace, t_start)
    history += lbfgs_history
    n_evals += n_lbfgs_evals
    mark("lbfgs")

    # (5) Gauss–Newton steps in the subspace the data determine, to the optimum L-BFGS creeps towards
    fin = gauss_newton_finish(obj, rj, value_and_grad, np.asarray(theta), options)
    x, r_after, J_after = fin.x, fin.r, fin.J
    if fin.steps:
        history.append(fin.loss)
        loss_trace.append((time.perf_counter() - t_start, fin.loss))
    n_evals += fin.n_evals
    converged = fin.converged if options.loss == "log" else converged
    mark("gauss_newton")
    theta = x[:P_unit]
    fitted_model = model_with(model, names, theta)
    after_total, after_runs = misfit_from_residuals(runs, r_after)
    se_all, corr_all, sigma2 = laplace_covariance(r_after, J_after)
    mark("uncertainty")
    P = len(names)
    ident, partner = identifiability(se_all, corr_all, _all_names(names, runs, options), P, options)
    se, corr = se_all[:P], corr_all[:P, :P]
    fitted = np.exp(theta)
    params_fit = obj.parameters(jnp.asarray(x))
    chain_fit = params_fit.chain()
    return FitResult(
        model=fitted_model,
        initial_model=model,
        names=names,
        initial=np.exp(theta0),
        fitted=fitted,
        std_error=fitted * se,
        rel_std_error=se,
        identifiable=ident,
        correlated_with=partner,
        correlation=corr,
        misfit_before_db=before_total,
        misfit_after_db=after_total,
        misfit_before_runs=before_runs,
        misfit_after_runs=after_runs,
        n_loss_evals=int(n_evals),
        wall_s=time.perf_counter() - t_start,
        converged=converged,
        history=history,
        skipped=skipped,
        peak_targets=targets,
        visibility=visibility,
        runs=runs,
        sigma2=sigma2,
        phases=phases,
        chain=None if chain_fit is None else (np.asarray(chain_fit[0]), [np.asarray(v) for v in chain_fit[1]]),
        chain_before=None if chain0 is None else (np.asarray(chain0[0]), [np.asarray(v) for v in chain0[1]]),
        chain_rel_std_error=se_all[P:] if options.measurement_chain else None,
        expected_misfit_db=expected_misfit_of(runs),
        noise_bandwidth_hz=float(model.excitation.noise_bandwidth_hz),
        loss_trace=loss_trace,
        parameters=params_fit,
    )


def _all_names(names, runs, options: FitOptions) -> list[str]:
    """The names of the fit vector: the unit's parameters, then the measurement chain's (when fitted)."""
    return list(names) + chain_names(runs) if options.measurement_chain else list(names)


__all__ = [
    "DEFAULT_PARAMS",
    "FitOptions",
    "FitParameters",
    "FitResult",
    "Objective",
    "RunSpectra",
    "chain_names",
    "default_nperseg",
    "dof_names",
    "expand_params",
    "expected_misfit_of",
    "expected_psd",
    "fit",
    "fit_measurement_chain",
    "get_param",
    "log_parameters",
    "log_residuals",
    "match_modes_to_peaks",
    "misfit_db",
    "misfit_from_residuals",
    "model_psd",
    "model_with",
    "param_names",
    "parameter_sections",
    "pick_peaks",
    "prepare_runs",
    "release_programs",
    "set_params",
]
