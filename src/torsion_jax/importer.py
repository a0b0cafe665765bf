"""Bench exports → `drive-unit-measurement/1`: the `torsion-jax import` command and `Measurement.from_arrays`.

A bench export is a CSV file as a bench software writes it (any header names, `,` `;` tab or `|` as delimiter, a
decimal point or comma, preamble lines above the header, a time column or none) or a UFF file whose datasets 58 hold
the signals. A channel map `COLUMN=DOF:UNIT` picks each signal (a CSV header name, a UFF `id1`, or a 1-based column /
dataset number), names the model DOF its sensor sees and the unit it is in; everything is converted once to SI
(rad/s, rad) and written with `write_measurement`, so the result reads back with `read_measurement`.

This is an I/O edge: every failure is an `InputError` whose one sentence names the file, the column or dataset, the
value found and what was expected. Nothing is written before all checks (including the plausibility of the mean
speeds, `measurement.check_plausibility`) have passed.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import InputError, require_file
from .measurement import (  # noqa: F401  (ChannelSpec, parse_channel_spec, from_arrays: re-exported)
    SENSOR_TYPES,
    UNITS,
    ChannelSpec,
    build_measurement,
    check_channel_specs,
    check_increasing_times,
    from_arrays,
    parse_channel_spec,
    read_uff_sets,
)

DELIMITERS = (";", "\t", ",", "|")
# A time stamp may sit at most this fraction of a sample period off the uniform grid (rounded stamps in text files);
# a missing or repeated sample is a whole period off.
TIME_TOLERANCE_PERIODS = 0.45
# a --sample-rate and the time column must agree this closely
SAMPLE_RATE_AGREEMENT = 1e-3
_TIME_NAME = re.compile(r"^\s*(time|t|zeit|temps|tiempo)(\b|_)", re.IGNORECASE)  # 'Time [s]', 'time_s', 't'…
_TIME_UNITS = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "min": 60.0}


# --- what the lab knows of its chain: --sensor-model and --anti-alias-filter ---------------------------------------

_SENSOR_KEYS = ("counts_per_rev", "timer_resolution_s")
_FILTER_KINDS = ("analog", "digital")


def parse_sensor_model(text: str, specs: Sequence[ChannelSpec], where: str = "--sensor-model") -> tuple[str, dict]:
    """`DOF=TYPE[:counts_per_rev=N][:timer_resolution_s=S]` → (the DOF, the sidecar's `sensor_model` object), for
    every channel mapped to that DOF (an angle and a speed of one shaft come from one sensor)."""
    example = "e.g. 'rotor=encoder:counts_per_rev=2048' or 'driveshaft=vibrometer'"
    if "=" not in text:
        raise InputError(f"{where}: value {text!r}; expected DOF=TYPE[:KEY=VALUE…], {example}.")
    dof, rhs = (x.strip() for x in text.split("=", 1))
    parts = [x.strip() for x in rhs.split(":")]
    if dof not in {s.dof for s in specs}:
        raise InputError(f"{where}: value {text!r} names DOF {dof!r}, which no --channel maps; expected one of: "
                         f"{', '.join(dict.fromkeys(s.dof for s in specs))}.")
    if parts[0] not in SENSOR_TYPES:
        raise InputError(f"{where}: value {text!r} has sensor type {parts[0]!r}; expected one of: "
                         f"{', '.join(SENSOR_TYPES)}.")
    out: dict = {"type": parts[0]}
    for kv in parts[1:]:
        key, _, val = (x.strip() for x in kv.partition("="))
        if key not in _SENSOR_KEYS:
            raise InputError(f"{where}: value {text!r} has key {key!r}; expected one of: {', '.join(_SENSOR_KEYS)}.")
        try:
            num = float(val)
        except ValueError:
            num = float("nan")
        if not (math.isfinite(num) and num > 0):
            raise InputError(f"{where}: value {text!r} has {key} {val!r}; expected a positive number.")
        out[key] = int(num) if key == "counts_per_rev" and num.is_integer() else num
    return dof, out


def parse_anti_alias_filter(text: str, where: str = "--anti-alias-filter") -> dict:
    """`ORDER:CORNER_HZ[:analog|digital]` → the sidecar's `anti_alias_filter` object (a Butterworth magnitude; the
    corner is checked against the record's Nyquist rate once the rate is known)."""
    parts = [x.strip() for x in str(text).split(":")]
    if len(parts) not in (2, 3):
        raise InputError(f"{where}: value {text!r}; expected ORDER:CORNER_HZ[:analog|digital], e.g. '8:4000:digital'.")
    try:
        order, corner = float(parts[0]), float(parts[1])
    except ValueError:
        order = corner = float("nan")
    if not (math.isfinite(order) and order > 0 and math.isfinite(corner) and corner > 0):
        raise InputError(f"{where}: value {text!r}; expected a positive order and a positive corner frequency [Hz], "
                         "e.g. '8:4000:digital'.")
    out: dict = {"order": int(order) if order.is_integer() else order, "corner_hz": corner}
    if len(parts) == 3:
        if parts[2] not in _FILTER_KINDS:
            raise InputError(f"{where}: value {text!r} has kind {parts[2]!r}; expected analog or digital.")
        out["kind"] = parts[2]
    return out


def with_chain(meas, sensor_models: dict, anti_alias: dict | None, where: str = "--anti-alias-filter"):
    """The measurement with the declared sensor models (by DOF) and recorder filter of the lab."""
    if anti_alias is not None and not anti_alias["corner_hz"] < meas.sample_rate_hz / 2:
        raise InputError(f"{where}: corner {anti_alias['corner_hz']:g} Hz; expected a corner below the record's "
                         f"Nyquist rate ({meas.sample_rate_hz / 2:g} Hz).")
    chans = tuple(dataclasses.replace(c, sensor_model=dict(sensor_models[c.dof])) if c.dof in sensor_models else c
                  for c in meas.channels)
    return dataclasses.replace(meas, channels=chans,
                               anti_alias_filter=dict(anti_alias) if anti_alias is not None else meas.anti_alias_filter)


# --- CSV exports ------------------------------------------------------------------------------------------------------


def _decode(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror}); expected a readable bench export.") from None
    for enc in ("utf-8-sig", "cp1252"):
        try:
            return raw.decode(enc)
        except UnicodeDecodeError:
            continue
    return raw.decode("latin-1")


