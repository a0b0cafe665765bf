"""Results as data: tidy tables of spectra (one row per run, channel, frequency and quantity).

`psd.csv` (and `psd.parquet` when pyarrow is installed) has the columns `run`, `channel`, `frequency_hz`,
`quantity`, `value`. `quantity` says which curve a row belongs to — `psd_measured`, `psd_design_model` (the
simulated twin of the run from the design model), `psd_final_model` (a diagnosis's extended model) — and `value` is
the one-sided PSD in (rad/s)²/Hz for an angular-velocity channel, rad²/Hz for an angle. `docs/formats.md` describes
the table; `pandas.read_csv(DIR / "psd.csv")` loads it.
"""

from __future__ import annotations

import csv
import importlib.util
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

PSD_COLUMNS = ("run", "channel", "frequency_hz", "quantity", "value")


def psd_rows(run: str, channel: str, quantity: str, f: Sequence[float], P: Sequence[float]) -> list[tuple]:
    """Rows of one curve: `(run, channel, frequency_hz, quantity, value)` per frequency bin [Hz, PSD unit]."""
    f = np.asarray(f, dtype=float).ravel()
    P = np.asarray(P, dtype=float).ravel()
    if f.shape != P.shape:
        raise ValueError(f"psd_rows: {f.size} frequencies and {P.size} PSD values; expected as many of each.")
    return [(run, channel, float(fi), quantity, float(pi)) for fi, pi in zip(f, P, strict=True)]


def write_psd_table(folder: str | Path, rows: Iterable[tuple], stem: str = "psd") -> list[str]:
    """Write `rows` as `folder/psd.csv`, and `folder/psd.parquet` when pyarrow is installed.

    Call it on the temporary folder of `outputs.atomic_dir`: the files appear together with the command's other
    outputs. **Returns:** the file names written.
    """
    folder = Path(folder)
    rows = list(rows)
    names = [f"{stem}.csv"]
    with open(folder / names[0], "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(PSD_COLUMNS)
        for r, c, f, q, v in rows:
            w.writerow((r, c, repr(f), q, f"{v:.10g}"))
    if importlib.util.find_spec("pyarrow") is not None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = list(zip(*rows, strict=True)) if rows else [[] for _ in PSD_COLUMNS]
        table = pa.table(
            {
                "run": pa.array(cols[0], pa.string()),
                "channel": pa.array(cols[1], pa.string()),
                "frequency_hz": pa.array(cols[2], pa.float64()),
                "quantity": pa.array(cols[3], pa.string()),
                "value": pa.array(cols[4], pa.float64()),
            }
        )
        pq.write_table(table, folder / f"{stem}.parquet")
        names.append(f"{stem}.parquet")
    return names


def read_psd_table(path: str | Path):
    """A `psd.csv` or `psd.parquet` as a pandas DataFrame (needs pandas: `pip install 'torsion-jax[io]'`)."""
    pd = require("pandas", "reading a PSD table")
    path = Path(path)
    if path.suffix == ".parquet":
        require("pyarrow", "reading a Parquet table")
    return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)


def require(module: str, what: str):
    """Import an optional dependency, or raise an `ImportError` whose sentence names the extra that installs it."""
    try:
        return __import__(module)
    except ImportError:
        raise ImportError(
            f"{what} needs {module}, which is not installed; install it with: pip install 'torsion-jax[io]'"
        ) from None


def read_sweep(path: str | Path):
    """A sweep table (`DIR/sweep.parquet` or `.csv`) as a pandas DataFrame, one row per design (needs the `[io]`
    extra: `pip install 'torsion-jax[io]'`)."""
    require("pandas", "reading a sweep table")
    p = Path(path)
    if p.suffix == ".parquet" or (p.is_dir() and (p / "sweep.parquet").exists()):
        require("pyarrow", "reading a Parquet table")
    import pandas as pd

    if p.is_dir():
        p = p / ("sweep.parquet" if (p / "sweep.parquet").exists() else "sweep.csv")
    if p.suffix == ".parquet":
        return pd.read_parquet(p)
    return pd.read_csv(p)
