"""Designs of a sweep as a pure function of (method, seed, design index).

A chunk's designs do not depend on the chunk size, so a chunked sweep equals an unchunked one exactly. `random` draws
uniforms from `jax.random.fold_in(key, index)`; `lhs` is a Latin hypercube whose per-dimension stratum permutation is
a keyed Feistel bijection of [0, N) evaluated per index (cycle walking), so no N-sized array is ever held; `grid` is
the full tensor grid with k points per axis (N = k^P), end points included. A range `NAME=LO:HI:log` is sampled
uniformly in ln p (`ParamRange.scale`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from .ranges import ParamRange

METHODS = ("lhs", "random", "grid")
# splitmix64 (Steele, Lea, Flood 2014, "Fast splittable pseudorandom number generators"; Vigna's reference code):
# the finaliser's shifts and multipliers, and the golden-ratio increment 2^64/φ that spreads the round keys
_SPLITMIX_MUL1 = np.uint64(0xBF58476D1CE4E5B9)
_SPLITMIX_MUL2 = np.uint64(0x94D049BB133111EB)
_GOLDEN_GAMMA = np.uint64(0x9E3779B97F4A7C15)
FEISTEL_ROUNDS = 6
# the LHS stratum key of dimension d is seed * _LHS_KEY_STRIDE + d + 1: a prime stride keeps the keys of different
# seeds and dimensions apart
_LHS_KEY_STRIDE = 1_000_003
# `jax.random.fold_in` streams of the two uniform draws: the `random` designs and the `lhs` jitter
_STREAM_RANDOM = 0
_STREAM_LHS_JITTER = 1


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser (uint64 → uint64, wrapping arithmetic): the Feistel round function."""
    with np.errstate(over="ignore"):
        x = x ^ (x >> np.uint64(30))
        x = x * _SPLITMIX_MUL1
        x = x ^ (x >> np.uint64(27))
        x = x * _SPLITMIX_MUL2
        x = x ^ (x >> np.uint64(31))
    return x


def feistel_permutation(idx: np.ndarray, n: int, key: int, rounds: int = FEISTEL_ROUNDS) -> np.ndarray:
    """π(idx) for a keyed pseudo-random bijection π of [0, n): a balanced Feistel network on 2^(2h) ≥ n values with
    cycle walking. Memory O(len(idx)), independent of n."""
    idx = np.asarray(idx, dtype=np.uint64)
    if n <= 1:
        return np.zeros_like(idx)
    h = max(1, math.ceil(math.log2(n) / 2))
    mask = np.uint64((1 << h) - 1)
    with np.errstate(over="ignore"):
        keys = _mix64(np.arange(1, rounds + 1, dtype=np.uint64) + np.uint64(key % 2**64) * _GOLDEN_GAMMA)

    def enc(x):
        left, right = x >> np.uint64(h), x & mask
        for k in keys:
            left, right = right, left ^ (_mix64(right ^ k) & mask)
        return (left << np.uint64(h)) | right

    out = enc(idx)
    bad = out >= np.uint64(n)
    while bad.any():
        out[bad] = enc(out[bad])
        bad = out >= np.uint64(n)
    return out


def _uniforms(seed: int, idx: np.ndarray, n_params: int, stream: int) -> np.ndarray:
    """Counter-based uniforms in [0, 1): row i depends only on (seed, stream, idx[i])."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), stream)
    idx = np.asarray(idx, dtype=np.int64)
    hi, lo = (idx >> 32).astype(np.uint32), (idx & 0xFFFFFFFF).astype(np.uint32)  # fold_in takes 32-bit data
    keys = jax.vmap(lambda h, i: jax.random.fold_in(jax.random.fold_in(key, h), i))(jnp.asarray(hi), jnp.asarray(lo))
    u = jax.vmap(lambda k: jax.random.uniform(k, (n_params,), dtype=jnp.float64))(keys)
    return np.asarray(u)


def grid_points_per_axis(n: int, n_params: int, source: str = "--samples") -> int:
    """k with k^P = n for a full grid (raises `InputError` when n is not a P-th power)."""
    k = round(n ** (1.0 / n_params))
    for kk in (k - 1, k, k + 1):
        if kk >= 2 and kk**n_params == n:
            return kk
    lo = max(2, math.floor(n ** (1.0 / n_params)))
    raise InputError(
        f"{source}: {n} designs is not a full grid over {n_params} parameter(s); expected k^{n_params} designs, "
        f"e.g. {lo**n_params} or {(lo + 1) ** n_params}."
    )


def sample_unit(method: str, n: int, n_params: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Unit-cube samples of designs `start … stop-1` of an `n`-design sweep, shape (stop − start, P)."""
    idx = np.arange(start, stop, dtype=np.int64)
    if method == "grid":
        k = grid_points_per_axis(n, n_params)
        sub = np.stack(np.unravel_index(idx, (k,) * n_params), axis=1)
        return sub / (k - 1.0)
    if method == "random":
        return _uniforms(seed, idx, n_params, _STREAM_RANDOM)
    if method == "lhs":
        jitter = _uniforms(seed, idx, n_params, _STREAM_LHS_JITTER)
        strata = np.stack(
            [feistel_permutation(idx, n, seed * _LHS_KEY_STRIDE + d + 1).astype(np.float64) for d in range(n_params)],
            axis=1,
        )
        return (strata + jitter) / n
    raise InputError(f"--method: '{method}'; expected one of {', '.join(METHODS)}.")


def sample_designs(ranges: Sequence[ParamRange], n: int, method: str = "lhs", seed: int = 0, start: int = 0,
                   stop: int | None = None) -> np.ndarray:
    """Parameter values of designs `start … stop-1` [SI], shape (·, P), column order of `ranges`."""
    stop = n if stop is None else stop
    u = sample_unit(method, n, len(ranges), seed, start, stop)
    return np.stack([r.scale(u[:, j]) for j, r in enumerate(ranges)], axis=1)
