"""Measurements in the `drive-unit-measurement/1` format (docs/formats.md §2): read, validate, write.

A measurement is a JSON sidecar that describes one steady-state (or ramp-up) run and names its data file, relative to
the sidecar: either Universal File Format dataset 58 (one dataset per channel in channel order, `id1` = channel name,
binary or ASCII, read and written with `pyuff`) or CSV (header row `time_s,<channel names…>`).

This is an I/O edge: every check of docs/formats.md §5 that applies to a measurement lives here, and every failure is an
`InputError` whose one sentence names the file, the key or column, the value found and what was expected. Readers never
modify their input; the writer is atomic (data file and sidecar are written under temporary names and renamed, the
sidecar last, so a reader never sees a sidecar whose data file is incomplete).

Inside the package everything is SI: angular velocities [rad/s], angles [rad], time [s]. The time axis of a record is
`t_i = i / sample_rate_hz`; the data file's own time stamps are checked against it and then not used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tempfile
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, require_file
from .names import DOFS
from .schemas import load_schema

# Keys, enums and units come from the sidecar's JSON Schema shipped in the package (schemas/, docs/formats.md).
_SCHEMA = load_schema("drive-unit-measurement-1")
_PROPS = _SCHEMA["properties"]
_CHANNEL_SCHEMA = _PROPS["channels"]["items"]

FORMAT = _PROPS["format"]["const"]
DATA_FORMATS = tuple(_PROPS["data"]["properties"]["format"]["enum"])
RUNS = tuple(_PROPS["run"]["enum"])
# quantity -> its SI unit as written in the sidecar. More quantities may be added.
QUANTITY_UNITS: dict[str, str] = dict(
    zip(_CHANNEL_SCHEMA["properties"]["quantity"]["enum"], _CHANNEL_SCHEMA["properties"]["unit"]["enum"], strict=True)
)
# the 8 DOFs of the torsional model, the default DOF names of a sidecar (no JAX needed to read a file)
DEFAULT_DOFS: tuple[str, ...] = DOFS

_TOP_REQUIRED = tuple(_SCHEMA["required"])
_TOP_OPTIONAL = tuple(k for k in _PROPS if k not in _TOP_REQUIRED)
_CHANNEL_REQUIRED = tuple(_CHANNEL_SCHEMA["required"])
_CHANNEL_OPTIONAL = tuple(k for k in _CHANNEL_SCHEMA["properties"] if k not in _CHANNEL_REQUIRED)

# Relative agreement required between the sidecar's sample rate and the data file's time step. UFF58 stores the
# abscissa increment as E13.5 (6 significant digits, a relative rounding error below 5e-6), so 1e-5 is the
# tightest bound that every correctly written file meets.
SAMPLE_RATE_RTOL = 1e-5
# A time stamp may deviate from the uniform grid t0 + i/fs by at most this fraction of a sample period (rounded time
# stamps in text files); a missing or repeated sample deviates by a whole period.
TIME_JITTER_FRACTION = 0.1
# Samples at exactly the extreme value that mark a channel as clipped: at least this many, and at least this
# fraction of the record. A continuous signal meets its maximum once; a saturated sensor or ADC sits on it.
CLIP_MIN_COUNT = 8
CLIP_MIN_FRACTION = 1e-3
# No torsional signal in SI comes near this magnitude (1e9 rad/s is 1e10 rpm); values beyond it are a corrupted or
# misread file (e.g. the wrong byte order), never a measurement.
PLAUSIBLE_ABS_MAX = 1e9
MIN_SAMPLES = 16


# --- the data model ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Channel:
    """One measured channel.

    **Arguments:**
    - `name`: the channel name (UFF `id1`, CSV column).
    - `dof`: the model DOF the sensor sees (`rotor`, `driveshaft`, …).
    - `quantity`: `angular_velocity` or `angle`.
    - `unit`: the SI unit of the quantity (`rad/s`, `rad`).
    - `sensor`: free-text description.
    """

    name: str
    dof: str
    quantity: str
    unit: str
    sensor: str = ""


@dataclass
class Measurement:
    """One bench (or simulated) run: metadata of the sidecar and the samples, SI.

    **Arguments:**
    - `name`: the sidecar's stem, e.g. `"rated"`.
    - `unit_under_test`, `arrangement`: as in the sidecar.
    - `run`: `"steady"` or `"ramp"`.
    - `motor_torque_Nm`: mean motor torque [N m].
    - `rotor_speed_rpm`: mean rotor speed [rpm], or `(start, end)` of a ramp.
    - `sample_rate_hz`: [Hz].
    - `channels`: the channels, in data-column order.
    - `data`: samples, shape `(n_samples, n_channels)`, float64, SI.
    - `design`: the design file the sidecar names, resolved against its folder (or `None`).
    - `notes`: free text.
    - `path`: the sidecar the measurement was read from (or `None`).
    - `provenance`: free-form metadata of how the run was made (a simulated run records its seed and solver here).
    """

    name: str
    unit_under_test: str
    arrangement: str
    run: str
    motor_torque_Nm: float
    rotor_speed_rpm: float | tuple[float, float]
    sample_rate_hz: float
    channels: tuple[Channel, ...]
    data: np.ndarray
    design: Path | None = None
    notes: str = ""
    path: Path | None = None
    provenance: dict = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.data.shape[0])

    @property
    def duration_s(self) -> float:
        """Record length n / fs [s]."""
        return self.n_samples / float(self.sample_rate_hz)

    @property
    def time(self) -> np.ndarray:
        """Time of each sample, `i / fs` [s], shape (n,)."""
        return np.arange(self.n_samples) / float(self.sample_rate_hz)

    @property
    def mean_rotor_speed_rpm(self) -> float:
        """Mean rotor speed [rpm]: the steady speed, or the mid-point of a linear ramp."""
        if self.run == "ramp":
            a, b = self.rotor_speed_rpm
            return 0.5 * (float(a) + float(b))
        return float(self.rotor_speed_rpm)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.channels)

    def channel_index(self, name: str) -> int:
        for i, c in enumerate(self.channels):
            if c.name == name:
                return i
        where = f"{self.path}: " if self.path else ""
        raise InputError(f"{where}channel {name!r} not found; expected one of: {', '.join(self.channel_names)}.")

    def channel(self, name: str) -> np.ndarray:
        """Samples of channel `name`, shape (n,) [SI]."""
        return self.data[:, self.channel_index(name)]

    @classmethod
    def from_arrays(cls, signals, channels, **kwargs) -> Measurement:
        """A validated measurement from arrays in bench units: `from_arrays` of this module (see there for the arguments).

        `Measurement.from_arrays({"motor": w_rpm, "out": w6_rpm}, {"motor": "rotor:rpm", "out": "driveshaft:rpm"},
        sample_rate_hz=20480, motor_torque_Nm=4.0, rotor_speed_rpm=1680.0, design="rdu1")`
        """
        return from_arrays(signals, channels, **kwargs)

    def rotor_speed_at(self, t: np.ndarray) -> np.ndarray:
        """The nominal rotor speed of the operating point at times `t` [rpm]: constant, or the linear ramp."""
        t = np.asarray(t, dtype=float)
        if self.run == "ramp":
            a, b = (float(v) for v in self.rotor_speed_rpm)
            return a + (b - a) * t / self.duration_s
        return np.full_like(t, float(self.rotor_speed_rpm))


# --- small validation helpers -----------------------------------------------------------------------------------------


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fail(path: Path, key: str, value: Any, expected: str) -> InputError:
    return InputError(f"{path}: key '{key}' has value {_short(value)}; expected {expected}.")


def _short(value: Any, limit: int = 80) -> str:
    s = repr(value)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _check_keys(path: Path, obj: Any, where: str, required: Sequence[str], optional: Sequence[str]) -> None:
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
    return f"{where}.{key}" if where else key


def _number(path: Path, obj: dict, where: str, key: str, *, positive=False, nonneg=False) -> float:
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
    v = obj[key]
    if not isinstance(v, str) or (nonempty and not v.strip()):
        raise _fail(path, _join(where, key), v, "a non-empty string" if nonempty else "a string")
    return v


def _reject_constant(name: str):
    raise ValueError(name)


def _pairs_no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


class _DuplicateKey(Exception):
    pass


def _load_sidecar(path: Path) -> dict:
    require_file(path, not_found=f"measurement sidecar not found; expected a {FORMAT} JSON file.",
                 expected=f"a {FORMAT} JSON sidecar")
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


@dataclass(frozen=True)
class _Sidecar:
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
    _check_keys(path, obj, "", _TOP_REQUIRED, _TOP_OPTIONAL)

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
        _check_keys(path, ch, where, _CHANNEL_REQUIRED, _CHANNEL_OPTIONAL)
        name = _string(path, ch, where, "name", nonempty=True)
        if name != name.strip() or "," in name or "\n" in name or name == "time_s" or len(name) > 80:
            raise _fail(
                path,
                f"{where}.name",
                name,
                "a name of at most 80 characters without commas, line breaks, surrounding blanks, and not 'time_s'",
            )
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
        channels.append(Channel(name, dof, quantity, unit, sensor))

    design = None
    if "design" in obj:
        d = _string(path, obj, "", "design", nonempty=True)
        design = _resolve_design_ref(path, d)
    notes = _string(path, obj, "", "notes") if "notes" in obj else ""
    provenance = obj.get("provenance", {})
    if not isinstance(provenance, dict):
        raise _fail(path, "provenance", provenance, "a JSON object")

    data_path = path.parent / fname
    meta = dict(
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
            from .design import BUNDLED, bundled_path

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
    if min_duration_s is not None and n / sc.fs < min_duration_s * (1 - 1e-12):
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
    )


def check_increasing_times(dp: Path, where: str, t: np.ndarray) -> None:
    """Time stamps finite and strictly increasing (one sentence naming the file, the column and the sample)."""
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(
            f"{dp}: {where} has the non-finite value {float(t[i])!r} at sample {i}; expected finite times [s]."
        )
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            f"{dp}: {where} is not increasing at sample {i} ({float(t[i - 1])!r} then {float(t[i])!r}); expected "
            "strictly increasing times [s]."
        )


def _check_time_axis(dp: Path, where: str, t: np.ndarray, fs: float) -> None:
    """Time stamps strictly increasing, on a uniform grid at the sidecar's sample rate."""
    check_increasing_times(dp, where, t)
    n = t.size
    idx = np.arange(n, dtype=float)
    # time step as the median of (t[i+k] - t[i]) / k over half-record spans k = n // 2: rounded time stamps enter
    # divided by k, and a single bad stamp moves only two of the n - k estimates (that one is caught below)
    k = n // 2
    step = float(np.median((t[k:] - t[: n - k]) / k))
    if abs(step * fs - 1.0) > SAMPLE_RATE_RTOL:
        raise InputError(
            f"{dp}: {where} has a time step of {step:.9g} s ({1.0 / step:.9g} Hz); expected 1/sample_rate_hz = "
            f"{1.0 / fs:.9g} s ({fs:g} Hz, from the sidecar)."
        )
    resid = t - (t[0] + idx / fs)
    resid -= np.median(resid)
    worst = int(np.argmax(np.abs(resid)))
    if abs(resid[worst]) > TIME_JITTER_FRACTION / fs:
        raise InputError(
            f"{dp}: {where} is irregular at sample {worst} (t = {float(t[worst])!r} s is {resid[worst] * fs:+.3g} "
            "sample "
            f"periods off the uniform grid); expected evenly spaced times at {fs:g} Hz."
        )


