"""Order and Campbell analysis: computed order tracking (`order_spectrum`) and Campbell data (`campbell`) of ramps.

`order_spectrum` integrates the reference speed to angle, resamples the signal uniformly in angle (cubic
convolution) and runs Welch over revolutions; `campbell` puts a spectrogram against the rotor speed with the model's
order and mode lines; `reference_speed_rad_s` gives both the rotor speed of a measurement.

Units: orders [-], order spectra [unit²/order], speeds [rad/s] inside and [rpm] on the Campbell axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..model.orders import dof_speed_ratios, excitation_orders
from .estimation import TWO_PI, frames, spectrogram, welch
from .segments import MIN_SEGMENTS, campbell_segment_length, order_segment_revolutions

# the shaft each DOF of the 8-DOF chain turns with (model/orders.py: speeds follow the tooth numbers)


def _cubic_interp(x, u):
    """Keys cubic convolution (a = −½) of uniform samples `x` at fractional indices `u` (JAX)."""
    n = x.shape[-1]
    i = jnp.floor(u)
    s = u - i
    i = i.astype(jnp.int32)
    xs = [x[..., jnp.clip(i + k, 0, n - 1)] for k in (-1, 0, 1, 2)]
    w_m1 = ((-0.5 * s + 1.0) * s - 0.5) * s
    w_0 = (1.5 * s - 2.5) * s * s + 1.0
    w_1 = ((-1.5 * s + 2.0) * s + 0.5) * s
    w_2 = (0.5 * s - 0.5) * s * s
    return w_m1 * xs[0] + w_0 * xs[1] + w_1 * xs[2] + w_2 * xs[3]


def angle_from_speed(speed_rad_s, fs: float):
    """Rotation angle θ(t_i) = ∫ ω dt by the trapezoidal rule, θ(0) = 0 [rad] (JAX)."""
    w = jnp.asarray(speed_rad_s, dtype=jnp.float64)
    inc = 0.5 * (w[1:] + w[:-1]) / float(fs)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(inc)])


def resample_to_angle(x, fs: float, speed_rad_s, samples_per_rev: int):
    """Computed order tracking: `x` resampled at uniform angle steps 2π/`samples_per_rev` of the shaft whose speed
    is `speed_rad_s` (integrated to angle, inverted by interpolation, then cubic interpolation of x).

    **Returns:** `(x_theta, revolutions)`: resampled signal and the revolutions it spans.
    """
    theta = angle_from_speed(speed_rad_s, fs)
    revs = float(theta[-1]) / TWO_PI
    m = int(math.floor(revs * samples_per_rev))
    grid = jnp.arange(m) * (TWO_PI / samples_per_rev)
    t_idx = jnp.interp(grid, theta, jnp.arange(theta.shape[0], dtype=jnp.float64))
    return _cubic_interp(jnp.asarray(x, dtype=jnp.float64), t_idx), revs


def order_spectrum(
    x,
    fs: float,
    speed_rad_s,
    *,
    samples_per_rev: int | None = None,
    revs_per_segment: int | None = None,
    min_segments: int = MIN_SEGMENTS,
    where: str = "record",
):
    """Order spectrum by computed order tracking: resample to the angle domain, Welch over revolutions.

    **Arguments:**
    - `x`: signal (n,); `fs`: sample rate [Hz]; `speed_rad_s`: the reference shaft's speed at each sample (n,) [rad/s]
      (positive: the angle must increase).
    - `samples_per_rev`: angular sampling (default: a power of two ≥ fs / slowest rev/s, so no content of the record
      aliases); `revs_per_segment`: Welch segment in revolutions (default: the finest with `min_segments`,
      `segments.order_segment_revolutions`).

    **Returns:** `(orders, P)`: orders [-] and the order PSD [unit²/order] (its integral over orders is the variance).
    """
    speed = np.asarray(speed_rad_s, dtype=np.float64)
    if speed.min() <= 0:
        raise InputError(
            f"{where}: the reference speed reaches {speed.min():.4g} rad/s; expected a positive speed for order "
            "tracking."
        )
    if samples_per_rev is None:
        samples_per_rev = 1 << math.ceil(math.log2(fs / (speed.min() / TWO_PI)))
    xr, revs = resample_to_angle(x, fs, speed, samples_per_rev)
    if revs_per_segment is None:
        revs_per_segment = order_segment_revolutions(revs, min_segments)
    nper = int(revs_per_segment * samples_per_rev)
    if nper > xr.shape[0]:
        raise InputError(
            f"{where}: {revs:.3g} revolutions are too few for order segments of {revs_per_segment} revolutions."
        )
    return welch(xr, float(samples_per_rev), nper)


@dataclass
class Campbell:
    """Campbell diagram data of a ramp: spectrogram against rotor speed, with order and mode lines.

    **Fields:** `frequency_hz` (nf,), `time_s` (nt,), `rotor_speed_rpm` (nt,), `psd` (nt, nf) [unit²/Hz],
    `order_lines` [(name, order)], `mode_lines` [(name, f_hz)], `channel`.
    """

    frequency_hz: np.ndarray
    time_s: np.ndarray
    rotor_speed_rpm: np.ndarray
    psd: np.ndarray
    order_lines: list = field(default_factory=list)
    mode_lines: list = field(default_factory=list)
    channel: str = ""


def _dof_speed_ratios(model) -> dict[str, float]:
    """Speed of each DOF per unit rotor speed: 1 for the rotor's shaft (rotor, pinion1) without a model; with one,
    every DOF at its shaft's speed ratio (`model.orders.dof_speed_ratios`, the tooth numbers)."""
    if model is None:
        return {"rotor": 1.0, "pinion1": 1.0}
    return dof_speed_ratios(model)


