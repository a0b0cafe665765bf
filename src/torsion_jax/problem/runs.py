"""The prepared runs of a campaign: each steady run's measured Welch PSD on the band, its statistics, floors,
operating point and model evaluation plan (`RunSpectra`), made once per campaign by `prepare_runs` (`Campaign`).

The fit and the diagnosis prepare their runs here, each by its own rules (`Preparation`: `FIT`, `DIAGNOSIS`): the
segment length, the band's lower edge, which channels are kept, where the rotor speed comes from and how the mean
is removed. Everything else — the Welch estimate, its statistics, the band's bins, the floors' start, the model's
evaluation plan — is one code path."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import equinox as eqx
import numpy as np

from .. import freqresp as fr
from .. import measurement_chain as mc
from ..errors import InputError
from ..model.drive_unit import dof_names
from ..spectra import averaging_segment_length, resolution_segment_length, welch_numpy, window_statistics
from .options import FitOptions

TWO_PI = 2.0 * math.pi
TORSIONAL_QUANTITIES = ("angular_velocity", "angle")  # what a torsional channel measures (`Preparation.channels`)

# The analysis band ends at this fraction of the sample rate, beyond the design's noise bandwidth (with the
# measurement chain): the sensor floor shows where the unit's response has died out, and the excitation's edge is
# told apart from the floor only where the response keeps falling below it (a band ending at 1.2 × the noise
# bandwidth let a golden sample's rotor floor take the edge's place, 20 dB too high). Below Nyquist by the margin
# of an anti-alias filter's transition.
BAND_TOP_FS = 0.45


@dataclass(frozen=True)
class Preparation:
    """The rules by which a strategy prepares its runs; `FIT` and `DIAGNOSIS` are the two the package uses.

    **Fields:**
    - `segments`: the Welch segment rule — `"resolution"` (`spectra.resolution_segment_length`: the finest bins with
      ≥ 7 averages; the fit weighs every bin and needs the lines resolved) or `"averaging"`
      (`spectra.averaging_segment_length`: ≥ 15 averages, bins of 1–5 Hz; the diagnosis's likelihood-ratio
      statistics need a well-averaged estimate).
    - `band_low_bins`, `band_low_hz`: the band starts at max(`band_low_bins` · df, `band_low_hz`) (unless the
      options give bands); the top is `BAND_TOP_FS` · f_s.
    - `channels`: `"all"` — every channel, one whose DOF or quantity the model cannot take is an `InputError` (the
      fit: the user chose the channels); `"torsional"` — the angle and angular-velocity channels of a torsional DOF
      of the model, the others left out with a reason (`RunSpectra.left_out`; the diagnosis runs on whatever the
      bench recorded).
    - `speed`: the operating point's rotor speed — `"sidecar"` (the sidecar's) or `"measured"` (the mean of an
      angular-velocity channel through its DOF's speed ratio, else the sidecar's: the bench holds the speed only on
      average, and the order lines sit at the actual speed).
    - `mean`: `"segment"` — the mean removed per Welch segment; `"record"` — the record's mean removed from each
      channel first, then per segment (the same estimate up to rounding).
    """

    segments: str = "resolution"
    band_low_bins: float = 2.0
    band_low_hz: float = 0.0
    channels: str = "all"
    speed: str = "sidecar"
    mean: str = "segment"


# A run-up (a ramp run) is prepared as quasi-stationary segments (`ramp_segments`), each a run of the campaign at
# its measured speed. The segment's Welch bin: the power of two nearest f_s / RAMP_BIN_HZ samples (10 Hz: the
# diagnosis's steady bins are 1–5 Hz, but a segment long enough for those would sweep a mesh line over hundreds of
# Hz; 10 Hz keeps the modes of a few % damping above 500 Hz resolved). Each segment holds RAMP_AVERAGES Hann segments
# at 50 % overlap (K = 15, the diagnosis's steady rule `spectra.segments.MIN_AVERAGES`: (K + 1)/2 Hann lengths),
# and its order lines are evaluated at the speed of each Hann segment (`freqresp.welch_psd_model`'s `n_avg`).
RAMP_BIN_HZ = 10.0
RAMP_AVERAGES = 15

FIT = Preparation()
DIAGNOSIS = Preparation(segments="averaging", band_low_bins=4.0, band_low_hz=8.0, channels="torsional",
                        speed="measured", mean="record")


@dataclass(frozen=True)
class RunSpectra:
    """One steady run prepared for the loss: measured Welch PSD on the band bins and the model evaluation plan.

    **Fields:** `name`; `motor_torque_Nm`, `rotor_speed_rpm` and `rotor_speed_rad_s` (the operating point: the rotor
    speed by the `Preparation.speed` rule, in the unit of each consumer, the one computed from the other);
    `channels`, `dofs`, `quantities` (static); `freqs_hz` (n_b,) the band's bins; `psd` (n_b, n_ch) measured; `floor` (n_ch,) the
    numerical floor P_f of the log loss; `plan` (`freqresp.PsdPlan`); `df_hz`; `n_segments` K and `k_eff`
    (effective averages, Welch 1967 for Hann at 50 % overlap); `full_f`, `full_psd` the whole measured spectrum
    (plots); `sensor_floor0` (n_ch,) the start value of the sensor floors (lowest running median of the band,
    `measurement_chain.estimate_floor`); `c_bins` the neighbouring-bin correlation of the estimate
    (`spectra.window_statistics`); `band` (lo, hi) [Hz] the band's edges; `nperseg`, `sample_rate_hz`, `record_s`;
    `left_out` ((channel, reason), …) the channels the preparation left out (`Preparation.channels`); `source` the
    sidecar's path. The rotor speed is the `Preparation.speed` rule's. The measurement chain's forms: `chain` (a
    `measurement_chain.ChannelChain` per channel, None until chosen: `problem.choose_measurement_chain`) and their
    arrays `signal_gain` / `floor_shape` (n_b, n_ch) (None: white floors, no filter); `declared` the sidecar's
    `(sensor, lowpass)` per channel (None where it says nothing). A run-up's segment (`ramp_segments`): `segment`
    (the ramp it is part of, its times [s]), `rotor_accel` the measured rate of the rotor speed [rad/s²], `span_s`
    the span its Welch segments' centres cover (K·hop/f_s) [s] and `n_avg` its Welch segments K, at whose speeds
    its lines are evaluated (`freqresp.welch_psd_model`), `slice_psd` (K, n_b, n_ch) each Welch segment's own
    periodogram on the band (its spectrogram, for the report); a steady run: None and zeros.
    """

    name: str
    motor_torque_Nm: float
    rotor_speed_rpm: float
    rotor_speed_rad_s: float
    channels: tuple[str, ...]
    dofs: tuple[str, ...]
    quantities: tuple[str, ...]
    freqs_hz: np.ndarray
    psd: np.ndarray
    floor: np.ndarray
    plan: Any
    df_hz: float
    n_segments: int
    k_eff: float
    full_f: np.ndarray = field(repr=False, default=None)
    full_psd: np.ndarray = field(repr=False, default=None)
    sensor_floor0: np.ndarray | None = None
    c_bins: float = 1.0
    band: tuple[float, float] = (0.0, 0.0)
    nperseg: int = 0
    sample_rate_hz: float = 0.0
    record_s: float = 0.0
    left_out: tuple = ()
    source: str = ""
    chain: tuple | None = None
    signal_gain: np.ndarray | None = field(repr=False, default=None)
    floor_shape: np.ndarray | None = field(repr=False, default=None)
    declared: tuple = ()
    segment: dict | None = None
    rotor_accel: float = 0.0
    span_s: float = 0.0
    n_avg: int = 0
    slice_psd: np.ndarray | None = field(repr=False, default=None)


class RunData(eqx.Module):
    """One prepared steady run as arrays on its uniform band bins (static channel layout): the form in which the
    diagnosis's likelihood evaluates the frequency model (`expected_psd` → `freqresp.welch_psd_model`), stacked and
    `vmap`ped over the runs of one shape. Made from a `RunSpectra` (`diagnosis.campaign.prepare_run`).

    **Fields:**
    - `freqs` (n_f,): Welch bin frequencies inside the analysis band, contiguous [Hz].
    - `P` (n_f, n_ch): measured Welch PSD [(rad/s)²/Hz or rad²/Hz].
    - `k_eff`: effective number of independent averages of the Welch estimate [-].
    - `motor_torque`: mean motor torque T_in [N m]; `rotor_speed`: mean rotor speed ω1 [rad/s].
    - `fs`: sample rate [Hz]; `record_s`: record length n/f_s [s] (the slowest speed fluctuation that is not part
      of the measured mean speed, see `freqresp.angle_structure`); `nperseg`: Welch segment length (static).
    - `excess` (n_f, n_ch): power added to the model PSD by accepted simulated extensions (`diagnosis.simulated`)
      [unit²/Hz], zeros otherwise.
    - `index`: the run's row in `Theta.log_floor` (its sensor floors).
    - `out_dofs`, `velocity`: static channel DOF indices (of the 8-DOF order) and whether each channel is an
      angular velocity.
    - `wander_cos` (m+1, n_g): the cosines of the line-wander integral at the run's lags
      (`freqresp.wander_cosines` of the design's motor-noise bandwidth and the segment nperseg/fs), computed once
      when the run is prepared; every model PSD of the run uses them (the likelihood's `theta` scales inertias,
      stiffnesses and dampings, never that bandwidth). None: computed in each evaluation.
    - `gain`, `floor_shape` (n_f, n_ch): the measurement chain's signal gain and floor shapes (`RunSpectra`'s;
      ones for a white floor without filter).
    - `fine_bins`, `oversample` (static): the lowest `fine_bins` bins integrate the broadband response against the
      Hann kernel on nodes df/`oversample` apart (`freqresp.welch_psd_model`; below `narrow_mode_region`, where a
      resonance is narrower than a few bins); 0: the response at the bin frequencies. The diagnosis sets them once
      for a campaign (`diagnosis.core.build_problem`), so that its runs of one shape stay one compiled group.
    - `rotor_accel` [rad/s²], `span_s` [s], `n_avg` (static): a run-up segment's swept lines (`RunSpectra`'s); 0
      for a steady run. `series_share` (static): the part of a measured record the run is (1 for a steady run,
      1/number of segments for a run-up's segment): a ramp's channel is one measured series
      (`diagnosis.likelihood.n_series`).
    """

    freqs: Any
    P: Any
    k_eff: Any
    motor_torque: Any
    rotor_speed: Any
    fs: Any
    record_s: Any
    excess: Any
    index: Any
    nperseg: int = eqx.field(static=True)
    out_dofs: tuple[int, ...] = eqx.field(static=True)
    velocity: tuple[bool, ...] = eqx.field(static=True)
    wander_cos: Any = None
    gain: Any = None
    floor_shape: Any = None
    fine_bins: int = eqx.field(static=True, default=0)
    oversample: int = eqx.field(static=True, default=1)
    rotor_accel: Any = 0.0
    span_s: Any = 0.0
    n_avg: int = eqx.field(static=True, default=0)
    series_share: float = eqx.field(static=True, default=1.0)


class Campaign(NamedTuple):
    """A prepared campaign: its steady runs (`RunSpectra`, in the order of the measurements) and, for each run left
    out, a sentence saying why. A tuple `(runs, skipped)`."""

    runs: list[RunSpectra]
    skipped: list[str]


# the fit's Welch segment rule (the largest power of two ≤ n/4); one definition for the package, `spectra.segments`
default_nperseg = resolution_segment_length


def band_mask(f: np.ndarray, bands) -> np.ndarray:
    """The bins of `f` [Hz] inside any of `bands` [(lo, hi), …] [Hz], edges included."""
    mask = np.zeros(f.shape, bool)
    for lo, hi in bands:
        mask |= (f >= lo) & (f <= hi)
    return mask


def start_floors(where: str, run_name: str, channels, quantities, P, f, k_eff: float) -> np.ndarray:
    """The start of the sensor floors (n_ch,) of a run's band spectra `P` (n_b, n_ch) at the bins `f` (the lowest
    running median, `measurement_chain.estimate_floor`), after checking that every channel carries a response of
    the unit (`measurement_chain.check_informative`, an `InputError` otherwise). The fit and the diagnosis start
    their measurement chains here."""
    floor0 = mc.estimate_floor(P, k_eff)
    mc.check_informative(where, run_name, list(channels), list(quantities), P=P, floor=floor0, f=f)
    return floor0


def narrow_mode_region(model, runs_op, df_hz: float) -> tuple[float, int]:
    """Frequency below which resonances are narrower than 4 bins (half-power half-width ζf < 4 df) and the oversampling
    that resolves the narrowest of them with spacing ≤ ζf/2 (so a halved damping is still resolved). From the initial
    model's tangent modes at each operating point `runs_op` [(T [N m], rpm)] (modal damping estimate vᵀDv/2ω)."""
    f_fine, hw_min = 0.0, math.inf
    for T, rpm in runs_op:
        M, C, D = fr.linearized(model, T, rpm)
        fhz, V = fr.tangent_modes(model, T)
        w = np.asarray(fhz) * TWO_PI
        V = np.asarray(V)
        zeta = np.einsum("im,ij,jm->m", V, np.asarray(D), V) / (2.0 * w)
        hw = zeta * np.asarray(fhz)
        narrow = hw < 4.0 * df_hz
        if narrow.any():
            f_fine = max(f_fine, 1.6 * float(np.asarray(fhz)[narrow].max()) + 6.0 * df_hz)
            hw_min = min(hw_min, float(hw[narrow].min()))
    if f_fine == 0.0:
        return 0.0, 1
    over = int(np.clip(math.ceil(2.0 * df_hz / max(hw_min, 1e-9)), 4, 64))
    return f_fine, over