def check_samples(dp: Path, data: np.ndarray, channels: Sequence[Channel], fs: float) -> None:
    n = data.shape[0]
    for j, ch in enumerate(channels):
        x = data[:, j]
        finite = np.isfinite(x)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise InputError(
                f"{dp}: channel '{ch.name}' has the non-finite sample {float(x[i])!r} at sample {i} (t = {i / fs:.6g} "
                "s); "
                "expected finite values."
            )
        big = np.abs(x) > PLAUSIBLE_ABS_MAX
        if big.any():
            i = int(np.flatnonzero(big)[0])
            raise InputError(
                f"{dp}: channel '{ch.name}' has the value {x[i]:.6g} {ch.unit} at sample {i}; expected a physically "
                f"plausible {ch.quantity} within ±{PLAUSIBLE_ABS_MAX:g} {ch.unit} (corrupted file or wrong byte "
                "order?)."
            )
        lo, hi = float(x.min()), float(x.max())
        if hi == lo:
            raise InputError(f"{dp}: channel '{ch.name}' is constant ({hi!r} {ch.unit}); expected a measured signal.")
        limit = max(CLIP_MIN_COUNT, int(math.ceil(CLIP_MIN_FRACTION * n)))
        for label, v in (("maximum", hi), ("minimum", lo)):
            count = int(np.count_nonzero(x == v))
            if count >= limit:
                raise InputError(
                    f"{dp}: channel '{ch.name}' is clipped: {count} samples sit at its {label} {v!r} {ch.unit}; "
                    f"expected fewer than {limit} (an unsaturated sensor)."
                )


