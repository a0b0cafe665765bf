"""The measurement chain: what a bench record carries besides the drive unit's response.

A speed sensor (laser rotational vibrometer, encoder) does not record the unit's angular velocity alone. What the
Welch estimate of a channel sees, in expectation, is

    S_meas(f) = S_unit(f; S_T) + N_ch,        S_T(f) = g · (RMS² / B) / (1 + (f / f_c)^(2n)),

- `N_ch`: an additive white noise floor per run and channel [unit²/Hz] — the sensor's noise. It shows where the
  unit's response has died out (on the RDU-1 bench: the drive-shaft channel above ~4 kHz, flat to Nyquist).
- the known motor-torque noise S_T, which the design gives as an RMS `motor_torque_noise_Nm` "flat up to about"
  `noise_bandwidth_hz` = B: its level factor g and the shape of its upper edge — a low-pass of corner f_c and order
  n — are uncertain properties of the excitation, not of the unit (a golden sample's rotor channel falls below a
  sharp-edged flat spectrum at 4–5 kHz and keeps falling beyond B).

These are **nuisance parameters**: they are fitted in every fit and every diagnosis step, reported as
`measurement_chain` in `fit.json` and `diagnosis.json`, and never named as a cause of the drive unit. Without them a
fit explains the sensor floor with the unit's parameters (a mode pulled into the band, a damping driven to zero) and
a diagnosis names a false cause (docs/fit.md, "The measurement chain").

Parametrisation (all unconstrained, log space): `noise = (ln g, ln(f_c/B), ln n)`, neutral start
`NOISE_START = (0, 0, ln 4)` — a 4th-order edge at B (order 4 is the middle of what current-controller and
anti-alias low-passes have, 2–8; the fit moves it); floors `ln N_ch`.

Everything here is pure JAX or NumPy on arrays; no model code (the frequency-domain model imports this module).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .stats import log_bias, log_variance, welch_median_bias

NOISE_PARAMS = ("noise_level", "noise_cutoff", "noise_order")
NOISE_START = np.array([0.0, 0.0, math.log(4.0)])
# The range of the excitation shape (ln g, ln(f_c/B), ln n): a level within e^±3 of the design's, a corner between
# 0.14 B and 4.5 B, an edge of order 0.5 to 256. Analog edges (a current controller, an anti-alias low-pass) are of
# order 2 to 8; a digital band limit (a generator's, a recorder's decimation filter) is a wall, which order 256
# resolves to a few bins (at 2 % above the corner it is 44 dB down). The nuisance-only fit (`fit_nuisances`) is
# bounded by it and the diagnosis's fits clip to it (`diagnosis.parameters.noise_params`). Without an upper bound a
# wall has its optimum at n → ∞, where a first-order fit never converges and stops where its step count ends: on the
# synthetic campaigns (a wall at B) a start moved by 0.01 moved a candidate's Wald z from 13 to 3 (docs/diagnose.md,
# "One preparation per campaign"). The bound of the order was 30 before; the fit's own phases are not bounded.
NOISE_LOWER = np.array([-3.0, -2.0, math.log(0.5)])
NOISE_UPPER = np.array([3.0, 1.5, math.log(256.0)])
# A channel whose measured PSD rises less than this far above its own floor on fewer than INFORMATIVE_FRACTION of
# the band's bins carries no response of the unit (first principles: 6 dB = the response is three times the floor;
# a running median over RUNNING_BINS bins has a Welch scatter well below 1 dB, so noise alone does not reach it).
INFORMATIVE_DB = 6.0
INFORMATIVE_FRACTION = 0.02
RUNNING_BINS = 31


def noise_shape(f, noise, bandwidth_hz):
    """Relative motor-noise PSD at `f` [Hz]: g / (1 + (f/f_c)^(2n)) for `noise` = (ln g, ln(f_c/B), ln n)."""
    f = jnp.asarray(f, dtype=jnp.float64)
    g = jnp.exp(noise[0])
    fc = bandwidth_hz * jnp.exp(noise[1])
    n = jnp.exp(noise[2])
    x = jnp.abs(f) / fc
    # (f/fc)^(2n) via exp(2n ln x), safe at f = 0
    lx = jnp.log(jnp.maximum(x, 1e-300))
    return g / (1.0 + jnp.exp(jnp.minimum(2.0 * n * lx, 700.0)))


def noise_shape_np(f, noise, bandwidth_hz):
    """`noise_shape` in NumPy (the nuisance-only fits on the host)."""
    g, fc, n = math.exp(noise[0]), bandwidth_hz * math.exp(noise[1]), math.exp(noise[2])
    lx = np.log(np.maximum(np.abs(np.asarray(f, float)) / fc, 1e-300))
    return g / (1.0 + np.exp(np.minimum(2.0 * n * lx, 700.0)))


def motor_noise_psd(rms_Nm, bandwidth_hz, f, noise=None):
    """One-sided motor-torque noise PSD S_T(f) [N² m²/Hz].

    `noise` None: the design's literal reading, RMS²/B flat up to B and zero above. Otherwise the fitted excitation
    shape `noise_shape` (level, corner, order) on the same RMS²/B level.
    """
    f = jnp.asarray(f, dtype=jnp.float64)
    level = rms_Nm**2 / bandwidth_hz
    if noise is None:
        return jnp.where((f >= 0.0) & (f <= bandwidth_hz), level, 0.0)
    return level * noise_shape(f, noise, bandwidth_hz)


def running_median(P: np.ndarray, bins: int = RUNNING_BINS) -> np.ndarray:
    """Running median of `P` (n,) or (n, c) along axis 0 over `bins` bins (edges: nearest-value padding)."""
    from scipy.ndimage import median_filter

    P = np.asarray(P, float)
    size = (bins,) + (1,) * (P.ndim - 1)
    return median_filter(P, size=size, mode="nearest")


def estimate_floor(P: np.ndarray, k_eff: float) -> np.ndarray:
    """Start value of each channel's white floor [unit²/Hz] from a measured PSD on the band (n, c): the lowest
    running median, corrected from median to mean. It is the floor where the unit's response dies out inside the
    band, and an upper bound of it elsewhere (the fit lowers it)."""
    rm = running_median(P)
    return rm.min(axis=0) / welch_median_bias(k_eff)


def informative_fraction(P: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Fraction of bins (per channel) whose running median lies `INFORMATIVE_DB` above the channel's floor."""
    rm = running_median(P)
    return np.mean(rm > np.asarray(floor)[None, :] * 10.0 ** (INFORMATIVE_DB / 10.0), axis=0)


