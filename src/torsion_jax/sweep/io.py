"""The sweep table on disk: chunk files, the manifest that lets a rerun resume, the final table.

An output folder holds `manifest.json` (the arguments and their SHA-256 `args_hash`), each finished chunk under
`.sweep-chunks/chunk_NNNNNN.{parquet,csv}` (written atomically), and once every chunk is there `sweep.{parquet,csv}`
(the chunks streamed into one file) and `summary.json`; the chunk files are then removed (docs/sweeps.md). Parquet
needs pyarrow; without it, or with `TORSION_JAX_NO_PYARROW=1`, the same columns go to CSV.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import jax
import numpy as np

from ..errors import InputError


def table_format() -> str:
    """`"parquet"` when pyarrow is importable and `TORSION_JAX_NO_PYARROW` is not `1`, else `"csv"`."""
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return "csv"
    return "csv" if os.environ.get("TORSION_JAX_NO_PYARROW", "") == "1" else "parquet"


def write_chunk(cols: dict[str, np.ndarray], path: Path, fmt: str) -> None:
    """Write a chunk's column dict to `path` atomically (text columns dictionary-encoded in Parquet; floats at full
    precision, `repr`, in CSV)."""
    tmp = path.with_name(f".{path.name}.tmp")
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = {}
        for k, v in cols.items():
            if v.dtype == object:
                arrays[k] = pa.array(list(v), type=pa.string()).dictionary_encode()
            else:
                arrays[k] = pa.array(v)
        pq.write_table(pa.table(arrays), tmp)
    else:
        keys = list(cols)
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(keys)
            rows = zip(*[cols[k].tolist() for k in keys], strict=True)
            for r in rows:
                w.writerow([repr(x) if isinstance(x, float) else x for x in r])
    os.replace(tmp, path)


def read_chunk(path: Path, fmt: str) -> dict[str, np.ndarray]:
    """A chunk file back as a column dict: numeric columns as float/int arrays, text columns as object arrays."""
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        t = pq.read_table(path)
        cols = {}
        for n, c in zip(t.column_names, t.columns, strict=True):
            text = pa.types.is_dictionary(c.type) or pa.types.is_string(c.type)
            cols[n] = np.asarray(c.to_pylist(), dtype=object) if text else c.to_numpy()
        return cols
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    cols = {}
    for j, k in enumerate(header):
        raw = [r[j] for r in body]
        try:
            cols[k] = np.array([float(x) for x in raw])
        except ValueError:  # order names
            cols[k] = np.array(raw, dtype=object)
    return cols


def concat_chunks(paths: list[Path], out: Path, fmt: str) -> None:
    """Stream the chunk files into one table file (bounded memory), atomically."""
    tmp = out.with_name(f".{out.name}.tmp")
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        writer = None
        try:
            for p in paths:
                t = pq.read_table(p)
                # unify dictionary columns to plain strings so all chunks share one schema
                t = pa.table({n: (c.cast(pa.string()) if pa.types.is_dictionary(c.type) else c)
                              for n, c in zip(t.column_names, t.columns, strict=True)})
                if writer is None:
                    writer = pq.ParquetWriter(tmp, t.schema)
                writer.write_table(t)
        finally:
            if writer is not None:
                writer.close()
    else:
        with open(tmp, "w") as fo:
            for i, p in enumerate(paths):
                with open(p) as fi:
                    header = fi.readline()
                    if i == 0:
                        fo.write(header)
                    for line in fi:
                        fo.write(line)
    os.replace(tmp, out)


def read_table(path: str | Path):
    """Read a sweep table (`sweep.parquet` or `sweep.csv`, or the folder holding it) into a pandas DataFrame
    (`tables.read_sweep`)."""
    from ..tables import read_sweep

    return read_sweep(path)


class ChunkFolder:
    """The output folder of one sweep (module docstring): checks what it holds, records the chunks, finishes it.

    **Arguments:** `out` the folder, `fmt` the table format, `args` the sweep's arguments and `args_hash` their
    SHA-256 (the manifest), `n_chunks` the number of chunks. Raises `InputError` when `out` is a file. With several
    processes only process 0 writes; every process reads the same chunk list.
    """

    def __init__(self, out: Path, fmt: str, args: dict, args_hash: str, n_chunks: int):
        if out.exists() and not out.is_dir():
            raise InputError(f"--out: '{out}' exists and is not a folder; expected an output folder.")
        self.out, self.fmt, self.args, self.args_hash, self.n_chunks = out, fmt, args, args_hash, n_chunks
        self.table_path = out / f"sweep.{fmt}"
        self.manifest_path = out / "manifest.json"
        self.chunk_dir = out / ".sweep-chunks"
        self.paths = [self.chunk_dir / f"chunk_{c:06d}.{fmt}" for c in range(n_chunks)]
        self.lead = jax.process_index() == 0

    def finished(self) -> tuple[Path, dict] | None:
        """`(table path, summary)` when the folder holds this sweep complete, else None. Raises `InputError` when it
        holds a sweep with other arguments (or an unreadable manifest)."""
        if not self.manifest_path.exists():
            return None
        try:
            old = json.loads(self.manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"{self.manifest_path}: not a sweep manifest; expected a folder of torsion-jax sweep "
                             "outputs or a new folder.") from None
        if old.get("args_hash") != self.args_hash:
            raise InputError(
                f"{self.manifest_path}: holds a sweep with other arguments (hash {str(old.get('args_hash'))[:12]}, "
                f"this run {self.args_hash[:12]}); expected the same arguments to resume, or a new --out folder."
            )
        if old.get("complete") and self.table_path.exists() and (self.out / "summary.json").exists():
            return self.table_path, json.loads((self.out / "summary.json").read_text())
        return None

    def _write_manifest(self, complete: bool) -> None:
        from ..outputs import to_json, write_text_atomic

        write_text_atomic(self.manifest_path, to_json({"args_hash": self.args_hash, "args": self.args,
                                                       "n_chunks": self.n_chunks, "complete": complete}))

    def start(self) -> list[bool]:
        """Create the folder and the manifest (process 0); returns which chunks are already done."""
        if self.lead:
            self.out.mkdir(parents=True, exist_ok=True)
            self.chunk_dir.mkdir(exist_ok=True)
            self._write_manifest(False)
        # Decide once which chunks are done, before any is written: with several processes every one must run the
        # same chunks (each chunk is a collective computation), so the listing is taken before a barrier.
        done = [p.exists() for p in self.paths]
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(f"torsion-jax sweep {self.args_hash[:16]} start")
        return done

    def read_chunk(self, c: int) -> dict[str, np.ndarray]:
        """The columns of the finished chunk `c`."""
        return read_chunk(self.paths[c], self.fmt)

    def write_chunk(self, c: int, cols: dict[str, np.ndarray]) -> None:
        """Record chunk `c` (process 0)."""
        if self.lead:
            write_chunk(cols, self.paths[c], self.fmt)

    def finish(self, summary: dict) -> Path:
        """Stream the chunks into the table, write `summary.json`, mark the manifest complete and remove the chunk
        files (process 0); returns the table's path."""
        from ..outputs import to_json, write_text_atomic

        if self.lead:
            concat_chunks(self.paths, self.table_path, self.fmt)
            write_text_atomic(self.out / "summary.json", to_json(summary))
            self._write_manifest(True)
            for p in self.paths:
                p.unlink(missing_ok=True)
            try:
                self.chunk_dir.rmdir()
            except OSError:
                pass
        return self.table_path