def prepare_runs(model, measurements, options: FitOptions = FitOptions(), rules: Preparation = FIT) -> Campaign:
    """Measured spectra of the steady runs and their model evaluation plans, by the preparation `rules`; in a
    campaign of ramps alone, of their segments (`steady_runs`).

    **Returns:** a `Campaign` `(runs, skipped)`: the prepared runs and, for each run left out, a sentence saying why
    (ramps beside steady runs; a ramp shorter than one segment; under `"torsional"` channels, a run with none).

    **Raises:** `InputError` when no steady run is left, a channel names a DOF the model lacks (under `"all"`
    channels), or a record is too short for the band.
    """
    steady, skipped = steady_runs(model, measurements, rules)
    runs = []
    for meas in steady:
        keep, _ = usable_channels(model, meas, rules)
        if not keep:
            skipped.append(f"{meas.path or meas.name}: run '{meas.name}' skipped: no channel the torsional model can "
                           "predict (an angle or angular velocity of a torsional DOF).")
            continue
        runs.append(prepare_run(model, meas, options, rules))
    if not runs:
        first = measurements[0].path if measurements else "<no measurement>"
        raise InputError(f"{first}: no steady run with a usable channel among the measurements; expected at least one "
                         "steady run with an angle or angular-velocity channel of a torsional DOF.")
    return Campaign(runs, skipped)