# --- plausibility: the mean speeds against the operating point --------------------------------------------------------

# Beyond this relative deviation of a channel's mean speed from the operating point, the file or its sidecar is wrong
# (a steady bench run holds its speed to well within 1 %; the bundled campaign is within 2 %).
PLAUSIBILITY_RTOL = 0.05
_RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
# measured/expected ratios that a unit or sign mix-up produces, and the words that name it
_MIXUPS: tuple[tuple[float, str], ...] = (
    (_RPM_PER_RAD_S, "rpm declared as rad/s (or an operating point in rad/s declared as rpm)"),
    (1.0 / _RPM_PER_RAD_S, "rad/s declared as rpm"),
    (180.0 / math.pi, "deg/s declared as rad/s"),
    (math.pi / 180.0, "rad/s declared as deg/s"),
    (1.0 / 6.0, "rpm declared as deg/s"),
    (6.0, "deg/s declared as rpm"),
    (1.0 / (2.0 * math.pi), "rev/s (Hz) declared as rad/s"),
    (-1.0, "a sensor mounted with reversed sign"),
)


def speed_factors(design: str | Path | Any | None) -> dict[str, float]:
    """Each DOF's speed per unit rotor speed in rigid-body motion, from the design's radii (no JAX needed).

    **Arguments:**
    - `design`: a design TOML path, a bundled name, a model with a `radius` field, or `None`.

    **Returns:** `{dof: factor}`: 1 for the rotor and pinion 1, r_p1/r_w1 for wheel 1 and pinion 2, and so on down to
    the sprocket. Without a readable design only the DOFs on the rotor shaft (factor 1 by construction) are listed:
    the design file itself is validated, with its own messages, by the command that loads it.
    """
    out = {"rotor": 1.0, "pinion1": 1.0}
    if design is None:
        return out
    keys = ("pinion1", "wheel1", "pinion2", "wheel2", "chainring", "sprocket")
    if isinstance(design, (str, Path)):
        import tomllib

        from .design import resolve_design_path

        try:
            with open(resolve_design_path(design), "rb") as fh:
                radius = tomllib.load(fh).get("radius", {})
            r = {k: float(radius[k]) for k in keys}
        except (OSError, ValueError, KeyError, TypeError, tomllib.TOMLDecodeError):
            return out
        if not all(math.isfinite(v) and v > 0 for v in r.values()):
            return out
    else:  # a model
        r = {k: float(getattr(design.radius, k)) for k in keys}
    s1 = r["pinion1"] / r["wheel1"]
    s2 = s1 * r["pinion2"] / r["wheel2"]
    s3 = s2 * r["chainring"] / r["sprocket"]
    out.update(wheel1=s1, pinion2=s1, wheel2=s2, driveshaft=s2, chainring=s2, sprocket=s3)
    return out