def _to_float(cell: str, decimal: str) -> float:
    c = cell.strip().strip('"').strip()
    if decimal == ",":
        c = c.replace(".", "").replace(",", ".") if re.fullmatch(r"[-+]?\d{1,3}(\.\d{3})+,\d*", c) else c.replace(
            ",", "."
        )
    return float(c)


def _is_numeric_row(cells: list[str], decimal: str) -> bool:
    try:
        for c in cells:
            _to_float(c, decimal)
    except ValueError:
        return False
    return True


def _sniff(lines: list[str]) -> tuple[str, str, int]:
    """(delimiter, decimal mark, index of the first data line) of a CSV export, from its last lines."""
    tail = [ln for ln in lines[-50:] if ln.strip()]
    for d in DELIMITERS:
        rows = list(csv.reader(tail, delimiter=d))
        widths = {len(r) for r in rows}
        if len(widths) != 1 or widths.pop() < 2:
            continue
        for decimal in ((".", ",") if d != "," else (".",)):
            if all(_is_numeric_row(r, decimal) for r in rows):
                # the data block starts at the first row of that width that is numeric, like the three after it
                width = len(rows[0])
                all_rows = list(csv.reader(lines, delimiter=d))
                ok = [len(r) == width and _is_numeric_row(r, decimal) for r in all_rows]
                for i in range(len(lines)):
                    if ok[i] and all(ok[i : i + 4]):
                        return d, decimal, i
    return "", "", -1


def _broken_row(path: Path, lines: list[str]) -> str | None:
    """Why a file whose data block was not found cannot be read, where one row is to blame: the data block found
    without its last line (a record cut off while written) or with one malformed line in its last 50 (a row with
    another number of fields, a cell that is not a number). **Returns:** the sentence, or None."""
    if len(lines) > 5:
        d, decimal, first = _sniff(lines[:-1])
        if d:
            n = len(next(csv.reader([lines[first]], delimiter=d)))
            got = next(csv.reader([lines[-1]], delimiter=d), [])
            what = (f"has {len(got)} fields where the {len(lines) - 1 - first} data rows above have {n}"
                    if len(got) != n else "holds a cell that is not a number")
            return (f"{path}: line {len(lines)} (the last) {lines[-1][:60]!r} {what}: the file looks cut off; "
                    "expected complete rows (delete that line to import the rows above it).")
    tail0 = max(0, len(lines) - 50)
    for k in range(len(lines) - 1, tail0 - 1, -1):
        rest = lines[:k] + lines[k + 1:]
        d, decimal, first = _sniff(rest)
        if d and first <= k:
            n = len(next(csv.reader([rest[first]], delimiter=d)))
            return (f"{path}: line {k + 1} {lines[k][:60]!r} is not a row of {n} numbers like the data rows around "
                    f"it (delimiter {d!r}, decimal mark {decimal!r}); expected one row of numbers per line.")
    return None


