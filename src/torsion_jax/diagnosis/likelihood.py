"""The Whittle likelihood of a campaign under the frequency-domain model, and its masked optax Adam fit.

The current model is a `Theta` (`diagnosis.parameters`); a candidate frees some of its entries (a 0/1 `Theta`
mask, applied to the gradient). The compiled programs, the model PSD of every run (`psd_all`) and the fit (`fit`),
take the raveled `Theta` and are compiled once per campaign *shape* (runs, bins, channels) and model structure; the
one compiled fit is called in a Python loop for every candidate, fold and start.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import stats
from ..problem import ADAM_CLIP_NORM, ADAM_LR_DIAGNOSIS
from . import parameters as dp

FIT_STEPS = 100  # Adam steps of a fit whose result is reported (the accepted candidate on the whole campaign)
CV_STEPS = 50  # Adam steps of the cross-validation fits (from the best grid start; the grid spacing is ~0.15 in log)
ADAM_LR = ADAM_LR_DIAGNOSIS  # the diagnosis's learning rate (`problem.options`, where the fit's stands beside it)


def template(n_emag: int, floor_shape: tuple[int, int] = (0, 0)) -> dp.Theta:
    """A `Theta` of the shapes of a campaign with `n_emag` EMAG orders and `floor_shape` = (runs, channels)."""
    return dp.neutral_theta(n_emag, np.zeros(floor_shape))


def _unravel(z, prob: "Problem") -> dp.Theta:
    return dp.unravel(z, template(len(prob.ctx.emag), prob.ctx.floor_shape))


def _unravel_host(z, prob: "Problem") -> dp.Theta:
    return dp.host(_unravel(jnp.asarray(z), prob))


class Problem(eqx.Module):
    """A campaign bound to its design: the arrays of every run, the model and the static context.

    Runs of the same shape (sample rate, segment length, band, channel layout) are stacked into `groups` and the
    model is `vmap`ped over them, so the compiled program has one run's size whatever the number of runs."""

    runs: tuple
    model: object
    ctx: dp.Context
    floors: tuple  # (n_ch,) per run: numerical floor added to model and measurement in the log [unit²/Hz]
    groups: tuple = ()
    group_index: tuple = eqx.field(static=True, default=())
    log_floor0: object = None  # (n_runs, n_ch) start of the sensor floors (the measurement chain)
    noise0: object = None  # (3,) start of the excitation shape (ln g, ln(f_c/B), ln n), or None: the neutral start


def make_problem(runs, model, ctx, floors, log_floor0=None, noise0=None) -> "Problem":
    """Group the runs by shape and stack each group (see `Problem`)."""
    import jax.tree_util as jtu

    keys: dict = {}
    for i, r in enumerate(runs):
        k = (r.freqs.shape[0], r.P.shape[1], r.nperseg, r.out_dofs, r.velocity)
        keys.setdefault(k, []).append(i)
    groups, index = [], []
    for k, idx in keys.items():
        groups.append(jtu.tree_map(lambda *xs: jnp.stack(xs), *[runs[i] for i in idx]))
        index.append(tuple(idx))
    if log_floor0 is None:
        log_floor0 = jnp.zeros(ctx.floor_shape)
    return Problem(runs=tuple(runs), model=model, ctx=ctx, floors=tuple(floors), groups=tuple(groups),
                   group_index=tuple(index), log_floor0=jnp.asarray(log_floor0),
                   noise0=None if noise0 is None else jnp.asarray(noise0))


def _group_psd(th: dp.Theta, prob: "Problem", g: int):
    return jax.vmap(lambda r: dp.run_psd(th, prob.model, prob.ctx, r))(prob.groups[g])


