"""torsion-jax: structural dynamics of e-bike drive units — model, simulate, compare, fit, diagnose.

float64 is switched on at import (`jax_enable_x64`): every array in the package is double precision.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from .design import bundled_path as bundled_path  # noqa: E402
from .design import load_design as load_design  # noqa: E402
from .errors import InputError as InputError  # noqa: E402
from .modal import Modes as Modes  # noqa: E402
from .modal import damped_modes as damped_modes  # noqa: E402
from .modal import energy_fractions as energy_fractions  # noqa: E402
from .modal import frequencies_hz as frequencies_hz  # noqa: E402
from .modal import modal_summary as modal_summary  # noqa: E402
from .modal import modes as modes  # noqa: E402
from .modal import sensitivity_autodiff as sensitivity_autodiff  # noqa: E402
from .modal import sensitivity_closed_form as sensitivity_closed_form  # noqa: E402
from .model.drive_unit import DOFS as DOFS  # noqa: E402
from .model.drive_unit import ELEMENTS as ELEMENTS  # noqa: E402
from .model.drive_unit import DriveUnit as DriveUnit  # noqa: E402
from .model.drive_unit import damping_matrix as damping_matrix  # noqa: E402
from .model.drive_unit import gear_ratio as gear_ratio  # noqa: E402
from .model.drive_unit import get_param as get_param  # noqa: E402
from .model.drive_unit import load_damping as load_damping  # noqa: E402
from .model.drive_unit import mass_matrix as mass_matrix  # noqa: E402
from .model.drive_unit import model_matrices as model_matrices  # noqa: E402
from .model.drive_unit import param_names as param_names  # noqa: E402
from .model.drive_unit import set_params as set_params  # noqa: E402
from .model.drive_unit import stiffness_matrix as stiffness_matrix  # noqa: E402

from .batched import batched_modes as batched_modes  # noqa: E402
from .batched import batched_modes_with_shapes as batched_modes_with_shapes  # noqa: E402
from .craig_bampton import CraigBamptonBody as CraigBamptonBody  # noqa: E402
from .measurement import Channel as Channel  # noqa: E402
from .measurement import Measurement as Measurement  # noqa: E402
from .measurement import read_measurement as read_measurement  # noqa: E402
from .measurement import resolve_design_for as resolve_design_for  # noqa: E402
from .measurement import sidecar_design as sidecar_design  # noqa: E402
from .measurement import write_measurement as write_measurement  # noqa: E402
from .model.embd import ExtendedDriveUnit as ExtendedDriveUnit  # noqa: E402
from .model.embd import bearing_compliance_model as bearing_compliance_model  # noqa: E402
from .model.embd import build_extended as build_extended  # noqa: E402
from .model.orders import excitation_orders as excitation_orders  # noqa: E402
from .simulate import SimulationError as SimulationError  # noqa: E402
from .simulate import simulate_like as simulate_like  # noqa: E402
from .simulate import solve as solve  # noqa: E402
from .simulate import solve_batch as solve_batch  # noqa: E402
from .simulate import static_equilibrium as static_equilibrium  # noqa: E402
from .spectra import Peak as Peak  # noqa: E402
from .spectra import campbell as campbell  # noqa: E402
from .spectra import default_nperseg as default_nperseg  # noqa: E402
from .spectra import designate as designate  # noqa: E402
from .spectra import find_peaks as find_peaks  # noqa: E402
from .spectra import model_lines as model_lines  # noqa: E402
from .spectra import order_spectrum as order_spectrum  # noqa: E402
from .spectra import pick_peaks as pick_peaks  # noqa: E402
from .spectra import spectrogram as spectrogram  # noqa: E402
from .spectra import table7 as table7  # noqa: E402
from .spectra import welch as welch  # noqa: E402
from .sweep import ParamRange as ParamRange  # noqa: E402
from .sweep import margin_improvements as margin_improvements  # noqa: E402
from .sweep import parse_param_ranges as parse_param_ranges  # noqa: E402
from .tables import read_sweep as read_sweep  # noqa: E402
from .sweep import resonance_margins as resonance_margins  # noqa: E402
from .sweep import sweep as design_sweep  # noqa: E402
from .tolerance import Distribution as Distribution  # noqa: E402
from .tolerance import load_tolerances as load_tolerances  # noqa: E402
from .tolerance import sobol_indices as sobol_indices  # noqa: E402
from .tolerance import tolerance_study as tolerance_study  # noqa: E402
from .labelled import FRF as FRF  # noqa: E402
from .labelled import frf as frf  # noqa: E402
from .labelled import mode_shapes as mode_shapes  # noqa: E402
from .labelled import sensitivities as sensitivities  # noqa: E402
from .importer import import_export as import_bench_export  # noqa: E402
from .measurement import check_plausibility as check_plausibility  # noqa: E402
from .measurement import speed_factors as speed_factors  # noqa: E402
from .progress import Progress as Progress  # noqa: E402
from .progress import set_quiet as set_quiet  # noqa: E402
from .tables import read_psd_table as read_psd_table  # noqa: E402

__version__ = "0.1.0"

# The public API: every name above, and nothing else (submodules such as `torsion_jax.sweep` stay importable as
# modules; their main function is re-exported under a distinct name, e.g. `design_sweep`).
__all__ = [
    "__version__",
    "bundled_path",
    "load_design",
    "InputError",
    "Modes",
    "damped_modes",
    "energy_fractions",
    "frequencies_hz",
    "modal_summary",
    "modes",
    "sensitivity_autodiff",
    "sensitivity_closed_form",
    "DOFS",
    "ELEMENTS",
    "DriveUnit",
    "damping_matrix",
    "gear_ratio",
    "get_param",
    "load_damping",
    "mass_matrix",
    "model_matrices",
    "param_names",
    "set_params",
    "stiffness_matrix",
    "batched_modes",
    "batched_modes_with_shapes",
    "CraigBamptonBody",
    "Channel",
    "Measurement",
    "read_measurement",
    "resolve_design_for",
    "sidecar_design",
    "write_measurement",
    "ExtendedDriveUnit",
    "bearing_compliance_model",
    "build_extended",
    "excitation_orders",
    "SimulationError",
    "simulate_like",
    "solve",
    "solve_batch",
    "static_equilibrium",
    "Peak",
    "campbell",
    "default_nperseg",
    "designate",
    "find_peaks",
    "model_lines",
    "order_spectrum",
    "pick_peaks",
    "spectrogram",
    "table7",
    "welch",
    "ParamRange",
    "margin_improvements",
    "parse_param_ranges",
    "read_sweep",
    "resonance_margins",
    "design_sweep",
    "Distribution",
    "load_tolerances",
    "sobol_indices",
    "tolerance_study",
    "FRF",
    "frf",
    "mode_shapes",
    "sensitivities",
    "import_bench_export",
    "check_plausibility",
    "speed_factors",
    "Progress",
    "set_quiet",
    "read_psd_table",
]