def read_csv_export(path: str | Path) -> tuple[list[str], list[list[str]], str, int]:
    """The header names, the data rows (cells as text), the decimal mark and the file line of the first data row.

    Lines above the header (a bench software's preamble) are ignored; a file without a header row gets the column
    numbers `1`, `2`, … as names.
    """
    path = Path(path)
    text = _decode(path)
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError(f"{path}: is empty; expected a bench export with a header row and data rows.")
    d, decimal, first = _sniff(lines)
    if not d:
        why = _broken_row(path, lines)
        if why:
            raise InputError(why)
        raise InputError(
            f"{path}: no block of data rows found (last row {lines[-1][:60]!r}); expected rows of numbers separated "
            "by ',', ';', tab or '|', the same number in every row."
        )
    rows = [r for r in csv.reader(lines[first:], delimiter=d) if any(c.strip() for c in r)]
    width = len(rows[0])
    if first > 0:
        header = [h.strip().strip('"').strip() for h in next(csv.reader([lines[first - 1]], delimiter=d))]
        if len(header) != width:
            raise InputError(
                f"{path}: header row {lines[first - 1][:80]!r} has {len(header)} fields; expected {width} like the "
                f"data rows (delimiter {d!r})."
            )
    else:
        header = [str(i + 1) for i in range(width)]
    return header, rows, decimal, first + 1


def _find_column(path: Path, header: list[str], column: str, what: str = "column") -> int:
    if column in header:
        if header.count(column) > 1:
            raise InputError(f"{path}: {what} {column!r} appears {header.count(column)} times; expected it once.")
        return header.index(column)
    folded = [h.casefold() for h in header]
    if folded.count(column.casefold()) == 1:
        return folded.index(column.casefold())
    num = column.lstrip("#")
    if num.isdigit() and 1 <= int(num) <= len(header):
        return int(num) - 1
    raise InputError(
        f"{path}: has no {what} {column!r}; expected one of: {', '.join(repr(h) for h in header)} (or a 1-based "
        "number)."
    )


def _numeric_column(path: Path, rows: list[list[str]], j: int, name: str, decimal: str, line0: int) -> np.ndarray:
    out = np.empty(len(rows))
    for i, r in enumerate(rows):
        try:
            out[i] = _to_float(r[j], decimal)
        except (ValueError, IndexError):
            cell = r[j] if j < len(r) else ""
            raise InputError(
                f"{path}: line {line0 + i}, column {name!r} holds {cell.strip()[:40]!r}; expected a number "
                f"(decimal mark {decimal!r})."
            ) from None
    if not np.all(np.isfinite(out)):
        i = int(np.flatnonzero(~np.isfinite(out))[0])
        raise InputError(f"{path}: line {line0 + i}, column {name!r} holds {float(out[i])}; expected a finite number.")
    return out


def _time_scale(name: str) -> float:
    m = re.search(r"[\[(]\s*([a-zµ]+)\s*[\])]|/\s*([a-zµ]+)\s*$|_([a-zµ]+)$", name, re.IGNORECASE)
    unit = next((g for g in (m.groups() if m else ()) if g), "s").lower()
    return _TIME_UNITS.get(unit, 1.0)


