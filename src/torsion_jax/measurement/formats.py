"""The files of a `drive-unit-measurement/1` measurement (docs/formats.md §2): read, validate, write.

A measurement is a JSON sidecar that describes one steady-state (or ramp-up) run and names its data file, relative to
the sidecar: either Universal File Format dataset 58 (one dataset per channel in channel order, `id1` = channel name,
binary or ASCII, read and written with `pyuff`) or CSV (header row `time_s,<channel names…>`).

This is an I/O edge: every check of docs/formats.md §5 on the sidecar's keys and on the data file's layout lives here
(the checks of the samples and of their plausibility are `validate`'s), and every failure is an `InputError` whose one
sentence names the file, the key or column, the value found and what was expected. Readers never modify their input;
the writer is atomic (data file and sidecar are written under temporary names and renamed, the sidecar last, so a
reader never sees a sidecar whose data file is incomplete).

The time axis of a record is `t_i = i / sample_rate_hz`; the data file's own time stamps are checked against it and
then not used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tempfile
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, require_file
from .channels import (
    CHANNEL_NAME_RULE,
    CHANNEL_OPTIONAL,
    CHANNEL_REQUIRED,
    DATA_FORMATS,
    DEFAULT_DOFS,
    FORMAT,
    MIN_SAMPLES,
    QUANTITY_UNITS,
    RUNS,
    SENSOR_TYPES,
    SIDECAR_OPTIONAL,
    SIDECAR_REQUIRED,
    TIME_COLUMN,
    Channel,
    valid_channel_name,
)
from .data import Measurement
from .validate import check_plausibility, check_samples, check_time_axis, rate_mismatch, speed_factors

# --- the sidecar's keys: one sentence per bad key ---------------------------------------------------------------------


def _is_number(v: Any) -> bool:
    """A JSON number: an int or a float, not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fail(path: Path, key: str, value: Any, expected: str) -> InputError:
    """The one sentence for a bad value: the file, the key, the value found (shortened) and what was expected."""
    return InputError(f"{path}: key '{key}' has value {_short(value)}; expected {expected}.")


def _short(value: Any, limit: int = 80) -> str:
    """`repr(value)`, cut to `limit` characters for a message."""
    s = repr(value)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _check_keys(path: Path, obj: Any, where: str, required: Sequence[str], optional: Sequence[str]) -> None:
    """`obj` (the object at key `where`) is a JSON object with every `required` key and no key outside `optional`."""
    if not isinstance(obj, dict):
        raise _fail(path, where, obj, "a JSON object")
    for k in obj:
        if k not in required and k not in optional:
            raise InputError(
                f"{path}: unknown key '{_join(where, k)}'; expected one of: "
                f"{', '.join(list(required) + list(optional))}."
            )
    for k in required:
        if k not in obj:
            raise InputError(f"{path}: key '{_join(where, k)}' is missing.")


def _join(where: str, key: str) -> str:
    """The dotted name of `key` inside the object at `where` (`""` for the top level)."""
    return f"{where}.{key}" if where else key


def _number(path: Path, obj: dict, where: str, key: str, *, positive=False, nonneg=False) -> float:
    """`obj[key]` as a finite float, positive or non-negative if asked."""
    v = obj[key]
    name = _join(where, key)
    if not _is_number(v):
        raise _fail(path, name, v, "a number")
    v = float(v)
    if not math.isfinite(v):
        raise _fail(path, name, v, "a finite number")
    if positive and not v > 0:
        raise _fail(path, name, v, "a positive number")
    if nonneg and v < 0:
        raise _fail(path, name, v, "a non-negative number")
    return v


def _string(path: Path, obj: dict, where: str, key: str, *, nonempty=False) -> str:
    """`obj[key]` as a string, not blank if asked."""
    v = obj[key]
    if not isinstance(v, str) or (nonempty and not v.strip()):
        raise _fail(path, _join(where, key), v, "a non-empty string" if nonempty else "a string")
    return v


def _reject_constant(name: str):
    """`json.loads`'s hook for `NaN`, `Infinity` and `-Infinity`: refuse them."""
    raise ValueError(name)


