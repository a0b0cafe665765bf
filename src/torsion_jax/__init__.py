"""torsion-jax: structural dynamics of e-bike drive units — model, simulate, compare, fit, diagnose.

float64 is switched on at import (`jax_enable_x64`): every array in the package is double precision.

The public API below is re-exported explicitly, name by name, but each submodule is imported on first use (PEP 562
`__getattr__`): `import torsion_jax` loads nothing (float64 is set through `JAX_ENABLE_X64` for JAX's first import,
or on JAX's config when it is loaded already), so `--help` is instant and the CLI's `modes` never imports diffrax or
the plotting stack. `from torsion_jax import simulate_like` works as before.
"""

import importlib as _importlib
import os as _os
import sys as _sys

if "jax" in _sys.modules:  # JAX already imported: switch float64 on now
    _sys.modules["jax"].config.update("jax_enable_x64", True)
else:  # JAX reads its flags from the environment when first imported: `import torsion_jax` itself does not load it
    _os.environ["JAX_ENABLE_X64"] = "1"

# public name -> (submodule, attribute)
_EXPORTS = {
    "bundled_path": (".design", "bundled_path"),
    "load_design": (".design", "load_design"),
    "InputError": (".errors", "InputError"),
    "Modes": (".modal", "Modes"),
    "damped_modes": (".modal", "damped_modes"),
    "energy_fractions": (".modal", "energy_fractions"),
    "frequencies_hz": (".modal", "frequencies_hz"),
    "modal_summary": (".modal", "modal_summary"),
    "modes": (".modal", "modes"),
    "sensitivity_autodiff": (".modal", "sensitivity_autodiff"),
    "sensitivity_closed_form": (".modal", "sensitivity_closed_form"),
    "DOFS": (".model.drive_unit", "DOFS"),
    "ELEMENTS": (".model.drive_unit", "ELEMENTS"),
    "AbstractDriveModel": (".model.base", "AbstractDriveModel"),
    "DriveUnit": (".model.drive_unit", "DriveUnit"),
    "damping_matrix": (".model.drive_unit", "damping_matrix"),
    "gear_ratio": (".model.drive_unit", "gear_ratio"),
    "get_param": (".model.drive_unit", "get_param"),
    "load_damping": (".model.drive_unit", "load_damping"),
    "mass_matrix": (".model.drive_unit", "mass_matrix"),
    "model_matrices": (".model.drive_unit", "model_matrices"),
    "param_names": (".model.drive_unit", "param_names"),
    "set_params": (".model.drive_unit", "set_params"),
    "stiffness_matrix": (".model.drive_unit", "stiffness_matrix"),
    "batched_modes": (".batched", "batched_modes"),
    "batched_modes_with_shapes": (".batched", "batched_modes_with_shapes"),
    "batched_frequencies": (".batched", "batched_frequencies"),
    "CraigBamptonBody": (".craig_bampton", "CraigBamptonBody"),
    "Channel": (".measurement", "Channel"),
    "Measurement": (".measurement", "Measurement"),
    "read_measurement": (".measurement", "read_measurement"),
    "resolve_design_for": (".measurement", "resolve_design_for"),
    "sidecar_design": (".measurement", "sidecar_design"),
    "write_measurement": (".measurement", "write_measurement"),
    "ExtendedDriveUnit": (".model.embd", "ExtendedDriveUnit"),
    "bearing_compliance_model": (".model.embd", "bearing_compliance_model"),
    "build_extended": (".model.embd", "build_extended"),
    "excitation_orders": (".model.orders", "excitation_orders"),
    "SimulationError": (".simulate", "SimulationError"),
    "simulate_like": (".simulate", "simulate_like"),
    "solve": (".simulate", "solve"),
    "solve_batch": (".simulate", "solve_batch"),
    "static_equilibrium": (".simulate", "static_equilibrium"),
    "Peak": (".spectra", "Peak"),
    "campbell": (".spectra", "campbell"),
    "default_nperseg": (".spectra", "default_nperseg"),
    "designate": (".spectra", "designate"),
    "find_peaks": (".spectra", "find_peaks"),
    "model_lines": (".spectra", "model_lines"),
    "order_spectrum": (".spectra", "order_spectrum"),
    "pick_peaks": (".spectra", "pick_peaks"),
    "spectrogram": (".spectra", "spectrogram"),
    "table7": (".spectra", "table7"),
    "welch": (".spectra", "welch"),
    "ParamRange": (".sweep", "ParamRange"),
    "margin_improvements": (".sweep", "margin_improvements"),
    "parse_param_ranges": (".sweep", "parse_param_ranges"),
    "read_sweep": (".tables", "read_sweep"),
    "resonance_margins": (".sweep", "resonance_margins"),
    "design_sweep": (".sweep", "sweep"),
    "Distribution": (".tolerance", "Distribution"),
    "load_tolerances": (".tolerance", "load_tolerances"),
    "sobol_indices": (".tolerance", "sobol_indices"),
    "tolerance_study": (".tolerance", "tolerance_study"),
    "FRF": (".labelled", "FRF"),
    "frf": (".labelled", "frf"),
    "mode_shapes": (".labelled", "mode_shapes"),
    "sensitivities": (".labelled", "sensitivities"),
    "import_bench_export": (".importer", "import_export"),
    "check_plausibility": (".measurement", "check_plausibility"),
    "speed_factors": (".measurement", "speed_factors"),
    "Progress": (".progress", "Progress"),
    "set_quiet": (".progress", "set_quiet"),
    "read_psd_table": (".tables", "read_psd_table"),
}

# The public API: the names of `_EXPORTS` and the version (submodules such as `torsion_jax.sweep` stay importable
# as modules; their main function is re-exported under a distinct name, e.g. `design_sweep`).
__all__ = sorted(_EXPORTS) + ["__version__"]
__version__ = "0.1.0"


def __getattr__(name):
    if name not in _EXPORTS:
        # a submodule (`tj.sweep.SweepConfig`), as an eager package import used to leave them all as attributes
        try:
            return _importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module 'torsion_jax' has no attribute {name!r}") from None
    mod, attr = _EXPORTS[name]
    value = getattr(_importlib.import_module(mod, __name__), attr)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
