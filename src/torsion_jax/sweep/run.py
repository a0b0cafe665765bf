"""`sweep`: a design sweep chunk by chunk, in memory or into a resumable output folder, with its summary."""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from ..errors import InputError
from .devices import design_mesh, evaluate_sharded
from .evaluate import SweepConfig, get_evaluator
from .io import ChunkFolder, table_format
from .ranges import ParamRange, parse_rpm
from .sampling import METHODS, grid_points_per_axis, sample_designs

SCHEMA = "torsion-jax/sweep/1"
DEFAULT_CHUNK = 8192  # designs per compiled batch of the library call (the CLI's default is its own, cli.py)


def _design_fingerprint(model) -> str:
    """SHA-256 of the model's structure and values (part of the arguments a resumed sweep must match)."""
    leaves = jax.tree_util.tree_leaves(model)
    h = hashlib.sha256(repr(jax.tree_util.tree_structure(model)).encode())
    for x in leaves:
        h.update(np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes())
    return h.hexdigest()


class _Stats:
    """Running min / max / mean of the numeric columns and the best design (largest `min_margin_pct`)."""

    def __init__(self, columns):
        self.columns = columns
        self.n = 0
        self.sum: dict[str, float] = {}
        self.min: dict[str, float] = {}
        self.max: dict[str, float] = {}
        self.best: dict | None = None
        self.crossing = 0

    def update(self, cols):
        n = len(cols["min_margin_pct"])
        for k, v in cols.items():
            if v.dtype == object:
                continue
            v = np.asarray(v, dtype=np.float64)
            self.sum[k] = self.sum.get(k, 0.0) + float(v.sum())
            self.min[k] = min(self.min.get(k, np.inf), float(v.min()))
            self.max[k] = max(self.max.get(k, -np.inf), float(v.max()))
        mm = cols["min_margin_pct"]
        i = int(np.argmax(mm))
        if self.best is None or mm[i] > self.best["min_margin_pct"]:
            self.best = {k: (v[i].item() if hasattr(v[i], "item") else v[i]) for k, v in cols.items()
                         if not k.startswith("dlnf")}
        self.crossing += int((cols["n_crossings"] > 0).sum())
        self.n += n

    def as_dict(self):
        return {k: {"min": self.min[k], "max": self.max[k], "mean": self.sum[k] / max(self.n, 1)}
                for k in self.columns if k in self.sum and not k.startswith("dlnf")}


