"""The per-record spectrum of `torsion-jax spectrum`: each channel's Welch PSD, peaks and designations, the run's
speed statistics and its simulated twin (the command itself is `commands.spectrum.run_spectrum`, docs/spectra.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .designations import designate_with
from .estimation import TWO_PI, frames, welch
from .orders import reference_speed_rad_s
from .peaks import pick_peaks

TWIN_SEED = 0  # the noise seed of every simulated twin, so that a rerun writes the same spectrum.json


@dataclass
class ChannelSpectrum:
    """One channel's spectrum in a run: `name`, `quantity`, the Welch estimate `f` [Hz] and `P` [unit²/Hz], the
    `peaks` (`pick_peaks`) and their `designations` ("unknown" where no line holds a peak or none were given)."""

    name: str
    quantity: str
    f: np.ndarray
    P: np.ndarray
    peaks: list
    designations: list


def spectrum_of(meas, nperseg: int, lines: list | None) -> list[ChannelSpectrum]:
    """Each channel's Welch PSD (segments of `nperseg`, linear detrend for angle channels, constant otherwise), its
    peaks (`pick_peaks`) and their designations among `lines` (`model_lines`; None: every peak "unknown")."""
    fs = float(meas.sample_rate_hz)
    out = []
    for j, c in enumerate(meas.channels):
        detrend = "linear" if c.quantity == "angle" else "constant"
        f, P = welch(meas.data[:, j], fs, nperseg, detrend=detrend)
        P = np.asarray(P)
        peaks = pick_peaks(f, P, meas.n_samples, nperseg)
        des = [designate_with(p.frequency_hz, lines, p.kind) if lines is not None else "unknown" for p in peaks]
        out.append(ChannelSpectrum(c.name, c.quantity, f, P, peaks, des))
    return out


def peaks_json(cs: ChannelSpectrum) -> list[dict]:
    """The peaks of `cs` as `spectrum.json` lists them: `{frequency_hz, level_db, designation, prominence_db, kind}`."""
    return [
        dict(
            frequency_hz=p.frequency_hz,
            level_db=p.level_db,
            designation=d,
            prominence_db=p.prominence_db,
            kind=p.kind,
        )
        for p, d in zip(cs.peaks, cs.designations, strict=True)
    ]


def speed_stats(meas, model=None, nperseg: int | None = None) -> tuple[float, float, str]:
    """Mean rotor speed [rpm], the relative spread of the speed averaged over Welch segments (the drift that widens
    an order line; the torsional vibration inside a segment makes sidebands, not a shift), and the source."""
    w, src = reference_speed_rad_s(meas, model)
    if meas.run == "ramp" or src == "operating point":
        return meas.mean_rotor_speed_rpm, 0.0, src
    mean = float(np.mean(w))
    spread = 0.0
    if nperseg is not None and nperseg <= w.size:
        seg = np.asarray(frames(jnp.asarray(w), nperseg, nperseg // 2).mean(axis=-1))
        spread = float(np.std(seg) / abs(mean)) if seg.size > 1 else 0.0
    return mean * 60.0 / TWO_PI, spread, src


def simulate_side(model, meas, duration_s):
    """The simulated twin of the run `meas` by `model`: `simulate.simulate_like` with seed `TWIN_SEED`, `duration_s`
    [s] long (None: as measured)."""
    from ..simulate import simulate_like  # diffrax: imported only when a twin is simulated

    return simulate_like(model, meas, seed=TWIN_SEED, duration_s=duration_s)