def steady_runs(model, measurements, rules: Preparation = FIT) -> tuple[list, list[str]]:
    """The steady runs — or, in a campaign of ramps alone, their segments (`ramp_segments`) — their channels checked
    against the model (under `"all"` channels); a sentence for each run left out."""
    skipped, steady = [], []
    names = tuple(dof_names(model))
    if not ramps_used(measurements):  # ramps beside steady runs are left out (the diagnosis's "auto")
        for m in measurements:
            if m.run != "steady":
                skipped.append(f"{m.path or m.name}: run '{m.run}' skipped: beside steady runs the fit uses those "
                               "(a campaign of ramps alone is fitted from their segments).")
        measurements = [m for m in measurements if m.run == "steady"]
    expanded, short = expand_ramps(model, measurements)
    skipped += [f"{m.path or m.name}: ramp '{m.name}' skipped: {m.duration_s:.3g} s is shorter than one segment "
                f"({need:.3g} s)." for m, need in short]
    for meas in expanded:
        where = meas.path or meas.name
        if rules.channels == "all":
            for ch in meas.channels:
                if ch.dof not in names:
                    raise InputError(
                        f"{where}: channel '{ch.name}' has dof {ch.dof!r}; expected one of {', '.join(names)}."
                    )
                if ch.quantity not in fr.QUANTITIES:
                    raise InputError(
                        f"{where}: channel '{ch.name}' has quantity {ch.quantity!r}; expected one of "
                        f"{', '.join(fr.QUANTITIES)}."
                    )
        steady.append(meas)
    if not steady:
        first = measurements[0].path if measurements else "<no measurement>"
        raise InputError(f"{first}: no steady run and no ramp long enough for one segment among the measurements; "
                         "expected at least one run = 'steady' or a ramp of at least one segment.")
    return steady, skipped