def check_informative(where: str, run: str, channels, quantities, *, P: np.ndarray, floor: np.ndarray, f: np.ndarray):
    """Raise `InputError` for the first channel whose measured PSD `P` (n, c) on the band `f` (n,) stays within
    `INFORMATIVE_DB` of its floor on all but `INFORMATIVE_FRACTION` of the bins: the sensor floor covers the band,
    the channel holds no response of the unit to fit (one sentence naming the file, the run and the channel)."""
    from .errors import InputError

    frac = informative_fraction(P, floor)
    for c, ch in enumerate(channels):
        if frac[c] < INFORMATIVE_FRACTION:
            unit = "(rad/s)²/Hz" if quantities[c] == "angular_velocity" else "rad²/Hz"
            raise InputError(
                f"{where}: run '{run}' channel '{ch}' rises more than {INFORMATIVE_DB:g} dB above its noise floor "
                f"({floor[c]:.3g} {unit}) on {100 * frac[c]:.1f} % of the band {f[0]:.4g}–{f[-1]:.4g} Hz; expected a "
                f"response above the sensor floor on at least {100 * INFORMATIVE_FRACTION:g} % of it (the floor covers "
                "the band: a sensor or wiring fault?)."
            )


def fit_nuisances(S_bb, S_lines, f, P, beta, bandwidth_hz, *, noise0=None, log_floor0=None, gain=None,
                  floor_shape=None):
    """Nuisance-only fit with the unit fixed: (noise (3,), log_floor per run) minimising the log residuals
    ln P̂ − ln(G·(S_bb·shape + S_lines) + N·F) − β over all runs (SciPy least squares on NumPy arrays: no compile).

    **Arguments:** per run lists of `S_bb` (n, c) broadband model PSD at the design's flat level RMS²/B (no edge),
    `S_lines` (n, c), `f` (n,), `P` (n, c) measured, `beta` (bias of the log of the estimate); `bandwidth_hz` B;
    `gain` G and `floor_shape` F (n, c) per run, the chain's forms (`ChannelChain.arrays`; None: white, no filter).

    **Returns:** `(noise, [log_floor (c,)…])`.
    """
    from scipy.optimize import least_squares

    R = len(P)
    nc = [p.shape[1] for p in P]
    noise0 = NOISE_START if noise0 is None else np.asarray(noise0, float)
    if log_floor0 is None:
        log_floor0 = [np.log(estimate_floor(p, 8.0)) for p in P]
    x0 = np.concatenate([noise0] + [np.asarray(v, float) for v in log_floor0])
    lP = [np.log(p) for p in P]

    def unpack(x):
        out, k = [], 3
        for c in nc:
            out.append(x[k : k + c])
            k += c
        return x[:3], out

    def res(x):
        nz, lf = unpack(x)
        out = []
        for r in range(R):
            S = S_bb[r] * noise_shape_np(f[r], nz, bandwidth_hz)[:, None] + S_lines[r]
            if gain is not None:
                S = gain[r] * S
            fl = np.exp(lf[r])[None, :]
            S = S + (fl if floor_shape is None else fl * floor_shape[r])
            out.append((lP[r] - np.log(S) - beta[r]).ravel())
        return np.concatenate(out)

    lo = np.concatenate([NOISE_LOWER, np.full(sum(nc), -200.0)])
    hi = np.concatenate([NOISE_UPPER, np.full(sum(nc), 200.0)])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    sol = least_squares(res, x0, bounds=(lo, hi), method="trf", x_scale=1.0, max_nfev=200)
    nz, lf = unpack(sol.x)
    return np.asarray(nz), [np.asarray(v) for v in lf]


