"""Fit model parameters to measured spectra (issue 4): spectral losses, robust start, optax loop, uncertainty.

**Forward model.** For every steady run and channel the model PSD is the frequency-domain response of the
linear(ised) model at the run's operating point (`freqresp.psd_from_plan`): motor-noise response plus the known order
lines, shaped as a Hann-window Welch estimate sees them (Hann leakage of the lines, kernel smoothing of resonances
narrower than a few bins). The measured PSD is the Welch estimate of the record (`spectra.welch`, Hann, 50 % overlap,
an explicit segment length).

**Loss.** With a per-channel noise floor P_f (default 40 dB below the channel's median over the band) the log
residual of bin k is

    r_k = ln(P̂_k + P_f) − ln(S_k + P_f) − β_K,       β_K = ψ(K_eff) − ln K_eff,

where β_K is the known bias of the log of a K_eff-average Welch estimate (χ²_{2K}/2K statistics). The default loss is
mean r_k² over all bands, channels and runs (a campaign shares one parameter set); `loss="whittle"` uses the Whittle
(Gamma) likelihood mean[ln S + P̂/S] instead. The misfit is reported in dB: RMS of 10·log10 of the ratio over the band.

**Parameters.** Any subset of the model by `section.key` name or shell pattern (`stiffness.*`, `damping.mesh1`,
`inertia.rotor`, extension sections such as `freewheel_law.*`), expanded with `fnmatch` over `param_names`. They are
optimised as θ = ln p (positive by construction). Choice: a flat name → value vector applied with `set_params`
(`eqx.tree_at`) rather than an `eqx.partition` filter spec, because (i) a fit selects single scalars inside a section
by name, (ii) the Laplace covariance, the correlation matrix and the scipy baseline need one flat vector, and (iii)
every phase then runs on one (P,) vector. An optional Gaussian prior pulls θ toward the initial (design)
values with a stated relative tolerance τ: + (σ₀²/n_eff) Σ ((θ − θ₀)/ln(1+τ))², scaled so that it is the MAP term of
the same likelihood (σ₀² = trigamma(K_eff), the Welch log-variance).

**Robust start** (a spectral loss has little gradient when peaks do not overlap, docs/physics.md §5): (1) peaks are picked
in the measured spectra and in the initial model's spectra; each model peak is assigned to the tangent mode it belongs
to (nearest eigenfrequency), modes are matched to measured peaks per channel by an order-preserving assignment; (2) a
few Levenberg–Marquardt steps move the model eigenfrequencies onto the matched peaks; (3) an adam phase (with
`clip_by_global_norm`) on the spectral loss plus an annealed peak-frequency term and, optionally, a 1-D Wasserstein
distance between normalised spectra, from several initial guesses in turn (the peak-matched start, the initial
model, and log-normal perturbations); (4) L-BFGS (`optax.lbfgs`, zoom line search) from the best start, on the
spectral loss alone, until the loss change and the gradient are small; (5) Gauss–Newton steps on the residuals in the
directions the data determine, until the Gauss–Newton model predicts less than `ftol` nats left
(`_gauss_newton_finish`: L-BFGS's own end depends on rounding in long valleys of the loss).

**Compiled programs.** A fit compiles three programs of its objective: the loss with its gradient, (x, w) ↦ (L, ∇L)
with the robust-start terms at weight w (the adam phase, w annealed to 0), the L-BFGS loop, and the residuals with
their Jacobian (the misfits before and after, and the uncertainty). They take the fit's numbers as arguments — the
model's arrays, each run's measured PSD, floors, Welch bias, operating point and evaluation plan (`RunArrays`), the
prior's mean — and are kept by the structure of the model and runs (`_structure`: the design's form, the channels,
the band's bins, the array shapes; `_program`). A second fit of the same structure — another unit on the same bench,
another start model, or the same campaign again — compiles nothing in the process, and across processes JAX's
persistent compilation cache (on for the command line) serves the same programs. All three call one traced residual
function per structure (`_shared_residuals`), so the frequency-domain model is traced once. A Levenberg–Marquardt
solver on the same Jacobian was measured on the RDU-1 campaign and not adopted: from the peak-matched start or the
design it stops at 2.60 dB (loss 0.358, 57–149 Jacobians, 28–72 s), where the adam multi-start and L-BFGS reach
2.56 dB (0.346); the campaign's loss has several basins and the robust start is what finds the lower one.

**Uncertainty.** Gauss–Newton (Laplace) covariance at the optimum, Cov(θ) = σ² c (JᵀJ)⁻¹ with J the Jacobian of the
residual vector, σ² estimated from the residuals and c = 1 + 2Σρ_k the Hann correlation of neighbouring bins. A
parameter is `identifiable: false` when its relative standard error exceeds `rel_se_max` (default 0.2) or its
correlation with another exceeds `corr_max` (0.95; the partner is named). The prior is left out of this judgement:
identifiability is a statement about the data.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import functools
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import freqresp as fr
from . import measurement_chain as mc
from . import stats
from .errors import InputError
from .model.drive_unit import dof_names, get_param, param_names, set_params  # noqa: F401
from .problem import (  # noqa: F401 (re-exported: `torsion_jax.fit.prepare_runs`, `fit.RunSpectra`, …)
    AOT, PROGRAMS, PROGRAMS_KEPT, RELEASED_WITH, Campaign, FitOptions, RunArrays, RunSpectra, array_shapes, as_runs,
    bind_run, chain_arrays, default_nperseg, expected_psd, fit_measurement_chain, log_residuals, misfit_db,
    misfit_from_residuals, model_psd, prepare_runs, program, release_programs, runs_program, structure, whittle,
)

_misfit_from_residuals = misfit_from_residuals  # the name studies/bench_fit.py uses
_PROGRAMS = PROGRAMS  # the name tests/test_fit_calibration.py uses

DEFAULT_PARAMS = ("stiffness.*", "damping.*")


# --- parameters ----------------------------------------------------------------------------------------------------


def parameter_sections(model) -> tuple[str, ...]:
    """All sections of `model` that hold scalar parameters (design sections and present extension sections)."""
    secs = []
    for f in dataclasses.fields(model):
        v = getattr(model, f.name)
        if v is not None and dataclasses.is_dataclass(v) and not isinstance(v, type):
            if param_names(model, (f.name,)):
                secs.append(f.name)
    return tuple(secs)


def expand_params(model, patterns: Sequence[str] | None, *, source: str = "--params") -> list[str]:
    """Parameter names selected by names or shell patterns, in model order, without duplicates.

    **Raises:** `InputError` naming an unknown parameter or a pattern that matches nothing.
    """
    patterns = list(DEFAULT_PARAMS if not patterns else patterns)
    allp = param_names(model, parameter_sections(model))
    out: list[str] = []
    for pat in patterns:
        if any(ch in pat for ch in "*?["):
            hit = [n for n in allp if fnmatch.fnmatchcase(n, pat)]
            if not hit:
                raise InputError(
                    f"{source}: pattern {pat!r} matches no parameter of design {model.name}; "
                    f"expected a pattern over section.key names such as 'stiffness.*'."
                )
        else:
            if pat not in allp:
                raise InputError(
                    f"{source}: {pat!r} is not a parameter of design {model.name}; expected one of "
                    f"{', '.join(allp)}."
                )
            hit = [pat]
        for n in hit:
            if n not in out:
                out.append(n)
    order = {n: i for i, n in enumerate(allp)}
    return sorted(out, key=order.__getitem__)


def _theta0(model, names) -> np.ndarray:
    vals = np.asarray([float(get_param(model, n)) for n in names])
    bad = [n for n, v in zip(names, vals) if not v > 0]
    if bad:
        raise InputError(
            f"parameter {bad[0]!r} has initial value {vals[names.index(bad[0])]!r}; expected a positive value (fitted "
            "in log space)."
        )
    return np.log(vals)


def model_with(model, names, theta):
    """`model` with the parameters `names` set to exp(θ) (θ = ln p)."""
    return set_params(model, {n: jnp.exp(theta[i]) for i, n in enumerate(names)})


# --- the loss ----------------------------------------------------------------------------------------------------------


class _ObjectiveData(eqx.Module):
    """The numbers of an `Objective` that its compiled programs take as arguments (`Objective.bound`)."""

    model: Any  # the model's arrays (`eqx.partition`)
    runs: tuple  # `RunArrays` per run
    theta0: jax.Array
    sigma0_sq: jax.Array


@dataclass
class Objective:
    """The fit's objective in the full vector x = [θ (P unit parameters, ln p), χ (measurement chain)]:
    `residuals(x)`, `spectral(x)` (the loss without prior), `total(x)`.

    χ = [ln g, ln(f_c/B), ln n, ln N (n_ch) of run 0, of run 1, …] (`measurement_chain`) when
    `options.measurement_chain`, else empty. `theta0` is the start of the unit parameters (the prior's mean)."""

    model: Any
    names: list[str]
    runs: list[RunSpectra]
    theta0: np.ndarray
    options: FitOptions
    forward: Callable | None = None

    def __post_init__(self):
        self.n_res = int(sum(r.psd.size for r in self.runs))
        k = float(np.mean([r.k_eff for r in self.runs]))
        self.sigma0_sq = stats.log_variance(k)  # Welch log-variance trigamma(K_eff)
        self.n_eff = self.n_res / fr.HANN_BIN_CORRELATION
        self.n_unit = len(self.names)
        self.floor_slices = []
        k0 = self.n_unit + 3
        if self.options.measurement_chain:
            for r in self.runs:
                self.floor_slices.append((k0, k0 + len(r.channels)))
                k0 += len(r.channels)
        model_arrays, self._model_static, rdata, key = structure(self.model, self.runs)
        self.biases = [float(d.log_bias) for d in rdata]  # β_K per run, for the host residuals
        self.data = _ObjectiveData(model=model_arrays, runs=rdata, theta0=jnp.asarray(self.theta0),
                                   sigma0_sq=jnp.asarray(self.sigma0_sq))
        o = self.options
        self.structure = (key, tuple(self.names), (o.loss, o.include_tones, o.measurement_chain, o.prior_tolerance),
                          id(self.forward))

    def bound(self, data: "_ObjectiveData") -> "Objective":
        """This objective on the numbers `data` (tracers, inside a program): the model, the runs, the prior's mean
        and σ₀² all come from `data`; everything else (the names, the options, the layout of x) from `self`."""
        view = copy.copy(self)
        view.model = eqx.combine(data.model, self._model_static)
        view.runs = [bind_run(r, d) for r, d in zip(self.runs, data.runs, strict=True)]
        view.theta0, view.sigma0_sq = data.theta0, data.sigma0_sq
        view.biases = [d.log_bias for d in data.runs]
        view._bound_to = data
        return view

    def split(self, x):
        """(θ, chain) of the full vector; chain = (noise (3,), [ln floor per run]) or None."""
        theta = x[: self.n_unit]
        if not self.options.measurement_chain:
            return theta, None
        return theta, (x[self.n_unit : self.n_unit + 3], [x[a:b] for a, b in self.floor_slices])

    def join(self, theta, chain) -> np.ndarray:
        theta = np.asarray(theta, float)
        if not self.options.measurement_chain:
            return theta
        return np.concatenate([theta, np.asarray(chain[0], float)] + [np.asarray(v, float) for v in chain[1]])

    def residuals(self, x):
        data = getattr(self, "_bound_to", None)
        if data is not None:  # inside a program: the one traced residual function of this structure
            return _shared_residuals(self)(x, data)
        return self._residuals(x)

    def _residuals(self, x):
        theta, chain = self.split(x)
        return log_residuals(
            model_with(self.model, self.names, theta), self.runs, include_tones=self.options.include_tones,
            forward=self.forward, chain=chain, biases=self.biases,
        )

    def spectral(self, x):
        if self.options.loss == "whittle":
            theta, chain = self.split(x)
            return whittle(model_with(self.model, self.names, theta), self.runs, self.options.include_tones,
                            self.forward, chain)
        r = self.residuals(x)
        return jnp.mean(r**2)

    def prior(self, x):
        tol = self.options.prior_tolerance
        if tol is None:
            return jnp.zeros(())
        s = math.log1p(tol)
        theta = x[: self.n_unit]
        return (self.sigma0_sq / self.n_eff) * jnp.sum(((theta - jnp.asarray(self.theta0)) / s) ** 2)

    def total(self, theta):
        return self.spectral(theta) + self.prior(theta)


# --- robust start: peaks, matching, Wasserstein ---------------------------------------------------------------------


def pick_peaks(f, P, prominence_db: float = 6.0):
    """Peaks of a PSD: (frequency [Hz], level [dB], prominence [dB]) with parabolic interpolation in dB."""
    from scipy.signal import find_peaks

    L = 10.0 * np.log10(np.maximum(np.asarray(P, float), 1e-300))
    idx, props = find_peaks(L, prominence=prominence_db)
    out = []
    for i, prom in zip(idx, props["prominences"]):
        if 0 < i < len(L) - 1:
            a, b, c = L[i - 1], L[i], L[i + 1]
            den = a - 2 * b + c
            p = 0.5 * (a - c) / den if den != 0 else 0.0
            fi = f[i] + p * (f[i + 1] - f[i])
            out.append((float(fi), float(b - 0.25 * (a - c) * p), float(prom)))
    return out


def _monotone_match(fm: Sequence[float], fp: Sequence[float], max_log: float) -> list[tuple[int, int]]:
    """Order-preserving matching of sorted model frequencies to sorted peak frequencies (DP maximising
    Σ 1 − (ln ratio / max_log)² over matched pairs; pairs beyond max_log are not allowed)."""
    n, m = len(fm), len(fp)
    S = np.zeros((n + 1, m + 1))
    back = np.zeros((n + 1, m + 1), int)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            best, arg = S[i - 1, j], 1
            if S[i, j - 1] > best:
                best, arg = S[i, j - 1], 2
            lr = abs(math.log(fm[i - 1] / fp[j - 1]))
            if lr < max_log:
                s = S[i - 1, j - 1] + 1.0 - (lr / max_log) ** 2
                if s > best:
                    best, arg = s, 3
            S[i, j], back[i, j] = best, arg
    pairs, i, j = [], n, m
    while i > 0 and j > 0:
        if back[i, j] == 3:
            pairs.append((i - 1, j - 1))
            i, j = i - 1, j - 1
        elif back[i, j] == 1:
            i -= 1
        else:
            j -= 1
    return pairs[::-1]


@eqx.filter_jit
def _tangent_frequencies(model, motor_torque_Nm):
    return fr.tangent_modes(model, motor_torque_Nm)[0]


def match_modes_to_peaks(model, runs: Sequence[RunSpectra], options: FitOptions = FitOptions()):
    """Match the initial model's visible modes to picked measured peaks.

    A mode is visible in a channel when the model PSD (broadband part, no lines) has a peak of at least
    `peak_prominence_db`/2 within 15 % of its eigenfrequency. Measured peaks within 2 bins of a known order line are
    left out (they are the lines, not modes). Per channel and run, modes and peaks are matched in frequency order
    (ratio within 1.6); a mode's target is the prominence-weighted log-mean of its matched peaks.

    **Returns:** dict `{mode index: target frequency [Hz]}` and the visibility table `{run: {channel: [modes]}}`.
    """
    targets: dict[int, list[tuple[float, float]]] = {}
    visible: dict[str, dict[str, list[int]]] = {}
    broadband = runs_program("broadband", model, runs, lambda mdl, rs: [model_psd(mdl, r, False, None) for r in rs])
    for run, S in zip(runs, broadband):
        fm = np.asarray(_tangent_frequencies(model, jnp.asarray(run.motor_torque_Nm, dtype=jnp.float64)))
        S = np.asarray(S)
        tones = fr.tone_frequencies_hz(model, run.rotor_speed_rpm)
        visible[run.name] = {}
        for c, ch in enumerate(run.channels):
            mpk = pick_peaks(run.freqs_hz, S[:, c], options.peak_prominence_db / 2)
            vis = set()
            for fpk, _, _ in mpk:
                i = int(np.argmin(np.abs(np.log(fm / fpk))))
                if abs(math.log(fm[i] / fpk)) < math.log(1.15):
                    vis.add(i)
            vis = sorted(vis)
            visible[run.name][ch] = vis
            meas_pk = [
                p
                for p in pick_peaks(run.freqs_hz, run.psd[:, c], options.peak_prominence_db)
                if tones.size == 0 or np.min(np.abs(tones - p[0])) > 2.0 * run.df_hz
            ]
            if not vis or not meas_pk:
                continue
            pairs = _monotone_match([fm[i] for i in vis], [p[0] for p in meas_pk], math.log(1.6))
            for a, b in pairs:
                targets.setdefault(vis[a], []).append((meas_pk[b][0], meas_pk[b][2]))
    out = {}
    for i, lst in targets.items():
        w = np.asarray([p for _, p in lst])
        out[i] = float(np.exp(np.sum(w * np.log([f for f, _ in lst])) / np.sum(w)))
    return out, visible


def _wasserstein(model, runs, include_tones, forward):
    """Mean over runs and channels of the 1-D Wasserstein-1 distance between the normalised model and measured
    spectra on the band (∫ |CDF_S − CDF_P̂| df, in units of the band width)."""
    tot, n = 0.0, 0
    for run in runs:
        S = model_psd(model, run, include_tones, forward)
        P = jnp.asarray(run.psd)
        cs = jnp.cumsum(S / jnp.sum(S, axis=0), axis=0)
        cp = jnp.cumsum(P / jnp.sum(P, axis=0), axis=0)
        tot = tot + jnp.sum(jnp.mean(jnp.abs(cs - cp), axis=0))
        n += P.shape[1]
    return tot / n


# --- results ---------------------------------------------------------------------------------------------------------


@dataclass
class FitResult:
    """Outcome of `fit`.

    **Fields:** `model` (fitted), `initial_model`, `names`, `initial`, `fitted`, `ratio`, `std_error` (parameter
    units, Laplace), `rel_std_error` (std of ln p), `identifiable`, `correlated_with` (name or None), `correlation`
    (P, P), `misfit_before_db`, `misfit_after_db`, per-run/channel misfits, `n_loss_evals`, `wall_s`, `converged`,
    `history` (loss per iteration), `skipped` (runs left out and why), `peak_targets`, `visibility`, `runs`,
    `loss_trace` ((seconds since the fit began, loss) after the adam phase, at every L-BFGS chunk and after the
    Gauss–Newton finish: the loss without the robust-start terms, for time-to-loss comparisons), `phases` (seconds of
    prepare, peaks, adam, lbfgs, gauss_newton, uncertainty). `converged`: the Gauss–Newton finish predicts less than
    `ftol` nats left (with `loss="whittle"`: L-BFGS's own test).
    """

    model: Any
    initial_model: Any
    names: list[str]
    initial: np.ndarray
    fitted: np.ndarray
    std_error: np.ndarray
    rel_std_error: np.ndarray
    identifiable: list[bool]
    correlated_with: list[str | None]
    correlation: np.ndarray
    misfit_before_db: float
    misfit_after_db: float
    misfit_before_runs: dict
    misfit_after_runs: dict
    n_loss_evals: int
    wall_s: float
    converged: bool
    history: list[float]
    skipped: list[str]
    peak_targets: dict
    visibility: dict
    runs: list[RunSpectra] = field(repr=False, default_factory=list)
    sigma2: float = float("nan")
    phases: dict = field(default_factory=dict)
    chain: tuple | None = None
    chain_before: tuple | None = None
    chain_rel_std_error: np.ndarray | None = None
    expected_misfit_db: float = float("nan")
    noise_bandwidth_hz: float = float("nan")
    loss_trace: list = field(default_factory=list)

    def run_psds(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per run, the expected Welch PSDs (n_b, n_ch) of the design model and of the fitted model on the fit's bins,
        each with its measurement chain (the design's fitted with the unit fixed), as the misfits are computed."""
        def psds(model, runs, chain):
            return [model_psd(model, r, True, None, chain, i) for i, r in enumerate(runs)]

        before, after = (
            runs_program("run-psds", m, self.runs, psds, args=(None if c is None else chain_arrays(c),))
            for m, c in ((self.initial_model, self.chain_before), (self.model, self.chain))
        )
        return [(np.asarray(a), np.asarray(b)) for a, b in zip(before, after, strict=True)]

    def measurement_chain(self) -> dict:
        """The fitted nuisance parameters: `{run: {channel: {noise_floor, noise_floor_db, std_error_db, resolved}}}`
        [unit²/Hz, dB re 1 unit²/Hz]. `resolved`: the floor is seen in the band (standard error below 1 dB). A floor
        hidden under the unit's response everywhere is not resolved: `noise_floor` is then an upper bound, the
        channel's lowest measured level (its running median, as a mean), and `fitted_floor` the value the fit left
        — empty without the measurement chain."""
        if self.chain is None:
            return {}
        out, k = {}, 3
        se = self.chain_rel_std_error
        for i, r in enumerate(self.runs):
            out[r.name] = {}
            for c, ch in enumerate(r.channels):
                lf = float(self.chain[1][i][c])
                sdb = stats.DB_PER_NEPER * float(se[k])
                resolved = bool(sdb < 1.0)
                if resolved or r.sensor_floor0 is None:
                    entry = {"noise_floor": math.exp(lf), "noise_floor_db": stats.DB_PER_NEPER * lf}
                else:
                    ub = float(r.sensor_floor0[c])
                    entry = {"noise_floor": ub, "noise_floor_db": stats.DB_PER_NEPER * math.log(ub), "upper_bound": True,
                             "fitted_floor": math.exp(lf)}
                out[r.name][ch] = entry | {"std_error_db": sdb, "resolved": resolved}
                k += 1
        return out

    def excitation_nuisance(self) -> dict:
        """The fitted shape of the known motor-noise excitation: level factor g, corner f_c [Hz] and order n of its
        upper edge (with standard errors of their logs) — empty without the measurement chain."""
        if self.chain is None:
            return {}
        nz = self.chain[0]
        se = self.chain_rel_std_error
        B = self.noise_bandwidth_hz
        return {
            "noise_level_factor": math.exp(float(nz[0])), "noise_level_rel_std_error": float(se[0]),
            "noise_corner_hz": B * math.exp(float(nz[1])), "noise_corner_rel_std_error": float(se[1]),
            "noise_order": math.exp(float(nz[2])), "noise_order_rel_std_error": float(se[2]),
            "design_noise_bandwidth_hz": B,
        }

    @property
    def ratio(self) -> np.ndarray:
        return self.fitted / self.initial

    def table(self) -> list[dict]:
        """One row per parameter: name, design, fitted, ratio, std_error, rel_std_error, identifiable, correlated_with."""
        rows = []
        for i, n in enumerate(self.names):
            rows.append(
                dict(
                    name=n,
                    design=float(self.initial[i]),
                    fitted=float(self.fitted[i]),
                    ratio=float(self.ratio[i]),
                    std_error=float(self.std_error[i]),
                    rel_std_error=float(self.rel_std_error[i]),
                    identifiable=bool(self.identifiable[i]),
                    correlated_with=self.correlated_with[i],
                )
            )
        return rows

    def to_json(self) -> dict:
        """The `torsion-jax/fit/1` object (docs/formats.md), with informative extra keys."""
        params = {}
        for row in self.table():
            entry = {k: row[k] for k in ("design", "fitted", "ratio", "std_error", "identifiable")}
            entry["rel_std_error"] = row["rel_std_error"]
            if row["correlated_with"] is not None:
                entry["correlated_with"] = row["correlated_with"]
            params[row["name"]] = entry
        return {
            "schema": "torsion-jax/fit/1",
            "parameters": params,
            "misfit_before_db": float(self.misfit_before_db),
            "misfit_after_db": float(self.misfit_after_db),
            "runs": [
                {
                    "measurement": r.name,
                    "motor_torque_Nm": r.motor_torque_Nm,
                    "rotor_speed_rpm": r.rotor_speed_rpm,
                    "df_hz": r.df_hz,
                    "band_hz": [float(r.freqs_hz[0]), float(r.freqs_hz[-1])],
                    "misfit_before_db": self.misfit_before_runs.get(r.name, {}),
                    "misfit_after_db": self.misfit_after_runs.get(r.name, {}),
                }
                for r in self.runs
            ],
            "skipped": list(self.skipped),
            "loss_evaluations": int(self.n_loss_evals),
            "converged": bool(self.converged),
            "expected_misfit_db": float(self.expected_misfit_db),
            "measurement_chain": self.measurement_chain(),
            "excitation_nuisance": self.excitation_nuisance(),
        }

    def format_table(self) -> str:
        """Printed table: parameter, design, fitted, ratio, std error, identifiable."""
        lines = [f"{'parameter':<28} {'design':>11} {'fitted':>11} {'ratio':>7} {'std error':>10}  identifiable"]
        for r in self.table():
            ident = "yes" if r["identifiable"] else (
                f"no (corr. with {r['correlated_with']})" if r["correlated_with"] else "no"
            )
            lines.append(
                f"{r['name']:<28} {r['design']:>11.4g} {r['fitted']:>11.4g} {r['ratio']:>7.3f} {r['std_error']:>10.3g}  {ident}"
            )
        lines.append(f"misfit: {self.misfit_before_db:.2f} dB before, {self.misfit_after_db:.2f} dB after "
                     f"({self.n_loss_evals} loss evaluations, {self.wall_s:.1f} s); Welch noise of these records "
                     f"{self.expected_misfit_db:.2f} dB")
        if self.chain is not None:
            ex = self.excitation_nuisance()
            lines.append(
                f"measurement chain (nuisance, not causes): motor noise x{ex['noise_level_factor']:.3f}, edge at "
                f"{ex['noise_corner_hz']:.0f} Hz, order {ex['noise_order']:.2f}; sensor floors:"
            )
            for run, chans in self.measurement_chain().items():
                parts = [
                    f"{ch} {v['noise_floor']:.3g}" if v["resolved"] else
                    f"{ch} under the response (≤ {v['noise_floor']:.2g}, not resolved)"
                    for ch, v in chans.items()
                ]
                lines.append(f"  {run}: " + ", ".join(parts))
        for s in self.skipped:
            lines.append(s)
        return "\n".join(lines)


# --- compiled programs -------------------------------------------------------------------------------------------------

_RESIDUALS: OrderedDict = OrderedDict()
RELEASED_WITH.append(_RESIDUALS)  # `release_programs` empties it with the problem's programs


def _shared_residuals(obj: "Objective"):
    """`jax.jit((x, data) ↦ r)` of `obj`'s structure, one per structure: the fit's programs all call it, so JAX
    traces the residuals (the frequency-domain model of every run, ~1.5 s of Python on the RDU-1 campaigns) once
    and transforms the one trace (JVP for the Jacobian, VJP for the gradients, the L-BFGS line search's calls)."""
    key = obj.structure
    hit = _RESIDUALS.get(key)
    if hit is None:
        hit = _RESIDUALS[key] = jax.jit(lambda x, data: obj.bound(data)._residuals(x))
        while len(_RESIDUALS) > PROGRAMS_KEPT:
            _RESIDUALS.popitem(last=False)
    return hit


def _objective_program(tag, obj: "Objective", extra, make):
    """The compiled program (data, *args) ↦ make(obj.bound(data))(*args), one per (tag, `obj.structure`, `extra`),
    returned bound to `obj.data`: call it with `*args`. It is built on the first objective of its structure; a later
    one of the same structure runs it on its own numbers."""
    prog = program((tag, obj.structure) + tuple(extra), (obj.forward,),
                    lambda: AOT(lambda data, *args: make(obj.bound(data))(*args)))
    return functools.partial(prog, obj.data)


# --- uncertainty -------------------------------------------------------------------------------------------------------


def _residuals_and_jacobian(residuals):
    """θ ↦ (r(θ), ∂r/∂θ (n, P)) in one program: the P columns are forward-mode derivatives along the basis
    directions, one after the other (`lax.map` of `jax.jvp`).

    Measured on the RDU-1 campaign (25 parameters, 58,968 residuals): 0.40 s per Jacobian, where `jax.jacfwd` (a
    `vmap` over the tangents) takes 2.4 s and `jax.linearize` with `lax.map` 0.58 s; batching the tangents
    multiplies the solves' working set, and XLA on the CPU runs the batched complex arithmetic far slower per
    tangent than the sequential one."""

    def rj(theta):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        cols = jax.lax.map(lambda t: jax.jvp(residuals, (theta,), (t,))[1], basis)
        return residuals(theta), cols.T

    return rj


def _jacobian_program(obj: "Objective"):
    return _objective_program("jacobian", obj, (), lambda o: _residuals_and_jacobian(o.residuals))


def laplace_uncertainty(obj: Objective, theta, options: FitOptions = FitOptions()):
    """Gauss–Newton (Laplace) uncertainty of θ = ln p from the residual Jacobian at `theta` (data only, no prior).

    **Returns:** `(se_log (P,), corr (P, P), sigma2)`: standard errors of ln p (≈ relative errors), the correlation
    matrix and the residual variance σ² = Σr²/(n − P). Directions without information get a standard error of
    ~1e6 (log units) through an eigenvalue floor, rather than an inverse of a singular matrix.
    """
    return _laplace(*_jacobian_program(obj)(jnp.asarray(theta)))


def _laplace(r, J):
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


# --- the fit -----------------------------------------------------------------------------------------------------------


def _progress(total, enabled, desc):
    """The package's progress display (`progress.Progress`: a bar on a terminal, periodic lines elsewhere)."""
    from .progress import Progress

    return Progress(desc, total=total, unit="step", quiet=None if enabled else True)


def _peak_term(model, names, idx: tuple, logt, T0, theta):
    """Mean squared log distance of the eigenfrequencies `idx` at θ from their matched peaks exp(`logt`)."""
    f = fr.tangent_modes(model_with(model, names, theta), T0)[0]
    return jnp.mean((jnp.log(f[jnp.asarray(idx)]) - logt) ** 2)


def _peak_levenberg(model, names, theta0, targets, T0, iters: int = 6):
    """A few Levenberg–Marquardt steps of the eigenfrequencies onto the matched peaks (damped toward θ₀)."""
    if not targets:
        return np.asarray(theta0), 0
    idx = np.asarray(sorted(targets))
    logt = np.log([targets[i] for i in idx])
    dyn, static = eqx.partition(model, eqx.is_array)

    def rj_of(theta, arrays, T):
        mdl = eqx.combine(arrays, static)
        return _residuals_and_jacobian(lambda th: jnp.log(fr.tangent_modes(model_with(mdl, names, th), T)[0][idx]))(
            theta)

    key = ("peak-levenberg", static, array_shapes(dyn), tuple(names), tuple(idx.tolist()))
    rj = program(key, (), lambda: AOT(rj_of))
    T = jnp.asarray(T0, dtype=jnp.float64)
    theta = np.asarray(theta0, float)
    mu = 1e-2
    for _ in range(iters):
        f, J = rj(jnp.asarray(theta), dyn, T)
        r = np.asarray(f) - logt
        J = np.asarray(J)
        A = J.T @ J + mu * np.eye(len(theta))
        step = -np.linalg.solve(A, J.T @ r)
        step = np.clip(step, -0.5, 0.5)  # at most a factor e^0.5 per step
        theta = theta + step
    return theta, iters


def _value_and_grad_program(obj: Objective, targets, T0):
    """The one compiled loss program of a fit: (x, w) ↦ (L(x), ∇L(x)) with L = the loss + prior + w × the
    robust-start terms (peak frequencies at the operating point T0, optional Wasserstein). Every adam start runs on
    it, w annealed from 1 to 0, and the starts' final losses are read from it at w = 0 (the L-BFGS loop has its own
    program, `_lbfgs`). The matched peaks and T0 are arguments; which modes are matched shapes the program."""
    options = obj.options
    idx = tuple(sorted(targets))
    logt = jnp.log(jnp.asarray([targets[i] for i in idx], dtype=jnp.float64))

    def make(o: Objective):
        def start_loss(x, w, logt, T0):
            peak = _peak_term(o.model, o.names, idx, logt, T0, x[: o.n_unit]) if idx else jnp.zeros(())
            out = o.total(x) + w * options.peak_weight * peak
            if options.wasserstein_weight:
                out = out + w * options.wasserstein_weight * _wasserstein(
                    model_with(o.model, o.names, x[: o.n_unit]), o.runs, options.include_tones, o.forward
                )
            return out

        return jax.value_and_grad(start_loss)

    prog = _objective_program("loss", obj, (options.peak_weight, options.wasserstein_weight, idx), make)
    T0 = jnp.asarray(T0, dtype=jnp.float64)
    return lambda x, w: prog(x, w, logt, T0)


@functools.lru_cache(maxsize=8)
def _adam_update(clip_norm: float, lr: float):
    """optax's clipped adam (`clip_by_global_norm`, `adam`) and its compiled update, one per (clip, rate)."""
    adam = optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr))

    @jax.jit
    def step(g, state, theta):
        upd, state = adam.update(g, state, theta)
        return optax.apply_updates(theta, upd), state

    return adam, step


def _adam_multistart(obj: Objective, starts, value_and_grad, options: FitOptions):
    """Adam from every start, the robust-start terms (peak matching, Wasserstein) annealed to zero over the phase;
    the starts take their steps in turn on the one compiled loss program (a `vmap` over the starts would be a second,
    larger program). **Returns:** (best start's parameters, loss history, loss evaluations, its loss)."""
    n_adam = int(options.adam_steps)
    adam, step = _adam_update(float(options.clip_norm), float(options.adam_lr))
    thetas = [jnp.asarray(s) for s in starts]
    states = [adam.init(t) for t in thetas]
    history: list[float] = []
    n_evals = 0
    bar = _progress(n_adam, options.progress, "fit: adam")
    for k in range(n_adam):
        w = jnp.asarray(1.0 - k / n_adam)  # anneal the robust-start terms to zero over the phase
        vals = []
        for i in range(len(thetas)):
            val, g = value_and_grad(thetas[i], w)
            thetas[i], states[i] = step(g, states[i], thetas[i])
            vals.append(float(val))
        n_evals += len(thetas)
        history.append(min(vals))
        bar.update(1, loss=history[-1])
    bar.close()
    zero = jnp.asarray(0.0)
    final = np.asarray([float(value_and_grad(t, zero)[0]) for t in thetas])
    n_evals += len(thetas)
    final = np.where(np.isfinite(final), final, np.inf)
    best = int(np.argmin(final))
    return thetas[best], history, n_evals, float(final[best])


def _lbfgs(obj: Objective, theta, options: FitOptions, trace=None, t_start=0.0):
    """L-BFGS on the spectral loss (+ prior), in jit-compiled chunks of steps (a while_loop with the convergence test
    on device); the host loop only drives the progress bar. The compiled chunk is kept with the objective's programs
    (`_program`). **Returns:** (parameters, loss history, loss evaluations, converged); appends (time since
    `t_start`, loss) per chunk to `trace`.

    The loop is compiled with the loss in it (the zoom line search evaluates it inside the loop): a separate program
    from the adam phase's. Three ways of running L-BFGS on the adam phase's program instead were measured, and save
    most of that compilation (~30 s of a cold fit): optax's `scale_by_lbfgs` direction with SciPy's strong-Wolfe
    search, SciPy's L-BFGS-B, and this very loop with the loss as a host callback (`jax.pure_callback`, the program's
    gradient through `jax.custom_vjp`; no deadlock, 11 s for the phase). On the synthetic 3-run unit of
    `tests/test_fit.py` all three stopped at a loss of 0.128971–0.128987 where this loop stops at 0.128935–0.128939
    (two runs; ≈ 2–3 nats of log-likelihood), with `stiffness.mesh1` +1.8–2.0 % from the truth against +1.0–1.1 %
    (its standard error 0.9 %). The stopping test (3 small changes in a row) ends in a long valley of the loss where
    the point it ends at depends on rounding; until a test that sees the valley (the Gauss–Newton model of the
    residuals over every direction, tried: it then follows `damping.mesh2` to 0) was settled, the loop that reaches the
    lower loss stayed; the fit now ends with Gauss–Newton steps restricted to the directions the data determine
    (`_gauss_newton_finish`), which take those ends to one point."""
    lbfgs = optax.lbfgs()
    lchunk = 10
    # `ftol` nats of the log-likelihood in units of the loss (mean squared log residual): 2ψ₁(K)/n_eff per nat
    ftol, gtol = float(options.ftol) * 2.0 * obj.sigma0_sq / obj.n_eff, float(options.gtol)

    def make(o: Objective):
        return functools.partial(_lbfgs_chunk, lbfgs, o.total, lchunk, gtol)

    lbfgs_chunk = _objective_program("lbfgs", obj, (lchunk, gtol), make)
    carry = (
        jnp.asarray(0), theta, lbfgs.init(theta), jnp.asarray(jnp.inf), jnp.asarray(0), jnp.asarray(jnp.inf),
        jnp.asarray(0), jnp.asarray(False),
    )
    bar = _progress(options.lbfgs_steps, options.progress, "fit: L-BFGS")
    history: list[float] = []
    converged, steps, n_evals = False, 0, 0
    ftol_arg = jnp.asarray(ftol)
    while steps < int(options.lbfgs_steps):
        carry = lbfgs_chunk((jnp.asarray(0),) + carry[1:], ftol_arg)
        k = int(carry[0])
        steps += k
        n_evals += int(carry[6])
        carry = carry[:6] + (jnp.asarray(0), carry[7])
        history.append(float(carry[3]))
        if trace is not None:
            trace.append((time.perf_counter() - t_start, history[-1]))
        bar.update(k, loss=history[-1])
        if int(carry[4]) >= 3 or float(carry[5]) <= gtol:
            converged = not bool(carry[7])
            break
        if k < lchunk:
            break
    bar.close()
    return carry[1], history, n_evals, converged


def _lbfgs_chunk(lbfgs, f_total, lchunk, gtol, carry, ftol):
    """Up to `lchunk` L-BFGS steps of `f_total` (a `while_loop`), stopping after 3 loss changes ≤ `ftol` in a row
    or at a gradient ≤ `gtol`; carry = (steps, θ, state, last loss, small changes, |∇|∞, evaluations, non-finite)."""
    vg = optax.value_and_grad_from_state(f_total)

    def cond(c):
        k, _, _, _, small, gnorm, _, _ = c
        return (k < lchunk) & (small < 3) & (gnorm > gtol)

    def body(c):
        k, theta, state, prev, small, _, evals, bad = c
        val, g = vg(theta, state=state)
        upd, state_new = lbfgs.update(g, state, theta, value=val, grad=g, value_fn=f_total)
        theta_new = optax.apply_updates(theta, upd)
        ok = jnp.all(jnp.isfinite(theta_new))
        theta = jnp.where(ok, theta_new, theta)
        rel = jnp.abs(prev - val) <= ftol
        small = jnp.where(ok, jnp.where(rel, small + 1, 0), 3)
        evals = evals + 1 + optax.tree_utils.tree_get(state_new, "num_linesearch_steps")
        return (k + 1, theta, state_new, val, small, jnp.max(jnp.abs(g)), evals, bad | ~ok)

    return jax.lax.while_loop(cond, body, carry)


GN_FINISH_JACOBIANS = 4  # at most this many Jacobians in the Gauss–Newton finish
GN_FINISH_HALVINGS = 6  # a step is halved at most this many times


@dataclass
class _Finish:
    x: np.ndarray
    r: np.ndarray  # the residuals at x (data only)
    J: np.ndarray  # their Jacobian at x
    loss: float  # the loss + prior at x
    steps: int = 0  # accepted steps
    n_evals: int = 1  # loss evaluations + Jacobians
    gain_left: float = float("nan")  # the Gauss–Newton model's predicted gain left at x [nats]
    converged: bool = False


def _gauss_newton_finish(obj: Objective, rj, loss_and_grad, x, options: FitOptions) -> _Finish:
    """The fit's last phase: damped Gauss–Newton steps on the log residuals, in the subspace the data determine.

    L-BFGS (its test: three loss changes below `ftol` nats in a row) stops in long, nearly flat valleys of the loss,
    and where it stops depends on rounding: on the synthetic unit of `tests/test_fit.py` a relative change of 1e-11
    in one start value moved its end from a loss of 0.128935 to 0.128979 (≈ 2 nats) and `stiffness.mesh1` from +1.1 %
    to +1.8 % of the truth; a tighter `ftol` only made it creep longer (150 steps at 1e-4 nats, unconverged).
    The loss is a mean of squared residuals, so its Gauss–Newton model predicts the gain left: there it was 1.9 and
    3.9 nats, and one or two steps took both ends to the same point (loss 0.1288926, `stiffness.mesh1` +1.31 % and
    +1.30 %).

    At each Jacobian (the uncertainty's program, no other compilation): the eigenvectors u and eigenvalues a of JᵀJ
    (+ the prior's), g = Jᵀr, and the directions whose Laplace standard error is at most `rel_se_max` (those the
    data determine: the fit's own identifiability bound). The step δ = −Σ u (uᵀg)/a over those directions is tried
    on the loss program (one evaluation each) and halved until the loss decreases. Directions the data do not
    determine stay where L-BFGS left them: a Gauss–Newton step along them follows, e.g., the damping of a mode above
    the band to zero (measured). It stops when the predicted gain, Σ (uᵀg)²/(a n) in the loss (n residuals), is
    below `ftol` nats (converged), when no halving lowers the loss, or after `GN_FINISH_JACOBIANS` Jacobians.
    Levenberg–Marquardt damping (μ from 10⁻³ of the largest eigenvalue, Nielsen's update) was measured instead and
    crawled: the valley's directions have eigenvalues far below μ (1.94 → 1.79 nats left after 3 steps on the
    synthetic unit, where the undamped step leaves 0.004). With `loss="whittle"` (not a sum of squares) it takes no
    step.
    """
    x = np.asarray(x, dtype=np.float64)
    r, J = (np.asarray(v) for v in rj(jnp.asarray(x)))
    out = _Finish(x=x, r=r, J=J, loss=float("nan"))
    if options.loss != "log":
        return out
    n, P = J.shape
    nat = 2.0 * obj.sigma0_sq / obj.n_eff  # one nat of log-likelihood in loss units
    tol = options.prior_tolerance
    # the prior as residual rows: loss = (Σ r² + Σ ρ²)/n with ρ = w (θ − θ0), w = √(n σ0²/n_eff)/ln(1 + tol)
    w_prior = 0.0 if tol is None else math.sqrt(n * obj.sigma0_sq / obj.n_eff) / math.log1p(tol)
    theta0 = np.asarray(obj.theta0, dtype=np.float64)
    unit = np.arange(obj.n_unit)

    def loss_at(x_):
        return float(loss_and_grad(jnp.asarray(x_), jnp.asarray(0.0))[0])

    out.loss = loss_at(x)
    jacobians = 1
    while True:
        sigma2 = float(np.sum(out.r**2) / max(n - P, 1))
        A, g = out.J.T @ out.J, out.J.T @ out.r
        if w_prior:
            A[unit, unit] += w_prior**2
            g[unit] += w_prior**2 * (out.x[unit] - theta0)
        a, U = np.linalg.eigh(0.5 * (A + A.T))
        # the Laplace standard error along each eigenvector is 1/√(a/(σ² c)) (`_laplace`)
        keep = a / (sigma2 * fr.HANN_BIN_CORRELATION) >= 1.0 / float(options.rel_se_max) ** 2
        a, b = a[keep], (U.T @ g)[keep]
        delta = U[:, keep] @ (-b / a)
        out.gain_left = float(np.sum(b**2 / a) / n) / nat
        if out.gain_left < float(options.ftol):
            out.converged = True
            break
        if jacobians >= GN_FINISH_JACOBIANS:
            break
        alpha, step = 1.0, None
        for _ in range(GN_FINISH_HALVINGS + 1):
            x_new = out.x + alpha * delta
            L_new = loss_at(x_new)
            out.n_evals += 1
            if np.isfinite(L_new) and L_new < out.loss:
                step = (x_new, L_new)
                break
            alpha *= 0.5
        if step is None:
            break
        out.x, out.loss = step
        out.r, out.J = (np.asarray(v) for v in rj(jnp.asarray(out.x)))
        jacobians += 1
        out.n_evals += 1
        out.steps += 1
    return out


def _identifiability(se_all, corr_all, all_names, P: int, options: FitOptions):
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
    theta0 = _theta0(model, names)
    obj = Objective(model, names, runs, theta0, options, forward)
    n_evals = 0

    # (0) the measurement chain at the design (nuisance-only fit): the "before" misfit is the design model's with
    # its best measurement chain, so the gain of the fit is the unit's, not the sensor floor's
    chain0 = fit_measurement_chain(model, runs, options, forward) if options.measurement_chain else None
    x0 = obj.join(theta0, chain0)
    P_unit = len(names)
    # the residuals come from the Jacobian's program (needed for the uncertainty anyway): a separate residual
    # program would cost more to compile (~6 s) than its two calls save (~0.4 s each)
    rj = _jacobian_program(obj)
    before_total, before_runs = misfit_from_residuals(runs, rj(jnp.asarray(x0))[0])

    # (1)–(2) peak matching and Levenberg–Marquardt on the eigenfrequencies
    T0 = runs[0].motor_torque_Nm
    targets, visibility = match_modes_to_peaks(model, runs, options)
    mark("prepare")
    theta_pk, n_pk = _peak_levenberg(model, names, theta0, targets, T0)
    mark("peaks")

    # (3) adam from each start (the unit parameters perturbed; the measurement chain starts at its design fit)
    starts = _start_points(obj, theta_pk, theta0, chain0, options)
    value_and_grad = _value_and_grad_program(obj, targets, T0)
    theta, history, n_adam_evals, adam_best = _adam_multistart(obj, starts, value_and_grad, options)
    n_evals += n_adam_evals
    mark("adam")
    loss_trace = [(time.perf_counter() - t_start, adam_best)]

    # (4) L-BFGS on the spectral loss (+ prior)
    theta, lbfgs_history, n_lbfgs_evals, converged = _lbfgs(obj, theta, options, loss_trace, t_start)
    history += lbfgs_history
    n_evals += n_lbfgs_evals
    mark("lbfgs")

    # (5) Gauss–Newton steps in the subspace the data determine, to the optimum L-BFGS creeps towards
    fin = _gauss_newton_finish(obj, rj, value_and_grad, np.asarray(theta), options)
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
    se_all, corr_all, sigma2 = _laplace(r_after, J_after)
    mark("uncertainty")
    P = len(names)
    ident, partner = _identifiability(se_all, corr_all, _all_names(names, runs, options), P, options)
    se, corr = se_all[:P], corr_all[:P, :P]
    fitted = np.exp(theta)
    chain_fit = obj.split(jnp.asarray(x))[1]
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
    )


