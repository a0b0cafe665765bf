"""Frequency-domain model of the drive unit: the steady-state response PSD of the linear(ised) model.

For a linear model M q̈ + D q̇ + C q = b T(t), driven by broadband motor-torque noise of one-sided PSD S_T, the
steady-state response is exact in the frequency domain (docs/physics.md §5):

    H(ω) = (C − ω² M + iω D)⁻¹ b,        S_y(f) = |s(ω) H_j(ω)|² S_T(f),

with s = iω for an angular-velocity channel and s = 1 for an angle channel, and S_T = RMS² / bandwidth below the
noise bandwidth (zero above). The known order excitations (`tonal_forcing`) add lines: a force phasor F at f₀ gives
the response phasor Y = s H̃(ω₀) F (H̃ the full receptance), a sinusoid of power |Y|²/2.

**How a Welch estimate sees this.** A Welch PSD with a Hann window of segment length N (bin df = fs/N) is, in
expectation, the true PSD convolved with the window's spectral kernel

    K(u) = (8/3) [½ sinc(u) + ¼ sinc(u − 1) + ¼ sinc(u + 1)]²,      u = (f − ν)/df,   ∫ K du = 1,

(the large-N form of |W(f)|² / (fs Σw²); `sinc` normalised). A tone of power A²/2 therefore shows as the line
(A²/2) K((f − f₀)/df)/df — its bins sum to the tone's power for any f₀ (Poisson summation: K is band-limited), which a
"power/df in the nearest bin" line only does when f₀ sits on a bin. Broadband resonances narrower than a few bins
(2ζf ≲ df) are smoothed by the same kernel: `PsdPlan` integrates S_y against K on a fine grid for those bins, so the
model matches a Welch estimate in expectation — the level of an unresolved peak still carries its damping (its area
scales with 1/ζ). `response_psd(..., df_hz=None)` gives the plain PSD at `freqs_hz` and puts each tone in its
nearest bin (power/spacing).

Linearisation: everything about the model comes from its `Linearisation` at the operating point
(`model.linearisation(T_in, ω₁)`, model/linearisation.py). A model without nonlinear sections uses its M, C, D; with
`[freewheel_law]`, `[backlash]` or `[mesh_variation]` the tangent stiffness and damping of each element are taken at
its static load (freewheel law tangent at the static twist, backlash contact state, mesh stiffness averaged over a mesh
cycle) from the element laws of `model/elements.py`. The bench load damping b (`load_damping`) of the operating point
acts on the sprocket.

Everything here is pure JAX, float64, jit-able and differentiable in every array of the model; frequencies are
batched (no Python loop over frequencies). Works on any `AbstractDriveModel` (`DriveUnit`, `ExtendedDriveUnit`).

Modules: `operator` (the linearised run: `linearized`, `Extension`, `run_operator`), `tones` (the tone table),
`kernels` (the Hann kernels), `lines` (order lines under speed fluctuation), `psd` (the response PSD: `PsdPlan`,
`psd_from_plan`, `welch_psd_model`, `response_psd`).
"""

from ..model.elements import element_tangents, static_deflections
from .kernels import HANN_BIN_CORRELATION, hann_kernel, hann_kernel_np, welch_line_kernel
from .lines import (
    LINE_LAGS,
    angle_structure,
    hann_autocorrelation,
    lag_line_weights,
    line_lags,
    structure_from_angle_psd,
    wander_cosines,
    wander_grid,
    windowed_line_psd,
    windowed_line_psd_uniform,
)
from .operator import (
    BEARING_DAMPING_RATIO,
    EXTENDED_ELEMENTS,
    FREEWHEEL_EXPONENT,
    MESHES,
    N_MSV_PARAMS,
    NEUTRAL_BEARING_STIFFNESS,
    Extension,
    RunOperator,
    dynamic_stiffness,
    lateral_masses,
    linearisation_operator,
    linearized,
    msv_harmonics,
    neutral_extension,
    run_operator,
    tangent_modes,
)
from .psd import QUANTITIES, PsdPlan, make_plan, mesh_force_statistics, psd_from_plan, response_psd, welch_psd_model
from .tones import (
    LINE_ELEMENTS,
    ToneTable,
    known_tone_table,
    line_name,
    linearisation_tone_table,
    mesh_force_harmonics,
    msv_coupled_forces,
    order1_forcing,
    te_line_coefficients,
    tonal_forcing,
    tone_frequencies_hz,
    tone_table,
)

# the names these had when freqresp was one module (tests/test_freqresp.py, docs/diagnose.md)
_hann_kernel_np = hann_kernel_np
_msv_coupled_forces = msv_coupled_forces

__all__ = [
    "BEARING_DAMPING_RATIO",
    "EXTENDED_ELEMENTS",
    "Extension",
    "FREEWHEEL_EXPONENT",
    "HANN_BIN_CORRELATION",
    "LINE_ELEMENTS",
    "LINE_LAGS",
    "MESHES",
    "NEUTRAL_BEARING_STIFFNESS",
    "N_MSV_PARAMS",
    "PsdPlan",
    "QUANTITIES",
    "RunOperator",
    "ToneTable",
    "angle_structure",
    "dynamic_stiffness",
    "element_tangents",
    "hann_autocorrelation",
    "hann_kernel",
    "hann_kernel_np",
    "known_tone_table",
    "lag_line_weights",
    "lateral_masses",
    "line_lags",
    "line_name",
    "linearisation_operator",
    "linearisation_tone_table",
    "linearized",
    "make_plan",
    "mesh_force_harmonics",
    "mesh_force_statistics",
    "msv_coupled_forces",
    "msv_harmonics",
    "neutral_extension",
    "order1_forcing",
    "psd_from_plan",
    "response_psd",
    "run_operator",
    "static_deflections",
    "structure_from_angle_psd",
    "tangent_modes",
    "te_line_coefficients",
    "tonal_forcing",
    "tone_frequencies_hz",
    "tone_table",
    "wander_cosines",
    "wander_grid",
    "welch_line_kernel",
    "welch_psd_model",
    "windowed_line_psd",
    "windowed_line_psd_uniform",
]