def nll(theta: dp.Theta, prob: Problem, weights: tuple):
    """Negative log-likelihood of the log-periodogram: Σ w (log P̂ − log S − β_K)² / (2 ψ₁(K)), on the problem's one
    residual, the bias-corrected log residual d = ln(P̂ + P_f) − ln(S + P_f) − β_K (`stats.log_residual`, the fit's
    too).

    For a Welch estimate P̂ = S χ²_{2K}/2K, log P̂ − log S has mean β_K = ψ(K) − log K and variance ψ₁(K) (digamma,
    trigamma). The Gaussian likelihood of the logs is the Whittle likelihood's robust companion: quadratic in the
    log error, so a handful of bins where the model has no line (a line smeared by speed wander, a leak) cannot
    dominate it the way the P̂/S term of the exact χ² likelihood does.
    """
    total = 0.0
    for g, idx in enumerate(prob.group_index):
        grp = prob.groups[g]
        fl = jnp.stack([prob.floors[i] for i in idx])
        w = jnp.stack([weights[i] for i in idx])[:, :, None]
        K = grp.k_eff[:, None, None]
        d = stats.log_residual(grp.P, _group_psd(theta, prob, g), fl, stats.log_bias_jax(K), xp=jnp)
        t = d**2 / (2.0 * stats.log_variance_jax(K))
        total = total + jnp.sum(w * t)
    return total


def nll_terms(theta: dp.Theta, prob: Problem) -> tuple:
    """Per-bin terms of `nll` (unweighted), (log P̂ − log S − β_K)² / (2 ψ₁(K)): a tuple over runs of (n_f, n_ch)
    NumPy arrays. Evaluated on the host from `psd_all`, so that every forward evaluation of the search (screening,
    held-out scores, dispersion, residuals) runs the one compiled model PSD: a separate compiled likelihood costs its
    own XLA compilation (docs/performance.md, "Measurements behind design choices")."""
    S = psd_all(theta, prob)
    out = []
    for i, r in enumerate(prob.runs):
        k = float(r.k_eff)
        d = stats.log_residual(np.asarray(r.P), np.asarray(S[i]), np.asarray(prob.floors[i]), stats.log_bias(k))
        out.append(d**2 / (2.0 * stats.log_variance(k)))
    return tuple(out)


def nll_host(theta: dp.Theta, prob: Problem, weights: tuple) -> float:
    """`nll` of one `Theta`, from `nll_terms` (the compiled model PSD, the sum on the host)."""
    terms = nll_terms(theta, prob)
    return float(sum(np.sum(np.asarray(w)[:, None] * t) for w, t in zip(weights, terms)))


def nll_each(thetas, prob: Problem, weights: tuple) -> np.ndarray:
    """`nll` of each `Theta` of a list under the same bin weights, one `nll_host` each (on a few CPU cores a batched
    program compiles far longer than it saves)."""
    return np.asarray([nll_host(th, prob, weights) for th in thetas])


def nll_paired(thetas, prob: Problem, weights: list) -> np.ndarray:
    """`nll` of each `thetas[k]` under its own bin weights `weights[k]`."""
    return np.asarray([nll_host(th, prob, w) for th, w in zip(thetas, weights)])


def _fit_one(z0, mask, prob: Problem, weights: tuple, steps: int):
    """Adam on the raveled `Theta` z0 over the entries where `mask` (raveled) is 1."""
    scale = jnp.maximum(sum(jnp.sum(w) for w in weights), 1.0)
    ref = nll(_unravel(z0, prob), prob, weights)

    def f(u):
        z = jnp.where(mask > 0, z0 + u, z0)
        return (nll(_unravel(z, prob), prob, weights) - ref) / scale

    # Adam with clipped gradients: one value-and-gradient per step keeps the compiled
    # program small; the start comes from the candidate's grid, so a short run refines a good basin.
    opt = optax.chain(optax.clip_by_global_norm(ADAM_CLIP_NORM), optax.adam(ADAM_LR))
    u0 = jnp.zeros_like(z0)
    state = opt.init(u0)
    vg = jax.value_and_grad(f)

    def step(_, carry):
        u, state, best_u, best_v = carry
        value, grad = vg(u)
        grad = jnp.where((mask > 0) & jnp.isfinite(grad), grad, 0.0)
        better = jnp.isfinite(value) & (value < best_v)
        best_u = jnp.where(better, u, best_u)
        best_v = jnp.where(better, value, best_v)
        updates, state = opt.update(grad, state, u)
        u = optax.apply_updates(u, updates)
        return u, state, best_u, best_v

    # `steps` is traced (a while loop): the cross-validation fits and the reported fits share one compiled program
    u, _, best_u, best_v = jax.lax.fori_loop(0, steps, step, (u0, state, u0, jnp.asarray(0.0)))
    z = jnp.where(mask > 0, z0 + best_u, z0)
    return z, ref + best_v * scale