def ramp_segment_length(fs: float) -> int:
    """A run-up segment's Welch segment length: the power of two nearest f_s / `RAMP_BIN_HZ` (at least 64)."""
    return max(64, 1 << int(round(math.log2(fs / RAMP_BIN_HZ))))


def ramp_segment_samples(fs: float) -> int:
    """The samples of one run-up segment at the sample rate `fs` [Hz]: (`RAMP_AVERAGES` + 1)/2 Welch segments of
    `ramp_segment_length` (50 % overlap)."""
    return (RAMP_AVERAGES + 1) * ramp_segment_length(fs) // 2


# `ramps` of the diagnosis and the fit: "use" — every ramp is cut into segments and used with the steady runs;
# "skip" — ramps are left out; "auto" (the default) — ramps are used where the campaign has no steady run, and left
# out beside steady runs (the mixed campaign's measurements in docs/diagnose.md, "Run-ups")
RAMP_CHOICES = ("auto", "use", "skip")


def ramps_used(measurements, ramps: str = "auto") -> bool:
    """Whether the ramps of `measurements` are cut into segments and used, by `ramps` (one of `RAMP_CHOICES`)."""
    if ramps not in RAMP_CHOICES:
        raise ValueError(f"ramps {ramps!r}; expected one of {', '.join(RAMP_CHOICES)}.")
    return ramps == "use" or (ramps == "auto" and not any(m.run == "steady" for m in measurements))


