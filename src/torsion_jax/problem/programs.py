"""The compiled programs of the spectral problem, kept by the structure of the model and runs.

A program takes the problem's numbers as arguments — the model's arrays and, per run, the measured PSD, floors,
Welch log bias, operating point and the plan's nodes and weights (`RunArrays`) — and is kept by what shapes it: the
model's static part and array shapes, and per run the channels, DOFs, quantities, the band's bins and the plan's
static choices (`structure`). A second campaign of one design with the same channels, record settings and bands,
or another model of the same form, therefore compiles nothing in the process; across processes JAX's persistent
compilation cache (the command line's, `jaxcache`) serves the same programs, whose text holds no campaign's numbers.
The fit's objective programs (`fit.objective`) are kept here too.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import stats
from .runs import RunSpectra


class RunArrays(eqx.Module):
    """The numbers of one prepared run that the compiled programs take as arguments: the measured PSD, the floors,
    the Welch log bias β_K, the operating point and the plan's nodes and weights. What stays out of it (the channels,
    DOFs and quantities, the band's bins, the plan's line shape and record length) shapes the program and is part of
    its key (`structure`)."""

    psd: jax.Array
    floor: jax.Array
    log_bias: jax.Array
    motor_torque_Nm: jax.Array
    rotor_speed_rpm: jax.Array
    nodes_hz: jax.Array
    index: jax.Array
    weight: jax.Array


def run_arrays(run: RunSpectra) -> RunArrays:
    """The `RunArrays` of a prepared run."""
    p = run.plan
    return RunArrays(
        psd=jnp.asarray(run.psd), floor=jnp.asarray(run.floor), log_bias=jnp.asarray(stats.log_bias(run.k_eff)),
        motor_torque_Nm=jnp.asarray(run.motor_torque_Nm, dtype=jnp.float64),
        rotor_speed_rpm=jnp.asarray(run.rotor_speed_rpm, dtype=jnp.float64),
        nodes_hz=jnp.asarray(p.nodes_hz), index=jnp.asarray(p.index), weight=jnp.asarray(p.weight),
    )


def bind_run(run: RunSpectra, d: RunArrays) -> RunSpectra:
    """`run` with the numbers of `d` (tracers, inside a program). The fields no program reads are dropped (None), so
    that a program built on one campaign cannot keep that campaign's numbers as constants."""
    plan = dataclasses.replace(run.plan, nodes_hz=d.nodes_hz, index=d.index, weight=d.weight)
    return dataclasses.replace(
        run, psd=d.psd, floor=d.floor, motor_torque_Nm=d.motor_torque_Nm, rotor_speed_rpm=d.rotor_speed_rpm,
        plan=plan, n_segments=None, k_eff=None, full_f=None, full_psd=None, sensor_floor0=None,
    )


def array_shapes(tree) -> tuple:
    """(shape, dtype) of every leaf of `tree`: the part of a program's key that its arrays give."""
    return tuple((np.shape(v), np.result_type(v).str) for v in jax.tree_util.tree_leaves(tree))


def structure(model, runs) -> tuple[Any, Any, tuple, tuple]:
    """(the model's arrays, its static part, the runs' numbers (`RunArrays` each), the key of the structure of
    `model` and `runs`).

    The key holds what a program built on them depends on other than their numbers: the model's structure (its
    static part, `eqx.partition`) and array shapes, and per run the channels, DOFs, quantities, the band's bins
    (`plan.freqs_hz`, whose spacing decides the line evaluation on the host) and the plan's static choices. Two
    campaigns of one design with the same channels, record settings and bands therefore share their programs."""
    dyn, static = eqx.partition(model, eqx.is_array)
    rdata = tuple(run_arrays(r) for r in runs)
    runs_key = tuple(
        (r.channels, r.dofs, r.quantities, r.plan.freqs_hz.tobytes(), r.plan.df_hz, r.plan.line_shape,
         r.plan.phase_noise, r.plan.record_s, array_shapes(d))
        for r, d in zip(runs, rdata, strict=True)
    )
    return dyn, static, rdata, (static, array_shapes(dyn), runs_key)


def chain_arrays(chain):
    """A measurement chain (noise (3,), [ln floor (n_ch,) per run]) as JAX arrays (a program's argument)."""
    return (jnp.asarray(chain[0]), [jnp.asarray(v) for v in chain[1]])


# --- the cache ---------------------------------------------------------------------------------------------------

PROGRAMS: OrderedDict = OrderedDict()
PROGRAMS_KEPT = 16  # compiled programs kept (least recently used dropped): a few objectives' worth
# caches of other modules that hold compiled programs of this structure (`fit.objective`'s traced residuals),
# emptied with this one by `release_programs`
RELEASED_WITH: list = []


def program(key, keep, build):
    """The compiled program `key` from the cache, built by `build()` on a miss.

    The programs take their numbers as arguments (the model's arrays, the runs' spectra and plans: `RunArrays`) and
    are keyed by the structure of the model and runs (`structure`) and the static choices that shape them. `keep`
    holds the objects whose `id` is in the key (a user's `forward` function), so that an id cannot be reused by
    another object while the entry lives."""
    hit = PROGRAMS.get(key)
    if hit is not None:
        PROGRAMS.move_to_end(key)
        return hit[1]
    prog = build()
    PROGRAMS[key] = (keep, prog)
    while len(PROGRAMS) > PROGRAMS_KEPT:
        PROGRAMS.popitem(last=False)
    return prog


def release_programs() -> None:
    """Drop the kept programs (`program`, and the caches registered in `RELEASED_WITH`); with `jax.clear_caches()`
    this frees every compiled program of the problem and the fit (each executable holds memory mappings of its own;
    the test suite releases them after every module)."""
    PROGRAMS.clear()
    for cache in RELEASED_WITH:
        cache.clear()


class AOT:
    """`jax.jit(fn)`, compiled ahead of time on the first call's shapes (`lower(...).compile()`) and then called
    directly (one compile per function, no retrace on later calls). The stalls once seen in multi-run fits were a
    deadlock of jaxlib's batched LAPACK kernels, removed by `torsion_jax.linalg.solve` (see that module)."""

    def __init__(self, fn):
        self.jitted = jax.jit(fn)
        self.compiled = None

    def __call__(self, *args):
        if self.compiled is None:
            self.compiled = self.jitted.lower(*args).compile()
        return self.compiled(*args)


def runs_program(tag, model, runs, make, extra=(), keep=(), args=()):
    """`make(model, runs, *args)` evaluated by a program compiled once per structure (`structure`) and `extra`: the
    model's arrays, the runs' numbers (`RunArrays`) and `args` (arrays) are its arguments. `keep`: objects whose `id`
    is in `extra`."""
    dyn, static, rdata, key = structure(model, runs)
    runs = list(runs)

    def build():
        return jax.jit(lambda d, rd, *a: make(eqx.combine(d, static), [bind_run(r, x) for r, x in zip(runs, rd)], *a))

    return program((tag, key) + tuple(extra), keep, build)(dyn, rdata, *args)