_fit_one_jit = eqx.filter_jit(_fit_one)


def fit(theta0: dp.Theta, mask: dp.Theta, prob: Problem, weights: tuple, steps: int = FIT_STEPS):
    """Adam (optax, gradients clipped to global norm 1) of `theta0` over the entries where the 0/1 `mask` is 1, on the
    bin weights `weights`; the best point of the path is returned. One compiled program per campaign shape serves
    every candidate, fold and start, and both step counts (`steps` is traced).

    The optimiser runs on the raveled `Theta` (`parameters.ravel`) with the mask as a gradient filter: a candidate
    frees single entries of a field, which a leaf-wise filter (`optax.masked`, `eqx.partition`) cannot express.

    **Returns:** `(theta, nll)`: the fitted `Theta` (NumPy leaves) and its negative log-likelihood.
    """
    z, v = _fit_one_jit(dp.ravel(theta0), dp.ravel(mask), prob, weights, jnp.asarray(steps, dtype=jnp.int32))
    return _unravel_host(z, prob), float(v)


@eqx.filter_jit
def _psd_all(z, prob: Problem):
    th = _unravel(z, prob)
    out = [None] * len(prob.runs)
    for g, idx in enumerate(prob.group_index):
        S = _group_psd(th, prob, g)
        for k, i in enumerate(idx):
            out[i] = S[k]
    return tuple(out)


def psd_all(theta: dp.Theta, prob: Problem):
    """Model PSD of every run (tuple of (n_f, n_ch)): the sensor floors of the measurement chain included, the
    numerical floors of the log likelihood excluded. Compiled once per campaign shape, on the raveled `Theta`."""
    return _psd_all(dp.ravel(theta), prob)


def fold_weights(prob: Problem, block: int = 2) -> tuple[tuple, tuple]:
    """Two interleaved folds of bins: blocks of `block` bins alternate between fold A and fold B, so that every
    resonance and every line (the Hann main lobe spans 4 bins) is seen by both folds, while most neighbouring-bin
    correlation stays inside a fold."""
    A, B = [], []
    for r in prob.runs:
        n = r.freqs.shape[0]
        k = (np.arange(n) // block) % 2
        A.append(jnp.asarray((k == 0).astype(np.float64)))
        B.append(jnp.asarray((k == 1).astype(np.float64)))
    return tuple(A), tuple(B)


def all_weights(prob: Problem) -> tuple:
    return tuple(jnp.ones(r.freqs.shape[0]) for r in prob.runs)


def misfit_db(theta: dp.Theta, prob: Problem, weights: tuple | None = None) -> float:
    """RMS over the (weighted) bins of all runs and channels of 10 log10((P̂ + floor)/(S + floor)) [dB]
    (`stats.misfit_db` of the dB residuals; no Welch bias β_K, see `stats`)."""
    S = psd_all(theta, prob)
    d = []
    for i, r in enumerate(prob.runs):
        fl = np.asarray(prob.floors[i])
        d.append(10 * np.log10((np.asarray(r.P) + fl) / (np.asarray(S[i]) + fl)))
    return stats.misfit_db(d, weights, db_per_unit=1.0)