def ramp_segments(model, meas) -> list:
    """The quasi-stationary segments of the ramp run `meas`: consecutive parts of (`RAMP_AVERAGES` + 1)/2 Welch
    segments of `ramp_segment_length` each (the record's remainder split between its two ends), each a `Measurement`
    of its samples with `segment` = {ramp, t0_s, t1_s, rotor_accel_rad_s2, nperseg, ramp_rpm, ramp_s, i0, n,
    n_segments} (the ramp's name, the segment's times [s], its rotor speed's rate, its Welch length, the ramp's
    nominal speeds [rpm] and length [s], the segment's first sample and length in the ramp, the ramp's segment
    count), named `<ramp>@<t0>s` and with the nominal speeds of its ends. The rotor speed's rate is the slope of a
    line fitted to an angular-velocity channel of a torsional DOF (through the DOF's speed ratio: the speed track
    taken from the record), else the sidecar's linear ramp. A ramp shorter than one segment gives none."""
    import dataclasses

    from ..model.orders import dof_speed_ratios

    fs = float(meas.sample_rate_hz)
    L = ramp_segment_length(fs)
    S = ramp_segment_samples(fs)
    n = meas.n_samples
    n_seg = n // S
    if n_seg == 0:
        return []
    off = (n - n_seg * S) // 2
    ratio = dof_speed_ratios(model)
    speed_col = next((i for i, c in enumerate(meas.channels)
                      if c.quantity == "angular_velocity" and c.dof in ratio and ratio[c.dof] > 0), None)
    a_rpm, b_rpm = (float(v) for v in meas.rotor_speed_rpm)
    nominal_accel = (b_rpm - a_rpm) * math.pi / 30.0 / meas.duration_s
    out = []
    for k in range(n_seg):
        i0 = off + k * S
        data = np.ascontiguousarray(meas.data[i0: i0 + S])
        accel = nominal_accel
        if speed_col is not None:
            t = np.arange(S) / fs
            accel = float(np.polyfit(t, data[:, speed_col], 1)[0]) / ratio[meas.channels[speed_col].dof]
        t0, t1 = i0 / fs, (i0 + S) / fs
        seg = {"ramp": meas.name, "t0_s": t0, "t1_s": t1, "rotor_accel_rad_s2": accel, "nperseg": L,
               "ramp_rpm": (a_rpm, b_rpm), "ramp_s": meas.duration_s, "i0": i0, "n": S,
               "n_segments": n_seg}
        rpm = tuple(float(v) for v in meas.rotor_speed_at(np.array([t0, t1])))
        out.append(dataclasses.replace(meas, name=f"{meas.name}@{t0:.2f}s", data=data, rotor_speed_rpm=rpm,
                                       segment=seg))
    return out


def expand_ramps(model, measurements) -> tuple[list, list]:
    """`measurements` with each ramp run replaced by its segments (`ramp_segments`), and [(ramp, the segment's
    length [s])] of the ramps too short for one segment (left out)."""
    out, short = [], []
    for meas in measurements:
        if meas.run == "ramp" and meas.segment is None:
            segs = ramp_segments(model, meas)
            if not segs:
                short.append((meas, ramp_segment_samples(float(meas.sample_rate_hz)) / meas.sample_rate_hz))
            out.extend(segs)
        else:
            out.append(meas)
    return out, short