def sweep(model, ranges: Sequence[ParamRange], samples: int, *, method: str = "lhs", seed: int = 0,
          rpm: tuple[float, float] | None = None, chunk: int = DEFAULT_CHUNK, out: str | Path | None = None,
          sensitivities: bool = True, track: bool = True, operating_points: Sequence[tuple[float, float]] = (),
          progress: bool = False, devices=None, fast: bool | None = None, path: str = "auto",
          design_label: str | None = None):
    """Run a design sweep. With `out`, chunks are written to `out` as they finish and the sweep resumes.

    **Arguments:**
    - `model`: the nominal design (any `AbstractDriveModel`); unswept parameters keep its values.
    - `ranges`: `ParamRange`s (see `parse_param_ranges`).
    - `samples`: number of designs N (a P-th power for `grid`).
    - `method`: `"lhs"`, `"random"` or `"grid"`; `seed`: sampling seed.
    - `rpm`: rotor speed range [rpm] of the margins (default: `parse_rpm(None, model)`).
    - `chunk`: designs per compiled batch (memory is O(chunk), not O(N)).
    - `out`: output folder (`sweep.parquet` or `sweep.csv`, `summary.json`, `manifest.json`); `None` → in memory.
    - `sensitivities`, `track`, `operating_points`: optional outputs (`SweepConfig`).
    - `progress`: show progress on stderr (`progress.Progress`); `devices`: devices of the mesh (default all).
    - `path`: how the modes are computed (`SweepConfig.path`); `fast`: deprecated (`SweepConfig.fast`).
    - `design_label`: the design's name in the summary (default `model.name`).

    **Returns:** `(table, summary)` — `table` a dict of numpy columns (in memory, `out=None`) or the path of the
    table file; `summary` the `torsion-jax/sweep/1` object.
    """
    if samples < 1:
        raise InputError(f"--samples: {samples}; expected a positive number of designs.")
    if chunk < 1:
        raise InputError(f"--chunk: {chunk}; expected a positive number of designs per batch.")
    if method not in METHODS:
        raise InputError(f"--method: '{method}'; expected one of {', '.join(METHODS)}.")
    if method == "grid":
        grid_points_per_axis(samples, len(ranges))
    rpm = parse_rpm(None, model) if rpm is None else (float(rpm[0]), float(rpm[1]))
    if fast is not None:
        warnings.warn("sweep(fast=...) is deprecated: use path='8dof-eigh' for fast=False (the dense eigh "
                      "reference) and the default path for fast=True", DeprecationWarning, stacklevel=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # said once above
        cfg = SweepConfig(names=tuple(r.name for r in ranges), rpm=rpm, sensitivities=sensitivities, track=track,
                          operating_points=tuple(operating_points), fast=fast, path=path)
    mesh = design_mesh(devices)
    nd = mesh.devices.size
    chunk_eff = -(-min(chunk, samples) // nd) * nd
    n_chunks = -(-samples // chunk_eff)
    evaluator = get_evaluator(model, cfg)
    columns = evaluator.columns()
    fmt = table_format()
    args = {
        "schema": SCHEMA, "design": _design_fingerprint(model), "parameters": [r.to_dict() for r in ranges],
        "samples": samples, "method": method, "seed": seed, "rpm": list(rpm), "chunk": chunk_eff,
        "sensitivities": sensitivities, "track": track, "operating_points": [list(o) for o in operating_points],
        "columns": columns, "format": fmt,
    }
    args_hash = hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()
    t0 = time.perf_counter()

    def chunk_values(c):
        start, stop = c * chunk_eff, min(samples, (c + 1) * chunk_eff)
        return sample_designs(ranges, samples, method, seed, start, stop)

    bar = None
    if progress:
        from ..progress import Progress  # a bar on a terminal, periodic lines elsewhere, nothing under --quiet

        bar = Progress("sweep", total=samples, unit="design")
    stats = _Stats(columns)
    try:
        folder = None if out is None else ChunkFolder(Path(out), fmt, args, args_hash, n_chunks)
        done = [False] * n_chunks
        if folder is not None:
            finished = folder.finished()
            if finished is not None:
                return finished
            done = folder.start()
        parts, resumed = [], 0
        for c in range(n_chunks):
            if done[c]:
                stats.update(folder.read_chunk(c))
                resumed += 1
                if bar is not None:
                    bar.update(min(samples, (c + 1) * chunk_eff) - c * chunk_eff)
                continue
            vals = chunk_values(c)
            cols = evaluate_sharded(evaluator, vals, mesh, pad_to=chunk_eff)
            stats.update(cols)
            if folder is None:
                parts.append(cols)
            else:
                folder.write_chunk(c, cols)
            if bar is not None:
                bar.update(len(vals))
        table = None if folder is not None else {k: np.concatenate([p[k] for p in parts]) for k in columns}
        elapsed = time.perf_counter() - t0
        summary = {
            "schema": SCHEMA,
            "design": design_label or model.name,
            "designs": int(samples),
            "columns": columns,
            "table": None if folder is None else folder.table_path.name,
            "parameters": [r.to_dict() for r in ranges],
            "method": method,
            "seed": seed,
            "rpm_range": list(rpm),
            "orders": [{"name": o.name, "order": o.order, "family": o.family} for o in evaluator.orders],
            "nominal_frequencies_hz": evaluator.nominal_hz.tolist(),
            "sensitivity_parameters": list(evaluator.sens_names),
            "margin_definition": "100*max(k*n_lo - f, f - k*n_hi, 0)/f, minimised over modes and orders [%]",
            "fraction_with_crossings": stats.crossing / max(stats.n, 1),
            "best_design": stats.best,
            "statistics": stats.as_dict(),
            "devices": int(nd),
            "processes": int(jax.process_count()),
            "elapsed_s": elapsed,
            "args_hash": args_hash,
        }
        if folder is None:
            return table, summary
        summary["resumed_chunks"] = resumed
        return folder.finish(summary), summary
    finally:
        if bar is not None:
            bar.close()