# ---------------------------------------------------------------------------------------------------------------
# The floor's form, per channel: a family of physical forms, chosen by held-out likelihood
# ---------------------------------------------------------------------------------------------------------------
#
# - `white`: a vibrometer's (or an amplifier's) noise, flat in frequency: N(f) = N.
# - `encoder`: a speed taken as the difference of sampled angles, ω[n] = (θ[n] − θ[n−1]) f_s, whose angle error is
#   white (quantisation, edge-timing jitter): the error's PSD is multiplied by the differencing transfer
#   |1 − e^{−i2πf/f_s}|² f_s² = |2 sin(πf/f_s)|² f_s², so N(f) = f_s² S_θ |2 sin(πf/f_s)|² rises by 40 dB per
#   decade to Nyquist. The same differencing filters the signal itself: the mean speed over a sample interval has
#   |H(f)|² = sinc²(f/f_s) against the angular velocity (−3 dB at 0.45 f_s), applied to the unit's model PSD.
# - `white+encoder`: their sum, N(f) = N_w (1 + |2 sin(πf/f_s)|² / |2 sin(πf_x/f_s)|²), white below f_x and rising
#   above it (an encoder read through a noisy amplifier), with the differencing transfer on the signal.
# An angle channel (an encoder read as an angle) has only the white form: its angle error is white.
# A declared low-pass of the sensor or the recorder (Butterworth of order n, corner f_c: |H|² = 1/(1 + (f/f_c)^2n))
# multiplies signal and floor alike (the sensor's noise passes the recorder's anti-alias filter).
#
# Every form has one level per run and channel, fitted in every fit and every diagnosis step (`log_floor`): the
# floor's PSD at the top bin of the run's band (the shape is normalised to 1 there), so that a level means the same
# thing [unit²/Hz] whatever the form. The form itself (and f_x) is chosen once per campaign and channel, with the
# design model's response and the fitted excitation shape held (`choose_floor_form`).
FLOOR_FORMS = ("white", "encoder", "white+encoder")
SENSOR_FORMS = {"vibrometer": ("white",), "encoder": ("encoder", "white+encoder")}  # a declared sensor's forms
# Held-out likelihood: the band's bins in alternating blocks of FOLD_BLOCK_BINS (two folds), each form fitted on one
# fold and its Whittle log-likelihood taken on the other, both ways, divided by the Welch bins' correlation c_bins
# (the information of n/c_bins independent bins). The block is 16 bins, four times the 4 bins on either side that
# Hann's Welch correlation reaches (`spectra.window_statistics`), so the two folds are nearly independent.
FOLD_BLOCK_BINS = 16
# The penalty per parameter [nats] of a form over white: 5 nats = e^5 ≈ 150 to 1 in held-out likelihood, well above
# the ±1 nat a held-out comparison of two equally good forms scatters by (first principles: the held-out log
# likelihood ratio of nested forms has a standard deviation of about √(2 · extra parameters) nats). A form that is
# not white needs this much evidence; measured on the calibration units (white vibrometer floors: every channel
# chosen white, docs/diagnose.md "The measurement chain's form") and on the encoder bench of `synthetic.BENCHES`.
FORM_PENALTY_NATS = 5.0
# A form other than white is compared only where its fitted floor is seen — raises the model PSD by more than half
# a bin's Welch scatter, ln(1 + N/S) > ½√ψ₁(K) (the diagnosis's rule for a floor that is `resolved`) — in at least
# one block of bins (FOLD_BLOCK_BINS) of each fold: otherwise the held-out comparison tests the signal's transfer
# (the differencing sinc²) against the unit's mis-modelled fall-off, not the floor's shape. Found on the calibration
# units re-recorded at 10,240 Hz: their rotor floors lie under the response everywhere, and without this rule two of
# seven rotor channels took an encoder form (by 5.0 and 52.8 nats), five stayed white.
FLOOR_SEEN_SCATTER = 0.5
# The rival that an encoder form must beat besides white: a white floor with the differencing transfer on the signal
# (not a form of the family — a speed that is differenced has a differenced floor). An encoder form is chosen only
# when its rising floor beats this rival by `FORM_PENALTY_NATS` as well: the evidence must come from the floor's
# shape, not from the signal's sinc² fall-off alone, which any low-pass of the chain imitates (`Measurement.resampled`'s
# polyphase filter at 10,240 Hz is −2 to −3 dB at 0.45 f_s, where sinc² is −3 dB).
TRANSFER_ONLY = "white (differenced signal)"
# Undeclared, a channel's floor is tested for another form than white only where the design model explains it: its
# model error φ (mean squared log residual over ψ₁(K) on the bins of the unit's response, the least over the trial
# forms) at most 2 — the model's error no larger
# than the Welch scatter — and a white floor resolved in a block of each fold. Elsewhere the design's misfit decides
# a held-out comparison (a rising floor takes the power of a missing bearing mode or of tooth impacts): on the
# calibration units re-recorded at 10,240 Hz the channels with φ 21–46 (bearing, backlash, stiffness variation:
# their drive shafts) and the rotor channels without a resolved floor took an encoder form before these rules. The
# form stays white there, reported with the reason (`forms_not_tested`).
FORM_MAX_MODEL_ERROR = 2.0
# f_x of `white+encoder` (where its white and rising parts are equal), tried at these fractions of the band's top
WHITE_ENCODER_CORNERS = (0.1, 0.2, 0.4, 0.7)
# A declared form whose held-out score is this far [nats] behind the best form of the family is reported as
# contradicted by the data (it is still used: the lab knows its bench; the report says the data disagree)
DECLARED_CONTRADICTED_NATS = 20.0
# A low-pass is applied only where it is declared: fitted to the data it trades with the motor-noise excitation's
# edge (on the golden calibration unit a fitted low-pass of order 5.4 at 5.4 kHz on the rotor channel beat the
# white floor by 19 nats: the unit's fall-off above the noise band, not a filter). An undeclared anti-alias filter
# is therefore not in the family; on a vibrometer bench at 10,240 Hz with an 8th-order filter at 4 kHz the rotor
# channel then takes the encoder form (its differencing transfer is the nearest fall-off): declare the filter.


