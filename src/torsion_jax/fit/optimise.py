"""The fit's optimisers, in the order a fit runs them: the robust start (peaks picked and matched to the model's
modes, Levenberg–Marquardt of the eigenfrequencies onto them), the adam multi-start, L-BFGS and the Gauss–Newton
finish.

**Robust start** (a spectral loss has little gradient when peaks do not overlap, docs/physics.md §5): (1) peaks are
picked in the measured spectra and in the initial model's spectra (`pick_peaks`); each model peak is assigned to the
tangent mode it belongs to (nearest eigenfrequency), modes are matched to measured peaks per channel by an
order-preserving assignment (`match_modes_to_peaks`); (2) a few Levenberg–Marquardt steps move the model
eigenfrequencies onto the matched peaks (`peak_levenberg`); (3) an adam phase (with `clip_by_global_norm`) on the
spectral loss plus an annealed peak-frequency term and, optionally, a 1-D Wasserstein distance between normalised
spectra, from several initial guesses in turn (`start_points`: the peak-matched start, the initial model, and
log-normal perturbations; `adam_multistart`); (4) L-BFGS (`optax.lbfgs`, zoom line search) from the best start, on
the spectral loss alone, until the loss change and the gradient are small (`lbfgs_phase`); (5) Gauss–Newton steps on
the residuals in the directions the data determine, until the Gauss–Newton model predicts less than `ftol` nats left
(`gauss_newton_finish`: L-BFGS's own end depends on rounding in long valleys of the loss).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import freqresp as fr
from ..problem import FitOptions, RunSpectra, array_shapes, model_psd, program, runs_program
from ..spectra import parabolic_peak
from .objective import Objective, model_with, objective_program, residuals_and_jacobian


# --- robust start: peaks, matching, Wasserstein ---------------------------------------------------------------------


def pick_peaks(f, P, prominence_db: float = 6.0):
    """Peaks of a PSD: (frequency [Hz], level [dB], prominence [dB]), every local maximum of the dB spectrum of at
    least `prominence_db` (`scipy.signal.find_peaks`), placed by the parabola through three dB bins
    (`spectra.parabolic_peak`).

    Not `spectra.find_peaks`, which leaves out peaks in the first two and the last two bins (DC and Nyquist of a
    whole spectrum; here the band's edges are ordinary bins): it would pick different peaks near the band's edges."""
    from scipy.signal import find_peaks

    L = 10.0 * np.log10(np.maximum(np.asarray(P, float), 1e-300))
    idx, props = find_peaks(L, prominence=prominence_db)
    out = []
    for i, prom in zip(idx, props["prominences"]):
        if 0 < i < len(L) - 1:
            p, level = parabolic_peak(L, int(i))
            fi = f[i] + p * (f[i + 1] - f[i])
            out.append((float(fi), float(level), float(prom)))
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


def _peak_term(model, names, idx: tuple, logt, T0, theta):
    """Mean squared log distance of the eigenfrequencies `idx` at θ from their matched peaks exp(`logt`)."""
    f = fr.tangent_modes(model_with(model, names, theta), T0)[0]
    return jnp.mean((jnp.log(f[jnp.asarray(idx)]) - logt) ** 2)


def peak_levenberg(model, names, theta0, targets, T0, iters: int = 6):
    """A few Levenberg–Marquardt steps of the eigenfrequencies onto the matched peaks (damped toward θ₀)."""
    if not targets:
        return np.asarray(theta0), 0
    idx = np.asarray(sorted(targets))
    logt = np.log([targets[i] for i in idx])
    dyn, static = eqx.partition(model, eqx.is_array)

    def rj_of(theta, arrays, T):
        mdl = eqx.combine(arrays, static)
        return residuals_and_jacobian(lambda th: jnp.log(fr.tangent_modes(model_with(mdl, names, th), T)[0][idx]))(
            theta)

    key = ("peak-levenberg", static, array_shapes(dyn), tuple(names), tuple(idx.tolist()))
    rj = program(key, rj_of)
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


def start_points(obj, theta_pk, theta0, chain0, options: FitOptions):
    """The adam starts (`options.n_starts`): the peak-matched point, the design, then the peak-matched point perturbed
    by `options.start_spread` (seeded); the measurement chain of each at its design fit."""
    S = max(1, int(options.n_starts))
    rng = np.random.default_rng(options.seed)
    starts = [theta_pk, theta0][:S]
    while len(starts) < S:
        starts.append(theta_pk + options.start_spread * rng.standard_normal(theta0.shape))
    return jnp.asarray(np.stack([obj.join(t, chain0) for t in starts]))


# --- adam, L-BFGS ---------------------------------------------------------------------------------------------------


def _progress(total, enabled, desc):
    """The package's progress display (`progress.Progress`: a bar on a terminal, periodic lines elsewhere)."""
    from ..progress import Progress

    return Progress(desc, total=total, unit="step", quiet=None if enabled else True)


def value_and_grad_program(obj: Objective, targets, T0):
    """The one compiled loss program of a fit: (x, w) ↦ (L(x), ∇L(x)) with L = the loss + prior + w × the
    robust-start terms (peak frequencies at the operating point T0, optional Wasserstein). Every adam start runs on
    it, w annealed from 1 to 0, and the starts' final losses are read from it at w = 0 (the L-BFGS loop has its own
    program, `lbfgs_phase`). The matched peaks and T0 are arguments; which modes are matched shapes the program."""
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

    prog = objective_program("loss", obj, (options.peak_weight, options.wasserstein_weight, idx), make)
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


def adam_multistart(obj: Objective, starts, value_and_grad, options: FitOptions):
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


def lbfgs_phase(obj: Objective, theta, options: FitOptions, trace=None, t_start=0.0):
    """L-BFGS on the spectral loss (+ prior), in jit-compiled chunks of steps (a while_loop with the convergence test
    on device); the host loop only drives the progress bar. The compiled chunk is kept with the objective's programs
    (`problem.program`). **Returns:** (parameters, loss history, loss evaluations, converged); appends (time since
    `t_start`, loss) per chunk to `trace`.

    The loop is compiled with the loss in it (the zoom line search evaluates it inside the loop): a separate program
    from the adam phase's. Three ways of running L-BFGS on the adam phase's program instead were measured, and save
    most of that compilation: optax's `scale_by_lbfgs` direction with SciPy's strong-Wolfe search, SciPy's L-BFGS-B,
    and this very loop with the loss as a host callback (`jax.pure_callback`, the program's gradient through
    `jax.custom_vjp`). On the synthetic 3-run unit of `tests/test_fit.py` all three stopped at a higher loss than this
    loop, with `stiffness.mesh1` further from the truth (the figures: docs/performance.md, "Measurements behind
    design choices"). The stopping test (3 small changes in a row) ends in a long valley of the loss where
    the point it ends at depends on rounding; until a test that sees the valley (the Gauss–Newton model of the
    residuals over every direction, tried: it then follows `damping.mesh2` to 0) was settled, the loop that reaches the
    lower loss stayed; the fit now ends with Gauss–Newton steps restricted to the directions the data determine
    (`gauss_newton_finish`), which take those ends to one point."""
    lbfgs = optax.lbfgs()
    lchunk = 10
    # `ftol` nats of the log-likelihood in units of the loss (mean squared log residual): 2ψ₁(K)/n_eff per nat
    ftol, gtol = float(options.ftol) * 2.0 * obj.sigma0_sq / obj.n_eff, float(options.gtol)

    def make(o: Objective):
        return functools.partial(_lbfgs_chunk, lbfgs, o.total, lchunk, gtol)

    lbfgs_chunk = objective_program("lbfgs", obj, (lchunk, gtol), make)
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


# --- the Gauss–Newton finish ----------------------------------------------------------------------------------------


GN_FINISH_JACOBIANS = 4  # at most this many Jacobians in the Gauss–Newton finish
GN_FINISH_HALVINGS = 6  # a step is halved at most this many times


@dataclass
class Finish:
    x: np.ndarray
    r: np.ndarray  # the residuals at x (data only)
    J: np.ndarray  # their Jacobian at x
    loss: float  # the loss + prior at x
    steps: int = 0  # accepted steps
    n_evals: int = 1  # loss evaluations + Jacobians
    gain_left: float = float("nan")  # the Gauss–Newton model's predicted gain left at x [nats]
    converged: bool = False


def gauss_newton_finish(obj: Objective, rj, loss_and_grad, x, options: FitOptions) -> Finish:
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
    out = Finish(x=x, r=r, J=J, loss=float("nan"))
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
        # the Laplace standard error along each eigenvector is 1/√(a/(σ² c)) (`laplace_covariance`)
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