def _start_points(obj, theta_pk, theta0, chain0, options: FitOptions):
    """The adam starts (`options.n_starts`): the peak-matched point, the design, then the peak-matched point perturbed
    by `options.start_spread` (seeded); the measurement chain of each at its design fit."""
    S = max(1, int(options.n_starts))
    rng = np.random.default_rng(options.seed)
    starts = [theta_pk, theta0][:S]
    while len(starts) < S:
        starts.append(theta_pk + options.start_spread * rng.standard_normal(theta0.shape))
    return jnp.asarray(np.stack([obj.join(t, chain0) for t in starts]))


def _all_names(names, runs, options: FitOptions) -> list[str]:
    """The names of the fit vector: the unit's parameters, then the measurement chain's (when fitted)."""
    return list(names) + chain_names(runs) if options.measurement_chain else list(names)


def chain_names(runs) -> list[str]:
    """Names of the measurement-chain entries of the fit vector, in its order (for correlations and reports)."""
    out = [f"measurement_chain.{n}" for n in mc.NOISE_PARAMS]
    for r in runs:
        out += [f"measurement_chain.floor[{r.name}/{ch}]" for ch in r.channels]
    return out


def expected_misfit_of(runs) -> float:
    """The misfit [dB] a right model reaches on these records: the Welch noise of each run's estimate, RMS over all
    band bins of all runs (`stats.expected_misfit_db`)."""
    n = np.asarray([r.psd.size for r in runs], float)
    e = np.asarray([stats.expected_misfit_db(r.k_eff) for r in runs])
    return float(np.sqrt(np.sum(n * e**2) / np.sum(n)))


# --- command line --------------------------------------------------------------------------------------------------------


