"""Atomic outputs: everything is written under a temporary name and renamed when complete (docs/formats.md §4).

A command that fails half-way leaves no partial output behind, and never touches its inputs.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def _default(o: Any):
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "item") and getattr(o, "shape", None) == ():
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def to_json(obj: Any) -> str:
    """JSON text of `obj`, NumPy/JAX scalars and arrays included; non-finite floats become null."""

    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (float, np.floating)):
            return float(x) if np.isfinite(x) else None
        if isinstance(x, np.ndarray) or (hasattr(x, "shape") and hasattr(x, "dtype")):
            return clean(np.asarray(x).tolist())
        return x

    return json.dumps(clean(obj), indent=2, default=_default)


def check_output_path(out: str | Path, *, folder: bool, option: str = "--out") -> None:
    """Refuse, before any work, an output the command could not write: a folder output (`folder`) that is an existing
    file or lies under one, a file output that is an existing folder or lies under a file, or a place without write
    permission. Raises `InputError` (one sentence: the option, the path, what is wrong, what is expected)."""
    from .errors import InputError

    out = Path(out)
    what = "an output folder" if folder else "a sidecar path RUN.json"
    if out.exists():
        if folder and not out.is_dir():
            raise InputError(f"{option}: {str(out)!r} is an existing file; expected {what} (new or existing).")
        if not folder and out.is_dir():
            raise InputError(f"{option}: {str(out)!r} is an existing folder; expected {what}.")
    anc = out if (folder and out.exists()) else out.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise InputError(f"{option}: {str(out)!r} lies under {str(anc)!r}, which is a file; expected {what} in a "
                         "folder.")
    if anc.exists() and not os.access(anc, os.W_OK | os.X_OK):
        raise InputError(f"{option}: {str(out)!r} cannot be written ({str(anc)!r} is not writable); expected {what} "
                         "in a writable folder.")


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write `text` to `path` via a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are ordinary files
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_dir(out: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside `out`; on success its files are moved into `out` (created if needed).

    Existing files in `out` that the command does not write are left alone; on failure nothing in `out` changes.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        yield tmp
        out.mkdir(parents=True, exist_ok=True)
        for f in sorted(tmp.rglob("*")):
            if f.is_file():
                dest = out / f.relative_to(tmp)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(f, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
