"""The vocabulary of the `drive-unit-measurement/1` format and its `Channel` (no JAX, no file access).

Keys, enums and units come from the sidecar's JSON Schema shipped in the package (schemas/, docs/formats.md §2), so
the reader, the writer and the schema cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..names import DOFS
from ..schemas import load_schema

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

# the keys of the sidecar's top level and of one channel object, required and optional
SIDECAR_REQUIRED = tuple(_SCHEMA["required"])
SENSOR_TYPES = tuple(_CHANNEL_SCHEMA["properties"]["sensor_model"]["properties"]["type"]["enum"])
SIDECAR_OPTIONAL = tuple(k for k in _PROPS if k not in SIDECAR_REQUIRED)
CHANNEL_REQUIRED = tuple(_CHANNEL_SCHEMA["required"])
CHANNEL_OPTIONAL = tuple(k for k in _CHANNEL_SCHEMA["properties"] if k not in CHANNEL_REQUIRED)
# a channel name is one UFF58 id1 record (80 characters) and one CSV column header
CHANNEL_NAME_MAX = _CHANNEL_SCHEMA["properties"]["name"]["maxLength"]
# the CSV data file's first column, so no channel may take its name
TIME_COLUMN = "time_s"
# what a channel name must be, for the reader's and the writer's messages
CHANNEL_NAME_RULE = (f"a name of at most {CHANNEL_NAME_MAX} characters without commas, line breaks, surrounding "
                     f"blanks, and not '{TIME_COLUMN}'")


def valid_channel_name(name) -> bool:
    """Whether `name` can be a channel name in both formats (`CHANNEL_NAME_RULE`): one UFF58 id1 record and one CSV
    column header, not the time column's. The reader and the writer apply the same rule."""
    return (isinstance(name, str) and bool(name) and name == name.strip() and "," not in name and "\n" not in name
            and "\r" not in name and name != TIME_COLUMN and len(name) <= CHANNEL_NAME_MAX)
# the shortest record the readers, the writer and the importer accept
MIN_SAMPLES = 16


@dataclass(frozen=True)
class Channel:
    """One measured channel.

    **Arguments:**
    - `name`: the channel name (UFF `id1`, CSV column).
    - `dof`: the model DOF the sensor sees (`rotor`, `driveshaft`, …).
    - `quantity`: `angular_velocity` or `angle`.
    - `unit`: the SI unit of the quantity (`rad/s`, `rad`).
    - `sensor`: free-text description.
    - `sensor_model`: what the lab declares of the sensor, `{"type": "vibrometer" | "encoder", "counts_per_rev":
      …, "timer_resolution_s": …}` (the last two optional, informative), or None (the floor's form is chosen from
      the data).
    """

    name: str
    dof: str
    quantity: str
    unit: str
    sensor: str = ""
    sensor_model: dict | None = None


def mean_rotor_speed_rpm(run: str, rotor_speed_rpm: float | tuple[float, float]) -> float:
    """The mean rotor speed of an operating point [rpm]: the steady speed, or the mid-point of a linear ramp."""
    if run == "ramp":
        return 0.5 * (float(rotor_speed_rpm[0]) + float(rotor_speed_rpm[1]))
    return float(rotor_speed_rpm)
