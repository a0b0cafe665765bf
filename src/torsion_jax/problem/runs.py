"""The prepared runs of a campaign: each steady run's measured Welch PSD on the band, its statistics, floors,
operating point and model evaluation plan (`RunSpectra`), made once per campaign by `prepare_runs` (`Campaign`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .. import freqresp as fr
from .. import measurement_chain as mc
from ..errors import InputError
from ..model.drive_unit import dof_names
from ..spectra import resolution_segment_length, welch_numpy, window_statistics
from .options import FitOptions

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class RunSpectra:
    """One steady run prepared for the loss: measured Welch PSD on the band bins and the model evaluation plan.

    **Fields:** `name`; `motor_torque_Nm`, `rotor_speed_rpm` (the sidecar's operating point); `channels`, `dofs`,
    `quantities` (static); `freqs_hz` (n_b,) the band's bins; `psd` (n_b, n_ch) measured; `floor` (n_ch,) the
    numerical floor P_f of the log loss; `plan` (`freqresp.PsdPlan`); `df_hz`; `n_segments` K and `k_eff`
    (effective averages, Welch 1967 for Hann at 50 % overlap); `full_f`, `full_psd` the whole measured spectrum
    (plots); `sensor_floor0` (n_ch,) the start value of the sensor floors (lowest running median of the band,
    `measurement_chain.estimate_floor`).
    """

    name: str
    motor_torque_Nm: float
    rotor_speed_rpm: float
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


def prepare_runs(model, measurements, options: FitOptions = FitOptions()) -> Campaign:
    """Measured spectra of the steady runs and their model evaluation plans.

    **Returns:** a `Campaign` `(runs, skipped)`: the prepared steady runs and, for each run left out, a sentence
    saying why (ramp runs: their speed, hence the order lines and the load damping, change over the record).

    **Raises:** `InputError` when no steady run is left, a channel names a DOF the model lacks, or a record is too
    short for the band.
    """
    steady, skipped = steady_runs(model, measurements)
    return Campaign([prepare_run(model, meas, options) for meas in steady], skipped)


def steady_runs(model, measurements) -> tuple[list, list[str]]:
    """The steady runs, their channels checked against the model; a sentence for each run left out."""
    skipped, steady = [], []
    names = tuple(dof_names(model))
    for meas in measurements:
        where = meas.path or meas.name
        if meas.run != "steady":
            skipped.append(f"{where}: run '{meas.run}' skipped: the fit uses steady runs (constant operating point).")
            continue
        for ch in meas.channels:
            if ch.dof not in names:
                raise InputError(f"{where}: channel '{ch.name}' has dof {ch.dof!r}; expected one of {', '.join(names)}.")
            if ch.quantity not in fr.QUANTITIES:
                raise InputError(
                    f"{where}: channel '{ch.name}' has quantity {ch.quantity!r}; expected one of {', '.join(fr.QUANTITIES)}."
                )
        steady.append(meas)
    if not steady:
        first = measurements[0].path if measurements else "<no measurement>"
        raise InputError(f"{first}: no steady run among the measurements; expected at least one run = 'steady'.")
    return steady, skipped


def prepare_run(model, meas, options: FitOptions) -> RunSpectra:
    """One steady run's Welch spectra in the band, its floors and its model evaluation plan."""
    fs = float(meas.sample_rate_hz)
    n = meas.n_samples
    where = meas.path or meas.name
    chs = ", ".join(c.name for c in meas.channels)
    if n < 64:
        raise InputError(
            f"{where}: run '{meas.name}' (channels {chs}) has {n} samples; expected at least 64 for a Welch estimate."
        )
    nperseg = options.nperseg or default_nperseg(n)
    if nperseg > n:
        raise InputError(
            f"{where}: run '{meas.name}' (channels {chs}) has {n} samples; expected at least the Welch segment "
            f"length nperseg = {nperseg}."
        )
    df = fs / nperseg
    f, P = welch_numpy(meas.data.T, fs, nperseg)
    P = P.T
    top = 0.45 * fs if options.measurement_chain else min(float(model.excitation.noise_bandwidth_hz), 0.45 * fs)
    bands = options.bands or ((2.0 * df, top),)
    mask = band_mask(f, bands) & (f > 0)
    if mask.sum() < 8:
        raise InputError(
            f"{meas.path or meas.name}: the bands {list(bands)} hold {int(mask.sum())} bins at df = {df:.3g} Hz; "
            "expected at least 8 (a longer record or wider bands)."
        )
    k_eff, _, K = window_statistics(nperseg, n)
    Pb = P[mask]
    floor0 = None
    if options.measurement_chain:
        floor0 = start_floors(str(where), meas.name, [c.name for c in meas.channels],
                              [c.quantity for c in meas.channels], Pb, f[mask], k_eff)
        floor = floor0 * 1e-2
    else:
        floor = np.median(Pb, axis=0) * 10.0 ** (-options.floor_db / 10.0)
    f_fine, over = narrow_mode_region(model, [(float(meas.motor_torque_Nm), float(meas.mean_rotor_speed_rpm))], df)
    plan = fr.make_plan(f[mask], df, fine_below_hz=f_fine, oversample=over, record_s=n / fs)
    return RunSpectra(
        name=meas.name,
        motor_torque_Nm=float(meas.motor_torque_Nm),
        rotor_speed_rpm=float(meas.mean_rotor_speed_rpm),
        channels=tuple(c.name for c in meas.channels),
        dofs=tuple(c.dof for c in meas.channels),
        quantities=tuple(c.quantity for c in meas.channels),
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
    )


def as_runs(model, items, options: FitOptions) -> list[RunSpectra]:
    """`items` as prepared runs: already `RunSpectra`, or `Measurement`s prepared with `options`."""
    items = list(items)
    if items and isinstance(items[0], RunSpectra):
        return items
    return prepare_runs(model, items, options)[0]