def _pairs_no_duplicates(pairs):
    """`json.loads`'s hook for each object: refuse a key that appears twice (JSON keeps the last one silently)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


class _DuplicateKey(Exception):
    """A key that appears twice in one JSON object (the key is `args[0]`)."""


def _load_sidecar(path: Path) -> dict:
    """The sidecar's JSON object: UTF-8, valid JSON, finite numbers, no key twice, an object at the top."""
    require_file(
        path,
        not_found=f"measurement sidecar not found; expected a {FORMAT} JSON file.",
        expected=f"a {FORMAT} JSON sidecar",
    )
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.start}); expected a {FORMAT} JSON sidecar.") from None
    except OSError as exc:
        raise InputError(
            f"{path}: cannot be read ({exc.strerror}); expected a readable {FORMAT} JSON sidecar."
        ) from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_pairs_no_duplicates)
    except _DuplicateKey as exc:
        raise InputError(f"{path}: key '{exc.args[0]}' appears twice; expected each key once.") from None
    except ValueError as exc:
        if isinstance(exc, json.JSONDecodeError):
            raise InputError(
                f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno}); expected a {FORMAT} "
                "sidecar."
            ) from None
        raise InputError(
            f"{path}: holds the non-finite constant {exc.args[0]}; expected finite JSON numbers."
        ) from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply; expected a {FORMAT} sidecar.") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: top level is {type(obj).__name__}; expected a JSON object ({FORMAT}).")
    return obj


# --- reading ----------------------------------------------------------------------------------------------------------

# relative slack on `min_duration_s`: a record of exactly that length passes whatever the rounding of n / fs
_DURATION_SLACK = 1e-12


@dataclass(frozen=True)
class _Sidecar:
    """A validated sidecar: the `Measurement`'s metadata (`meta`, plus the sidecar's `duration`), its channels, the
    data file and its format, the sample rate `fs` [Hz] and the sample count the data file must hold."""

    meta: dict
    channels: tuple[Channel, ...]
    data_path: Path
    data_format: str
    fs: float
    n_expected: int


def _parse_sidecar(path: Path, obj: dict, dofs: Sequence[str]) -> _Sidecar:
    """Validate a sidecar's keys and build its `_Sidecar`. Long by nature: one check per key of the format, in the
    order of docs/formats.md §2, each with its own one-sentence message."""
    if "format" not in obj:
        raise InputError(f"{path}: key 'format' is missing; expected \"{FORMAT}\".")
    if obj["format"] != FORMAT:
        raise _fail(path, "format", obj["format"], f'"{FORMAT}"')
    _check_keys(path, obj, "", SIDECAR_REQUIRED, SIDECAR_OPTIONAL)

    uut = _string(path, obj, "", "unit_under_test")
    arrangement = _string(path, obj, "", "arrangement", nonempty=True)
    if arrangement != "test_bench":
        raise _fail(path, "arrangement", arrangement, '"test_bench"')
    run = obj.get("run", "steady")
    if run not in RUNS:
        raise _fail(path, "run", run, '"steady" or "ramp"')

    op = obj["operating_point"]
    _check_keys(path, op, "operating_point", ("motor_torque_Nm", "rotor_speed_rpm"), ())
    torque = _number(path, op, "operating_point", "motor_torque_Nm", nonneg=True)
    rpm_raw = op["rotor_speed_rpm"]
    key = "operating_point.rotor_speed_rpm"
    if run == "ramp":
        if (
            not isinstance(rpm_raw, list)
            or len(rpm_raw) != 2
            or not all(_is_number(v) and math.isfinite(float(v)) and float(v) > 0 for v in rpm_raw)
        ):
            raise _fail(path, key, rpm_raw, "[start, end] with two positive speeds in rpm for a ramp run")
        if float(rpm_raw[0]) == float(rpm_raw[1]):
            raise _fail(
                path, key, rpm_raw, 'two different speeds [start, end] for a ramp run (equal speeds: use run "steady")'
            )
        rpm: float | tuple[float, float] = (float(rpm_raw[0]), float(rpm_raw[1]))
    else:
        if isinstance(rpm_raw, list):
            raise _fail(
                path,
                key,
                rpm_raw,
                'one positive speed in rpm for a steady run (a [start, end] pair needs "run": "ramp")',
            )
        rpm = _number(path, op, "operating_point", "rotor_speed_rpm", positive=True)

    fs = _number(path, obj, "", "sample_rate_hz", positive=True)
    duration = _number(path, obj, "", "duration_s", positive=True)
    n_expected = int(round(duration * fs))
    if n_expected < MIN_SAMPLES:
        raise _fail(path, "duration_s", duration, f"a record of at least {MIN_SAMPLES} samples at {fs:g} Hz")

    data = obj["data"]
    _check_keys(path, data, "data", ("file", "format"), ())
    fname = _string(path, data, "data", "file", nonempty=True)
    dformat = data["format"]
    if dformat not in DATA_FORMATS:
        raise _fail(path, "data.format", dformat, '"uff58" or "csv"')

    chans = obj["channels"]
    if not isinstance(chans, list) or not chans:
        raise _fail(path, "channels", chans, "a non-empty list of channel objects")
    channels = []
    seen = set()
    for i, ch in enumerate(chans):
        where = f"channels[{i}]"
        _check_keys(path, ch, where, CHANNEL_REQUIRED, CHANNEL_OPTIONAL)
        name = _string(path, ch, where, "name", nonempty=True)
        if not valid_channel_name(name):
            raise _fail(path, f"{where}.name", name, CHANNEL_NAME_RULE)
        if name in seen:
            raise _fail(path, f"{where}.name", name, "a channel name used once")
        seen.add(name)
        dof = _string(path, ch, where, "dof")
        if dof not in dofs:
            raise _fail(path, f"{where}.dof", dof, f"one of the model's DOFs: {', '.join(dofs)}")
        quantity = _string(path, ch, where, "quantity")
        if quantity not in QUANTITY_UNITS:
            raise _fail(path, f"{where}.quantity", quantity, f"one of: {', '.join(QUANTITY_UNITS)}")
        unit = _string(path, ch, where, "unit")
        if unit != QUANTITY_UNITS[quantity]:
            raise _fail(path, f"{where}.unit", unit, f'"{QUANTITY_UNITS[quantity]}" for quantity {quantity} (SI)')
        sensor = _string(path, ch, where, "sensor") if "sensor" in ch else ""
        sensor_model = _sensor_model(path, ch, where, quantity) if "sensor_model" in ch else None
        channels.append(Channel(name, dof, quantity, unit, sensor, sensor_model))

    design = None
    if "design" in obj:
        d = _string(path, obj, "", "design", nonempty=True)
        design = _resolve_design_ref(path, d)
    notes = _string(path, obj, "", "notes") if "notes" in obj else ""
    provenance = obj.get("provenance", {})
    if not isinstance(provenance, dict):
        raise _fail(path, "provenance", provenance, "a JSON object")

    anti_alias = _anti_alias(path, obj, fs) if "anti_alias_filter" in obj else None
    data_path = path.parent / fname
    meta = dict(
        anti_alias_filter=anti_alias,
        unit_under_test=uut,
        arrangement=arrangement,
        run=run,
        motor_torque_Nm=torque,
        rotor_speed_rpm=rpm,
        design=design,
        notes=notes,
        provenance=provenance,
        duration=duration,
    )
    return _Sidecar(meta, tuple(channels), data_path, dformat, fs, n_expected)


