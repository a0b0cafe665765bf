"""Benchmark (issue 4): fit all 7 stiffnesses and 7 dampings of RDU-1 to the bundled 4-run campaign.

The bundled `rdu1/campaign` holds 4 steady runs and a ramp-up; the ramp is skipped by `prepare_runs` with its
stated reason, so one parameter set (14 values, fitted as θ = ln p) is fitted to the 4 steady runs at once.
Compared in the same process, on the same prepared runs, the same residual vector and the same start
θ₀ = ln(design values):
  (a) `torsion_jax.fit.fit` with default `FitOptions` (peak matching, Levenberg–Marquardt on the
      eigenfrequencies, vmapped adam over 4 starts, L-BFGS), wall time *including* all compilation;
  (b) `scipy.optimize.least_squares(method="trf", jac="2-point")` on the residual vector
      `Objective.residuals`, which is jit-compiled once with `jax.jit` (AOT: `lower().compile()`, as `fit` does).
      So the baseline gets a compiled residual; only its Jacobian is finite-difference (P + 1 residual calls per
      Jacobian). Default ftol/xtol/gtol 1e-8, `max_nfev` capped so that it ends; residual calls are counted
      exactly by a wrapper.
The ratio is conservative: the baseline's time excludes the one-off compile of its residual (printed apart),
ours includes every compile.

    .venv/bin/python studies/bench_fit.py [--max-nfev N] [--quick]

`--quick`: only the first 2 steady runs and `max_nfev` 300 (a smoke run; not the issue's setup).
Last line: `ratio: N` = scipy wall time / torsion-jax fit wall time (cold: compile included); the line before it
gives the same ratio for a second fit in the same process (warm, nothing compiled: the fit keeps its programs); a third fit from another start model on newly prepared runs
shows that a fit of the same structure compiles nothing either. Neither
optimiser converges on this campaign (sloppy damping directions: the fit ends at its 150 L-BFGS steps, SciPy on
`xtol`, at a worse optimum), so the bench also prints the time each needs to reach the baseline's final loss
(`FitResult.loss_trace`) and that ratio.

Uses `torsion_jax.fit.log_parameters`, `torsion_jax.fit.Objective` and `torsion_jax.problem.misfit_from_residuals`
(re-exported by `torsion_jax.fit`) because the baseline must see exactly the loss the fit sees.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize as so

from torsion_jax import fit as tf
from torsion_jax.cli import expand_measurement_args
from torsion_jax.measurement import read_measurement, resolve_design_for


def timed_fit(label, model, runs, names, opts):
    """`tf.fit` on prepared runs, timed; prints its wall time, evaluations, misfit, convergence and phases."""
    t = time.perf_counter()
    res = tf.fit(model, None, names, opts, runs=runs)
    wall = time.perf_counter() - t
    print(f"{label}: {wall:.1f} s wall (FitResult.wall_s {res.wall_s:.1f} s), {res.n_loss_evals} loss(+gradient) "
          f"evaluations, misfit {res.misfit_after_db:.3f} dB, converged: {res.converged}")
    print("  phases [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in res.phases.items()))
    return res, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-nfev", type=int, default=3000, help="cap on least_squares residual evaluations")
    ap.add_argument("--quick", action="store_true", help="2 runs, max_nfev 300 (smoke run)")
    args = ap.parse_args()
    max_nfev = 300 if args.quick else args.max_nfev

    paths = expand_measurement_args(["rdu1/campaign"])
    meas = [read_measurement(p) for p in paths]
    model = resolve_design_for(meas, "rdu1")
    opts = tf.FitOptions(progress=False)
    t = time.perf_counter()
    runs, skipped = tf.prepare_runs(model, meas, opts)
    prep_s = time.perf_counter() - t
    if args.quick:
        runs = runs[:2]
    names = tf.expand_params(model, ["stiffness.*", "damping.*"])
    P = len(names)
    n_res = int(sum(r.psd.size for r in runs))
    print(f"runs: {len(runs)} steady ({', '.join(r.name for r in runs)}); skipped: {len(skipped)}")
    for s in skipped:
        print(f"  skipped: {s}")
    print(f"parameters: {P} ({', '.join(names)})")
    print(f"residuals: {n_res}; prepare_runs (Welch of the records, not in either time): {prep_s:.2f} s")

    # (a) torsion-jax fit, compile-inclusive
    res, wall_ours = timed_fit("torsion-jax fit", model, runs, names, opts)
    # (a') the same fit again in this process (warm: what a second fit of the same shapes costs)
    res_w, wall_warm = timed_fit("torsion-jax fit, second call (warm)", model, runs, names, opts)
    # (a'') another fit of the same structure: the runs prepared anew (other objects) and another start model (the
    # design's stiffnesses ×0.95): the programs take the numbers as arguments, so this compiles nothing either
    other = tf.set_params(model, {n: 0.95 * float(tf.get_param(model, n)) for n in names if n.startswith("stiffness.")})
    runs_o = tf.prepare_runs(model, meas, opts)[0][: len(runs)]
    res_o, wall_other = timed_fit("torsion-jax fit, another start model and new run objects (same structure)", other,
                                  runs_o, names, opts)

    # (b) scipy least_squares, 2-point finite-difference Jacobian, on the jit-compiled residual
    obj = tf.Objective(model, names, runs, tf.log_parameters(model, names), opts)
    # the same vector as the fit's: unit parameters and the measurement chain, from the same nuisance-only start
    chain0 = tf.fit_measurement_chain(model, runs, opts) if opts.measurement_chain else None
    theta0 = obj.join(obj.theta0, chain0)
    t = time.perf_counter()
    res_c = jax.jit(obj.residuals).lower(jnp.asarray(theta0)).compile()
    r0 = np.asarray(res_c(jnp.asarray(theta0)))
    compile_sp = time.perf_counter() - t
    calls = [0]

    def fun(theta):
        calls[0] += 1
        return np.asarray(res_c(jnp.asarray(theta)))

    t = time.perf_counter()
    sp = so.least_squares(fun, theta0, method="trf", jac="2-point", ftol=1e-8, xtol=1e-8, gtol=1e-8,
                          max_nfev=max_nfev)
    wall_sp = time.perf_counter() - t
    sp_before = tf.misfit_from_residuals(runs, r0)[0]
    sp_after = tf.misfit_from_residuals(runs, sp.fun)[0]
    print(f"scipy least_squares (trf, 2-point FD Jacobian, jit-compiled residual): {wall_sp:.1f} s wall "
          f"(+ {compile_sp:.1f} s one-off residual compile, not counted), {calls[0]} residual evaluations "
          f"(nfev {sp.nfev}, njev {sp.njev}), status {sp.status}: {sp.message}")

    # agreement of the two optima (ln p)
    d = np.abs(np.log(res.fitted) - sp.x[: len(names)])
    print(f"max |ln p_torsion-jax - ln p_scipy| = {d.max():.3f} ({names[int(np.argmax(d))]}); "
          f"loss mean r^2: torsion-jax "
          f"{float(np.mean(np.asarray(res_c(jnp.asarray(obj.join(np.log(res.fitted), res.chain))))**2)):.5f}, "
          f"scipy {float(np.mean(sp.fun**2)):.5f}")

    # time to the baseline's final loss: neither optimiser converges in the campaign's sloppy damping directions
    # (the fit runs out of L-BFGS steps, SciPy stops on `xtol`), so the wall times compare different end points;
    # this compares the time each needs to reach the same loss (the baseline's end)
    sp_loss = float(np.mean(sp.fun**2))

    def time_to(result):
        hit = [t for t, f in result.loss_trace if f <= sp_loss]
        return hit[0] if hit else float("nan")

    tt_cold, tt_warm = time_to(res), time_to(res_w)
    print(f"time to the baseline's final loss {sp_loss:.5f}: torsion-jax {tt_cold:.1f} s cold, {tt_warm:.1f} s warm; "
          f"scipy {wall_sp:.1f} s")

    print()
    print(f"{'method':<44} {'wall s':>8} {'evals':>8}   misfit before -> after [dB]")
    print(f"{'torsion-jax fit (compile incl.)':<44} {wall_ours:8.1f} {res.n_loss_evals:8d}   "
          f"{res.misfit_before_db:.3f} -> {res.misfit_after_db:.3f}")
    print(f"{'torsion-jax fit, second call (warm)':<44} {wall_warm:8.1f} {res_w.n_loss_evals:8d}   "
          f"{res_w.misfit_before_db:.3f} -> {res_w.misfit_after_db:.3f}")
    print(f"{'torsion-jax fit, same structure, other start':<44} {wall_other:8.1f} {res_o.n_loss_evals:8d}   "
          f"{res_o.misfit_before_db:.3f} -> {res_o.misfit_after_db:.3f}")
    print(f"{'scipy least_squares trf 2-point (jit resid.)':<44} {wall_sp:8.1f} {calls[0]:8d}   "
          f"{sp_before:.3f} -> {sp_after:.3f}")
    print(f"target: torsion-jax fit under 60 s on this 2-core machine: "
          f"{'met' if wall_ours < 60 else 'NOT met'} ({wall_ours:.1f} s)")
    print(f"ratio to the baseline's loss: {wall_sp / tt_cold:.2f} cold, {wall_sp / tt_warm:.2f} warm")
    print(f"ratio warm: {wall_sp / wall_warm:.2f} (target 3)")
    print(f"ratio: {wall_sp / wall_ours:.2f}")


if __name__ == "__main__":
    main()
