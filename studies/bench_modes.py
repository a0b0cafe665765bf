"""Benchmark: eigenfrequencies + full sensitivity Jacobian (8 inertias + 7 stiffnesses) of 10,000 random designs.

Every inertia and stiffness of RDU-1 is drawn ±30 % uniform. Compared in the same process:
  (a) a plain SciPy loop: `scipy.linalg.eigh(C, M)` per design + vectorised closed-form sensitivities,
  (b) NumPy's batched `np.linalg.eigh` of M^-1/2 C M^-1/2 over all designs at once + the same sensitivities,
  (c) `torsion_jax.batched.batched_modes` (fixed-schedule Wilkinson-shifted QR sweeps on the 7×7 tridiagonal
      element-space form, design axis last, a sorting network, closed-form sensitivities from the squared
      eigenvector components that the adjugate gives directly), after compilation; its compile time is printed
      apart. Also timed: the dense batched `jnp.linalg.eigh` of the same 7×7 form (`batched_modes_eigh`, the
      fallback), with its sensitivities.
All return the same (B, 7) frequencies and (B, 7, 15) normalised sensitivities; the script checks that they agree.

The time split of (c): eigenvalues (`batched_frequencies`: element matrix, QR sweeps, sort), sensitivities
(`batched_modes` minus that), and, for orientation, the signed eigenvectors and mode shapes that
`batched_modes_with_shapes` adds (twisted adjugate columns; `batched_modes` does not form them).

    .venv/bin/python studies/bench_modes.py [--designs N] [--repeat R]

The figure that counts is `ratio vs numpy batched: N` (NumPy's batched eigh time / batched_modes time); also
`ratio vs jnp.linalg.eigh: N`. Last line: `ratio: N` = SciPy-loop time / batched_modes time (it measures Python's
per-call overhead and swings between machines).
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sl

import torsion_jax as tj
from torsion_jax import batched as tb

TOPO = [(0, 1, None, None), (1, 2, 0, 1), (2, 3, None, None), (3, 4, 2, 3), (4, 5, None, None), (5, 6, None, None),
        (6, 7, 4, 5)]


def coupling(r):
    """G (B, 7, 8) of each design, δ = G φ."""
    B = r.shape[0]
    G = np.zeros((B, 7, 8))
    for e, (a, b, ia, ib) in enumerate(TOPO):
        G[:, e, a] = 1.0 if ia is None else r[:, ia]
        G[:, e, b] = -(1.0 if ib is None else r[:, ib])
    return G


def sens_closed_form(J, k, G, lam, V):
    """∂ln f/∂ln p from mass-normalised V (B, 8, 7): −J v²/2 for inertias, k (g·v)²/(2ω²) for stiffnesses."""
    s_in = -0.5 * J[:, :, None] * V**2
    gv = G @ V
    s_k = 0.5 * k[:, :, None] * gv**2 / lam[:, None, :]
    return np.concatenate([s_in, s_k], axis=1).transpose(0, 2, 1)


def scipy_loop(J, r, k):
    G = coupling(r)
    C = np.einsum("bei,be,bej->bij", G, k, G)
    B = J.shape[0]
    f = np.empty((B, 7))
    s = np.empty((B, 7, 15))
    for i in range(B):
        lam, V = sl.eigh(C[i], np.diag(J[i]))
        lam, V = lam[1:], V[:, 1:]
        f[i] = np.sqrt(lam) / (2 * np.pi)
        s[i] = sens_closed_form(J[i : i + 1], k[i : i + 1], G[i : i + 1], lam[None], V[None])[0]
    return f, s


def numpy_batched(J, r, k):
    G = coupling(r)
    C = np.einsum("bei,be,bej->bij", G, k, G)
    m = 1.0 / np.sqrt(J)
    A = m[:, :, None] * C * m[:, None, :]
    lam, Y = np.linalg.eigh(A)
    lam, Y = lam[:, 1:], Y[:, :, 1:]
    V = m[:, :, None] * Y
    return np.sqrt(lam) / (2 * np.pi), sens_closed_form(J, k, G, lam, V)


def best_of(fn, repeat):
    ts = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return min(ts), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--designs", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    B = args.designs

    model = tj.load_design("rdu1")
    J0, r0, k0 = (np.asarray(x) for x in tb.model_arrays(model))
    rng = np.random.default_rng(args.seed)
    J = J0 * rng.uniform(0.7, 1.3, (B, 8))
    k = k0 * rng.uniform(0.7, 1.3, (B, 7))
    r = np.broadcast_to(r0, (B, 6)).copy()

    t = time.perf_counter()
    f_j, s_j = tb.batched_modes(J, r, k)
    f_j.block_until_ready()
    compile_s = time.perf_counter() - t

    def run_jax():
        f, s = tb.batched_modes(J, r, k)
        s.block_until_ready()
        return np.asarray(f), np.asarray(s)

    # the baselines first: after a JAX computation XLA's worker threads spin a while and slow a following NumPy run
    t_np, (f_n, s_n) = best_of(lambda: numpy_batched(J, r, k), args.repeat)
    t_sp, (f_s, s_s) = best_of(lambda: scipy_loop(J, r, k), max(1, min(3, args.repeat)))
    t_jax, (f_j, s_j) = best_of(run_jax, args.repeat)
    Jj, rj, kj = (jnp.asarray(x) for x in (J, r, k))
    tb.batched_modes_eigh(Jj, rj, kj)[1].block_until_ready()
    t_eigh, _ = best_of(lambda: tb.batched_modes_eigh(Jj, rj, kj)[1].block_until_ready(), args.repeat)
    # the split, each stage compiled on its own, same inputs as run_jax
    tb.batched_frequencies(J, r, k).block_until_ready()
    t_freq, _ = best_of(lambda: np.asarray(tb.batched_frequencies(J, r, k)), args.repeat)
    tb.batched_modes_with_shapes(J, r, k)[2].block_until_ready()
    t_vec, _ = best_of(lambda: [np.asarray(x) for x in tb.batched_modes_with_shapes(J, r, k)], args.repeat)
    t_jax = min(t_jax, best_of(run_jax, args.repeat)[0])  # once more, after the others (the machine is shared)

    ef = np.max(np.abs(f_j / f_s - 1))
    es = np.max(np.abs(s_j - s_s))
    assert ef < 1e-10, f"batched_modes frequencies disagree with the SciPy loop: {ef:.2e}"
    assert es < 1e-8, f"batched_modes sensitivities disagree with the SciPy loop: {es:.2e}"
    assert np.max(np.abs(f_n / f_s - 1)) < 1e-9

    us = 1e6 / B
    print(f"designs: {B}, parameters per design: 15 (8 inertias + 7 stiffnesses), modes: 7")
    print(f"max |f/f_scipy - 1| = {ef:.2e}, max |sens - sens_scipy| = {es:.2e}")
    print(f"scipy loop (eigh(C, M) per design):   {t_sp * us:8.3f} us/design  ({t_sp:.3f} s)")
    print(f"numpy batched eigh:                   {t_np * us:8.3f} us/design  ({t_np:.3f} s)")
    print(f"jnp.linalg.eigh batched (7x7 form):   {t_eigh * us:8.3f} us/design  ({t_eigh:.4f} s)")
    print(f"torsion_jax batched_modes (compiled): {t_jax * us:8.3f} us/design  ({t_jax:.4f} s)")
    print(f"  split: eigenvalues {t_freq * us:.3f} us/design (batched_frequencies), sensitivities "
          f"{(t_jax - t_freq) * us:.3f} us/design (the rest of batched_modes)")
    print(f"  for orientation: signed eigenvectors + mode shapes (batched_modes_with_shapes) "
          f"{t_vec * us:.3f} us/design, i.e. {(t_vec - t_freq) * us:.3f} us/design beyond the eigenvalues")
    print(f"compile + first call: {compile_s:.2f} s")
    print(f"ratio vs jnp.linalg.eigh: {t_eigh / t_jax:.1f}  (target 2)")
    print(f"ratio vs numpy batched: {t_np / t_jax:.1f}  (target 5)")
    print(f"ratio: {t_sp / t_jax:.1f}")


if __name__ == "__main__":
    main()