def _resolve_design_ref(sidecar: Path, ref: str) -> Path:
    """The sidecar's `design`: a path relative to the sidecar, or the name of a bundled example (`rdu1`)."""
    p = Path(ref)
    if not p.is_absolute():
        cand = sidecar.parent / p
        if not cand.exists():
            from ..design import BUNDLED, bundled_path

            if ref in BUNDLED:
                return bundled_path(ref)
        p = cand
    return Path(os.path.normpath(p))


def sidecar_design(path: str | Path) -> Path | None:
    """The design a sidecar names (resolved against its folder, or a bundled example), without reading its data.

    Lets a command choose the model — and so the DOF names a channel may use — before validating the files.
    """
    path = Path(path)
    obj = _load_sidecar(path)
    if "design" not in obj:
        return None
    return _resolve_design_ref(path, _string(path, obj, "", "design", nonempty=True))


def read_measurement(
    path: str | Path,
    *,
    dofs: Iterable[str] | None = None,
    min_duration_s: float | None = None,
    design: str | Path | Any | None = None,
) -> Measurement:
    """Read and validate a `drive-unit-measurement/1` sidecar and its data file.

    **Arguments:**
    - `path`: the JSON sidecar.
    - `dofs`: the DOF names a channel may name (default: the 8 DOFs; pass `dof_names(model)` for an extended model).
    - `min_duration_s`: the shortest record the caller can use [s] (e.g. for a frequency resolution), or `None`.
    - `design`: the design whose gear ratios the plausibility check uses (a path, a bundled name or a model); by
      default the design the sidecar names. Without any design only the rotor-side channels (ratio 1) are checked.

    **Returns:** a `Measurement` with SI data of shape (n_samples, n_channels).

    **Raises:** `InputError` with one sentence naming the file, the key or column, the value and the expectation, for
    every violation of docs/formats.md §2 and §5: unknown format, missing/unknown keys, wrong types, signs or units, a
    DOF or quantity not known, a sample rate that disagrees with the data file, a non-increasing or irregular time
    column, NaN/inf samples, a clipped or constant channel, a truncated or unreadable data file, a missing data file,
    a record shorter than the sidecar's `duration_s` or than `min_duration_s`, and a channel whose mean speed
    disagrees with the operating point by more than 5 % (`check_plausibility`).
    """
    path = Path(path)
    obj = _load_sidecar(path)
    sc = _parse_sidecar(path, obj, tuple(dofs) if dofs is not None else DEFAULT_DOFS)
    dp = sc.data_path
    if not dp.exists():
        raise _fail(path, "data.file", dp.name, f"an existing data file beside the sidecar ({dp} not found)")
    if not dp.is_file():
        raise _fail(path, "data.file", dp.name, "a regular file, not a directory")
    if sc.data_format == "csv":
        data = _read_csv(dp, sc)
    else:
        data = _read_uff58(dp, sc)
    n = data.shape[0]
    if n != sc.n_expected:
        raise InputError(
            f"{dp}: holds {n} samples per channel; expected {sc.n_expected} (duration_s = {sc.meta['duration']:g} s "
            f"at sample_rate_hz = {sc.fs:g} Hz in {path.name}); the file may be truncated."
        )
    check_samples(dp, data, sc.channels, sc.fs)
    if min_duration_s is not None and n / sc.fs < min_duration_s * (1 - _DURATION_SLACK):
        raise _fail(path, "duration_s", n / sc.fs, f"a record of at least {min_duration_s:g} s")
    m = sc.meta
    check_plausibility(
        data,
        sc.channels,
        m["run"],
        m["rotor_speed_rpm"],
        speed_factors(design if design is not None else m["design"]),
        where=str(dp),
        sidecar=f"operating_point.rotor_speed_rpm in {path.name}",
    )
    return Measurement(
        name=path.stem,
        unit_under_test=m["unit_under_test"],
        arrangement=m["arrangement"],
        run=m["run"],
        motor_torque_Nm=m["motor_torque_Nm"],
        rotor_speed_rpm=m["rotor_speed_rpm"],
        sample_rate_hz=sc.fs,
        channels=sc.channels,
        data=data,
        design=m["design"],
        notes=m["notes"],
        path=path,
        provenance=m["provenance"],
        anti_alias_filter=m["anti_alias_filter"],
    )


