"""The expected spectrum of a prepared run, its log residuals and misfit, and the measurement chain fitted with the
unit fixed (the nuisance-only fit)."""

from __future__ import annotations

import math
from typing import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import freqresp as fr
from .. import measurement_chain as mc
from .. import stats
from ..model.drive_unit import DOFS
from .options import FitOptions
from .programs import runs_program
from .runs import RunData, RunSpectra, as_runs


def expected_psd(model, run, extension=None, *, include_tones: bool = True, noise=None):
    """Expected Welch PSD (n_b, n_ch) of the prepared run `run` under `model`, on its band's bins and channels: the
    frequency-domain model at the run's operating point — the one entry of the problem into the frequency model, for
    the fit (a `RunSpectra`: `freqresp.psd_from_plan` on `run.plan`, its nodes fine where resonances are narrow) and
    the diagnosis (a `RunData`: `freqresp.welch_psd_model` on the uniform bins, traceable and `vmap`pable over runs
    of one shape, with the run's line-wander cosines). The two evaluate the same model; the candidate causes of the
    diagnosis are its `extension`.

    **Arguments:**
    - `extension`: a `freqresp.Extension` (candidate causes) or None.
    - `include_tones`: the known order lines.
    - `noise`: the measurement chain's excitation shape (ln g, ln(f_c/B), ln n), or None (the design's flat noise).

    **Returns:** S (n_b, n_ch) [unit²/Hz], without sensor floors.
    """
    if isinstance(run, RunData):
        return fr.welch_psd_model(
            model, run.motor_torque, run.rotor_speed, run.freqs, dofs=tuple(DOFS[i] for i in run.out_dofs),
            quantities=tuple("angular_velocity" if v else "angle" for v in run.velocity),
            segment_s=run.nperseg / run.fs, record_s=run.record_s, noise=noise, extension=extension,
            include_tones=include_tones, wander_cos=run.wander_cos, fine_bins=run.fine_bins,
            oversample=run.oversample, rotor_accel=run.rotor_accel, span_s=run.span_s, n_avg=run.n_avg,
        )
    return fr.psd_from_plan(
        model, run.motor_torque_Nm, run.rotor_speed_rpm, run.plan, dofs=run.dofs, quantity=run.quantities,
        include_tones=include_tones, noise=noise, extension=extension,
    )


def model_psd(model, run: RunSpectra, include_tones: bool = True, forward=None, chain=None, i_run: int = 0):
    """Expected Welch PSD (n_b, n_ch) of `run` under `model`: `expected_psd` or `forward(model, run)`, with the
    measurement chain `chain` = (noise (3,), [ln floor (n_ch,) per run]) — the excitation shape and run `i_run`'s
    sensor floors — or without it (`chain` None)."""
    noise = None if chain is None else chain[0]
    if forward is not None:
        S = forward(model, run)
    else:
        S = expected_psd(model, run, include_tones=include_tones, noise=noise)
    if run.signal_gain is not None:
        S = jnp.asarray(run.signal_gain) * S
    if chain is not None:
        fl = jnp.exp(chain[1][i_run])[None, :]
        S = S + (fl if run.floor_shape is None else fl * jnp.asarray(run.floor_shape))
    return S


def log_residuals(model, runs: Sequence[RunSpectra], *, include_tones: bool = True, forward=None, chain=None,
                  biases=None):
    """Vector of log-PSD residuals r = ln(P̂ + P_f) − ln(S + P_f) − β_K over all runs, channels and band bins
    (S with the measurement chain `chain`, see `model_psd`; β_K per run from `biases`, default each run's K_eff)."""
    out = []
    for i, run in enumerate(runs):
        S = model_psd(model, run, include_tones, forward, chain, i)
        beta = stats.log_bias(run.k_eff) if biases is None else biases[i]
        out.append(stats.log_residual(run.psd, S, run.floor, beta, xp=jnp).reshape(-1))
    return jnp.concatenate(out)