def sample_rate_from_time(path: Path, where: str, t: np.ndarray, sample_rate_hz: float | None) -> float:
    """The sample rate of a time column [Hz], checked for a uniform, increasing time base (and against a given rate)."""
    if t.size < 2:
        raise InputError(f"{path}: {where} holds {t.size} time stamp(s); expected a record of many samples.")
    check_increasing_times(path, where, t)
    idx = np.arange(t.size, dtype=float)
    slope, t0 = np.polyfit(idx, t, 1)  # least squares: rounded stamps average out
    fs_est = 1.0 / slope
    fs = float(sample_rate_hz) if sample_rate_hz is not None else fs_est
    if sample_rate_hz is not None and abs(fs_est / fs - 1.0) > SAMPLE_RATE_AGREEMENT:
        raise InputError(
            f"{path}: {where} has a sample rate of {fs_est:.6g} Hz; expected --sample-rate {fs:g} Hz (within "
            f"{SAMPLE_RATE_AGREEMENT:.1%})."
        )
    if sample_rate_hz is None:
        r = round(fs_est)
        if abs(fs_est - r) <= 1e-6 * fs_est:
            fs = float(r)
    resid = (t - t[0]) * fs - idx
    resid -= np.median(resid)
    worst = int(np.argmax(np.abs(resid)))
    if abs(resid[worst]) > TIME_TOLERANCE_PERIODS:
        raise InputError(
            f"{path}: {where} is non-uniform at sample {worst} (t = {t[worst]!r} s is {resid[worst]:+.3g} sample "
            f"periods off the uniform grid at {fs:.6g} Hz); expected evenly spaced samples (a missing or repeated "
            "sample?)."
        )
    return fs


def _signals_from_csv(path: Path, specs: Sequence[ChannelSpec], sample_rate_hz: float | None, time_column: str | None):
    header, rows, decimal, line0 = read_csv_export(path)
    if time_column is not None:
        jt: int | None = _find_column(path, header, time_column, "time column")
    else:
        cands = [j for j, h in enumerate(header) if _TIME_NAME.match(h)]
        jt = cands[0] if cands else None
    cols = []
    for s in specs:
        j = _find_column(path, header, s.column)
        if j == jt:
            raise InputError(f"{path}: column {s.column!r} is the time column; expected a signal column.")
        cols.append(_numeric_column(path, rows, j, header[j], decimal, line0))
    if jt is not None:
        t = _numeric_column(path, rows, jt, header[jt], decimal, line0) * _time_scale(header[jt])
        fs = sample_rate_from_time(path, f"time column {header[jt]!r}", t, sample_rate_hz)
    elif sample_rate_hz is not None:
        fs = float(sample_rate_hz)
    else:
        raise InputError(
            f"{path}: has no time column (columns: {', '.join(repr(h) for h in header)}); expected a column named "
            "'Time …' or a --sample-rate HZ."
        )
    return np.column_stack(cols), fs


# --- UFF exports ------------------------------------------------------------------------------------------------------


def _signals_from_uff(path: Path, specs: Sequence[ChannelSpec], sample_rate_hz: float | None):
    types, sets = read_uff_sets(path, "datasets 58")
    if not sets:
        raise InputError(f"{path}: holds no UFF dataset; expected datasets 58 (time responses).")
    ids = [str(ds.get("id1", "")).strip() for ds in sets]
    cols, fss = [], []
    for s in specs:
        if s.column in ids:
            k = ids.index(s.column)
        elif s.column.lstrip("#").isdigit() and 1 <= int(s.column.lstrip("#")) <= len(sets):
            k = int(s.column.lstrip("#")) - 1
        else:
            raise InputError(
                f"{path}: has no dataset with id1 {s.column!r}; expected one of: {', '.join(repr(i) for i in ids)} "
                "(or a 1-based dataset number)."
            )
        where = f"dataset {k + 1} ({ids[k]!r})"
        if types[k] != 58 or sets[k].get("type") != 58:
            raise InputError(f"{path}: {where} is of type {types[k]}; expected dataset 58 (a time response).")
        ds = sets[k]
        if ds.get("func_type") not in (0, 1):
            raise InputError(f"{path}: {where} has function type {ds.get('func_type')!r}; expected 1 (time response).")
        y = np.asarray(ds.get("data"))
        if y.ndim != 1 or np.iscomplexobj(y) or y.size != ds.get("num_pts"):
            raise InputError(
                f"{path}: {where} holds {y.size} values; expected num_pts = {ds.get('num_pts')} real values (the "
                "file may be truncated)."
            )
        if ds.get("abscissa_spacing") == 1:
            inc = float(ds.get("abscissa_inc", float("nan")))
            if not (math.isfinite(inc) and inc > 0):
                raise InputError(f"{path}: {where} has abscissa increment {inc!r}; expected a positive time step [s].")
            fs = 1.0 / inc
            if sample_rate_hz is not None and abs(fs / sample_rate_hz - 1.0) > SAMPLE_RATE_AGREEMENT:
                raise InputError(
                    f"{path}: {where} has a sample rate of {fs:.6g} Hz; expected --sample-rate {sample_rate_hz:g} Hz."
                )
            fs = float(sample_rate_hz) if sample_rate_hz is not None else fs
        else:
            fs = sample_rate_from_time(path, f"{where} abscissa", np.asarray(ds["x"], dtype=float), sample_rate_hz)
        if cols and y.size != cols[0].size:
            raise InputError(
                f"{path}: {where} holds {y.size} samples; expected {cols[0].size} like the first mapped dataset."
            )
        if fss and abs(fs / fss[0] - 1.0) > 1e-5:
            raise InputError(
                f"{path}: {where} is sampled at {fs:.6g} Hz; expected {fss[0]:.6g} Hz like the first mapped dataset."
            )
        cols.append(np.asarray(y, dtype=np.float64))
        fss.append(fs)
    fs = fss[0]
    r = round(fs)
    if abs(fs - r) <= 1e-5 * fs:  # E13.5 abscissa increments: 6 significant digits
        fs = float(r)
    return np.column_stack(cols), fs