def _sensor_model(path: Path, ch: dict, where: str, quantity: str) -> dict:
    """A channel's `sensor_model` checked: `type` one of `SENSOR_TYPES`, the optional numbers positive."""
    sm = ch["sensor_model"]
    w = _join(where, "sensor_model")
    if not isinstance(sm, dict):
        raise _fail(path, w, sm, 'a JSON object such as {"type": "encoder"}')
    _check_keys(path, sm, w, ("type",), ("counts_per_rev", "timer_resolution_s"))
    if sm["type"] not in SENSOR_TYPES:
        raise _fail(path, _join(w, "type"), sm["type"], f"one of: {', '.join(SENSOR_TYPES)}")
    out = {"type": sm["type"]}
    for k in ("counts_per_rev", "timer_resolution_s"):
        if k in sm:
            out[k] = _number(path, sm, w, k, positive=True)
    return out


def _anti_alias(path: Path, obj: dict, fs: float) -> dict:
    """The sidecar's `anti_alias_filter` checked: a positive order and a corner below Nyquist."""
    aa = obj["anti_alias_filter"]
    if not isinstance(aa, dict):
        raise _fail(path, "anti_alias_filter", aa, 'a JSON object {"order": n, "corner_hz": f}')
    _check_keys(path, aa, "anti_alias_filter", ("order", "corner_hz"), ("kind",))
    order = _number(path, aa, "anti_alias_filter", "order", positive=True)
    corner = _number(path, aa, "anti_alias_filter", "corner_hz", positive=True)
    if not corner < fs / 2:
        raise _fail(path, "anti_alias_filter.corner_hz", corner, f"a corner below Nyquist ({fs / 2:g} Hz)")
    out = {"order": order, "corner_hz": corner}
    if "kind" in aa:
        if aa["kind"] not in ("analog", "digital"):
            raise _fail(path, "anti_alias_filter.kind", aa["kind"], '"analog" or "digital"')
        out["kind"] = aa["kind"]
    return out