def check_plausibility(
    data: np.ndarray,
    channels: Sequence[Channel],
    run: str,
    rotor_speed_rpm: float | tuple[float, float],
    factors: dict[str, float],
    *,
    where: str,
    sidecar: str = "operating_point.rotor_speed_rpm",
) -> None:
    """The mean of each angular-velocity channel agrees with the operating point within `PLAUSIBILITY_RTOL`.

    The expected mean is ω̄ = 2π/60 · n̄ · u_dof [rad/s], n̄ the steady speed or the mid-point of a linear ramp [rpm]
    and u_dof the DOF's rigid-body speed factor (`speed_factors`). Channels whose DOF has no factor (extension DOFs,
    or no design known for a DOF behind a gear stage) and angle channels are not checked.

    **Raises:** `InputError` naming the channel, both speeds and the likely unit mix-up.
    """
    n_bar = 0.5 * (float(rotor_speed_rpm[0]) + float(rotor_speed_rpm[1])) if run == "ramp" else float(rotor_speed_rpm)
    for j, ch in enumerate(channels):
        if ch.quantity != "angular_velocity" or ch.dof not in factors:
            continue
        u = factors[ch.dof]
        expected = n_bar / _RPM_PER_RAD_S * u
        mean = float(np.mean(data[:, j]))
        dev = mean / expected - 1.0
        if abs(dev) <= PLAUSIBILITY_RTOL:
            continue
        ratio = mean / expected
        near_mix = [(abs(math.log(ratio / f)), words) for f, words in _MIXUPS if ratio / f > 0]
        best = min(near_mix) if near_mix else (math.inf, None)
        cause = best[1] if best[0] <= 2 * PLAUSIBILITY_RTOL else None
        if cause is None and ch.dof in ("rotor", "pinion1"):
            far = {d: v for d, v in factors.items() if v != 1.0}
            near = [d for d, v in far.items() if abs(ratio / v - 1.0) <= 2 * PLAUSIBILITY_RTOL]
            if near:
                cause = f"a sensor on the {'/'.join(near)} declared as dof '{ch.dof}'"
        if cause is None and u != 1.0 and abs(ratio * u - 1.0) <= 2 * PLAUSIBILITY_RTOL:
            cause = f"a rotor-speed sensor declared as dof '{ch.dof}'"
        hint = f"likely {cause}" if cause else "check the channel's unit and dof and the operating point"
        via = "" if u == 1.0 else f" through the design's speed ratio {1.0 / u:.4g}"
        raise InputError(
            f"{where}: channel '{ch.name}' has a mean speed of {mean:.6g} rad/s ({mean * _RPM_PER_RAD_S:.6g} rpm); "
            f"expected {expected:.6g} rad/s ({expected * _RPM_PER_RAD_S:.6g} rpm) from the operating point "
            f"{n_bar:g} rpm ({sidecar}){via} within {PLAUSIBILITY_RTOL:.0%}, found {dev:+.1%}: {hint}."
        )