def whittle(model, runs, include_tones, forward, chain=None):
    """The Whittle loss mean[ln S + P̂/S − ln P̂ − 1] over all band bins, channels and runs (floors added to both)."""
    tot, n = 0.0, 0
    for i, run in enumerate(runs):
        S = model_psd(model, run, include_tones, forward, chain, i) + jnp.asarray(run.floor)[None, :]
        Ph = jnp.asarray(run.psd) + jnp.asarray(run.floor)[None, :]
        tot = tot + jnp.sum(stats.whittle_terms(Ph, S) - jnp.log(Ph) - 1.0)
        n += run.psd.size
    return tot / n


def misfit_from_residuals(runs, r) -> tuple[float, dict]:
    """(total misfit [dB], `{run: {channel: dB}}`) of the residual vector `r` of `log_residuals` (`stats.misfit_db`)."""
    r = np.asarray(r)
    total = stats.misfit_db(r)
    detail, i = {}, 0
    for run in runs:
        nb, nc = run.psd.shape
        rr = r[i : i + nb * nc].reshape(nb, nc)
        i += nb * nc
        detail[run.name] = {ch: stats.misfit_db(rr[:, c]) for c, ch in enumerate(run.channels)}
    return total, detail


def misfit_db(model, runs_or_measurements, *, options: FitOptions = FitOptions(), forward=None, per_run=False,
              chain=None):
    """Misfit [dB]: RMS over all band bins, channels and runs of 10·log10((S + P_f)/(P̂ + P_f)) (bias-corrected).

    `runs_or_measurements`: prepared `RunSpectra` or `Measurement`s (prepared with `options`). With
    `options.measurement_chain` the model includes the measurement chain: `chain` as given, else fitted to the data
    with the unit fixed (`fit_measurement_chain`). With `per_run`, also a dict `{run: {channel: dB}}`.
    """
    runs = as_runs(model, runs_or_measurements, options)
    if options.measurement_chain and chain is None:
        chain = fit_measurement_chain(model, runs, options, forward)
    res = eqx.filter_jit(
        lambda mdl, ch: log_residuals(mdl, runs, include_tones=options.include_tones, forward=forward, chain=ch)
    )
    total, detail = misfit_from_residuals(runs, res(model, chain))
    return (total, detail) if per_run else total


FLAT_NOISE = np.array([0.0, math.log(50.0), 0.0])  # an edge far above any band: S_T flat at RMS²/B


def chain_parts(model, runs, options: FitOptions, forward=None):
    """Per run the model PSD's broadband part at the design's flat noise level and the rest (the order lines,
    clipped at 0), (n_b, n_ch) each, from one compiled program (with `forward`: zeros and its PSD) — what the
    nuisance-only fit and the choice of the chain's forms hold fixed."""
    flat = jnp.asarray(FLAT_NOISE)

    def parts(mdl, runs):
        out = []
        for run in runs:
            if forward is not None:
                out.append((jnp.zeros_like(jnp.asarray(run.psd)), forward(mdl, run)))
                continue
            bbf = expected_psd(mdl, run, include_tones=False, noise=flat)
            full = expected_psd(mdl, run, include_tones=options.include_tones, noise=flat)
            out.append((bbf, full - bbf))
        return out

    comps = runs_program("chain-parts", model, runs, parts, (id(forward), options.include_tones), (forward,))
    return [np.asarray(a) for a, _ in comps], [np.maximum(np.asarray(b), 0.0) for _, b in comps]


def fit_measurement_chain(model, runs: Sequence[RunSpectra], options: FitOptions = FitOptions(), forward=None):
    """The measurement chain fitted with the unit fixed at `model` (the nuisance-only fit; `measurement_chain`).

    The broadband response at a flat motor-noise level and the order lines are computed once (one compiled call);
    the excitation shape and the floors are then fitted by SciPy least squares on those arrays.

    **Returns:** `(noise (3,), [ln floor (n_ch,) per run])` as JAX arrays.
    """
    S_bb, S_lines = chain_parts(model, runs, options, forward)
    noise, lf = _nuisance_fit(model, runs, S_bb, S_lines)
    if forward is not None:
        noise = mc.NOISE_START
    return jnp.asarray(noise), [jnp.asarray(v) for v in lf]


