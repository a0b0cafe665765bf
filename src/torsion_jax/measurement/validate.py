"""The checks of a measurement's samples and its plausibility against the design (docs/formats.md §5).

The same rules for every way into a `Measurement`: the sidecar readers (CSV and UFF58 time axes, `read_measurement`),
the bench importer (`torsion-jax import`) and `from_arrays`. Every failure is an `InputError` whose one sentence names
the file (or source), the channel or column, the sample, the value found and what was expected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .channels import Channel, mean_rotor_speed_rpm

# Relative agreement required between the sidecar's sample rate and the data file's time step. UFF58 stores the
# abscissa increment as E13.5 (6 significant digits, a relative rounding error below 5e-6), so 1e-5 is the
# tightest bound that every correctly written file meets.
SAMPLE_RATE_RTOL = 1e-5
# A time stamp may deviate from the uniform grid t0 + i/fs by at most this fraction of a sample period (rounded time
# stamps in text files); a missing or repeated sample deviates by a whole period.
TIME_JITTER_FRACTION = 0.1
# Samples at exactly the extreme value that mark a channel as clipped: at least this many, and at least this
# fraction of the record. A continuous signal meets its maximum once; a saturated sensor or ADC sits on it.
CLIP_MIN_COUNT = 8
CLIP_MIN_FRACTION = 1e-3
# No torsional signal in SI comes near this magnitude (1e9 rad/s is 1e10 rpm); values beyond it are a corrupted or
# misread file (e.g. the wrong byte order), never a measurement.
PLAUSIBLE_ABS_MAX = 1e9


def check_increasing_times(dp: Path, where: str, t: np.ndarray) -> None:
    """Time stamps finite and strictly increasing (one sentence naming the file, the column and the sample)."""
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(
            f"{dp}: {where} has the non-finite value {float(t[i])!r} at sample {i}; expected finite times [s]."
        )
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            f"{dp}: {where} is not increasing at sample {i} ({float(t[i - 1])!r} then {float(t[i])!r}); expected "
            "strictly increasing times [s]."
        )


def rate_mismatch(step: float, fs: float) -> bool:
    """Whether a data file's time step `step` [s] disagrees with the sidecar's sample rate `fs` [Hz] beyond
    `SAMPLE_RATE_RTOL`."""
    return abs(step * fs - 1.0) > SAMPLE_RATE_RTOL


def check_time_axis(dp: Path, where: str, t: np.ndarray, fs: float) -> None:
    """Time stamps [s] strictly increasing, on a uniform grid at the sidecar's sample rate `fs` [Hz] (one sentence
    naming the file, the column `where` and the first bad sample)."""
    check_increasing_times(dp, where, t)
    n = t.size
    idx = np.arange(n, dtype=float)
    # time step as the median of (t[i+k] - t[i]) / k over half-record spans k = n // 2: rounded time stamps enter
    # divided by k, and a single bad stamp moves only two of the n - k estimates (that one is caught below)
    k = n // 2
    step = float(np.median((t[k:] - t[: n - k]) / k))
    if rate_mismatch(step, fs):
        raise InputError(
            f"{dp}: {where} has a time step of {step:.9g} s ({1.0 / step:.9g} Hz); expected 1/sample_rate_hz = "
            f"{1.0 / fs:.9g} s ({fs:g} Hz, from the sidecar)."
        )
    resid = t - (t[0] + idx / fs)
    resid -= np.median(resid)
    worst = int(np.argmax(np.abs(resid)))
    if abs(resid[worst]) > TIME_JITTER_FRACTION / fs:
        raise InputError(
            f"{dp}: {where} is irregular at sample {worst} (t = {float(t[worst])!r} s is {resid[worst] * fs:+.3g} "
            f"sample periods off the uniform grid); expected evenly spaced times at {fs:g} Hz."
        )


def check_samples(dp: Path, data: np.ndarray, channels: Sequence[Channel], fs: float) -> None:
    """Every channel of `data` (shape `(n, n_channels)`, SI) finite, within `PLAUSIBLE_ABS_MAX`, not constant and not
    clipped (`CLIP_MIN_COUNT`, `CLIP_MIN_FRACTION`); `dp` is the file (or source) the sentence names, `fs` [Hz]."""
    n = data.shape[0]
    for j, ch in enumerate(channels):
        x = data[:, j]
        finite = np.isfinite(x)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise InputError(
                f"{dp}: channel '{ch.name}' has the non-finite sample {float(x[i])!r} at sample {i} (t = {i / fs:.6g} "
                "s); expected finite values."
            )
        big = np.abs(x) > PLAUSIBLE_ABS_MAX
        if big.any():
            i = int(np.flatnonzero(big)[0])
            raise InputError(
                f"{dp}: channel '{ch.name}' has the value {x[i]:.6g} {ch.unit} at sample {i}; expected a physically "
                f"plausible {ch.quantity} within ±{PLAUSIBLE_ABS_MAX:g} {ch.unit} (corrupted file or wrong byte "
                "order?)."
            )
        lo, hi = float(x.min()), float(x.max())
        if hi == lo:
            raise InputError(f"{dp}: channel '{ch.name}' is constant ({hi!r} {ch.unit}); expected a measured signal.")
        limit = max(CLIP_MIN_COUNT, int(math.ceil(CLIP_MIN_FRACTION * n)))
        for label, v in (("maximum", hi), ("minimum", lo)):
            count = int(np.count_nonzero(x == v))
            if count >= limit:
                raise InputError(
                    f"{dp}: channel '{ch.name}' is clipped: {count} samples sit at its {label} {v!r} {ch.unit}; "
                    f"expected fewer than {limit} (an unsaturated sensor)."
                )


# Beyond this relative deviation of a channel's mean speed from the operating point, the file or its sidecar is wrong
# (a steady bench run holds its speed to well within 1 %; the bundled campaign is within 2 %).
PLAUSIBILITY_RTOL = 0.05
_RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)  # 60 s/min over 2π rad/rev
# measured/expected ratios that a unit or sign mix-up produces, and the words that name it
_MIXUPS: tuple[tuple[float, str], ...] = (
    (_RPM_PER_RAD_S, "rpm declared as rad/s (or an operating point in rad/s declared as rpm)"),
    (1.0 / _RPM_PER_RAD_S, "rad/s declared as rpm"),
    (180.0 / math.pi, "deg/s declared as rad/s"),
    (math.pi / 180.0, "rad/s declared as deg/s"),
    (1.0 / 6.0, "rpm declared as deg/s"),
    (6.0, "deg/s declared as rpm"),
    (1.0 / (2.0 * math.pi), "rev/s (Hz) declared as rad/s"),
    (-1.0, "a sensor mounted with reversed sign"),
)


def speed_factors(design: str | Path | Any | None) -> dict[str, float]:
    """Each DOF's speed per unit rotor speed in rigid-body motion, from the design's radii (no JAX needed).

    **Arguments:**
    - `design`: a design TOML path, a bundled name, a model with a `radius` field, or `None`.

    **Returns:** `{dof: factor}`: 1 for the rotor and pinion 1, r_p1/r_w1 for wheel 1 and pinion 2, and so on down to
    the sprocket. Without a readable design only the DOFs on the rotor shaft (factor 1 by construction) are listed:
    the design file itself is validated, with its own messages, by the command that loads it.
    """
    out = {"rotor": 1.0, "pinion1": 1.0}
    if design is None:
        return out
    keys = ("pinion1", "wheel1", "pinion2", "wheel2", "chainring", "sprocket")
    if isinstance(design, (str, Path)):
        import tomllib

        from ..design import resolve_design_path

        try:
            with open(resolve_design_path(design), "rb") as fh:
                radius = tomllib.load(fh).get("radius", {})
            r = {k: float(radius[k]) for k in keys}
        except (OSError, ValueError, KeyError, TypeError, tomllib.TOMLDecodeError):
            return out
        if not all(math.isfinite(v) and v > 0 for v in r.values()):
            return out
    else:  # a model
        r = {k: float(getattr(design.radius, k)) for k in keys}
    s1 = r["pinion1"] / r["wheel1"]
    s2 = s1 * r["pinion2"] / r["wheel2"]
    s3 = s2 * r["chainring"] / r["sprocket"]
    out.update(wheel1=s1, pinion2=s1, wheel2=s2, driveshaft=s2, chainring=s2, sprocket=s3)
    return out


def check_plausibility(
    data: np.ndarray,
    channels: Sequence[Channel],
    run: str,
    rotor_speed_rpm: float | tuple[float, float],
    factors: dict[str, float],
    *,
    where: str,
    sidecar: str = "operating_point.rotor_speed_rpm",
) -> None:
    """The mean of each angular-velocity channel agrees with the operating point within `PLAUSIBILITY_RTOL`.

    The expected mean is ω̄ = 2π/60 · n̄ · u_dof [rad/s], n̄ the steady speed or the mid-point of a linear ramp [rpm]
    and u_dof the DOF's rigid-body speed factor (`speed_factors`). Channels whose DOF has no factor (extension DOFs,
    or no design known for a DOF behind a gear stage) and angle channels are not checked.

    **Raises:** `InputError` naming the channel, both speeds and the likely unit mix-up.
    """
    n_bar = mean_rotor_speed_rpm(run, rotor_speed_rpm)
    for j, ch in enumerate(channels):
        if ch.quantity != "angular_velocity" or ch.dof not in factors:
            continue
        u = factors[ch.dof]
        expected = n_bar / _RPM_PER_RAD_S * u
        mean = float(np.mean(data[:, j]))
        ratio = mean / expected
        dev = ratio - 1.0
        if abs(dev) <= PLAUSIBILITY_RTOL:
            continue
        near_mix = [(abs(math.log(ratio / f)), words) for f, words in _MIXUPS if ratio / f > 0]
        best = min(near_mix) if near_mix else (math.inf, None)
        cause = best[1] if best[0] <= 2 * PLAUSIBILITY_RTOL else None
        if cause is None and ch.dof in ("rotor", "pinion1"):
            far = {d: v for d, v in factors.items() if v != 1.0}
            near = [d for d, v in far.items() if abs(ratio / v - 1.0) <= 2 * PLAUSIBILITY_RTOL]
            if near:
                cause = f"a sensor on the {'/'.join(near)} declared as dof '{ch.dof}'"
        if cause is None and u != 1.0 and abs(ratio * u - 1.0) <= 2 * PLAUSIBILITY_RTOL:
            cause = f"a rotor-speed sensor declared as dof '{ch.dof}'"
        hint = f"likely {cause}" if cause else "check the channel's unit and dof and the operating point"
        via = "" if u == 1.0 else f" through the design's speed ratio {1.0 / u:.4g}"
        raise InputError(
            f"{where}: channel '{ch.name}' has a mean speed of {mean:.6g} rad/s ({mean * _RPM_PER_RAD_S:.6g} rpm); "
            f"expected {expected:.6g} rad/s ({expected * _RPM_PER_RAD_S:.6g} rpm) from the operating point "
            f"{n_bar:g} rpm ({sidecar}){via} within {PLAUSIBILITY_RTOL:.0%}, found {dev:+.1%}: {hint}."
        )


# --- the sample rate against the design's excitation orders (`torsion-jax import --sample-rate`) -----------------
# Sample rates of acquisition systems (powers of two and the 2.56·2ⁿ / 10·2ⁿ families of DSP front ends, audio rates):
# the rates a wrong --sample-rate is most often mistaken for.
COMMON_RATES_HZ = (1024.0, 2048.0, 2560.0, 4096.0, 5120.0, 8192.0, 10240.0, 12800.0, 16384.0, 20480.0, 25600.0,
                   32768.0, 40960.0, 44100.0, 48000.0, 51200.0, 65536.0, 96000.0, 102400.0, 128000.0, 192000.0,
                   204800.0)
# lines counted: at least this prominent in the rotor channel's PSD [dB over their surroundings] (a tonal excitation
# stands 20–40 dB over the broadband response; a resonance of the noise-excited unit is broad and lower)
ORDER_LINE_PROMINENCE_DB = 15.0
ORDER_LINES = 3  # the most prominent lines checked
ORDER_REL_TOL = 0.01  # a line sits on an order within 1 % (speed wander of a steady run, well under it) or one bin
HIGH_ORDER = 8.0


def order_lines(x: np.ndarray, fs: float, rotor_hz: float) -> tuple[list[float], float]:
    """The frequencies [Hz] of the `ORDER_LINES` most prominent lines of the signal `x` (Welch PSD, bins of at most
    an eighth of the rotor frequency), between half the rotor frequency and 0.45 fs, and the bin width [Hz]."""
    import scipy.signal

    n = x.size
    nper = 1 << max(6, int(math.ceil(math.log2(8.0 * fs / max(rotor_hz, 1e-9)))))
    nper = min(nper, 1 << int(math.floor(math.log2(max(n // 4, 64)))))
    f, P = scipy.signal.welch(x - x.mean(), fs=fs, nperseg=nper)
    L = 10.0 * np.log10(np.maximum(P, 1e-300))
    band = (f > 0.5 * rotor_hz) & (f < 0.45 * fs)
    idx, props = scipy.signal.find_peaks(np.where(band, L, L.min()), prominence=ORDER_LINE_PROMINENCE_DB)
    order = np.argsort(-props["prominences"])[:ORDER_LINES]
    return [float(f[idx[k]]) for k in order], float(f[1] - f[0])


def check_rate_against_orders(si: np.ndarray, channels: Sequence[Channel], rpm: float, fs: float,
                              orders: Sequence[float], *, where: str, option: str = "--sample-rate") -> None:
    """A given sample rate must put the rotor channel's strongest lines on the design's excitation orders where
    another common rate would: when none of its `ORDER_LINES` most prominent lines sits on an order of `rpm` at `fs`,
    but every one does at one of `COMMON_RATES_HZ` (at least two lines, one of them at an order ≥ `HIGH_ORDER`), the
    rate given is wrong (the lines' frequencies scale with it).
    A run whose lines are not orders at any rate (resonances only) passes: the check names a rate only on evidence."""
    j = next((k for k, c in enumerate(channels) if c.dof == "rotor" and c.quantity == "angular_velocity"), None)
    if j is None or not orders or not (rpm > 0):
        return
    f_rot = rpm / 60.0
    lines, df = order_lines(np.asarray(si[:, j], dtype=np.float64), fs, f_rot)
    if len(lines) < 2:
        return
    ords = np.asarray(sorted(orders), dtype=np.float64)

    def on_orders(scale: float) -> list[bool]:
        out = []
        for f in lines:
            o = f * scale / f_rot
            tol = ORDER_REL_TOL * ords + df * scale / f_rot
            out.append(bool(np.any(np.abs(ords - o) <= tol)))
        return out

    if any(on_orders(1.0)):
        return
    for rate in COMMON_RATES_HZ:
        r = rate / fs
        # evidence: every line on an order at that rate, one of them a high order (≥ 8: EMAG and mesh orders, sparse
        # there, so that a chance match of low orders, dense below 5, names no rate)
        if abs(r - 1.0) > 1e-3 and all(on_orders(r)) and max(lines) * r / f_rot >= HIGH_ORDER:
            at = ", ".join(f"{f / f_rot:.2f}" for f in lines)
            then = ", ".join(f"{f * rate / fs / f_rot:.2f}" for f in lines)
            raise InputError(
                f"{where}: {option} {fs:g} Hz puts the rotor channel's strongest lines at orders {at} of {rpm:g} rpm, "
                f"none an excitation order of the design; at {rate:g} Hz they are orders {then}, the design's: "
                f"expected the recorder's sample rate (is it {rate:g} Hz?)."
            )
