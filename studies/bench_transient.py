"""Benchmark: 1 s of the full RDU-1 model (all nonlinear elements on, motor noise, all known excitations), output at
20,480 Hz, diffrax vs scipy.integrate.solve_ivp (LSODA with the exact Jacobian, DOP853) on the same vector field at the
same tolerances, in the same process; and a vmap over 16 operating points vs 16 sequential runs (one batch, and two
sub-batches of 8 grouped by speed, which measured slower: see docs/performance.md).

Run: `.venv/bin/python studies/bench_transient.py [--duration S]`. The last line is `ratio: N` (diffrax vs the best
scipy method). Compile time is reported separately and excluded from the ratios.
"""

from __future__ import annotations

import argparse
import copy
import time
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import scipy.integrate

import torsion_jax as tj
from torsion_jax import simulate as S
from torsion_jax.design import design_from_dict

SECTIONS = dict(
    backlash={"mesh1": 2.0e-5, "mesh2": 1.5e-5},
    mesh_variation={"mesh1_depth": 0.15, "mesh1_contact_ratio": 1.6, "mesh2_fourier_cos": [0.05, 0.01]},
    freewheel_law={"twist_rad": [0.0, 0.002, 0.004, 0.008, 0.016], "torque_Nm": [0.0, 1.5, 4.0, 11.0, 30.0]},
    torque_ripple={"orders": [24, 8], "amplitude_Nm": [0.02, 0.01], "phase_rad": [0.0, 1.0]},
)
RTOL, ATOL = 1e-8, 1e-8
FS = 20480.0


def full_model():
    with open(tj.bundled_path("rdu1"), "rb") as fh:
        d = tomllib.load(fh)
    d = copy.deepcopy(d)
    d.update(SECTIONS)
    return design_from_dict(d, "rdu1+nonlinear")