# --- CSV --------------------------------------------------------------------------------------------------------------

# 17 significant digits: every float64 survives the text round trip (IEEE 754-2008 §5.12.2, max_digits10)
CSV_FLOAT_FORMAT = "%.17g"


def _csv_columns(channels: Sequence[Channel]) -> list[str]:
    """The CSV data file's header: the time column, then the channels in sidecar order."""
    return [TIME_COLUMN] + [c.name for c in channels]


def _read_csv(dp: Path, sc: _Sidecar) -> np.ndarray:
    """The samples of a CSV data file, shape `(n, n_channels)`, its header and time column checked."""
    expected = _csv_columns(sc.channels)
    try:
        raw = dp.read_bytes()
    except OSError as exc:
        raise InputError(f"{dp}: cannot be read ({exc.strerror}); expected a readable CSV data file.") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{dp}: not UTF-8 text (byte {exc.start}); expected a CSV data file.") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    if not text:
        raise InputError(f"{dp}: is empty; expected a header row {','.join(expected)}.")
    if not text.endswith("\n"):
        raise InputError(
            f"{dp}: the last row ends without a line break; expected complete rows (the file may be truncated)."
        )
    lines = text.splitlines()
    header = [h.strip() for h in lines[0].split(",")]
    if header != expected:
        raise InputError(
            f"{dp}: header row is {lines[0][:120]!r}; expected {','.join(expected)!r} (channels in sidecar order)."
        )
    body = lines[1:]
    ncol = len(expected)
    if not body:
        raise InputError(f"{dp}: has a header but no data rows; expected {sc.n_expected} rows.")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.loadtxt(body, delimiter=",", dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        arr = None
    if arr is None or arr.shape[1] != ncol or arr.shape[0] != len(body):
        _csv_locate_error(dp, body, expected)
        raise InputError(f"{dp}: rows could not be read as numbers; expected {ncol} comma-separated numbers per row.")
    check_time_axis(dp, f"column '{TIME_COLUMN}'", arr[:, 0], sc.fs)
    return np.ascontiguousarray(arr[:, 1:], dtype=np.float64)


def _csv_locate_error(dp: Path, body: list[str], expected: list[str]) -> None:
    """Find the first bad row/cell of a CSV body and raise the sentence that names it."""
    ncol = len(expected)
    for i, line in enumerate(body):
        row = i + 2  # 1-based file line, after the header
        cells = line.split(",")
        if len(cells) != ncol:
            raise InputError(
                f"{dp}: line {row} has {len(cells)} fields ({line[:60]!r}); expected {ncol} ({TIME_COLUMN} and one per "
                "channel)."
            )
        for name, cell in zip(expected, cells, strict=True):
            try:
                float(cell)
            except ValueError:
                raise InputError(
                    f"{dp}: line {row}, column '{name}' holds {cell.strip()[:40]!r}; expected a number."
                ) from None


# --- UFF58 ------------------------------------------------------------------------------------------------------------

# Codes of UFF dataset 58 (the Universal File Format's dataset 58 as pyuff's `prepare_58` documents it): the function
# type (record 6 field 1; 0 general), the ordinate data type (record 7 field 1), the abscissa specific data type
# (record 8 field 1; 0 unknown), the binary header's byte orderings and IEEE floating-point format (record 1 fields 3,
# 4), and the width of the id1 … id5 records.
UFF_FUNC_TIME_RESPONSE = 1
UFF_ORD_REAL_SINGLE, UFF_ORD_REAL_DOUBLE = 2, 4
UFF_ABSCISSA_TIME = 17
UFF_BYTE_ORDERS = (1, 2)  # little-endian, big-endian
UFF_FP_IEEE = 2
UFF_ID_CHARS = 80


@contextlib.contextmanager
def _pyuff_quiet():
    """pyuff prints progress to stdout and warns on valid files: silence both while it reads or writes."""
    with warnings.catch_warnings(), open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
        warnings.simplefilter("ignore")
        yield


def read_uff_sets(path: Path, expected: str) -> tuple[list[int], list[dict]]:
    """The dataset types and the datasets (pyuff's dicts) of a UFF file, pyuff's console output and warnings silenced.

    A file that pyuff cannot read is an `InputError` naming `expected` (what the caller wanted the file to hold).
    """
    import pyuff

    try:
        with _pyuff_quiet():
            uff = pyuff.UFF(str(path))
            types = [int(t) for t in uff.get_set_types()]
            sets = uff.read_sets() if types else []
    except Exception as exc:  # pyuff raises bare Exceptions on malformed input
        raise InputError(f"{path}: not a readable UFF file ({exc}); expected {expected}.") from None
    return types, [sets] if isinstance(sets, dict) else list(sets)


def _read_uff58(dp: Path, sc: _Sidecar) -> np.ndarray:
    """The samples of a UFF58 data file, shape `(n, n_channels)`, each dataset's header and abscissa checked."""
    nch = len(sc.channels)
    types, sets = read_uff_sets(dp, f"{nch} datasets 58 (one per channel)")
    if len(sets) != nch:
        raise InputError(
            f"{dp}: holds {len(sets)} complete UFF datasets; expected {nch} datasets 58 (one per channel in "
            f"{sc.data_path.name}'s sidecar; the file may be truncated)."
        )
    cols = []
    for j, (ds, ch) in enumerate(zip(sets, sc.channels, strict=True)):
        where = f"dataset {j + 1}"
        if types[j] != 58 or ds.get("type") != 58:
            raise InputError(f"{dp}: {where} is of type {types[j]}; expected dataset 58 for channel '{ch.name}'.")
        name = str(ds.get("id1", "")).strip()
        if name != ch.name:
            raise InputError(
                f"{dp}: {where} has id1 {name!r}; expected the channel name {ch.name!r} (channels in sidecar order)."
            )
        func_type = ds.get("func_type")
        if func_type not in (0, UFF_FUNC_TIME_RESPONSE):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has function type {func_type!r}; expected {UFF_FUNC_TIME_RESPONSE} (time "
                "response)."
            )
        if ds.get("abscissa_spec_data_type") not in (0, UFF_ABSCISSA_TIME):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has abscissa data type {ds.get('abscissa_spec_data_type')!r}; expected "
                f"{UFF_ABSCISSA_TIME} (time)."
            )
        odt = ds.get("ord_data_type")
        if odt not in (UFF_ORD_REAL_SINGLE, UFF_ORD_REAL_DOUBLE):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has ordinate data type {odt!r}; expected {UFF_ORD_REAL_SINGLE} or "
                f"{UFF_ORD_REAL_DOUBLE} (real data)."
            )
        y = np.asarray(ds.get("data"))
        num_pts = ds.get("num_pts")
        if y.ndim != 1 or num_pts != y.size or np.iscomplexobj(y):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') holds {y.size} values; expected num_pts = {num_pts} real values "
                "(the file may be truncated)."
            )
        if ds.get("binary"):
            width = 8 if odt == UFF_ORD_REAL_DOUBLE else 4  # bytes of a double or a single
            per = 1 if ds.get("abscissa_spacing") == 1 else 2
            if (
                # uneven abscissa: pyuff's own writer counts only the ordinates, the format all values
                ds.get("n_bytes") not in {num_pts * width * per, num_pts * width}
                or ds.get("byte_ordering") not in UFF_BYTE_ORDERS
                or ds.get("fp_format") != UFF_FP_IEEE
            ):
                raise InputError(
                    f"{dp}: {where} ('{ch.name}') has an inconsistent binary header (n_bytes {ds.get('n_bytes')!r}, "
                    f"byte order {ds.get('byte_ordering')!r}, fp format {ds.get('fp_format')!r}); expected "
                    f"{num_pts * width * per} bytes of IEEE floats."
                )
        spacing = ds.get("abscissa_spacing")
        if spacing == 1:
            inc = float(ds.get("abscissa_inc", float("nan")))
            if not math.isfinite(inc) or inc <= 0 or rate_mismatch(inc, sc.fs):
                raise InputError(
                    f"{dp}: {where} ('{ch.name}') has abscissa increment {inc!r} s "
                    f"({(1 / inc) if inc else float('inf'):.6g} Hz); "
                    f"expected 1/sample_rate_hz = {1.0 / sc.fs:.6g} s ({sc.fs:g} Hz, from the sidecar)."
                )
        elif spacing == 0:
            check_time_axis(dp, f"{where} ('{ch.name}') abscissa", np.asarray(ds["x"], dtype=float), sc.fs)
        else:
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has abscissa spacing {spacing!r}; expected 1 (even) or 0 (uneven)."
            )
        if cols and y.size != cols[0].size:
            raise InputError(
                f"{dp}: {where} ('{ch.name}') holds {y.size} samples; expected {cols[0].size} like channel "
                f"'{sc.channels[0].name}'."
            )
        cols.append(np.asarray(y, dtype=np.float64))
    return np.ascontiguousarray(np.stack(cols, axis=1))


