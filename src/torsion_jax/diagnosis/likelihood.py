"""The Whittle likelihood of a campaign under the frequency-domain model, and its masked optax Adam fit.

The current model is a `Theta` (`diagnosis.parameters`); a candidate frees some of its entries (a 0/1 `Theta`
mask, applied to the gradient). The compiled programs, the model PSD of every run (`psd_all`) and the fit (`fit`),
take the raveled `Theta` and are compiled once per campaign *shape* (runs, bins, channels) and model structure; the
one compiled fit is called in a Python loop for every candidate, fold and start.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import stats
from ..problem import ADAM_CLIP_NORM, ADAM_LR_DIAGNOSIS
from . import parameters as dp

FIT_STEPS = 50  # Adam steps of a fit whose result is reported (the accepted candidate on the whole campaign), before its polish
CV_STEPS = 20  # Adam steps of the cross-validation fits (from the best grid start; the grid spacing is ~0.15 in log), before their polish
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
        k = (r.freqs.shape[0], r.P.shape[1], r.nperseg, r.out_dofs, r.velocity, r.fine_bins, r.oversample, r.n_avg,
             r.series_share)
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


def fit(theta0: dp.Theta, mask: dp.Theta, prob: Problem, weights: tuple, steps: int = FIT_STEPS, *,
        polish: bool = True):
    """Adam (optax, gradients clipped to global norm 1) of `theta0` over the entries where the 0/1 `mask` is 1, on the
    bin weights `weights`, from whose best point a Gauss–Newton polish (`polish_fit`) converges the fit to its
    stated tolerance. One compiled program per campaign shape serves every candidate, fold and start, and both step
    counts (`steps` is traced); the polish runs the compiled model PSD only.

    The optimiser runs on the raveled `Theta` (`parameters.ravel`) with the mask as a gradient filter: a candidate
    frees single entries of a field, which a leaf-wise filter (`optax.masked`, `eqx.partition`) cannot express.
    Adam alone (`polish=False`) stops where its step count ends: in the flat directions of a weak candidate (a
    freewheel law's reference torque beside the sensor floors) that is not converged, and a start perturbed by 1e-9
    or another XLA threading moved an estimate by 0.4 of its standard error.

    **Returns:** `(theta, nll)`: the fitted `Theta` (NumPy leaves) and its negative log-likelihood.
    """
    z, v = _fit_one_jit(dp.ravel(theta0), dp.ravel(mask), prob, weights, jnp.asarray(steps, dtype=jnp.int32))
    th, v = _unravel_host(z, prob), float(v)
    if polish:
        th, v, _ = polish_fit(th, mask, prob, weights)
    return th, v


# --- the Gauss–Newton polish ---------------------------------------------------------------------------------------
# The stated tolerance of every fit: the Gauss–Newton decrement ½ gᵀ H⁻¹ g (the decrease of the negative
# log-likelihood still to be had, in nats) below `POLISH_TOL`. First principles: a statistic of the search is
# 2 Δnll / (c_bins φ) with c_bins φ ≥ 1, so 1e-3 nats moves none by more than 0.002 against thresholds of 10 and
# more, and leaves each fitted entry within √(2 · 1e-3) ≈ 0.045 of its standard error from the optimum.
POLISH_TOL = 1e-3
POLISH_MAX_ITER = 80  # Levenberg iterations at most: 1–4 from a fold fit's Adam point on the calibration units, 7–12 for
# the ripple and stiffness-variation candidates, 16 on a large-misfit run (RDU-1's first steady run, light load, 450
# nats from its optimum after 20 Adam steps) before the diagnosis saw narrow modes through the Welch kernel, 51 on that
# run since (2026-12-24; the cap was 30, and tests/test_polish.py failed on it): with large residuals Gauss–Newton
# converges linearly, not quadratically
POLISH_RCOND = 1e-8  # eigen-directions of H below this fraction of its largest are not determined by the data: left alone
FD_STEP = 1e-4  # central-difference step of the Jacobian on the raveled Theta (log factors, amplitudes: O(1) entries)


def standardised_residuals(z_flat, prob: Problem, like: dp.Theta, weights: tuple | None = None) -> np.ndarray:
    """r = √w · d/√ψ₁(K) of every bin and channel of every run, flattened (d the bias-corrected log residual of
    `nll`): nll = ½ Σ r² exactly. From the compiled model PSD (`psd_all`) of the raveled `Theta` `z_flat`
    (shaped like `like`); `weights` None: every bin at weight 1."""
    S = psd_all(dp.unravel(jnp.asarray(z_flat), like), prob)
    out = []
    for i, r in enumerate(prob.runs):
        k = float(r.k_eff)
        d = stats.log_residual(np.asarray(r.P), np.asarray(S[i]), np.asarray(prob.floors[i]), stats.log_bias(k))
        d = d / np.sqrt(stats.log_variance(k))
        if weights is not None:
            d = np.sqrt(np.asarray(weights[i], dtype=np.float64))[:, None] * d
        out.append(d.ravel())
    return np.concatenate(out)


def _floor_columns(like: dp.Theta, prob: Problem) -> dict:
    """{raveled position of a sensor floor entry: the positions of its residuals in `standardised_residuals`}. A
    floor (run r, channel c) changes that run's channel only, so all floors share one pair of evaluations in
    `jacobian` (a Curtis–Powell–Reid grouping of columns with disjoint supports)."""
    lf = np.asarray(like.log_floor)
    if lf.size == 0:
        return {}
    pos = np.flatnonzero(np.asarray(dp.ravel(dp.mask(like, fields=("log_floor",)))) > 0)
    offsets, out = [0], {}
    for r in prob.runs:
        offsets.append(offsets[-1] + r.P.shape[0] * r.P.shape[1])
    for k, j in enumerate(pos):
        ri, c = divmod(k, lf.shape[1])
        if ri < len(prob.runs) and c < prob.runs[ri].P.shape[1]:
            n_f, n_c = prob.runs[ri].P.shape
            out[int(j)] = offsets[ri] + np.arange(n_f) * n_c + c
        else:
            out[int(j)] = np.zeros(0, dtype=int)  # a padded channel: no residual depends on it
    return out


def jacobian(z_flat, index, prob: Problem, like: dp.Theta, weights: tuple | None = None) -> np.ndarray:
    """∂r/∂z of `standardised_residuals` over the raveled entries `index`, (n_bins·n_ch, len(index)), by central
    differences of step `FD_STEP` (no program beyond the model PSD is compiled); the sensor floors among them share
    one pair of evaluations (`_floor_columns`). Where a residual is not finite at either side (an entry at the edge
    of the model's domain), its derivative is taken as zero: that bin gives the direction no information."""
    z_flat = np.asarray(z_flat, dtype=np.float64)
    floors = _floor_columns(dp.host(like), prob)

    def diff(e):
        c = (standardised_residuals(z_flat + e, prob, like, weights)
             - standardised_residuals(z_flat - e, prob, like, weights)) / (2 * FD_STEP)
        return np.where(np.isfinite(c), c, 0.0)

    cols = {}
    grouped = [int(j) for j in index if int(j) in floors]
    if grouped:
        e = np.zeros_like(z_flat)
        e[grouped] = FD_STEP
        c = diff(e)
        for j in grouped:
            col = np.zeros_like(c)
            col[floors[j]] = c[floors[j]]
            cols[j] = col
    for j in index:
        if int(j) not in cols:
            e = np.zeros_like(z_flat)
            e[j] = FD_STEP
            cols[int(j)] = diff(e)
    return np.stack([cols[int(j)] for j in index], axis=1)


def polish_fit(theta: dp.Theta, mask: dp.Theta, prob: Problem, weights: tuple, *, tol: float = POLISH_TOL,
               max_iter: int = POLISH_MAX_ITER):
    """Levenberg (isotropic damping in the eigenbasis of H) on nll = ½ Σ r² (`standardised_residuals`) over the
    entries where `mask` is 1, from `theta`, to the decrement ½ gᵀ H⁻¹ g < `tol` (g = Jᵀr, H = JᵀJ, the Gauss–Newton
    Hessian, `jacobian`). Each step solves (H + μ λ_max) δ = −g in the eigenbasis of H (Levenberg; directions the data do not determine, eigenvalues
    below `POLISH_RCOND` of the largest λ_max, are left alone), is kept only where the likelihood falls, and μ adapts
    (÷4 kept, ×8 rejected). A point that is not finite is returned unchanged.

    **Returns:** `(theta, nll, info)` with info {"iterations", "decrement", "converged"}."""
    like = dp.host(theta)
    z = np.asarray(dp.ravel(like), dtype=np.float64)
    index = np.flatnonzero(np.asarray(dp.ravel(dp.host(mask))) > 0)
    r = standardised_residuals(z, prob, like, weights)
    f = 0.5 * float(r @ r)
    info = {"iterations": 0, "decrement": math.inf, "converged": False}
    if not np.isfinite(f) or index.size == 0:
        return like, f, info | {"converged": index.size == 0}
    mu = 1e-3
    for it in range(max_iter):
        J = jacobian(z, index, prob, like, weights)
        g, H = J.T @ r, J.T @ J
        w, V = np.linalg.eigh(H)
        w_max = max(float(w[-1]), 1e-300)
        keep = w > POLISH_RCOND * w_max
        w, V = w[keep], V[:, keep]
        gv = V.T @ g
        dec = 0.5 * float(np.sum(gv**2 / w))
        info = {"iterations": it, "decrement": dec, "converged": dec < tol}
        if dec < tol:
            break
        for _ in range(10):  # Levenberg: a damped step until the likelihood falls
            zt = z.copy()
            zt[index] -= V @ (gv / (w + mu * w_max))
            rt = standardised_residuals(zt, prob, like, weights)
            ft = 0.5 * float(rt @ rt)
            if np.isfinite(ft) and ft < f:
                z, r, f, mu = zt, rt, ft, max(mu / 4.0, 1e-12)
                break
            mu *= 8.0
        else:
            break  # no damped step lowers the likelihood: the point is the optimum to rounding
    else:
        info["iterations"] = max_iter
    return _unravel_host(z, prob), f, info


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


def _db_residuals(theta: dp.Theta, prob: Problem) -> list:
    """10 log10((P̂ + floor)/(S + floor)) [dB] per run, (n_f, n_ch) (no Welch bias β_K, see `stats`)."""
    S = psd_all(theta, prob)
    d = []
    for i, r in enumerate(prob.runs):
        fl = np.asarray(prob.floors[i])
        d.append(10 * np.log10((np.asarray(r.P) + fl) / (np.asarray(S[i]) + fl)))
    return d


def misfit_db(theta: dp.Theta, prob: Problem, weights: tuple | None = None) -> float:
    """RMS over the (weighted) bins of all runs and channels of 10 log10((P̂ + floor)/(S + floor)) [dB]
    (`stats.misfit_db` of the dB residuals; no Welch bias β_K, see `stats`)."""
    return stats.misfit_db(_db_residuals(theta, prob), weights, db_per_unit=1.0)


def held_out_misfit(theta: dp.Theta, prob: Problem, weights: tuple) -> tuple[float, float, np.ndarray]:
    """(`misfit_db` [dB], Σ over the weighted bins of every run and channel of the squared dB residual [dB²], the
    same sum per run (n_runs,)) from one evaluation of the model: the sum is the one whose mean `misfit_db` is the
    root of; a difference of two such sums on the same bins is what a candidate removes, independent of the bins
    where neither model changes (`search.MIN_SIZE_DB2`), and its parts per run where it removes it."""
    d = _db_residuals(theta, prob)
    runs = np.asarray([float(np.sum(np.asarray(w)[:, None] * x**2)) for x, w in zip(d, weights, strict=True)])
    return stats.misfit_db(d, weights, db_per_unit=1.0), float(runs.sum()), runs


def n_series(prob: Problem) -> float:
    """The number of measured series of the problem: Σ over its runs of their channels, a run-up's segments counted
    as the one record they are parts of (`RunData.series_share`)."""
    return float(sum(np.asarray(r.P).shape[1] * r.series_share for r in prob.runs))