# --- CSV --------------------------------------------------------------------------------------------------------------


def _read_csv(dp: Path, sc: _Sidecar) -> np.ndarray:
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
        raise InputError(f"{dp}: is empty; expected a header row time_s,{','.join(c.name for c in sc.channels)}.")
    if not text.endswith("\n"):
        raise InputError(
            f"{dp}: the last row ends without a line break; expected complete rows (the file may be truncated)."
        )
    lines = text.splitlines()
    header = [h.strip() for h in lines[0].split(",")]
    expected = ["time_s"] + [c.name for c in sc.channels]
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
    _check_time_axis(dp, "column 'time_s'", arr[:, 0], sc.fs)
    return np.ascontiguousarray(arr[:, 1:], dtype=np.float64)


def _csv_locate_error(dp: Path, body: list[str], expected: list[str]) -> None:
    """Find the first bad row/cell of a CSV body and raise the sentence that names it."""
    ncol = len(expected)
    for i, line in enumerate(body):
        row = i + 2  # 1-based file line, after the header
        cells = line.split(",")
        if len(cells) != ncol:
            raise InputError(
                f"{dp}: line {row} has {len(cells)} fields ({line[:60]!r}); expected {ncol} (time_s and one per "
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


def read_uff_sets(path: Path, expected: str) -> tuple[list[int], list[dict]]:
    """(dataset types, datasets) of a UFF file read by pyuff (its console output and warnings silenced); a file that
    pyuff cannot read is an `InputError` naming `expected` (what the caller wanted the file to hold)."""
    import pyuff

    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(open(os.devnull, "w")):
            warnings.simplefilter("ignore")
            uff = pyuff.UFF(str(path))
            types = [int(t) for t in uff.get_set_types()]
            sets = uff.read_sets() if types else []
    except Exception as exc:  # pyuff raises bare Exceptions on malformed input
        raise InputError(f"{path}: not a readable UFF file ({exc}); expected {expected}.") from None
    return types, [sets] if isinstance(sets, dict) else list(sets)


def _read_uff58(dp: Path, sc: _Sidecar) -> np.ndarray:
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
        if func_type not in (0, 1):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has function type {func_type!r}; expected 1 (time response)."
            )
        if ds.get("abscissa_spec_data_type") not in (0, 17):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has abscissa data type {ds.get('abscissa_spec_data_type')!r}; expected "
                "17 (time)."
            )
        odt = ds.get("ord_data_type")
        if odt not in (2, 4):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') has ordinate data type {odt!r}; expected 2 or 4 (real data)."
            )
        y = np.asarray(ds.get("data"))
        num_pts = ds.get("num_pts")
        if y.ndim != 1 or num_pts != y.size or np.iscomplexobj(y):
            raise InputError(
                f"{dp}: {where} ('{ch.name}') holds {y.size} values; expected num_pts = {num_pts} real values "
                "(the file may be truncated)."
            )
        if ds.get("binary"):
            width = 8 if odt == 4 else 4
            per = 1 if ds.get("abscissa_spacing") == 1 else 2
            if (
                # uneven abscissa: pyuff's own writer counts only the ordinates, the format all values
                ds.get("n_bytes") not in {num_pts * width * per, num_pts * width}
                or ds.get("byte_ordering") not in (1, 2)
                or ds.get("fp_format") != 2
            ):
                raise InputError(
                    f"{dp}: {where} ('{ch.name}') has an inconsistent binary header (n_bytes {ds.get('n_bytes')!r}, "
                    f"byte order {ds.get('byte_ordering')!r}, fp format {ds.get('fp_format')!r}); expected "
                    f"{num_pts * width * per} bytes of IEEE floats."
                )
        spacing = ds.get("abscissa_spacing")
        if spacing == 1:
            inc = float(ds.get("abscissa_inc", float("nan")))
            if not math.isfinite(inc) or inc <= 0 or abs(inc * sc.fs - 1.0) > SAMPLE_RATE_RTOL:
                raise InputError(
                    f"{dp}: {where} ('{ch.name}') has abscissa increment {inc!r} s "
                    f"({(1 / inc) if inc else float('inf'):.6g} Hz); "
                    f"expected 1/sample_rate_hz = {1.0 / sc.fs:.6g} s ({sc.fs:g} Hz, from the sidecar)."
                )
        elif spacing == 0:
            _check_time_axis(dp, f"{where} ('{ch.name}') abscissa", np.asarray(ds["x"], dtype=float), sc.fs)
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
    if len(set(names)) != len(names) or any(("," in n or n == "time_s" or not n) for n in names):
        raise ValueError(f"{where}: channel names {names!r}; expected unique names without commas.")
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
        from .design import BUNDLED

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
            "channels": [dataclasses.asdict(c) for c in meas.channels],
            "notes": meas.notes,
        }
    )
    if meas.provenance:
        obj["provenance"] = meas.provenance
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
            id4=(c.sensor or "NONE")[:80],
            id5="NONE",
            func_type=1,
            rsp_node=j + 1,
            rsp_dir=0,
            ref_node=0,
            ref_dir=0,
            abscissa_spacing=1,
            abscissa_spec_data_type=17,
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

            with warnings.catch_warnings(), contextlib.redirect_stdout(open(os.devnull, "w")):
                warnings.simplefilter("ignore")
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
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)  # mkstemp makes 0600; the final file gets the usual permissions
    return Path(name)