def usable_channels(model, meas, rules: Preparation = FIT) -> tuple[list[int], list[tuple[str, str]]]:
    """(the data columns the preparation keeps, [(channel, reason) for each one left out]) of `meas` under `rules`:
    every channel under `"all"`; under `"torsional"` those measuring an angle or angular velocity of a torsional DOF
    of the drive unit."""
    if rules.channels == "all":
        return list(range(len(meas.channels))), []
    from ..model.drive_unit import DOFS

    keep, out = [], []
    for i, ch in enumerate(meas.channels):
        if ch.dof not in DOFS:
            out.append((ch.name, f"DOF '{ch.dof}' is not a torsional DOF"))
        elif ch.quantity not in TORSIONAL_QUANTITIES:
            out.append((ch.name, f"quantity '{ch.quantity}' is not modelled by the diagnosis"))
        else:
            keep.append(i)
    return keep, out


def measured_rotor_speed_rad_s(meas, model) -> float:
    """Mean rotor speed [rad/s]: from an angular-velocity channel of a torsional DOF when there is one (through the
    DOF's speed ratio), else the sidecar's operating point (`Preparation.speed` = `"measured"`)."""
    from ..model.orders import dof_speed_ratios

    dof_ratio = dof_speed_ratios(model)
    for ch in meas.channels:
        if ch.quantity == "angular_velocity" and ch.dof in dof_ratio:
            m = float(np.mean(meas.channel(ch.name)))
            if m > 0:
                return m / dof_ratio[ch.dof]
    return float(meas.rotor_speed_rpm) * math.pi / 30.0


def measured_rotor_speed_rpm(meas, model) -> float:
    """`measured_rotor_speed_rad_s` in rpm."""
    return measured_rotor_speed_rad_s(meas, model) * 30.0 / math.pi


def declared_chain(meas, chans) -> tuple:
    """Per channel of `chans`, what the sidecar declares of its measurement chain: `(sensor type or None, low-pass
    (order, corner [Hz]) or None)`, or None where it declares nothing."""
    aa = meas.anti_alias_filter
    lp = None if aa is None else (float(aa["order"]), float(aa["corner_hz"]), aa.get("kind", "analog"))
    out = []
    for c in chans:
        sm = c.sensor_model
        typ = None if sm is None else sm["type"]
        out.append(None if typ is None and lp is None else (typ, lp))
    return tuple(out)