# --- writing ----------------------------------------------------------------------------------------------------------


def _validate_for_write(meas: Measurement) -> None:
    """A measurement must be valid before it is written: same rules as the reader."""
    where = f"measurement {meas.name!r}"
    data = np.asarray(meas.data)
    if data.ndim != 2 or data.shape[1] != len(meas.channels):
        raise ValueError(f"{where}: data has shape {data.shape}; expected (n_samples, {len(meas.channels)}).")
    if data.shape[0] < MIN_SAMPLES:
        raise ValueError(f"{where}: {data.shape[0]} samples; expected at least {MIN_SAMPLES}.")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{where}: data holds non-finite samples; expected finite values.")
    if meas.run not in RUNS:
        raise ValueError(f"{where}: run {meas.run!r}; expected 'steady' or 'ramp'.")
    if not (meas.sample_rate_hz > 0 and math.isfinite(meas.sample_rate_hz)):
        raise ValueError(f"{where}: sample_rate_hz {meas.sample_rate_hz!r}; expected a positive number.")
    names = [c.name for c in meas.channels]
    bad = [n for n in names if not valid_channel_name(n)]
    if bad:
        raise ValueError(f"{where}: channel name {bad[0]!r}; expected {CHANNEL_NAME_RULE} (the reader's rule).")
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: channel names {names!r}; expected each name used once.")
    for c in meas.channels:
        if QUANTITY_UNITS.get(c.quantity) != c.unit:
            raise ValueError(f"{where}: channel {c.name!r} quantity {c.quantity!r} unit {c.unit!r}; expected SI units.")


