"""Batched design sweeps: eigenfrequencies, sensitivities and resonance margins of many designs at once.

A sweep varies named parameters (`section.key`, docs/formats.md) over ranges, samples designs (grid, random or
Latin hypercube), and evaluates every design with one jit-compiled, vmapped program, chunk by chunk so memory stays
bounded for any sweep size. Chunks are written as they finish and a rerun with the same arguments resumes.

The modules, in the order the data flows:
- `ranges.py`: the swept parameters, the speed range, the operating points (parsed and validated);
- `sampling.py`: designs as a pure function of (method, seed, design index);
- `margins.py`: resonance margins to the excitation order lines, the capped margin score;
- `evaluate.py`: `SweepConfig` and the compiled `DesignEvaluator` (modes, sensitivities, margins, MAC tracking,
  response levels);
- `devices.py`: the device mesh, sharded evaluation, multi-host start;
- `io.py`: chunk files, the resumable output folder, the table;
- `run.py`: `sweep`, the chunked run and its summary;
- `improve.py`: `margin_improvements`, the design changes that buy margin.

Every name below stays importable as `torsion_jax.sweep.<name>`.
"""

from ..model.orders import excitation_orders as excitation_orders
from .devices import design_mesh as design_mesh
from .devices import evaluate_sharded as evaluate_sharded
from .devices import maybe_initialize_distributed as maybe_initialize_distributed
from .evaluate import PATHS as PATHS
from .evaluate import RESPONSE_DOFS as RESPONSE_DOFS
from .evaluate import SENS_PARAMS_8DOF as SENS_PARAMS_8DOF
from .evaluate import TWO_PI as TWO_PI
from .evaluate import DesignEvaluator as DesignEvaluator
from .evaluate import EvaluatorInputs as EvaluatorInputs
from .evaluate import SweepConfig as SweepConfig
from .evaluate import get_evaluator as get_evaluator
from .evaluate import mac_tracking as mac_tracking
from .evaluate import modes_8dof as modes_8dof
from .evaluate import response_grid_hz as response_grid_hz
from .improve import margin_improvements as margin_improvements
from .io import read_table as read_table
from .margins import MARGIN_CAP_PCT as MARGIN_CAP_PCT
from .margins import crossing_speeds_rpm as crossing_speeds_rpm
from .margins import margin_score as margin_score
from .margins import margins_soa as margins_soa
from .margins import order_lines_hz as order_lines_hz
from .margins import resonance_margins as resonance_margins
from .ranges import DEFAULT_CADENCE_RPM as DEFAULT_CADENCE_RPM
from .ranges import ParamRange as ParamRange
from .ranges import parse_operating_points as parse_operating_points
from .ranges import parse_param_range as parse_param_range
from .ranges import parse_param_ranges as parse_param_ranges
from .ranges import parse_rpm as parse_rpm
from .ranges import sweepable_names as sweepable_names
from .run import SCHEMA as SCHEMA
from .run import sweep as sweep
from .sampling import feistel_permutation as feistel_permutation
from .sampling import grid_points_per_axis as grid_points_per_axis
from .sampling import sample_designs as sample_designs
from .sampling import sample_unit as sample_unit

__all__ = [
    "DEFAULT_CADENCE_RPM", "MARGIN_CAP_PCT", "PATHS", "RESPONSE_DOFS", "SCHEMA", "SENS_PARAMS_8DOF", "TWO_PI",
    "DesignEvaluator", "EvaluatorInputs", "ParamRange", "SweepConfig", "crossing_speeds_rpm", "design_mesh",
    "evaluate_sharded", "excitation_orders", "feistel_permutation", "get_evaluator", "grid_points_per_axis",
    "mac_tracking", "margin_improvements", "margin_score", "margins_soa", "maybe_initialize_distributed",
    "modes_8dof", "order_lines_hz", "parse_operating_points", "parse_param_range", "parse_param_ranges", "parse_rpm",
    "read_table", "resonance_margins", "response_grid_hz", "sample_designs", "sample_unit", "sweep",
    "sweepable_names",
]