# --- building the measurement -----------------------------------------------------------------------------------------


def import_export(
    data_path: str | Path,
    channel_specs: Sequence[str],
    *,
    motor_torque_Nm: float,
    rotor_speed_rpm: str | float,
    out: str | Path,
    design: str | Path | None = None,
    sample_rate_hz: float | None = None,
    time_column: str | None = None,
    data_format: str = "csv",
    unit_under_test: str = "",
    notes: str = "",
    sensor_models: Sequence[str] = (),
    anti_alias_filter: str | None = None,
) -> Path:
    """Read a bench export (CSV or UFF58), convert it, validate it and write the sidecar `out` plus its data file.

    `sensor_models` (`DOF=TYPE[:KEY=VALUE…]`, `parse_sensor_model`) and `anti_alias_filter`
    (`ORDER:CORNER_HZ[:KIND]`, `parse_anti_alias_filter`) write what the lab knows of its measurement chain into the
    sidecar (docs/formats.md §1).

    **Returns:** the sidecar path. Nothing is written unless every check passes; the export is never modified.
    """
    src = Path(data_path)
    require_file(src, not_found="not found; expected a bench export (CSV or UFF).",
                 expected="a bench export file (CSV or UFF)")
    out = Path(out)
    if out.suffix.lower() != ".json":
        raise InputError(f"--out: value {str(out)!r}; expected a sidecar path ending in .json.")
    if sample_rate_hz is not None and not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise InputError(f"--sample-rate: value {sample_rate_hz!r}; expected a positive rate [Hz].")
    specs = [parse_channel_spec(s) for s in channel_specs]
    check_channel_specs(specs, str(src))
    declared: dict = {}
    for text in sensor_models:
        dof, sm = parse_sensor_model(text, specs)
        if dof in declared:
            raise InputError(f"--sensor-model: DOF {dof!r} declared twice; expected one sensor model per DOF.")
        declared[dof] = sm
    aa = parse_anti_alias_filter(anti_alias_filter) if anti_alias_filter is not None else None
    is_uff = _looks_like_uff(src)
    if is_uff:
        data, fs = _signals_from_uff(src, specs, sample_rate_hz)
    else:
        data, fs = _signals_from_csv(src, specs, sample_rate_hz, time_column)
    meas = build_measurement(
        data,
        specs,
        sample_rate_hz=fs,
        motor_torque_Nm=motor_torque_Nm,
        rotor_speed_rpm=rotor_speed_rpm,
        design=design,
        name=out.stem,
        unit_under_test=unit_under_test,
        notes=notes or f"imported from {src.name}",
        source=str(src),
        provenance={"imported_from": src.name, "channels": list(channel_specs)},
        rate_option="--sample-rate" if sample_rate_hz is not None else None,
    )
    meas = with_chain(meas, declared, aa)
    data_out = out.with_suffix(".csv" if data_format == "csv" else ".uff")
    if src.resolve() in (out.resolve(), data_out.resolve()):
        raise InputError(f"--out: {str(out)!r} would overwrite the export {src}; expected another name.")
    from .measurement import write_measurement

    return write_measurement(meas, out, data_format)


def _looks_like_uff(path: Path) -> bool:
    if path.suffix.lower() in (".uff", ".unv", ".uf"):
        return True
    if path.suffix.lower() in (".csv", ".txt", ".tsv", ".dat"):
        return False
    with open(path, "rb") as fh:
        head = fh.read(200).lstrip()
    return head.startswith(b"-1")


