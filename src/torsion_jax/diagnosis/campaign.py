"""Measured spectra of a campaign for the diagnosis: each steady run prepared by the spectral problem
(`problem.prepare_run` with the `problem.DIAGNOSIS` rules) and its arrays for the likelihood (`prepare_run` →
`RunInfo`: the problem's `RunSpectra` with the likelihood's `RunData`).

The diagnosis's rules (`problem.Preparation`): the segment length `choose_nperseg` (≥ 15 averages, a bin of 1–5 Hz;
the fit's is the largest power of two ≤ n/4); the band [max(4 df, 8 Hz), 0.45 f_s] (the fit's [2 df, 0.45 f_s]); the
channels of a torsional DOF measured as an angle or angular velocity, the others left out with a reason (the fit
refuses a channel its model cannot take); the record's mean removed per channel; the rotor speed measured on an
angular-velocity channel (the fit's: the sidecar's). The model is evaluated on a uniform bin grid
(`freqresp.welch_psd_model`; the fit's a `freqresp.PsdPlan`).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from .. import freqresp as fr
from ..model.drive_unit import DOFS
from ..problem import DIAGNOSIS, FitOptions, RunData, RunSpectra, chain_gain, chain_shape, usable_channels
from ..problem import prepare_run as _prepare
from ..spectra import averaging_segment_length

# the diagnosis's Welch segment rule (≥ MIN_AVERAGES averages, bins of MIN_BIN_HZ–MAX_BIN_HZ); one definition for
# the package, `spectra.segments`
choose_nperseg = averaging_segment_length


@dataclass
class RunInfo:
    """One prepared run of the diagnosis: the spectral problem's `RunSpectra` (`spectra`) and the likelihood's
    arrays (`run`), with the names the report and the JSON use."""

    spectra: RunSpectra
    run: RunData

    name = property(lambda self: self.spectra.name)
    channels = property(lambda self: self.spectra.channels)
    channel_dofs = property(lambda self: self.spectra.dofs)
    quantities = property(lambda self: self.spectra.quantities)
    f_all = property(lambda self: self.spectra.full_f)
    P_all = property(lambda self: self.spectra.full_psd)
    band = property(lambda self: self.spectra.band)
    K = property(lambda self: self.spectra.n_segments)
    c_bins = property(lambda self: self.spectra.c_bins)
    motor_torque_Nm = property(lambda self: self.spectra.motor_torque_Nm)
    rotor_speed_rpm = property(lambda self: self.spectra.rotor_speed_rpm)
    source = property(lambda self: self.spectra.source)
    floor0 = property(lambda self: self.spectra.sensor_floor0)  # start of the sensor floors (n_ch,)


def prepare_run(meas, model, *, nperseg: int | None = None, index: int = 0, series_share: float = 1.0):
    """The run `meas` prepared by the `problem.DIAGNOSIS` rules and its `RunData` for the likelihood.

    `index`: the run's row of the sensor floors; `series_share`: the part of its record it is (`RunData`).

    **Returns:** `(info, left_out)`: the `RunInfo`, or None when no channel is an angle or angular velocity of a
    torsional DOF, and the channels left out ((name, reason), …)."""
    keep, left_out = usable_channels(model, meas, DIAGNOSIS)
    if not keep:
        return None, left_out
    sp = _prepare(model, meas, FitOptions(nperseg=nperseg, progress=False), DIAGNOSIS)
    L = sp.nperseg
    run = RunData(
        freqs=jnp.asarray(sp.freqs_hz),
        P=jnp.asarray(sp.psd),
        k_eff=jnp.asarray(sp.k_eff),
        motor_torque=jnp.asarray(sp.motor_torque_Nm),
        rotor_speed=jnp.asarray(sp.rotor_speed_rad_s),
        fs=jnp.asarray(sp.sample_rate_hz),
        record_s=jnp.asarray(sp.record_s),
        excess=jnp.zeros(sp.psd.shape),
        index=jnp.asarray(int(index)),
        nperseg=L,
        out_dofs=tuple(DOFS.index(d) for d in sp.dofs),
        velocity=tuple(q == "angular_velocity" for q in sp.quantities),
        wander_cos=fr.wander_cosines(model.excitation.noise_bandwidth_hz, L / sp.sample_rate_hz),
        gain=jnp.asarray(chain_gain(sp)),
        floor_shape=jnp.asarray(chain_shape(sp)),
        rotor_accel=jnp.asarray(sp.rotor_accel),
        span_s=jnp.asarray(sp.span_s),
        n_avg=sp.n_avg,
        series_share=float(series_share),
    )
    return RunInfo(spectra=sp, run=run), list(left_out)


def with_chain(info: RunInfo, spectra: RunSpectra) -> RunInfo:
    """`info` with the measurement chain's forms of `spectra` (`problem.choose_measurement_chain`) in its arrays."""
    import dataclasses

    run = dataclasses.replace(info.run, gain=jnp.asarray(chain_gain(spectra)),
                              floor_shape=jnp.asarray(chain_shape(spectra)))
    return RunInfo(spectra=spectra, run=run)
