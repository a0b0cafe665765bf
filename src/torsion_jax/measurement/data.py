"""The `Measurement` record, and the way from bench signals to one (`parse_channel_spec`, `build_measurement`,
`from_arrays` = `Measurement.from_arrays`; the importer builds on them).

Inside a `Measurement` everything is SI: angular velocities [rad/s], angles [rad], time [s]; its time axis is
`t_i = i / sample_rate_hz`. Bench signals come in the units a user types (`UNITS`) and are converted here, once.
`Measurement.from_arrays` is why the record and its constructors share a module: the class cannot call a module that
imports it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .channels import DEFAULT_DOFS, MIN_SAMPLES, QUANTITY_UNITS, Channel, mean_rotor_speed_rpm
from .validate import check_plausibility, check_rate_against_orders, check_samples, speed_factors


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
    - `anti_alias_filter`: the recorder's declared low-pass `{"order": n, "corner_hz": f_c}` (Butterworth
      magnitude), or None.
    - `segment`: for a quasi-stationary part of a ramp (`problem.ramp_segments`), where it lies and how fast the
      speed moves (`problem.ramp_segments` lists its keys); None for a whole record.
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
    anti_alias_filter: dict | None = None
    segment: dict | None = None

    @property
    def n_samples(self) -> int:
        """Number of samples per channel."""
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
        return mean_rotor_speed_rpm(self.run, self.rotor_speed_rpm)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """The channel names, in data-column order."""
        return tuple(c.name for c in self.channels)

    def channel_index(self, name: str) -> int:
        """The data column of channel `name`; an `InputError` naming the sidecar and the known channels if none."""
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
        """A validated measurement from arrays in bench units: the function `from_arrays` (see there for the arguments).

        `Measurement.from_arrays({"motor": w_rpm, "out": w6_rpm}, {"motor": "rotor:rpm", "out": "driveshaft:rpm"},
        sample_rate_hz=20480, motor_torque_Nm=4.0, rotor_speed_rpm=1680.0, design="rdu1")`
        """
        return from_arrays(signals, channels, **kwargs)

    def resampled(self, rate_hz: float, seconds: float | None = None) -> Measurement:
        """The record as a recorder at `rate_hz` would give it: resampled through a polyphase anti-alias filter
        (`scipy.signal.resample_poly`, Kaiser window; the record's ends extended linearly, so the mean speed makes no
        edge transient), then cut to its first `seconds`. The rate ratio is taken as a fraction with a denominator
        up to 1000 (20480 → 10240, 25600, 51200 exactly). Angle channels resample as any signal."""
        import dataclasses
        from fractions import Fraction

        import scipy.signal

        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise InputError(f"{self.name}: resampling rate {float(rate_hz)}; expected a positive rate [Hz].")
        fr = Fraction(float(rate_hz) / float(self.sample_rate_hz)).limit_denominator(1000)
        data = self.data
        if fr != 1:
            data = scipy.signal.resample_poly(self.data, fr.numerator, fr.denominator, axis=0, padtype="line")
        if seconds is not None:
            data = data[: int(round(seconds * rate_hz))]
        return dataclasses.replace(self, data=np.ascontiguousarray(data, dtype=np.float64),
                                   sample_rate_hz=float(rate_hz))

    def rotor_speed_at(self, t: np.ndarray) -> np.ndarray:
        """The nominal rotor speed of the operating point at times `t` [rpm]: constant, or the linear ramp."""
        t = np.asarray(t, dtype=float)
        if self.run == "ramp":
            a, b = (float(v) for v in self.rotor_speed_rpm)
            return a + (b - a) * t / self.duration_s
        return np.full_like(t, float(self.rotor_speed_rpm))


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
        """`angular_velocity` or `angle`, from the unit."""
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
    """A channel map with at least one channel, each written name once, and one channel on the rotor (`where` starts
    the sentence)."""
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
    rate_option: str | None = None,
) -> Measurement:
    """Convert raw signals to a validated SI `Measurement` (the common end of `from_arrays` and the importer).

    **Arguments:**
    - `data`: the signals, shape `(n_samples, len(specs))`, columns in `specs` order, each in its spec's unit.
    - `specs`: the channel map (`parse_channel_spec`).
    - `sample_rate_hz` [Hz], `motor_torque_Nm` [N m], `rotor_speed_rpm`: the steady speed [rpm] or a ramp
      (`parse_rotor_speed`).
    - `design`: design path or bundled name: its DOFs bound the channels' DOFs and its gear ratios the plausibility
      check; written to the sidecar.
    - `name`, `unit_under_test`, `notes`, `provenance`: as in `Measurement`.
    - `source`: what the sentences name first (the export file, or `"signals"` for `from_arrays`).
    - `rate_option`: the option that gave the sample rate (`"--sample-rate"`), when a person typed it: a steady run
      with a design then has its rate checked against the design's excitation orders (`check_rate_against_orders`).

    **Returns:** the `Measurement`, after the checks of `check_samples` and `check_plausibility`.
    """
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
        Channel(s.name, s.dof, s.quantity, QUANTITY_UNITS[s.quantity], f"imported from column {s.column!r} in {s.unit}")
        for s in specs
    )
    check_samples(Path(source), si, channels, float(sample_rate_hz))
    if design is not None:
        from ..design import load_design

        design_model = load_design(design)  # a bad design file is its own one-sentence error, before anything else
        dofs = tuple(design_model.dof_names())
        for c in channels:
            if c.dof not in dofs:
                raise InputError(
                    f"{source}: channel {c.name!r} names DOF {c.dof!r}; expected one of the design's "
                    f"DOFs: {', '.join(dofs)}."
                )
    op = "--rpm" if source != "signals" else "rotor_speed_rpm"
    check_plausibility(si, channels, run, rpm, speed_factors(design), where=source, sidecar=op)
    if rate_option is not None and design is not None and run == "steady":
        from ..model.orders import excitation_orders

        check_rate_against_orders(si, channels, float(rpm), float(sample_rate_hz),
                                  [o.order for o in excitation_orders(design_model)], where=source, option=rate_option)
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
    specs = [
        parse_channel_spec(f"{col}={spec}", DEFAULT_DOFS, where=f"channels[{col!r}]") for col, spec in channels.items()
    ]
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