def best_of(fn, n=3):
    best, out = float("inf"), None
    for _ in range(n):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=1.0)
    args = ap.parse_args()
    dur = args.duration
    m = full_model()
    T, rpm = 4.0, 1680.0
    ts = jnp.arange(int(round(dur * FS))) / FS
    ctx = S.make_context(m, T, rpm, dur, seed=0)
    y0 = S.initial_state(m, T, rpm)
    idx = (8, 13)  # rotor and driveshaft speed
    kw = dict(solver="auto", rtol=jnp.asarray(RTOL), atol=jnp.asarray(ATOL), max_steps=2_000_000)

    t = time.perf_counter()
    sol = jax.block_until_ready(S.solve(m, ctx, y0, ts, idx, **kw))
    t_compile = time.perf_counter() - t
    t_dfx, sol = best_of(lambda: S.solve(m, ctx, y0, ts, idx, **kw))
    assert sol.ok, sol.message
    print(
        f"model: RDU-1 + backlash, mesh variation, freewheel table, torque ripple; {dur:g} s at {FS:g} Hz, "
        f"rtol {RTOL:g}, atol {ATOL:g}"
    )
    print(
        f"diffrax FusedDopri8 (unrolled Dopri8, PID, ForwardMode, SaveAt(ts, fn)): "
        f"compile {t_compile:.2f} s, run {t_dfx:.4f} s, "
        f"{int(sol.num_steps)} steps ({int(sol.num_rejected)} rejected)"
    )

    # scipy on the same (jitted) vector field; LSODA gets the exact jitted Jacobian (a stronger baseline)
    pctx = S.prepare_context(m, ctx)
    f = jax.jit(lambda t, y: S.vector_field(t, y, (m, pctx)))
    jac = jax.jit(jax.jacfwd(lambda t, y: S.vector_field(t, y, (m, pctx)), argnums=1))
    fn = lambda t, y: np.asarray(f(t, y))  # noqa: E731
    jn = lambda t, y: np.asarray(jac(t, y))  # noqa: E731
    fn(0.0, np.asarray(y0))
    jn(0.0, np.asarray(y0))
    times = {}
    ref = None
    for meth, extra in (("LSODA", dict(jac=jn)), ("DOP853", {})):
        times[meth] = float("inf")
        for _ in range(2):  # best of 2, like the best of 3 for diffrax (the machine may be shared)
            t = time.perf_counter()
            r = scipy.integrate.solve_ivp(
                fn,
                (0.0, float(ts[-1])),
                np.asarray(y0),
                method=meth,
                t_eval=np.asarray(ts),
                rtol=RTOL,
                atol=ATOL,
                **extra,
            )
            times[meth] = min(times[meth], time.perf_counter() - t)
        assert r.success, r.message
        print(f"scipy {meth}: {times[meth]:.3f} s, nfev {r.nfev}")
        if meth == "DOP853":
            ref = r.y[list(idx)].T
    err = np.max(np.abs(np.asarray(sol.ys) - ref), axis=0)
    fl = np.sqrt(np.mean((ref - ref.mean(axis=0)) ** 2, axis=0))
    print(f"diffrax vs DOP853: max |Δω| = {err.max():.2e} rad/s ({np.max(err / fl):.2e} of the fluctuation RMS)")
    best = min(times, key=times.get)
    ratio = times[best] / t_dfx
    for k, v in times.items():
        print(f"speed-up vs {k}: {v / t_dfx:.1f}x")

    # batch: 16 operating points (torque, speed, seed) in one vmapped solve vs 16 sequential solves
    torques = np.linspace(1.0, 4.0, 16)
    speeds = np.linspace(1200.0, 2400.0, 16)
    ctxs = [
        S.make_context(m, float(a), float(b), dur, seed=i) for i, (a, b) in enumerate(zip(torques, speeds, strict=True))
    ]
    y0s = [S.initial_state(m, float(a), float(b)) for a, b in zip(torques, speeds, strict=True)]
    bctx = S.stack_contexts(ctxs)
    by0 = jnp.stack(y0s)
    t = time.perf_counter()
    jax.block_until_ready(S.solve_batch(m, bctx, by0, ts, idx, **kw))
    t_bcompile = time.perf_counter() - t
    t_batch, bsol = best_of(lambda: S.solve_batch(m, bctx, by0, ts, idx, **kw), n=2)
    assert bsol.ok, bsol.message
    t = time.perf_counter()
    seq = [jax.block_until_ready(S.solve(m, c, y, ts, idx, **kw)) for c, y in zip(ctxs, y0s, strict=True)]
    t_seq = time.perf_counter() - t
    dmax = max(float(jnp.max(jnp.abs(bsol.ys[i] - seq[i].ys))) for i in range(16))
    steps = np.array([int(r.num_steps) for r in seq])
    print(
        f"batch of 16 operating points (vmapped vector field, shared adaptive step, worst-member error norm): "
        f"{int(bsol.num_steps)} steps; sequential members {steps.min()}-{steps.max()} steps (mean {steps.mean():.0f})"
    )
    print(
        f"batch of 16 operating points: vmap {t_batch:.3f} s (compile {t_bcompile:.2f} s), sequential {t_seq:.3f} s, "
        f"batch speed-up {t_seq / t_batch:.1f}x, max |vmap - sequential| = {dmax:.1e} rad/s"
    )
    print(
        f"  per step: batch {t_batch / int(bsol.num_steps) * 1e6:.1f} us for 16 members "
        f"({t_batch / int(bsol.num_steps) / 16 * 1e6:.1f} us per member), sequential "
        f"{t_seq / steps.sum() * 1e6:.1f} us"
    )
    # grouping by expected stiffness: the step count grows with speed (and load, which rises with it here), so two
    # sub-batches of 8 sorted by speed take their own hardest member's step count each
    order = np.argsort(speeds)
    groups = [order[:8], order[8:]]
    gctx = [S.stack_contexts([ctxs[i] for i in g]) for g in groups]
    gy0 = [jnp.stack([y0s[i] for i in g]) for g in groups]
    jax.block_until_ready(S.solve_batch(m, gctx[0], gy0[0], ts, idx, **kw))  # compile (both groups share the shape)
    t_groups, gsol = best_of(
        lambda: [S.solve_batch(m, c, y, ts, idx, **kw) for c, y in zip(gctx, gy0, strict=True)], n=2
    )
    print(
        f"  grouped by speed, 2 sub-batches of 8: {t_groups:.3f} s, steps {[int(g.num_steps) for g in gsol]}, "
        f"speed-up {t_seq / t_groups:.1f}x (vs {t_seq / t_batch:.1f}x for one batch of 16)"
    )
    print(f"best scipy method: {best}")
    print(f"ratio: {ratio:.1f}")


if __name__ == "__main__":
    main()