def prepare_run(model, meas, options: FitOptions | None = None, rules: Preparation = FIT) -> RunSpectra:
    """One steady run's Welch spectra in the band, its floors and its model evaluation plan, by `rules` (`options`:
    the segment length, bands and floors of `FitOptions`, default `FitOptions()`)."""
    options = FitOptions() if options is None else options
    fs = float(meas.sample_rate_hz)
    n = meas.n_samples
    where = meas.path or meas.name
    keep, left_out = usable_channels(model, meas, rules)
    chans = [meas.channels[i] for i in keep]
    chs = ", ".join(c.name for c in chans)
    if n < 64:
        raise InputError(
            f"{where}: run '{meas.name}' (channels {chs}) has {n} samples; expected at least 64 for a Welch estimate."
        )
    seg = meas.segment
    if seg is not None:
        nperseg = int(seg["nperseg"])
    elif options.nperseg:
        nperseg = int(options.nperseg)
    elif rules.segments == "averaging":
        nperseg = averaging_segment_length(fs, n)
    else:
        nperseg = default_nperseg(n)
    if nperseg > n:
        raise InputError(
            f"{where}: run '{meas.name}' (channels {chs}) has {n} samples; expected at least the Welch segment "
            f"length nperseg = {nperseg} ({nperseg / fs:.2f} s of data)."
        )
    df = fs / nperseg
    slices = None
    if seg is not None:
        # a run-up's segment: its speed track (a line; an angle's, a parabola) removed from each channel, then each
        # Welch segment's own line, so the ramp's trend leaks no power into the band
        t = np.arange(n) / fs
        Ps, xs = [], []
        for i in keep:
            x = np.asarray(meas.data[:, i], dtype=np.float64)
            deg = 2 if meas.channels[i].quantity == "angle" else 1
            x = x - np.polyval(np.polyfit(t, x, deg), t)
            f, Pi = welch_numpy(x, fs, nperseg, detrend="linear")
            Ps.append(Pi)
            xs.append(x)
        P = np.stack(Ps, axis=1)
        # each Welch segment's own periodogram: the run-up's spectrogram (the report's Campbell diagram)
        from ..spectra import spectrogram

        _, _, sl = spectrogram(np.stack(xs), fs, nperseg, noverlap=nperseg // 2, detrend="linear")
        slices = np.transpose(np.asarray(sl), (2, 1, 0))  # (K, n_f, n_ch)
    elif rules.mean == "record":
        Ps = []
        for i in keep:
            x = np.asarray(meas.data[:, i], dtype=np.float64)
            f, Pi = welch_numpy(x - x.mean(), fs, nperseg)
            Ps.append(Pi)
        P = np.stack(Ps, axis=1)
    else:
        f, P = welch_numpy(np.asarray(meas.data)[:, keep].T, fs, nperseg)
        P = P.T
    top = BAND_TOP_FS * fs if options.measurement_chain else min(float(model.excitation.noise_bandwidth_hz),
                                                                  BAND_TOP_FS * fs)
    lo = max(rules.band_low_bins * df, rules.band_low_hz)
    bands = options.bands or ((lo, top),)
    mask = band_mask(f, bands) & (f > 0)
    if mask.sum() < 8:
        raise InputError(
            f"{meas.path or meas.name}: the bands {list(bands)} hold {int(mask.sum())} bins at df = {df:.3g} Hz; "
            "expected at least 8 (a longer record or wider bands)."
        )
    k_eff, c_bins, K = window_statistics(nperseg, n)
    Pb = P[mask]
    floor0 = None
    if options.measurement_chain:
        floor0 = start_floors(str(where), meas.name, [c.name for c in chans], [c.quantity for c in chans], Pb,
                              f[mask], k_eff)
        floor = floor0 * 1e-2
    else:
        floor = np.median(Pb, axis=0) * 10.0 ** (-options.floor_db / 10.0)
    if rules.speed == "measured":
        rad_s = measured_rotor_speed_rad_s(meas, model)
        rpm = rad_s * 30.0 / math.pi
    else:
        rpm = float(meas.mean_rotor_speed_rpm)
        rad_s = rpm * math.pi / 30.0
    f_fine, over = narrow_mode_region(model, [(float(meas.motor_torque_Nm), rpm)], df)
    accel, span, n_avg = 0.0, 0.0, 0
    if seg is not None:
        accel, span, n_avg = float(seg["rotor_accel_rad_s2"]), K * (nperseg - nperseg // 2) / fs, K
    plan = fr.make_plan(f[mask], df, fine_below_hz=f_fine, oversample=over, record_s=n / fs, rotor_accel=accel,
                        span_s=span, n_avg=n_avg)
    return RunSpectra(
        name=meas.name,
        motor_torque_Nm=float(meas.motor_torque_Nm),
        rotor_speed_rpm=rpm,
        rotor_speed_rad_s=rad_s,
        channels=tuple(c.name for c in chans),
        dofs=tuple(c.dof for c in chans),
        quantities=tuple(c.quantity for c in chans),
        freqs_hz=f[mask],
        psd=Pb,
        floor=floor,
        plan=plan,
        df_hz=df,
        n_segments=K,
        k_eff=k_eff,
        full_f=f,
        full_psd=P,
        sensor_floor0=floor0,
        c_bins=c_bins,
        band=tuple(float(b) for b in (bands[0][0], bands[-1][1])),
        nperseg=nperseg,
        sample_rate_hz=fs,
        record_s=n / fs,
        left_out=tuple(left_out),
        source=str(where),
        declared=declared_chain(meas, chans),
        segment=seg,
        rotor_accel=accel,
        span_s=span,
        n_avg=n_avg,
        slice_psd=None if slices is None else slices[:, mask],
    )


def as_runs(model, items, options: FitOptions) -> list[RunSpectra]:
    """`items` as prepared runs: already `RunSpectra`, or `Measurement`s prepared with `options`."""
    items = list(items)
    if items and isinstance(items[0], RunSpectra):
        return items
    return prepare_runs(model, items, options)[0]
