"""Devices, sharding and multi-host runs of a sweep.

Each chunk is placed on a 1-D device mesh (axis `design`, `NamedSharding`) and the compiled evaluator runs
data-parallel over all devices; the chunk is padded to a multiple of the device count. With the environment of
`jax.distributed` (see `maybe_initialize_distributed`) the mesh spans all hosts.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from ..errors import InputError
from .evaluate import DesignEvaluator

_DIST_ENV = ("TORSION_JAX_COORDINATOR", "TORSION_JAX_NUM_PROCESSES", "TORSION_JAX_PROCESS_ID")
_dist_done = False


def maybe_initialize_distributed() -> bool:
    """Call `jax.distributed.initialize()` when a multi-host run is configured; returns whether it did.

    Configured means either `TORSION_JAX_COORDINATOR=host:port`, `TORSION_JAX_NUM_PROCESSES`,
    `TORSION_JAX_PROCESS_ID` (explicit), or `TORSION_JAX_DISTRIBUTED=1` (let JAX detect the cluster: SLURM, Open MPI,
    Kubernetes, TPU pods). Must run before any computation; calling it twice is harmless.
    """
    global _dist_done
    if _dist_done:
        return True
    env = os.environ
    if all(k in env for k in _DIST_ENV):
        try:
            n, pid = int(env["TORSION_JAX_NUM_PROCESSES"]), int(env["TORSION_JAX_PROCESS_ID"])
        except ValueError:
            raise InputError(
                "environment: TORSION_JAX_NUM_PROCESSES and TORSION_JAX_PROCESS_ID must be integers; found "
                f"{env['TORSION_JAX_NUM_PROCESSES']!r}, {env['TORSION_JAX_PROCESS_ID']!r}."
            ) from None
        jax.distributed.initialize(coordinator_address=env["TORSION_JAX_COORDINATOR"], num_processes=n,
                                   process_id=pid)
        _dist_done = True
    elif env.get("TORSION_JAX_DISTRIBUTED", "") == "1":
        jax.distributed.initialize()
        _dist_done = True
    return _dist_done


def design_mesh(devices=None):
    """1-D `jax.sharding.Mesh` over `devices` (default: all devices of all processes), axis name `design`."""
    devs = np.array(jax.devices() if devices is None else list(devices))
    return jax.sharding.Mesh(devs, ("design",))


def _place(values: np.ndarray, mesh):
    """Put a (B, P) chunk on the mesh, sharded over the design axis (B a multiple of the device count).

    Multi-host: every process holds the whole chunk (it is a pure function of the arguments) and contributes its
    addressable shards.
    """
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("design"))
    if jax.process_count() == 1:
        return jax.device_put(values, sharding)
    return jax.make_array_from_callback(values.shape, sharding, lambda idx: values[idx])


def replicate_on_mesh(tree, mesh):
    """Every array of `tree` as a global array replicated on the mesh (multi-host: each process holds the same
    nominal model and contributes its addressable copies)."""
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def one(x):
        if not isinstance(x, jax.Array | np.ndarray):
            return x
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree_util.tree_map(one, tree)


def _gather(tree):
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def evaluate_sharded(evaluator: DesignEvaluator, values: np.ndarray, mesh=None, pad_to: int | None = None):
    """Evaluate designs `values` (B, P) data-parallel over the mesh; the batch is padded (by repeating the last design)
    to `pad_to` or to a multiple of the device count, and the padding dropped again. Returns the column dict."""
    mesh = design_mesh() if mesh is None else mesh
    nd = mesh.devices.size
    B = values.shape[0]
    target = max(B, pad_to or 0)
    target = -(-target // nd) * nd
    padded = values if target == B else np.concatenate([values, np.repeat(values[-1:], target - B, axis=0)])
    # one process: the nominal model's arrays go to the mesh with the call; several: as global replicated arrays
    inputs = None if jax.process_count() == 1 else replicate_on_mesh(evaluator.inputs, mesh)
    raw = _gather(evaluator.raw(_place(np.ascontiguousarray(padded), mesh), inputs))
    raw = {k: np.asarray(v)[..., :B] for k, v in raw.items()}
    return evaluator.table(values, raw)