def _write_csv(dest: Path, meas: Measurement) -> None:
    table = np.column_stack([meas.time, np.asarray(meas.data, dtype=np.float64)])
    header = ",".join(["time_s"] + [c.name for c in meas.channels])
    with open(dest, "w", encoding="utf-8", newline="\n") as fh:
        np.savetxt(fh, table, delimiter=",", fmt="%.17g", header=header, comments="")


# --- designs for measurements -----------------------------------------------------------------------------------------


def resolve_design_for(measurements: Sequence[Measurement], design_arg: str | Path | None):
    """The design model for a set of measurements: `--design` wins; else the sidecars' common `design`.

    **Raises:** `InputError` when no design is known, when the sidecars name different designs, or when the named
    design file does not exist (the sentence names the sidecar and its `design` key).
    """
    from .design import load_design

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


# --- from bench signals: the channel map, units and the operating point (shared by `from_arrays` and the importer) ---

# unit as the user types it -> (quantity, factor to SI)
UNITS: dict[str, tuple[str, float]] = {
    "rpm": ("angular_velocity", 2.0 * math.pi / 60.0),
    "rad/s": ("angular_velocity", 1.0),
    "deg/s": ("angular_velocity", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "deg": ("angle", math.pi / 180.0),
}


@dataclass(frozen=True)
class ChannelSpec:
    """One entry of the channel map: `column` (name or 1-based number) → `dof`, in `unit`, written as `name`."""

    column: str
    dof: str
    unit: str
    name: str

    @property
    def quantity(self) -> str:
        return UNITS[self.unit][0]


def parse_channel_spec(text: str, dofs: Sequence[str] = DEFAULT_DOFS, *, where: str = "--channel") -> ChannelSpec:
    """Parse `COLUMN=DOF:UNIT` (the column may itself hold `=` or `:`; the last `=` and the last `:` split).

    The written channel is named `<dof>_speed` or `<dof>_angle`.
    """
    if "=" not in text or ":" not in text.rsplit("=", 1)[1]:
        raise InputError(f"{where}: value {text!r}; expected COLUMN=DOF:UNIT, e.g. 'Motor speed [rpm]=rotor:rpm'.")
    column, rhs = text.rsplit("=", 1)
    dof, unit = (s.strip() for s in rhs.rsplit(":", 1))
    column = column.strip()
    if not column:
        raise InputError(f"{where}: value {text!r} names no column; expected COLUMN=DOF:UNIT.")
    if dof not in dofs:
        raise InputError(f"{where}: value {text!r} has DOF {dof!r}; expected one of: {', '.join(dofs)}.")
    if unit not in UNITS:
        raise InputError(f"{where}: value {text!r} has unit {unit!r}; expected one of: {', '.join(UNITS)}.")
    suffix = "speed" if UNITS[unit][0] == "angular_velocity" else "angle"
    return ChannelSpec(column, dof, unit, f"{dof}_{suffix}")


def check_channel_specs(specs: Sequence[ChannelSpec], where: str) -> None:
    if not specs:
        raise InputError(f"{where}: no channel mapped; expected at least one --channel COLUMN=DOF:UNIT.")
    names = [s.name for s in specs]
    for n in names:
        if names.count(n) > 1:
            raise InputError(f"{where}: two channels map to {n!r}; expected each DOF and quantity once.")
    if not any(s.dof == "rotor" for s in specs):
        raise InputError(
            f"{where}: no channel is mapped to the rotor (mapped: {', '.join(s.column for s in specs)}); expected "
            "one COLUMN=rotor:UNIT, the speed reference of every analysis."
        )


def parse_rotor_speed(value: Any, where: str) -> tuple[str, float | tuple[float, float]]:
    """A steady speed or a `START:END` ramp [rpm], validated."""
    text = str(value)
    try:
        parts = [float(p) for p in text.split(":")] if isinstance(value, str) else list(np.atleast_1d(value))
    except ValueError:
        raise InputError(f"{where}: value {text!r}; expected a speed in rpm or START:END for a ramp.") from None
    if len(parts) not in (1, 2) or not all(math.isfinite(float(p)) and float(p) > 0 for p in parts):
        raise InputError(f"{where}: value {text!r}; expected one positive speed in rpm or START:END for a ramp.")
    if len(parts) == 2:
        if float(parts[0]) == float(parts[1]):
            raise InputError(f"{where}: value {text!r}; expected two different speeds START:END for a ramp.")
        return "ramp", (float(parts[0]), float(parts[1]))
    return "steady", float(parts[0])


def build_measurement(
    data: np.ndarray,
    specs: Sequence[ChannelSpec],
    *,
    sample_rate_hz: float,
    motor_torque_Nm: float,
    rotor_speed_rpm: Any,
    design: str | Path | None = None,
    name: str = "run",
    unit_under_test: str = "",
    notes: str = "",
    source: str = "arrays",
    provenance: dict | None = None,
) -> Measurement:
    """Convert raw signals (columns in `specs` order, in the specs' units) to a validated SI `Measurement`."""
    check_channel_specs(specs, source)
    if not (isinstance(motor_torque_Nm, (int, float)) and math.isfinite(motor_torque_Nm) and motor_torque_Nm >= 0):
        raise InputError(f"{source}: motor torque {motor_torque_Nm!r}; expected a non-negative number [N m].")
    if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise InputError(f"{source}: sample rate {sample_rate_hz!r}; expected a positive number [Hz].")
    run, rpm = parse_rotor_speed(rotor_speed_rpm, f"{source}: rotor speed")
    data = np.asarray(data, dtype=np.float64)
    if data.shape[0] < MIN_SAMPLES:
        raise InputError(f"{source}: holds {data.shape[0]} samples; expected at least {MIN_SAMPLES}.")
    si = data * np.array([UNITS[s.unit][1] for s in specs])
    channels = tuple(
        Channel(s.name, s.dof, s.quantity, "rad/s" if s.quantity == "angular_velocity" else "rad",
                f"imported from column {s.column!r} in {s.unit}")
        for s in specs
    )
    check_samples(Path(source), si, channels, float(sample_rate_hz))
    if design is not None:
        from .design import load_design

        design_model = load_design(design)  # a bad design file is its own one-sentence error, before anything else
        dofs = tuple(design_model.dof_names())
        for c in channels:
            if c.dof not in dofs:
                raise InputError(f"{source}: channel {c.name!r} names DOF {c.dof!r}; expected one of the design's "
                                 f"DOFs: {', '.join(dofs)}.")
    op = "--rpm" if source != "signals" else "rotor_speed_rpm"
    check_plausibility(si, channels, run, rpm, speed_factors(design), where=source, sidecar=op)
    return Measurement(
        name=name,
        unit_under_test=unit_under_test,
        arrangement="test_bench",
        run=run,
        motor_torque_Nm=float(motor_torque_Nm),
        rotor_speed_rpm=rpm,
        sample_rate_hz=float(sample_rate_hz),
        channels=channels,
        data=np.ascontiguousarray(si),
        design=Path(design) if design is not None else None,
        notes=notes,
        provenance=dict(provenance or {}),
    )


def from_arrays(
    signals: Mapping[str, Any],
    channels: Mapping[str, str],
    *,
    sample_rate_hz: float,
    motor_torque_Nm: float,
    rotor_speed_rpm: float | str | tuple[float, float],
    design: str | Path | None = None,
    name: str = "run",
    unit_under_test: str = "",
    notes: str = "",
) -> Measurement:
    """A validated `Measurement` from arrays in bench units (the Python twin of `torsion-jax import`).

    **Arguments:**
    - `signals`: `{column: samples}`, 1-D arrays of equal length.
    - `channels`: `{column: "DOF:UNIT"}` for the signals to keep, e.g. `{"motor": "rotor:rpm"}`; units `rpm`,
      `rad/s`, `deg/s`, `rad`, `deg`. Signals not listed are ignored.
    - `sample_rate_hz`: [Hz].
    - `motor_torque_Nm`: mean motor torque [N m]; `rotor_speed_rpm`: the steady rotor speed [rpm], or `(start, end)`
      of a ramp.
    - `design`: design path or bundled name, for the sidecar and for the plausibility check through the gear ratios.

    **Returns:** a `Measurement` in SI (channels named `<dof>_speed` / `<dof>_angle`); `write_measurement` writes it.

    **Raises:** `InputError` for an unknown unit or DOF, a missing or non-numeric signal, unequal lengths, non-finite
    or constant samples, or a mean speed more than 5 % off the operating point.
    """
    dofs = DEFAULT_DOFS
    specs = [parse_channel_spec(f"{col}={spec}", dofs, where=f"channels[{col!r}]") for col, spec in channels.items()]
    cols = []
    for s in specs:
        if s.column not in signals:
            raise InputError(
                f"signals: no signal {s.column!r}; expected one of: {', '.join(repr(k) for k in signals)}."
            )
        try:
            x = np.asarray(signals[s.column], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"signals[{s.column!r}]: not numeric; expected a 1-D array of numbers.") from None
        if x.ndim != 1:
            raise InputError(f"signals[{s.column!r}]: shape {x.shape}; expected a 1-D array.")
        if cols and x.size != cols[0].size:
            raise InputError(f"signals[{s.column!r}]: {x.size} samples; expected {cols[0].size} like the first signal.")
        cols.append(x)
    if isinstance(rotor_speed_rpm, tuple | list):
        rotor_speed_rpm = f"{rotor_speed_rpm[0]}:{rotor_speed_rpm[1]}"
    return build_measurement(
        np.column_stack(cols) if cols else np.zeros((0, 0)),
        specs,
        sample_rate_hz=sample_rate_hz,
        motor_torque_Nm=motor_torque_Nm,
        rotor_speed_rpm=rotor_speed_rpm,
        design=design,
        name=name,
        unit_under_test=unit_under_test,
        notes=notes,
        source="signals",
    )