def sidecar_dict(meas: Measurement, data_file: str, data_format: str, sidecar_dir: Path) -> dict:
    """The JSON object of the sidecar of `meas` (docs/formats.md §2), its data in `data_file`."""
    rpm = list(meas.rotor_speed_rpm) if meas.run == "ramp" else float(meas.rotor_speed_rpm)
    fs = float(meas.sample_rate_hz)
    obj: dict[str, Any] = {
        "format": FORMAT,
        "unit_under_test": meas.unit_under_test,
    }
    if meas.design is not None:
        from ..design import BUNDLED

        d = Path(meas.design)
        # a bundled example by name stays a name: the sidecar then reads on any installation
        obj["design"] = str(d) if (str(d) in BUNDLED and not d.exists()) else _design_ref(d, sidecar_dir)
    obj.update(
        {
            "arrangement": meas.arrangement,
            "run": meas.run,
            "operating_point": {"motor_torque_Nm": float(meas.motor_torque_Nm), "rotor_speed_rpm": rpm},
            "sample_rate_hz": int(fs) if fs.is_integer() else fs,
            "duration_s": meas.n_samples / fs,
            "data": {"file": data_file, "format": data_format},
            "channels": [{k: v for k, v in dataclasses.asdict(c).items() if v is not None} for c in meas.channels],
            "notes": meas.notes,
        }
    )
    if meas.provenance:
        obj["provenance"] = meas.provenance
    if meas.anti_alias_filter is not None:
        obj["anti_alias_filter"] = dict(meas.anti_alias_filter)
    return obj


def _design_ref(design: Path, sidecar_dir: Path) -> str:
    """Relative to the sidecar when the design lies in its folder or the one above (a campaign), else absolute."""
    design = design.resolve()
    try:
        rel = os.path.relpath(design, sidecar_dir.resolve())
    except ValueError:  # another drive (Windows)
        return str(design)
    return rel if rel.split(os.sep).count("..") <= 1 else str(design)


def _uff_datasets(meas: Measurement, binary: bool) -> list[dict]:
    """One pyuff dataset 58 (time response, even abscissa) per channel of `meas`, in channel order."""
    import pyuff

    fs = float(meas.sample_rate_hz)
    t = meas.time
    out = []
    for j, c in enumerate(meas.channels):
        ds = pyuff.prepare_58(
            binary=1 if binary else 0,
            id1=c.name,
            id2=f"{c.quantity.replace('_', ' ')} {c.unit}",
            id3=f"sample rate {fs:g} Hz",
            id4=(c.sensor or "NONE")[:UFF_ID_CHARS],
            id5="NONE",
            func_type=UFF_FUNC_TIME_RESPONSE,
            rsp_node=j + 1,
            rsp_dir=0,
            ref_node=0,
            ref_dir=0,
            abscissa_spacing=1,
            abscissa_spec_data_type=UFF_ABSCISSA_TIME,
            ordinate_spec_data_type=0,
            orddenom_spec_data_type=0,
            z_axis_spec_data_type=0,
            data=np.ascontiguousarray(meas.data[:, j], dtype=np.float64),
            x=t,
        )
        out.append(ds)
    return out


