"""The spectral problem under the fit and the diagnosis: a campaign's steady runs prepared once, the expected
spectrum of a prepared run under a model, its log residuals and misfit, and the measurement chain fitted with the
unit fixed.

**Prepared runs** (`runs`). `prepare_runs(model, measurements, options, rules)` → `Campaign(runs, skipped)`: for each
steady run a `RunSpectra` — the measured Welch PSD (`spectra.welch_numpy`, Hann, 50 % overlap) on the band's bins
(`band_mask`), its statistics K, K_eff and c_bins (`spectra.window_statistics`), the operating point (motor torque
[N m], rotor speed [rpm]), the numerical floor of the log loss, the start of the sensor floors (`start_floors`) and
the frequency model's evaluation plan (`freqresp.make_plan`, fine below `narrow_mode_region`); a ramp run is cut
into quasi-stationary segments first (`ramp_segments`), each a run whose order lines the model sweeps across it; each
run left out gets a sentence saying why. The rules that differ between the fit and the diagnosis — segment length,
band's lower edge, channels kept, rotor speed from the sidecar or the record, mean removal — are a `Preparation`
(`FIT`, `DIAGNOSIS`); the diagnosis prepares each campaign once, by `DIAGNOSIS`, and starts its measurement chain
on those runs.

**Expected spectrum** (`spectrum`). `expected_psd(model, run, extension)` is the one entry into the frequency model
for a prepared run (`freqresp.psd_from_plan`); `model_psd` adds the measurement chain (the excitation shape and the
sensor floors) or a user's `forward`. The log residual of bin k is

    r_k = ln(P̂_k + P_f) − ln(S_k + P_f) − β_K,       β_K = ψ(K_eff) − ln K_eff

(`log_residuals`; `whittle` the Whittle form), and the misfit [dB] the RMS of (10/ln 10) r over the band
(`misfit_from_residuals`, `misfit_db`, both `stats.misfit_db`). `fit_measurement_chain` is the nuisance-only fit:
the sensor floors and the motor-noise edge with the unit fixed, which the fit and the diagnosis both start from.

**Programs** (`programs`). The compiled programs take the problem's numbers as arguments (`RunArrays`) and are
compiled by `eqx.filter_jit` once per structure of the model and runs (`structure`, `ProgramSpec`, `program`,
`runs_program`; `release_programs` frees them).

**Options** (`options`). `FitOptions` (the preparation's segment, bands and floors, and the fit's settings) and the
optimiser defaults of the fit and the diagnosis (`ADAM_LR_FIT`, `ADAM_LR_DIAGNOSIS`, `ADAM_CLIP_NORM`).
"""

from __future__ import annotations

from .options import ADAM_CLIP_NORM, ADAM_LR_DIAGNOSIS, ADAM_LR_FIT, FitOptions
from .programs import (
    ProgramSpec,
    RunArrays,
    array_shapes,
    bind_run,
    chain_arrays,
    program,
    release_programs,
    run_arrays,
    run_program,
    runs_program,
    structure,
)
from .runs import (
    BAND_TOP_FS,
    RAMP_AVERAGES,
    RAMP_CHOICES,
    RAMP_BIN_HZ,
    DIAGNOSIS,
    FIT,
    TORSIONAL_QUANTITIES,
    Campaign,
    Preparation,
    RunData,
    RunSpectra,
    as_runs,
    band_mask,
    default_nperseg,
    measured_rotor_speed_rad_s,
    measured_rotor_speed_rpm,
    narrow_mode_region,
    expand_ramps,
    prepare_run,
    prepare_runs,
    ramp_segment_length,
    ramp_segment_samples,
    ramps_used,
    ramp_segments,
    start_floors,
    steady_runs,
    usable_channels,
)
from .spectrum import (
    FLAT_NOISE,
    chain_gain,
    chain_parts,
    chain_shape,
    choose_forms_at,
    choose_measurement_chain,
    expected_psd,
    fit_measurement_chain,
    log_residuals,
    misfit_db,
    misfit_from_residuals,
    model_psd,
    whittle,
)

__all__ = [
    "ADAM_CLIP_NORM",
    "BAND_TOP_FS",
    "RAMP_AVERAGES",
    "RAMP_CHOICES",
    "RAMP_BIN_HZ",
    "DIAGNOSIS",
    "FIT",
    "Preparation",
    "RunData",
    "TORSIONAL_QUANTITIES",
    "measured_rotor_speed_rad_s",
    "measured_rotor_speed_rpm",
    "usable_channels",
    "ADAM_LR_DIAGNOSIS",
    "ADAM_LR_FIT",
    "Campaign",
    "FLAT_NOISE",
    "FitOptions",
    "ProgramSpec",
    "RunArrays",
    "RunSpectra",
    "array_shapes",
    "as_runs",
    "band_mask",
    "bind_run",
    "chain_arrays",
    "chain_gain",
    "chain_parts",
    "chain_shape",
    "choose_forms_at",
    "choose_measurement_chain",
    "default_nperseg",
    "expected_psd",
    "fit_measurement_chain",
    "log_residuals",
    "misfit_db",
    "misfit_from_residuals",
    "model_psd",
    "narrow_mode_region",
    "expand_ramps",
    "prepare_run",
    "prepare_runs",
    "ramp_segment_length",
    "ramp_segment_samples",
    "ramps_used",
    "ramp_segments",
    "program",
    "release_programs",
    "run_arrays",
    "run_program",
    "runs_program",
    "start_floors",
    "steady_runs",
    "structure",
    "whittle",
]
