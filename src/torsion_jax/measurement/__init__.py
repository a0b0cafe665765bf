"""Measurements in the `drive-unit-measurement/1` format (docs/formats.md §2): the record, its files, its checks.

A measurement is a JSON sidecar that describes one steady-state (or ramp-up) run and names its data file (UFF58 or
CSV). Inside the package everything is SI: angular velocities [rad/s], angles [rad], time [s]. None of its modules
imports JAX at module level.

The modules, lowest first (each imports only those listed before it):
- `channels`: the format's vocabulary from its JSON Schema (`FORMAT`, `RUNS`, `QUANTITY_UNITS`, …) and `Channel`;
- `validate`: the checks of the samples (finite, unclipped, time axes) and of the mean speeds against the
  operating point through the design's gear ratios (`check_samples`, `speed_factors`, `check_plausibility`);
- `data`: the `Measurement` record and the way from bench signals to one (`parse_channel_spec`,
  `build_measurement`, `from_arrays` = `Measurement.from_arrays`);
- `formats`: the files: the sidecar's keys, CSV and UFF58 data, `read_measurement`, `write_measurement`,
  `sidecar_design`, `resolve_design_for`.

Every public name is re-exported here: import from `torsion_jax.measurement`.
"""

from __future__ import annotations

from .channels import DATA_FORMATS as DATA_FORMATS
from .channels import DEFAULT_DOFS as DEFAULT_DOFS
from .channels import FORMAT as FORMAT
from .channels import MIN_SAMPLES as MIN_SAMPLES
from .channels import QUANTITY_UNITS as QUANTITY_UNITS
from .channels import RUNS as RUNS
from .channels import SENSOR_TYPES as SENSOR_TYPES
from .channels import SIDECAR_OPTIONAL as _TOP_OPTIONAL  # noqa: F401  (the names tests/test_formats.py checks)
from .channels import SIDECAR_REQUIRED as _TOP_REQUIRED  # noqa: F401
from .channels import Channel as Channel
from .data import UNITS as UNITS
from .data import ChannelSpec as ChannelSpec
from .data import Measurement as Measurement
from .data import build_measurement as build_measurement
from .data import check_channel_specs as check_channel_specs
from .data import from_arrays as from_arrays
from .data import parse_channel_spec as parse_channel_spec
from .data import parse_rotor_speed as parse_rotor_speed
from .formats import read_measurement as read_measurement
from .formats import read_uff_sets as read_uff_sets
from .formats import resolve_design_for as resolve_design_for
from .formats import sidecar_design as sidecar_design
from .formats import sidecar_dict as sidecar_dict
from .formats import write_measurement as write_measurement
from .validate import CLIP_MIN_COUNT as CLIP_MIN_COUNT
from .validate import CLIP_MIN_FRACTION as CLIP_MIN_FRACTION
from .validate import PLAUSIBILITY_RTOL as PLAUSIBILITY_RTOL
from .validate import PLAUSIBLE_ABS_MAX as PLAUSIBLE_ABS_MAX
from .validate import SAMPLE_RATE_RTOL as SAMPLE_RATE_RTOL
from .validate import TIME_JITTER_FRACTION as TIME_JITTER_FRACTION
from .validate import check_increasing_times as check_increasing_times
from .validate import check_plausibility as check_plausibility
from .validate import check_samples as check_samples
from .validate import speed_factors as speed_factors
