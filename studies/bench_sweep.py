"""Benchmark: batched design sweep vs a SciPy loop, NumPy's batched eigh and OpenTorsion, in one process.

Work per design: the 7 elastic eigenfrequencies, the full normalised sensitivity Jacobian ∂ln f/∂ln p (7 × 15, the
8 inertias and 7 stiffnesses) and the resonance margins to every excitation order over the speed range
(`min_margin_pct` and per-mode margins). Designs: the RDU-1 design with all 15 inertias and stiffnesses drawn
uniformly within ±25 % (`torsion_jax.sweep.sample_designs`, method random).

- batched: `torsion_jax.sweep.DesignEvaluator` (jit + vmap, `batched.batched_modes_soa_fs` for the 8-DOF chain), chunks
  of `--chunk` designs, results copied back to host memory, over all `--designs` designs;
- SciPy loop: per design `scipy.linalg.eigh(C, M)`, closed-form sensitivities, NumPy margins, over `--subset`
  designs, extrapolated per design;
- NumPy batched: `numpy.linalg.eigh` of the stacked reduced matrices M^-1/2 C M^-1/2, over all designs;
- OpenTorsion: `opentorsion.Assembly.modal_analysis()` (eigenfrequencies only — it has no sensitivities) of the
  chain referred to the rotor shaft (exact congruence: J_j u_j², k_e (r_a u_a)², u the rigid-body speed ratios),
  over the subset.

Prints throughput [designs/s] of each, the agreement of the results, peak resident memory, and last `ratio: N` = batched
throughput / SciPy-loop throughput.

    python studies/bench_sweep.py [--designs 100000] [--subset 2000] [--chunk 2048] [--repeats 3]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import scipy.linalg

import torsion_jax as tj
from torsion_jax import sweep as sw

NAMES = tuple(tj.param_names(tj.load_design("rdu1"), ("inertia", "stiffness")))


def _radii(model):
    return np.array([float(tj.get_param(model, f"radius.{k}")) for k in
                     ("pinion1", "wheel1", "pinion2", "wheel2", "chainring", "sprocket")])


def _coupling(r):
    G = np.zeros((7, 8))
    ga = [1, r[0], 1, r[2], 1, 1, r[4]]
    gb = [1, r[1], 1, r[3], 1, 1, r[5]]
    for e in range(7):
        G[e, e], G[e, e + 1] = ga[e], -gb[e]
    return G


def scipy_loop(values, r, orders, lo, hi):
    G = _coupling(r)
    n = values.shape[0]
    freq = np.empty((n, 7))
    sens = np.empty((n, 7, 15))
    mmin = np.empty(n)
    for b in range(n):
        J, k = values[b, :8], values[b, 8:]
        M = np.diag(J)
        C = G.T @ (k[:, None] * G)
        lam, V = scipy.linalg.eigh(C, M)  # M-normalised vectors
        lam, V = lam[1:], V[:, 1:]
        freq[b] = np.sqrt(lam) / (2 * np.pi)
        gv = G @ V
        sens[b, :, 8:] = (k[:, None] * gv**2 / (2 * lam[None, :])).T
        sens[b, :, :8] = (-0.5 * J[:, None] * V**2).T
        f = freq[b][:, None]
        d = np.maximum(np.maximum(orders[None] * lo - f, f - orders[None] * hi), 0.0)
        mmin[b] = (100 * d / f).min()
    return freq, sens, mmin


def numpy_batched(values, r, orders, lo, hi, chunk):
    G = _coupling(r)
    out_f, out_s, out_m = [], [], []
    for s in range(0, values.shape[0], chunk):
        v = values[s:s + chunk]
        J, k = v[:, :8], v[:, 8:]
        Gs = G[None] / np.sqrt(J)[:, None, :]
        A = np.einsum("ei,be,ej->bij", G, k, G) / np.sqrt(J[:, :, None] * J[:, None, :])
        lam, Y = np.linalg.eigh(A)
        lam, Y = lam[:, 1:], Y[:, :, 1:]
        V = Y / np.sqrt(J)[:, :, None]
        gv = np.einsum("ei,bim->bem", G, V)
        s_k = k[:, None, :] * np.swapaxes(gv, 1, 2) ** 2 / (2 * lam[:, :, None])
        s_j = -0.5 * J[:, None, :] * np.swapaxes(V, 1, 2) ** 2
        f = np.sqrt(lam) / (2 * np.pi)
        d = np.maximum(np.maximum(orders * lo - f[..., None], f[..., None] - orders * hi), 0.0)
        out_f.append(f)
        out_s.append(np.concatenate([s_j, s_k], axis=-1))
        out_m.append((100 * d / f[..., None]).min(axis=(1, 2)))
        del Gs
    return np.concatenate(out_f), np.concatenate(out_s), np.concatenate(out_m)


def opentorsion_loop(values, r):
    import opentorsion as ot

    u = np.array([1.0, 1.0, r[0] / r[1], r[0] / r[1], r[0] / r[1] * r[2] / r[3], r[0] / r[1] * r[2] / r[3],
                  r[0] / r[1] * r[2] / r[3], r[0] / r[1] * r[2] / r[3] * r[4] / r[5]])
    ga = np.array([1, r[0], 1, r[2], 1, 1, r[4]])
    out = np.empty((values.shape[0], 7))
    for b in range(values.shape[0]):
        J, k = values[b, :8], values[b, 8:]
        Jeq = J * u**2
        keq = k * (ga * u[:-1]) ** 2
        shafts = [ot.Shaft(e, e + 1, None, None, k=keq[e], I=0.0) for e in range(7)]
        disks = [ot.Disk(j, Jeq[j]) for j in range(8)]
        asm = ot.Assembly(shafts, disk_elements=disks)
        wn, _, _ = asm.modal_analysis()
        w = np.sort(np.abs(np.asarray(wn)))
        # each undamped frequency appears as a ± pair in the state-space form; keep one of each, drop the rigid mode
        w = w[::2] if len(w) == 16 else w
        out[b] = np.sort(w)[-7:] / (2 * np.pi)
    return out


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description="batched design sweep benchmark")
    ap.add_argument("--designs", type=int, default=100_000)
    ap.add_argument("--subset", type=int, default=2_000)
    ap.add_argument("--chunk", type=int, default=2048, help="designs per batch (2048 measured fastest on 2 CPU cores)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions of the batched run (best kept)")
    a = ap.parse_args(argv)
    model = tj.load_design("rdu1")
    rpm = sw.parse_rpm(None, model)
    lo, hi = rpm[0] / 60.0, rpm[1] / 60.0
    orders = np.array([o.order for o in sw.excitation_orders(model)])
    r = _radii(model)
    nominal = np.array([float(tj.get_param(model, n)) for n in NAMES])
    ranges = [sw.ParamRange(n, 0.75 * v, 1.25 * v) for n, v in zip(NAMES, nominal, strict=True)]
    values = sw.sample_designs(ranges, a.designs, "random", seed=0)
    sub = values[: a.subset]
    print(f"designs: {a.designs}, subset for the loops: {a.subset}, {len(orders)} orders, rotor "
          f"{rpm[0]:.0f}-{rpm[1]:.0f} rpm, chunk {a.chunk}")

    # The baselines run first: after a JAX computation XLA's CPU worker threads keep spinning for a while, and on 2
    # cores that slows a following single-threaded NumPy/SciPy loop by up to 10x (measured), which would flatter
    # the ratio.
    # --- SciPy loop -------------------------------------------------------------------------------------------------
    t = time.perf_counter()
    fs_, ss_, ms_ = scipy_loop(sub, r, orders, lo, hi)
    dt = time.perf_counter() - t
    thr_s = a.subset / dt
    print(f"SciPy loop (eigh(C, M)) : {thr_s:12,.0f} designs/s  ({dt:.3f} s for {a.subset}, extrapolated)")

    # --- NumPy batched eigh -------------------------------------------------------------------------------------------
    t = time.perf_counter()
    fn_, sn_, mn_ = numpy_batched(values, r, orders, lo, hi, a.chunk)
    dt = time.perf_counter() - t
    thr_n = a.designs / dt
    print(f"NumPy batched eigh      : {thr_n:12,.0f} designs/s  ({dt:.3f} s for {a.designs})")

    # --- OpenTorsion --------------------------------------------------------------------------------------------------
    n_ot = a.subset
    t = time.perf_counter()
    fo_ = opentorsion_loop(sub[:n_ot], r)
    dt = time.perf_counter() - t
    thr_o = n_ot / dt
    print(f"OpenTorsion modal (f only): {thr_o:10,.0f} designs/s  ({dt:.3f} s for {n_ot})")

    # --- batched (jit + vmap) -------------------------------------------------------------------------------------
    import jax
    import jax.numpy as jnp

    ev = sw.DesignEvaluator(model, sw.SweepConfig(NAMES, rpm, sensitivities=True, track=False))

    split = {}

    def run_batched():
        # results land in preallocated host arrays, design axis last (the evaluator's layout), as the loops fill theirs
        t_in = t_dev = t_out = 0.0
        fs, ss, ms = np.empty((7, a.designs)), np.empty((15, 7, a.designs)), np.empty(a.designs)
        for s in range(0, a.designs, a.chunk):
            t0 = time.perf_counter()
            v = values[s:s + a.chunk]
            n = v.shape[0]
            if n < a.chunk:  # pad the last chunk: one compiled shape
                v = np.concatenate([v, np.repeat(v[-1:], a.chunk - n, axis=0)])
            vj = jnp.asarray(v)
            t1 = time.perf_counter()
            out = jax.block_until_ready(ev.raw(vj))
            t2 = time.perf_counter()
            fs[:, s:s + n] = np.asarray(out["freq"])[:, :n]
            ss[..., s:s + n] = np.asarray(out["sens"])[..., :n]
            ms[s:s + n] = np.asarray(out["min_margin"])[:n]
            t3 = time.perf_counter()
            t_in, t_dev, t_out = t_in + t1 - t0, t_dev + t2 - t1, t_out + t3 - t2
        split["t"] = (t_in, t_dev, t_out)
        return fs, ss, ms

    t = time.perf_counter()
    jax.block_until_ready(ev.raw(jnp.asarray(values[: a.chunk])))
    t_compile = time.perf_counter() - t
    best = np.inf
    for _ in range(a.repeats):
        t = time.perf_counter()
        fb, sb, mb = run_batched()
        dt = time.perf_counter() - t
        if dt < best:
            best, best_split = dt, split["t"]
    # the compiled evaluator alone, its stages compiled apart on one chunk: modes+sensitivities, then margins
    vj = jnp.asarray(values[: a.chunk])
    r_all = ev.raw(vj)
    jax.block_until_ready(r_all)
    t_ev = min(_timed(lambda: jax.block_until_ready(ev.raw(vj))) for _ in range(5))
    from torsion_jax import batched as tb

    # the same modes and sensitivities on the design axis last, as the evaluator calls them (inertias, stiffnesses
    # swept; radii nominal)
    Jt, kt = jnp.asarray(values[: a.chunk, :8].T), jnp.asarray(values[: a.chunk, 8:].T)
    rt = jnp.asarray(np.repeat(r[:, None], a.chunk, axis=1))
    jax.block_until_ready(tb.batched_modes_soa_fs(Jt, rt, kt))
    t_modes = min(_timed(lambda: jax.block_until_ready(tb.batched_modes_soa_fs(Jt, rt, kt))) for _ in range(5))
    fb, sb = fb.T, np.transpose(sb, (2, 1, 0))  # to (B, 7) and (B, 7, 15) for the comparison, outside the timing
    thr_b = a.designs / best
    print(f"batched jit+vmap        : {thr_b:12,.0f} designs/s  ({best:.3f} s for {a.designs}, compile "
          f"{t_compile:.2f} s)")
    t_in, t_dev, t_out = best_split
    us = 1e6 / a.designs
    print(f"  where the time goes: chunk slicing/padding + transfer in {t_in * us:.3f} us/design, compiled evaluator "
          f"{t_dev * us:.3f} us/design, copies to the host arrays {t_out * us:.3f} us/design, Python loop "
          f"{(best - t_in - t_dev - t_out) * us:.3f} us/design")
    print(f"  inside the evaluator (one chunk of {a.chunk}): all {t_ev * 1e6 / a.chunk:.3f} us/design, of which "
          f"modes + sensitivities (batched_modes_soa_fs) {t_modes * 1e6 / a.chunk:.3f} us/design; margins and "
          f"the parameter gather the rest")

    # --- agreement ----------------------------------------------------------------------------------------------------
    rel = lambda x, y: float(np.max(np.abs(x - y) / np.abs(y)))  # noqa: E731
    print(f"max rel. deviation of f, batched vs SciPy     : {rel(fb[:a.subset], fs_):.2e}")
    print(f"max abs. deviation of sens, batched vs SciPy  : {float(np.max(np.abs(sb[:a.subset] - ss_))):.2e}")
    print(f"max abs. deviation of min_margin_pct vs SciPy : {float(np.max(np.abs(mb[:a.subset] - ms_))):.2e}")
    print(f"max rel. deviation of f, NumPy vs batched     : {rel(fn_, fb):.2e}")
    print(f"max rel. deviation of f, OpenTorsion vs SciPy : {rel(fo_, fs_[:n_ot]):.2e}")
    dev_s = float(np.max(np.abs(sb[:a.subset] - ss_)))
    if rel(fb[:a.subset], fs_) > 1e-9 or dev_s > 1e-8:
        print("WARNING: the batched results disagree with the SciPy reference; the throughput below is not valid")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    # peak resident set size of the whole process (XLA buffers included). tracemalloc is not used: it traces every
    # Python allocation and slows the Python-level baseline loops about tenfold (measured), flattering the ratio.
    print(f"peak memory: {rss:.0f} MiB resident (whole process, JAX runtime and all arrays included); "
          "target < 2048 MiB")
    print(f"ratios: batched/SciPy {thr_b / thr_s:.1f}, batched/NumPy {thr_b / thr_n:.1f}, "
          f"batched/OpenTorsion {thr_b / thr_o:.0f}; target 500,000 designs/s: "
          f"{'met' if thr_b >= 5e5 else 'NOT met'}")
    print(f"ratio: {thr_b / thr_s:.1f}")


if __name__ == "__main__":
    main()
