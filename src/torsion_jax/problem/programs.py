"""The compiled programs of the spectral problem, kept by the structure of the model and runs.

A program takes the problem's numbers as arguments — the model's arrays and, per run, the measured PSD, floors,
Welch log bias, operating point and the plan's nodes and weights (`RunArrays`) — and is kept by what shapes it: the
model's static part and array shapes, and per run the channels, DOFs, quantities, the band's bins and the plan's
static choices (`structure`). A second campaign of one design with the same channels, record settings and bands,
or another model of the same form, therefore compiles nothing in the process; across processes JAX's persistent
compilation cache (the command line's, `jaxcache`) serves the same programs, whose text holds no campaign's numbers.
The fit's objective programs (`fit.objective`) are made here too. `eqx.filter_jit` keeps the compiled programs
(in JAX's caches: `jax.clear_caches` frees them), selected by a `ProgramSpec`, the static argument that holds the
structure's key.
"""

from __future__ import annotations

import dataclasses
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
    its key (`structure`). A run-up segment's rate of the rotor speed (`PsdPlan.rotor_accel`) is a number; its span
    and Welch count are static."""

    psd: jax.Array
    floor: jax.Array
    log_bias: jax.Array
    motor_torque_Nm: jax.Array
    rotor_speed_rpm: jax.Array
    nodes_hz: jax.Array
    index: jax.Array
    weight: jax.Array
    signal_gain: jax.Array
    floor_shape: jax.Array
    rotor_accel: jax.Array


def run_arrays(run: RunSpectra) -> RunArrays:
    """The `RunArrays` of a prepared run."""
    p = run.plan
    return RunArrays(
        psd=jnp.asarray(run.psd), floor=jnp.asarray(run.floor), log_bias=jnp.asarray(stats.log_bias(run.k_eff)),
        motor_torque_Nm=jnp.asarray(run.motor_torque_Nm, dtype=jnp.float64),
        rotor_speed_rpm=jnp.asarray(run.rotor_speed_rpm, dtype=jnp.float64),
        nodes_hz=jnp.asarray(p.nodes_hz), index=jnp.asarray(p.index), weight=jnp.asarray(p.weight),
        signal_gain=jnp.ones(np.shape(run.psd)) if run.signal_gain is None else jnp.asarray(run.signal_gain),
        floor_shape=jnp.ones(np.shape(run.psd)) if run.floor_shape is None else jnp.asarray(run.floor_shape),
        rotor_accel=jnp.asarray(p.rotor_accel, dtype=jnp.float64),
    )


def bind_run(run: RunSpectra, d: RunArrays) -> RunSpectra:
    """`run` with the numbers of `d` (tracers, inside a program). The fields no program reads are dropped (None), so
    that a program built on one campaign cannot keep that campaign's numbers as constants."""
    plan = dataclasses.replace(run.plan, nodes_hz=d.nodes_hz, index=d.index, weight=d.weight,
                               rotor_accel=d.rotor_accel)
    return dataclasses.replace(
        run, psd=d.psd, floor=d.floor, motor_torque_Nm=d.motor_torque_Nm, rotor_speed_rpm=d.rotor_speed_rpm,
        plan=plan, n_segments=None, k_eff=None, full_f=None, full_psd=None, sensor_floor0=None,
        signal_gain=d.signal_gain, floor_shape=d.floor_shape, chain=None,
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
         r.plan.phase_noise, r.plan.record_s, r.plan.span_s, r.plan.n_avg, array_shapes(d))
        for r, d in zip(runs, rdata, strict=True)
    )
    return dyn, static, rdata, (static, array_shapes(dyn), runs_key)


def chain_arrays(chain):
    """A measurement chain (noise (3,), [ln floor (n_ch,) per run]) as JAX arrays (a program's argument)."""
    return (jnp.asarray(chain[0]), [jnp.asarray(v) for v in chain[1]])


# --- the compiled programs ------------------------------------------------------------------------------------


class ProgramSpec:
    """The static part of a compiled program: the key of its structure (`structure` and the static choices that
    shape it) and the function it compiles. Equal, and of equal hash, exactly when the keys are: `eqx.filter_jit`
    keeps one compiled program per key, built on the first function of its key (a later spec of the same key runs
    that program on its own arguments). `keep` holds the objects whose `id` is in the key (a user's `forward`
    function), so that an id cannot be reused by another object while the program lives."""

    __slots__ = ("key", "fn", "keep", "_hash")

    def __init__(self, key, fn, keep=()):
        self.key, self.fn, self.keep = key, fn, tuple(keep)
        self._hash = hash(key)

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other) -> bool:
        return self is other or (
            isinstance(other, ProgramSpec) and self._hash == other._hash and self.key == other.key
        )


@eqx.filter_jit
def run_program(spec: ProgramSpec, *args):
    """`spec.fn(*args)`, compiled by `eqx.filter_jit`: the arrays of `args` are the program's arguments, `spec`
    (static, compared by its key) and the other leaves of `args` select the program."""
    return spec.fn(*args)


def program(key, fn, keep=()):
    """The compiled program of `fn` under `key`: a function of `fn`'s arguments, compiled (`run_program`,
    `eqx.filter_jit`) once per `key` and argument shapes. The programs take their numbers as arguments (the model's
    arrays, the runs' spectra and plans: `RunArrays`) and are keyed by the structure of the model and runs
    (`structure`) and the static choices that shape them. `keep`: objects whose `id` is in `key`.

    Python numbers among the arguments are passed as (weakly typed) arrays, as `jax.jit` would trace them, so that
    a new value (a weight annealed over the steps) runs the same program rather than compiling another."""
    spec = ProgramSpec(key, fn, keep)

    def call(*args):
        return run_program(spec, *jax.tree_util.tree_map(as_argument, args))

    return call


def as_argument(v):
    """A Python number as an array (a traced argument of `run_program`), anything else as it is."""
    return jnp.asarray(v) if isinstance(v, (bool, int, float, complex)) else v


def release_programs() -> None:
    """Free every compiled program of the problem and the fit (`jax.clear_caches`: `eqx.filter_jit` keeps them in
    JAX's caches). Each executable holds memory mappings of its own; the test suite releases them after every
    module."""
    jax.clear_caches()


def runs_program(tag, model, runs, make, extra=(), keep=(), args=()):
    """`make(model, runs, *args)` evaluated by a program compiled once per structure (`structure`) and `extra`: the
    model's arrays, the runs' numbers (`RunArrays`) and `args` (arrays) are its arguments. `keep`: objects whose `id`
    is in `extra`."""
    dyn, static, rdata, key = structure(model, runs)
    runs = list(runs)

    def run(d, rd, *a):
        return make(eqx.combine(d, static), [bind_run(r, x) for r, x in zip(runs, rd)], *a)

    return program((tag, key) + tuple(extra), run, keep)(dyn, rdata, *args)