def differencing_gain(f, fs):
    """|H(f)|² = sinc²(f/f_s) of a speed taken as the difference of angles sampled at f_s, against the angular
    velocity (NumPy)."""
    return np.sinc(np.asarray(f, float) / float(fs)) ** 2


def differencing_noise(f, fs):
    """|2 sin(πf/f_s)|²: the differencing transfer of a white angle error, without the f_s² (NumPy)."""
    return (2.0 * np.sin(np.pi * np.asarray(f, float) / float(fs))) ** 2


def lowpass_kind(lowpass) -> str:
    """The kind of a declared low-pass `(order, corner[, kind])`: its third entry, "analog" where it has none."""
    return lowpass[2] if len(lowpass) > 2 else "analog"


def lowpass_gain(f, order: float, corner_hz: float, kind: str = "analog", fs: float | None = None):
    """|H(f)|² = 1/(1 + (f/f_c)^(2n)) of a Butterworth low-pass of order n and corner f_c (`kind="analog"`), or of
    the digital Butterworth at the sample rate `fs` (the bilinear transform, `scipy.signal.butter(..., fs=fs)`:
    1/(1 + (tan(πf/f_s)/tan(πf_c/f_s))^(2n)), `kind="digital"`) (NumPy)."""
    f = np.abs(np.asarray(f, float))
    if kind == "digital":
        x = np.tan(np.pi * np.minimum(f / float(fs), 0.5 - 1e-12)) / math.tan(math.pi * float(corner_hz) / float(fs))
        return 1.0 / (1.0 + np.exp(np.minimum(2.0 * float(order) * np.log(np.maximum(x, 1e-300)), 700.0)))
    x = f / float(corner_hz)
    return 1.0 / (1.0 + np.exp(np.minimum(2.0 * float(order) * np.log(np.maximum(x, 1e-300)), 700.0)))