def write_measurement(meas: Measurement, path: str | Path, data_format: str = "csv", *, binary: bool = True) -> Path:
    """Write `meas` as a `drive-unit-measurement/1` sidecar `path` plus its data file beside it.

    **Arguments:**
    - `meas`: the run; its `design` (if any) is written relative to the sidecar.
    - `path`: the sidecar `RUN.json`; the data file is `RUN.csv` or `RUN.uff`.
    - `data_format`: `"csv"` (time and channels at 17 significant digits: exact round trip) or `"uff58"` (one
      dataset 58 per channel, through pyuff; `binary=True` writes IEEE doubles, exact; ASCII writes 12 digits).

    **Returns:** the sidecar path.

    Atomic: both files are written under temporary names in the target folder, then renamed, the sidecar last.
    """
    path = Path(path)
    if data_format not in DATA_FORMATS:
        raise ValueError(f"data_format {data_format!r}; expected 'csv' or 'uff58'.")
    _validate_for_write(meas)
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = ".csv" if data_format == "csv" else ".uff"
    data_path = path.with_suffix(ext)
    if data_path == path:
        raise ValueError(f"{path}: the sidecar needs a .json name distinct from its data file.")
    obj = sidecar_dict(meas, data_path.name, data_format, path.parent)
    tmp_data = _tmp_name(data_path)
    tmp_side = _tmp_name(path)
    try:
        if data_format == "csv":
            _write_csv(tmp_data, meas)
        else:
            import pyuff

            with _pyuff_quiet():
                # mode "add" on the empty temporary file: pyuff's "overwrite" reopens a binary dataset with "wb" and
                # truncates its own header
                pyuff.UFF(str(tmp_data)).write_sets(_uff_datasets(meas, binary), mode="add")
        tmp_side.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp_data, data_path)
        os.replace(tmp_side, path)
    except BaseException:
        for p in (tmp_data, tmp_side):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(p)
        raise
    return path


def _tmp_name(target: Path) -> Path:
    """A new empty file beside `target` (hidden, `.tmp`) with the permissions a plain `open` would give it."""
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)  # mkstemp makes 0600; the final file gets the usual permissions
    return Path(name)


def _write_csv(dest: Path, meas: Measurement) -> None:
    """The CSV data file of `meas`: the time column and the channels, every value exact (`CSV_FLOAT_FORMAT`)."""
    table = np.column_stack([meas.time, np.asarray(meas.data, dtype=np.float64)])
    header = ",".join(_csv_columns(meas.channels))
    with open(dest, "w", encoding="utf-8", newline="\n") as fh:
        np.savetxt(fh, table, delimiter=",", fmt=CSV_FLOAT_FORMAT, header=header, comments="")


# --- designs for measurements -----------------------------------------------------------------------------------------


def resolve_design_for(measurements: Sequence[Measurement], design_arg: str | Path | None):
    """The design model for a set of measurements: `--design` wins; else the sidecars' common `design`.

    **Raises:** `InputError` when no design is known, when the sidecars name different designs, or when the named
    design file does not exist (the sentence names the sidecar and its `design` key).
    """
    from ..design import load_design

    if design_arg is not None:
        return load_design(design_arg)
    named = [(m, m.design) for m in measurements if m.design is not None]
    if not named:
        first = measurements[0].path if measurements else "<no measurement>"
        raise InputError(
            f"{first}: key 'design' is missing and no --design was given; expected a design file or bundled name."
        )
    paths = {Path(os.path.normpath(d)).resolve() for _, d in named}
    if len(paths) > 1:
        (m1, d1), (m2, d2) = named[0], next(x for x in named if Path(x[1]).resolve() != Path(named[0][1]).resolve())
        raise InputError(
            f"{m2.path}: key 'design' names {str(d2)!r} but {m1.path} names {str(d1)!r}; expected one design for all "
            "measurements (or give --design)."
        )
    m, d = named[0]
    if not Path(d).exists():
        raise _fail(
            Path(m.path) if m.path else Path("<measurement>"),
            "design",
            str(d),
            "an existing design file (relative to the sidecar)",
        )
    return load_design(d)
