"""Measured spectra of a campaign for the diagnosis: each steady run's Welch estimate on the analysis band, its
statistics and its starting sensor floors (`prepare_run` → `RunInfo` with the likelihood's `RunData`).

The Welch estimate and its statistics are the package's one measured-spectrum pipeline, `spectra.welch_numpy` and
`spectra.window_statistics` (K_eff of overlapping Hann segments, Welch 1967, and the neighbouring-bin correlation
c_bins by which the likelihood-ratio statistic is divided), shared with the fit; the band's bins and the start of
the sensor floors are the spectral problem's (`problem.band_mask`, `problem.start_floors`). What is the diagnosis's
own here, and differs from the fit's preparation (`problem.prepare_runs`, which the diagnosis runs as well to start
its measurement chain, `diagnosis.core`):

- the segment length (`choose_nperseg`: ≥ 15 averages, a bin of 1–5 Hz; the fit's `problem.default_nperseg` is the
  largest power of two ≤ n/4);
- the band [max(4 df, 8 Hz), 0.45 f_s] (the fit's [2 df, 0.45 f_s]);
- the channels: those of a torsional DOF measured as an angle or angular velocity, the others left out with a
  reason (the fit refuses a channel its model cannot take);
- each channel's Welch estimate of the record less its mean, one channel at a time (the fit's: all channels at once,
  the mean removed per segment only; the same estimate up to rounding);
- the operating point: the mean rotor speed of an angular-velocity channel [rad/s] (the fit's: the sidecar's [rpm]);
- the model evaluation: a uniform bin grid (`freqresp.welch_psd_model`; the fit's a `freqresp.PsdPlan`).

Merging the two would change the diagnosis's numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from .. import freqresp as fr
from ..errors import InputError
from ..problem import band_mask, start_floors
from ..spectra import averaging_segment_length, welch_numpy, window_statistics
from ..model.drive_unit import DOFS
from ..model.orders import dof_speed_ratios
from .parameters import RunData

# the diagnosis's Welch segment rule (≥ MIN_AVERAGES averages, bins of MIN_BIN_HZ–MAX_BIN_HZ); one definition for
# the package, `spectra.segments`
choose_nperseg = averaging_segment_length


@dataclass
class RunInfo:
    """Book-keeping of one run beside its arrays: names, channels, spectra for the report."""

    name: str
    run: RunData
    channels: tuple[str, ...]
    channel_dofs: tuple[str, ...]
    quantities: tuple[str, ...]
    f_all: np.ndarray
    P_all: np.ndarray
    band: tuple[float, float]
    K: int
    c_bins: float
    motor_torque_Nm: float
    rotor_speed_rpm: float
    source: str = ""
    floor: np.ndarray = field(default_factory=lambda: np.zeros(0))
    floor0: np.ndarray = field(default_factory=lambda: np.zeros(0))  # start of the sensor floors (n_ch,)


def mean_rotor_speed(meas, model) -> float:
    """Mean rotor speed [rad/s]: from an angular-velocity channel when there is one (the bench holds the speed only
    on average, the lines sit at the actual speed), else the sidecar's operating point."""
    dof_ratio = dof_speed_ratios(model)
    for ch in meas.channels:
        if ch.quantity == "angular_velocity" and ch.dof in dof_ratio:
            m = float(np.mean(meas.channel(ch.name)))
            if m > 0:
                return m / dof_ratio[ch.dof]
    return float(meas.rotor_speed_rpm) * math.pi / 30.0


# The analysis band ends at this fraction of the sample rate, beyond the design's noise bandwidth, as the fit's does:
# the sensor floor shows where the unit's response has died out, and the excitation's edge is told apart from the
# floor only where the response keeps falling below it (a band ending at 1.2 × the noise bandwidth let a golden
# sample's rotor floor take the edge's place, 20 dB too high).
BAND_TOP_FS = 0.45


def prepare_run(meas, model, *, nperseg: int | None = None, f_lo: float | None = None, f_hi: float | None = None,
                index: int = 0):
    """Welch spectra of the usable channels of a steady run and its `RunData` for the likelihood.

    Channels whose DOF is not one of the 8 torsional DOFs, or whose quantity is not an angle or an angular
    velocity, are left out (the returned tuple names them with the reason)."""
    fs = float(meas.sample_rate_hz)
    n = int(meas.data.shape[0])
    L = choose_nperseg(fs, n) if nperseg is None else int(nperseg)
    if L > n:
        raise InputError(
            f"{meas.path or meas.name}: record of {n} samples is shorter than one Welch segment of {L} samples; "
            f"expected at least {L / fs:.2f} s of data."
        )
    k_eff, c_bins, K = window_statistics(L, n)
    df = fs / L
    lo = max(4.0 * df, 8.0) if f_lo is None else f_lo
    hi = BAND_TOP_FS * fs if f_hi is None else f_hi
    skipped = []
    names, dofs, qs, Ps = [], [], [], []
    f_all = None
    for i, ch in enumerate(meas.channels):
        if ch.dof not in DOFS:
            skipped.append((ch.name, f"DOF '{ch.dof}' is not a torsional DOF"))
            continue
        if ch.quantity not in ("angular_velocity", "angle"):
            skipped.append((ch.name, f"quantity '{ch.quantity}' is not modelled by the diagnosis"))
            continue
        x = np.asarray(meas.data[:, i], dtype=np.float64)
        f_all, P = welch_numpy(x - x.mean(), fs, L)
        names.append(ch.name)
        dofs.append(ch.dof)
        qs.append(ch.quantity)
        Ps.append(P)
    if not names:
        return None, skipped
    P_all = np.stack(Ps, axis=1)
    sel = band_mask(f_all, ((lo, hi),))
    floor0 = start_floors(str(meas.path or meas.name), meas.name, names, qs, P_all[sel], f_all[sel], k_eff)
    w1 = mean_rotor_speed(meas, model)
    run = RunData(
        freqs=jnp.asarray(f_all[sel]),
        P=jnp.asarray(P_all[sel]),
        k_eff=jnp.asarray(k_eff),
        motor_torque=jnp.asarray(float(meas.motor_torque_Nm)),
        rotor_speed=jnp.asarray(w1),
        fs=jnp.asarray(fs),
        record_s=jnp.asarray(n / fs),
        excess=jnp.zeros(P_all[sel].shape),
        index=jnp.asarray(int(index)),
        nperseg=L,
        out_dofs=tuple(DOFS.index(d) for d in dofs),
        velocity=tuple(q == "angular_velocity" for q in qs),
        wander_cos=fr.wander_cosines(model.excitation.noise_bandwidth_hz, L / fs),
    )
    info = RunInfo(
        name=meas.name, run=run, channels=tuple(names), channel_dofs=tuple(dofs), quantities=tuple(qs),
        f_all=f_all, P_all=P_all, band=(lo, hi), K=K, c_bins=c_bins,
        motor_torque_Nm=float(meas.motor_torque_Nm), rotor_speed_rpm=w1 * 30.0 / math.pi,
        source=str(meas.path or meas.name), floor0=floor0,
    )
    return info, skipped