def form_arrays(form: str, f, fs: float, quantity: str = "angular_velocity", corner_hz: float | None = None,
                lowpass=None):
    """(signal gain (n,), floor shape (n,)) of a floor `form` on the bins `f` of a run sampled at `fs`: the model
    PSD of the unit is multiplied by the gain and the floor is its level times the shape (1 at the top bin)."""
    f = np.asarray(f, float)
    gain = np.ones_like(f)
    if form == "white" or quantity != "angular_velocity":
        shape = np.ones_like(f)
    elif form == TRANSFER_ONLY:
        gain = differencing_gain(f, fs)
        shape = np.ones_like(f)
    elif form == "encoder":
        gain = differencing_gain(f, fs)
        shape = differencing_noise(f, fs)
    elif form == "white+encoder":
        gain = differencing_gain(f, fs)
        shape = 1.0 + differencing_noise(f, fs) / differencing_noise(float(corner_hz), fs)
    else:
        raise ValueError(f"floor form {form!r}; expected one of {FLOOR_FORMS}")
    if lowpass is not None:
        lp = lowpass_gain(f, lowpass[0], lowpass[1], lowpass_kind(lowpass), fs)
        gain, shape = gain * lp, shape * lp
    return gain, shape / shape[-1]


@dataclass(frozen=True)
class ChannelChain:
    """The measurement chain of one channel of a campaign: the floor's `form` (`FLOOR_FORMS`), `corner_hz` f_x of
    `white+encoder`, a declared `lowpass` (order, corner [Hz]) or None, the `declared` sensor (`SENSOR_FORMS` key) or
    None, and the held-out evidence `{form: score [nats] above the best}` (score = −held-out log-likelihood +
    `FORM_PENALTY_NATS` per extra parameter; 0 for the chosen form)."""

    form: str = "white"
    corner_hz: float | None = None
    lowpass: tuple | None = None
    declared: str | None = None
    evidence: dict | None = None
    contradicted: bool = False
    unresolved: tuple = ()
    model_error: float = 1.0
    not_tested: str | None = None

    def arrays(self, f, fs: float, quantity: str = "angular_velocity"):
        return form_arrays(self.form, f, fs, quantity, self.corner_hz, self.lowpass)

    def describe(self) -> dict:
        out = {"form": self.form, "chosen_by": "declared" if self.declared else "held-out likelihood"}
        if self.corner_hz is not None:
            out["white_encoder_corner_hz"] = float(self.corner_hz)
        if self.lowpass is not None:
            out["lowpass"] = {"order": float(self.lowpass[0]), "corner_hz": float(self.lowpass[1]),
                              "kind": lowpass_kind(self.lowpass), "declared": True}
        if self.declared:
            out["declared_sensor"] = self.declared
            out["declared_contradicted"] = bool(self.contradicted)
        if self.evidence:
            out["evidence_nats"] = {k: float(v) for k, v in self.evidence.items()}
        out["model_error_phi"] = float(self.model_error)
        if self.not_tested:
            out["forms_not_tested"] = self.not_tested
        if self.unresolved:
            out["forms_not_testable"] = list(self.unresolved)
        return out