def reference_speed_rad_s(meas, model=None) -> tuple[np.ndarray, str]:
    """The rotor speed at each sample [rad/s] and where it came from.

    An angular-velocity channel on a DOF with a known speed ratio (rotor first; the others need the `model`'s tooth
    numbers) is scaled to the rotor; else an angle channel on such a DOF, differentiated; else the nominal operating
    point (the steady speed or the linear ramp).
    """
    ratio = _dof_speed_ratios(model)
    order = sorted(range(len(meas.channels)), key=lambda j: meas.channels[j].dof != "rotor")
    for quantity in ("angular_velocity", "angle"):
        for j in order:
            c = meas.channels[j]
            if c.dof in ratio and c.quantity == quantity:
                x = np.asarray(meas.data[:, j], dtype=np.float64)
                if quantity == "angle":
                    x = np.gradient(x, 1.0 / meas.sample_rate_hz)
                return x / ratio[c.dof], f"channel {c.name}"
    rpm = meas.rotor_speed_at(meas.time)
    return rpm * TWO_PI / 60.0, "operating point"


def campbell(meas, channel: str, model=None, *, nperseg: int | None = None, modes_hz=None) -> Campbell:
    """Campbell data of `channel` of a (ramp) measurement: spectrogram (50 % overlap) against the rotor speed.

    The rotor speed of each slice is the mean of the reference speed (`reference_speed_rad_s`) over the slice.
    Default segment: `segments.campbell_segment_length` (the largest power of two with at least 32 slices).
    """
    j = meas.channel_index(channel)
    fs = float(meas.sample_rate_hz)
    n = meas.n_samples
    if nperseg is None:
        nperseg = campbell_segment_length(n)
    noverlap = nperseg // 2
    x = np.asarray(meas.data[:, j])
    if meas.channels[j].quantity == "angle":
        x = np.gradient(x, 1.0 / fs)
    f, t, S = spectrogram(x, fs, nperseg, noverlap)
    speed, _ = reference_speed_rad_s(meas, model)
    seg = frames(jnp.asarray(speed), nperseg, nperseg - noverlap)
    rpm = np.asarray(jnp.mean(seg, axis=-1)) * 60.0 / TWO_PI
    order_lines, mode_lines = [], []
    if model is not None:
        order_lines = [(o.name, o.order) for o in excitation_orders(model)]
        if modes_hz is None:
            from ..modal import frequencies_hz

            modes_hz = np.asarray(frequencies_hz(model))
        mode_lines = [(f"mode {i}", float(fm)) for i, fm in enumerate(modes_hz, 1)]
    return Campbell(frequency_hz=np.asarray(f), time_s=np.asarray(t), rotor_speed_rpm=rpm, psd=np.asarray(S).T,
                    order_lines=order_lines, mode_lines=mode_lines, channel=channel)
