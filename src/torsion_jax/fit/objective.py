"""The fit's objective: the parameters it selects (`expand_params`, θ = ln p) as a pytree (`FitParameters`: the
unit's log values and the measurement chain, with the `section.key` names as a view), the loss over it
(`Objective`), and its compiled programs (the shared traced residuals, the residuals with their Jacobian), kept with
the problem's programs (`problem.programs`).

**Parameters.** Any subset of the model by `section.key` name or shell pattern (`stiffness.*`, `damping.mesh1`,
`inertia.rotor`, extension sections such as `freewheel_law.*`), expanded with `fnmatch` over `param_names`. They are
optimised as θ = ln p (positive by construction), applied to the model with `set_params` (`eqx.tree_at`) rather than
an `eqx.partition` filter spec, because a fit selects single scalars inside a section by name. The parameters are
one `FitParameters` (an `equinox.Module`: θ, the excitation shape, the floors of each run); the optimisers run on
its raveled form x (`jax.flatten_util.ravel_pytree`, in field order: x = [θ, ln g, ln(f_c/B), ln n, ln N of run 0,
of run 1, …]), since the Laplace covariance, the correlation matrix, L-BFGS, the Gauss–Newton finish and the SciPy
baseline each need one flat vector. An optional Gaussian prior pulls θ toward the initial (design)
values with a stated relative tolerance τ: + (σ₀²/n_eff) Σ ((θ − θ₀)/ln(1+τ))², scaled so that it is the MAP term of
the same likelihood (σ₀² = trigamma(K_eff), the Welch log-variance).
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .. import freqresp as fr
from .. import measurement_chain as mc
from .. import stats
from ..errors import InputError
from ..model.drive_unit import get_param, param_names, set_params
from ..problem import (
    FitOptions,
    RunSpectra,
    bind_run,
    log_residuals,
    program,
    structure,
    whittle,
)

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


def log_parameters(model, names) -> np.ndarray:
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


def chain_names(runs) -> list[str]:
    """Names of the measurement-chain entries of the fit vector, in its order (for correlations and reports)."""
    out = [f"measurement_chain.{n}" for n in mc.NOISE_PARAMS]
    for r in runs:
        out += [f"measurement_chain.floor[{r.name}/{ch}]" for ch in r.channels]
    return out


class FitParameters(eqx.Module):
    """The fit's parameters as a pytree: the unit's log values θ = ln p of the named parameters and the measurement
    chain (the excitation shape and each run's sensor floors), with the names as a view (`values`).

    **Fields:** `theta` (P,) [ln of each parameter's unit]; `noise` (3,) (ln g, ln(f_c/B), ln n) or None without
    the measurement chain; `log_floor` ((n_ch,) per run) [ln unit²/Hz]; `names` (static): the parameters'
    `section.key` names, in θ's order."""

    theta: Any
    noise: Any
    log_floor: tuple
    names: tuple = eqx.field(static=True)

    def values(self) -> dict[str, float]:
        """{`section.key`: value} of the unit's parameters (exp θ) — the view a user reads the fit by."""
        th = np.exp(np.asarray(self.theta, dtype=float))
        return {n: float(v) for n, v in zip(self.names, th, strict=True)}

    def chain(self):
        """The measurement chain (noise (3,), [ln floor (n_ch,) per run]), or None when it is not fitted."""
        return None if self.noise is None else (self.noise, list(self.log_floor))

    def apply(self, model):
        """`model` with the named parameters set to exp θ."""
        return model_with(model, self.names, self.theta)

    def ravel(self):
        """x, the flat vector the optimisers run on (`jax.flatten_util.ravel_pytree`, fields in order)."""
        return ravel_pytree(self)[0]


# --- the objective -------------------------------------------------------------------------------------------------


class ObjectiveData(eqx.Module):
    """The numbers of an `Objective` that its compiled programs take as arguments (`Objective.bound`)."""

    model: Any  # the model's arrays (`eqx.partition`)
    runs: tuple  # `RunArrays` per run
    theta0: jax.Array
    sigma0_sq: jax.Array


@dataclass
class Objective:
    """The fit's objective over its parameters (`FitParameters`), on their raveled form x = [θ (P unit parameters,
    ln p), χ (measurement chain)]: `residuals(x)`, `spectral(x)` (the loss without prior), `total(x)`;
    `parameters(x)` is the pytree of a vector, `join(θ, chain)` the vector of a pytree's parts.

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
        self.data = ObjectiveData(model=model_arrays, runs=rdata, theta0=jnp.asarray(self.theta0),
                                   sigma0_sq=jnp.asarray(self.sigma0_sq))
        o = self.options
        self.structure = (key, tuple(self.names), (o.loss, o.include_tones, o.measurement_chain, o.prior_tolerance),
                          id(self.forward))

    def bound(self, data: "ObjectiveData") -> "Objective":
        """This objective on the numbers `data` (tracers, inside a program): the model, the runs, the prior's mean
        and σ₀² all come from `data`; everything else (the names, the options, the layout of x) from `self`."""
        view = copy.copy(self)
        view.model = eqx.combine(data.model, self._model_static)
        view.runs = [bind_run(r, d) for r, d in zip(self.runs, data.runs, strict=True)]
        view.theta0, view.sigma0_sq = data.theta0, data.sigma0_sq
        view.biases = [d.log_bias for d in data.runs]
        view._bound_to = data
        return view

    def parameters(self, x) -> FitParameters:
        """The `FitParameters` of the vector x (the inverse of `FitParameters.ravel`)."""
        theta = x[: self.n_unit]
        if not self.options.measurement_chain:
            return FitParameters(theta=theta, noise=None, log_floor=(), names=tuple(self.names))
        return FitParameters(theta=theta, noise=x[self.n_unit : self.n_unit + 3],
                             log_floor=tuple(x[a:b] for a, b in self.floor_slices), names=tuple(self.names))

    def join(self, theta, chain) -> np.ndarray:
        """The vector x of θ and the measurement chain (None without it): `FitParameters.ravel`, on the host."""
        noise = None if chain is None or not self.options.measurement_chain else np.asarray(chain[0], float)
        floors = () if noise is None else tuple(np.asarray(v, float) for v in chain[1])
        p = FitParameters(theta=np.asarray(theta, float), noise=noise, log_floor=floors, names=tuple(self.names))
        return np.asarray(p.ravel())

    def residuals(self, x):
        data = getattr(self, "_bound_to", None)
        if data is not None:  # inside a program: the one traced residual function of this structure
            return shared_residuals(self)(x, data)
        return self._residuals(x)

    def _residuals(self, x):
        p = self.parameters(x)
        return log_residuals(
            p.apply(self.model), self.runs, include_tones=self.options.include_tones,
            forward=self.forward, chain=p.chain(), biases=self.biases,
        )

    def spectral(self, x):
        if self.options.loss == "whittle":
            p = self.parameters(x)
            return whittle(p.apply(self.model), self.runs, self.options.include_tones, self.forward, p.chain())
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


# --- its compiled programs -----------------------------------------------------------------------------------------

def shared_residuals(obj: "Objective"):
    """(x, data) ↦ r of `obj`'s structure, one compiled program per structure (`problem.program`): the fit's
    programs all call it, so JAX traces the residuals (the frequency-domain model of every run, ~1.5 s of Python on
    the RDU-1 campaigns) once and transforms the one trace (JVP for the Jacobian, VJP for the gradients, the L-BFGS
    line search's calls)."""
    return program(("residuals", obj.structure), lambda x, data: obj.bound(data)._residuals(x), (obj.forward,))


def objective_program(tag, obj: "Objective", extra, make):
    """The compiled program (data, *args) ↦ make(obj.bound(data))(*args), one per (tag, `obj.structure`, `extra`),
    returned bound to `obj.data`: call it with `*args`. It is built on the first objective of its structure; a later
    one of the same structure runs it on its own numbers."""
    prog = program((tag, obj.structure) + tuple(extra), lambda data, *args: make(obj.bound(data))(*args),
                   (obj.forward,))
    return functools.partial(prog, obj.data)


def residuals_and_jacobian(residuals):
    """θ ↦ (r(θ), ∂r/∂θ (n, P)) in one program: the P columns are forward-mode derivatives along the basis
    directions, one after the other (`lax.map` of `jax.jvp`).

    Faster on the CPU than `jax.jacfwd` (a `vmap` over the tangents) and `jax.linearize` with `lax.map`
    (docs/performance.md, "Measurements behind design choices"): batching the tangents multiplies the solves'
    working set, and XLA on the CPU runs the batched complex arithmetic far slower per tangent than the sequential
    one."""

    def rj(theta):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        cols = jax.lax.map(lambda t: jax.jvp(residuals, (theta,), (t,))[1], basis)
        return residuals(theta), cols.T

    return rj


def jacobian_program(obj: "Objective"):
    return objective_program("jacobian", obj, (), lambda o: residuals_and_jacobian(o.residuals))