def chain_entry(cc: ChannelChain, fs: float, f_top: float, level: float, quantity: str = "angular_velocity") -> dict:
    """The JSON of a channel's chain form with its floor `level` (the floor's PSD at the band's top bin `f_top`
    [unit²/Hz]) in physical terms: the white part [unit²/Hz] and, for the encoder forms, the white angle error's PSD
    S_θ [rad²/Hz] and RMS [rad] (N(f) = f_s² S_θ |2 sin(πf/f_s)|², RMS² = S_θ f_s / 2)."""
    out = cc.describe()
    if quantity != "angular_velocity" or cc.form == "white":
        out["white_floor"] = level
        return out
    d_top = float(differencing_noise(f_top, fs))
    lp = cc.lowpass
    lp_top = 1.0 if lp is None else float(lowpass_gain(f_top, lp[0], lp[1], lowpass_kind(lp), fs))
    if cc.form == "encoder":
        s_theta = level / lp_top / (fs**2 * d_top)
        out["white_floor"] = 0.0
    else:
        d_x = float(differencing_noise(cc.corner_hz, fs))
        white = level / lp_top / (1.0 + d_top / d_x)
        out["white_floor"] = white
        s_theta = white / d_x / fs**2
    out["angle_noise_psd"] = s_theta
    out["angle_noise_rms_rad"] = math.sqrt(s_theta * fs / 2.0)
    return out