def _nuisance_fit(model, runs, S_bb, S_lines):
    beta = [stats.log_bias(r.k_eff) for r in runs]
    gains = None if all(r.signal_gain is None for r in runs) else [chain_gain(r) for r in runs]
    shapes = None if all(r.floor_shape is None for r in runs) else [chain_shape(r) for r in runs]
    f0 = []
    for r in runs:
        lf0 = np.log(np.asarray(r.sensor_floor0))
        if r.floor_shape is not None:  # the lowest running median against the shape (an upper bound of the level)
            lf0 = np.log(np.min(mc.running_median(np.asarray(r.psd)) / np.maximum(np.asarray(r.floor_shape), 1e-300),
                                axis=0) / stats.welch_median_bias(8.0))
        f0.append(lf0)
    return mc.fit_nuisances(
        S_bb, S_lines, [r.freqs_hz for r in runs], [np.asarray(r.psd) for r in runs], beta,
        float(model.excitation.noise_bandwidth_hz), noise0=mc.NOISE_START, log_floor0=f0, gain=gains,
        floor_shape=shapes,
    )


def chain_gain(run) -> np.ndarray:
    """The run's signal gain of its measurement chain (n_b, n_ch) (ones: no differencing, no filter)."""
    return np.ones(np.shape(run.psd)) if run.signal_gain is None else np.asarray(run.signal_gain)


def chain_shape(run) -> np.ndarray:
    """The run's floor shapes (n_b, n_ch), 1 at the band's top bin (ones: white)."""
    return np.ones(np.shape(run.psd)) if run.floor_shape is None else np.asarray(run.floor_shape)


def choose_measurement_chain(model, runs: Sequence[RunSpectra], options: FitOptions = FitOptions(), forward=None,
                             undeclared: str = "test"):
    """The runs with their measurement chain's forms chosen (`RunSpectra.chain`, `signal_gain`, `floor_shape`):
    per channel name of the campaign, the floor's form of `measurement_chain.FLOOR_FORMS` by held-out likelihood
    (`measurement_chain.choose_floor_forms`) with the unit's model PSD held at `model`, the excitation's shape and
    the levels refitted for each trial form; a form the sidecar declares (`RunSpectra.declared`) restricts the
    choice to that sensor's forms, and a declared low-pass is applied; `undeclared="white"` keeps the other channels
    white (`measurement_chain.choose_floor_forms`). With `forward` (a user's forward model) the floors stay white."""
    runs = list(runs)
    if forward is not None or not runs:
        return runs
    S_bb, S_lines = chain_parts(model, runs, options)
    return choose_forms_at(model, runs, S_bb, S_lines, undeclared)


def choose_forms_at(model, runs, S_bb, S_lines, undeclared: str = "test", at: str = "the design"):
    """`runs` with the chain's forms chosen (`measurement_chain.choose_floor_forms`) for the unit's model PSD given
    as its broadband part `S_bb` at the design's flat noise level and the rest `S_lines` ((n_b, n_ch) per run; a
    model whose excitation shape is already fitted: zeros and its whole PSD); `at` names that model in the reasons
    a form was not tested."""
    import dataclasses

    declared = {}
    for r in runs:
        for ch, d in zip(r.channels, r.declared or (None,) * len(r.channels), strict=True):
            if d is not None and ch not in declared:
                declared[ch] = d
    chosen = mc.choose_floor_forms(
        S_bb, S_lines, [r.freqs_hz for r in runs], [np.asarray(r.psd) for r in runs], [float(r.k_eff) for r in runs],
        [float(r.c_bins) for r in runs], [float(r.sample_rate_hz) for r in runs], [r.channels for r in runs],
        [r.quantities for r in runs], float(model.excitation.noise_bandwidth_hz), declared, undeclared, at,
    )
    out = []
    for r in runs:
        cc = tuple(chosen[ch] for ch in r.channels)
        arr = [cc[c].arrays(r.freqs_hz, float(r.sample_rate_hz), r.quantities[c]) for c in range(len(cc))]
        out.append(dataclasses.replace(r, chain=cc, signal_gain=np.stack([a[0] for a in arr], axis=1),
                                       floor_shape=np.stack([a[1] for a in arr], axis=1)))
    return out