def fold_masks(n: int):
    """The two folds of a band of `n` bins: alternating blocks of `FOLD_BLOCK_BINS`."""
    blk = (np.arange(n) // FOLD_BLOCK_BINS) % 2
    return blk == 0, blk == 1


def whittle_nll(S, P, K, c_bins):
    """The Whittle negative log-likelihood K Σ (P̂/S − ln(P̂/S) − 1) / c_bins of estimates P̂ of K averages
    (NumPy; 0 where the model is the estimate)."""
    r = np.asarray(P) / np.asarray(S)
    return float(K * np.sum(r - np.log(r) - 1.0) / c_bins)


def choose_floor_forms(S_bb, S_lines, f, P, k_eff, c_bins, fs, channels, quantities, bandwidth_hz,
                       declared=None, undeclared: str = "test", at: str = "the design") -> dict:
    """The floor's form of every channel of a campaign, by held-out likelihood (see `FLOOR_FORMS`), with the unit
    fixed and the excitation's shape and every level refitted for each trial form (`fit_nuisances`).

    **Arguments:** per run lists of `S_bb` (n, c) the broadband model PSD at the design's flat noise level,
    `S_lines` (n, c), `f` (n,), `P` (n, c) measured, `k_eff`, `c_bins`, `fs`, `channels` and `quantities` (names
    per run); `bandwidth_hz` B; `declared` `{channel: (sensor type or None, low-pass (order, corner) or None)}`;
    `undeclared`: `"test"` (an undeclared channel's form is chosen by the data) or `"white"` (it stays white:
    the diagnosis at the design, whose unit is not yet explained; `diagnosis.core.forms_at_final`); `at` names the
    unit's model in the reasons of `forms_not_tested` ("the design", "the final model").

    Channels are taken one at a time in their campaign order (each trial with the others at their forms so far),
    once: the forms of two channels interact only through the shared excitation shape.

    **Returns:** `{channel: ChannelChain}`.
    """
    declared = declared or {}
    R = len(P)
    names = []
    for chs in channels:
        for ch in chs:
            if ch not in names:
                names.append(ch)
    qty = {ch: q for chs, qs in zip(channels, quantities, strict=True) for ch, q in zip(chs, qs, strict=True)}
    beta = [log_bias(k) for k in k_eff]
    folds = [fold_masks(len(ff)) for ff in f]
    everything = [np.ones(len(ff), bool) for ff in f]
    assign = {ch: ("white", None) for ch in names}

    def arrays(asg):
        gains, shapes = [], []
        for r in range(R):
            gs = [form_arrays(asg[ch][0], f[r], fs[r], quantities[r][c], asg[ch][1],
                              (declared.get(ch) or (None, None))[1]) for c, ch in enumerate(channels[r])]
            gains.append(np.stack([g for g, _ in gs], axis=1))
            shapes.append(np.stack([h for _, h in gs], axis=1))
        return gains, shapes

    def fit(asg, masks):
        gains, shapes = arrays(asg)
        sub = lambda xs: [x[m] for x, m in zip(xs, masks, strict=True)]  # noqa: E731
        Pm, Fm = sub(P), sub(shapes)
        lf0 = [np.log(np.maximum(np.min(running_median(p) / np.maximum(fl, 1e-300), axis=0), 1e-300)
                      / welch_median_bias(8.0)) for p, fl in zip(Pm, Fm, strict=True)]
        noise, lf = fit_nuisances(sub(S_bb), sub(S_lines), sub(f), Pm, beta, bandwidth_hz, log_floor0=lf0,
                                  gain=sub(gains), floor_shape=Fm)
        return noise, lf, gains, shapes

    def model(noise, lf, gains, shapes, r):
        sh = noise_shape_np(f[r], noise, bandwidth_hz)[:, None]
        unit = gains[r] * (S_bb[r] * sh + S_lines[r])
        return unit, np.exp(lf[r])[None, :] * shapes[r]

    def nll(fitted, masks):
        noise, lf, gains, shapes = fitted
        tot = 0.0
        for r in range(R):
            unit, fl = model(noise, lf, gains, shapes, r)
            m = masks[r]
            tot += whittle_nll((unit + fl)[m], P[r][m], k_eff[r], c_bins[r])
        return tot

    def testable(fitted, ch):
        """Whether the fitted floor of `ch` is seen in at least a block of bins of each fold."""
        noise, lf, gains, shapes = fitted
        in_a = in_b = 0
        for r in range(R):
            if ch not in channels[r]:
                continue
            c = channels[r].index(ch)
            unit, fl = model(noise, lf, gains, shapes, r)
            lim = math.expm1(FLOOR_SEEN_SCATTER * math.sqrt(log_variance(k_eff[r])))
            seen = fl[:, c] > lim * unit[:, c]
            in_a += int(np.sum(seen & folds[r][0]))
            in_b += int(np.sum(seen & folds[r][1]))
        return min(in_a, in_b) >= FOLD_BLOCK_BINS

    def model_error(fitted, ch):
        """φ = mean d² / ψ₁(K) of the channel's log residuals on the bins of the unit's response (where the fitted
        floor is not seen; 1 for a right model)."""
        num = den = 0.0
        for r in range(R):
            if ch in channels[r]:
                c = channels[r].index(ch)
                unit, fl = model(*fitted, r)
                lim = math.expm1(FLOOR_SEEN_SCATTER * math.sqrt(log_variance(k_eff[r])))
                resp = fl[:, c] <= lim * unit[:, c]
                d = np.log(P[r][resp, c]) - np.log(unit[resp, c] + fl[resp, c]) - beta[r]
                num += float(np.sum(d**2))
                den += d.size * log_variance(k_eff[r])
        return max(1.0, num / den) if den > 0 else 1.0

    out = {}
    for ch in names:
        decl = declared.get(ch) or (None, None)
        forms = FLOOR_FORMS if qty[ch] == "angular_velocity" else ("white",)
        top = min(float(ff[-1]) for ff, chs in zip(f, channels, strict=True) if ch in chs)
        # every trial form fitted to all bins (f_x of white+encoder: the grid value that fits all bins best)
        trial_forms = forms + ((TRANSFER_ONLY,) if len(forms) > 1 else ())
        fits = {}
        for form in trial_forms:
            best = None
            for fx in ([None] if form != "white+encoder" else [top * q for q in WHITE_ENCODER_CORNERS]):
                fitted = fit(assign | {ch: (form, fx)}, everything)
                v = nll(fitted, everything)
                if best is None or v < best[0]:
                    best = (v, fx, fitted)
            fits[form] = best[1:]
        # the channel's model error: the least over the trial forms (a floor of the right form does not count as
        # the unit's error); the held-out log-likelihood is tempered by it, as the diagnosis tempers its tests
        phi = min(model_error(ft, ch) for _, ft in fits.values())
        why_not = None
        if len(forms) > 1 and decl[0] is None:
            if undeclared == "white":
                why_not = ("not tested at the start model, which does not yet explain the unit (the diagnosis tests "
                           "it at its final model; declare the sensor with the sidecar's sensor_model)")
            elif not testable(fits["white"][1], ch):
                why_not = f"no floor resolved at {at} (the response lies above it in the band)"
            elif phi > FORM_MAX_MODEL_ERROR:
                why_not = f"{at} misfits the channel (model error φ = {phi:.3g})"
        if why_not is not None:
            trial_forms = ("white",)
        scores, corners, unseen = {}, {}, []
        for form in trial_forms:
            fx, fitted = fits[form]
            if form not in ("white", TRANSFER_ONLY) and not testable(fitted, ch):
                unseen.append(form)  # its floor is not seen in both folds: the data cannot test its shape
                continue
            asg = assign | {ch: (form, fx)}
            held = sum(nll(fit(asg, [fo[i] for fo in folds]), [fo[1 - i] for fo in folds]) for i in (0, 1))
            scores[form] = held / phi + FORM_PENALTY_NATS * n_form_params(form)
            corners[form] = fx
        rival = scores.pop(TRANSFER_ONLY, None)
        allowed = tuple(k for k in scores if decl[0] is None or k in SENSOR_FORMS[decl[0]]) or ("white",)
        if decl[0] is None and rival is not None:  # an encoder form's floor must beat the transfer alone
            allowed = tuple(k for k in allowed if k == "white" or scores[k] < rival - FORM_PENALTY_NATS)
        chosen = min(allowed, key=lambda k: scores[k])
        contradicted = decl[0] is not None and scores[chosen] - min(scores.values()) > DECLARED_CONTRADICTED_NATS
        assign[ch] = (chosen, corners[chosen])
        evidence = {k: v - scores[chosen] for k, v in scores.items()}
        if rival is not None:
            evidence[TRANSFER_ONLY] = rival - scores[chosen]
        out[ch] = ChannelChain(form=chosen, corner_hz=corners[chosen], lowpass=decl[1], declared=decl[0],
                               evidence=evidence, contradicted=bool(contradicted), unresolved=tuple(unseen),
                               model_error=phi, not_tested=why_not)
    return out


def n_form_params(form: str) -> int:
    """The parameters of a floor form beyond white's one level per run: the form itself counts one (encoder), f_x
    one more (white+encoder)."""
    return (form != "white") + (form == "white+encoder")  # TRANSFER_ONLY: one, as encoder


__all__ = [
    "ChannelChain",
    "chain_entry",
    "DECLARED_CONTRADICTED_NATS",
    "FLOOR_FORMS",
    "FOLD_BLOCK_BINS",
    "FORM_PENALTY_NATS",
    "SENSOR_FORMS",
    "choose_floor_forms",
    "fold_masks",
    "whittle_nll",
    "differencing_gain",
    "differencing_noise",
    "form_arrays",
    "lowpass_gain",
    "INFORMATIVE_DB",
    "check_informative",
    "NOISE_PARAMS",
    "NOISE_LOWER",
    "NOISE_START",
    "NOISE_UPPER",
    "estimate_floor",
    "fit_nuisances",
    "informative_fraction",
    "motor_noise_psd",
    "noise_shape",
    "noise_shape_np",
    "running_median",
]
