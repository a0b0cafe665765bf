"""Discrepancies between a campaign and the design model: shifted resonances, lines missing on either side, level
errors per band, and modes that move with load across the campaign. Each is designated (`spectra.designate`)."""

from __future__ import annotations

import math

import numpy as np

from . import likelihood as lk

# a shift is reported when it exceeds the larger of 1.5 bins and this fraction of the frequency
SHIFT_MIN_REL = 0.02
PEAK_PROMINENCE_DB = 10.0  # peaks compared (both spectra): prominent enough to be structure, not Welch scatter
LEVEL_ERROR_DB = 3.0  # band level errors reported above this size (≈ 3× the Welch scatter of a band median)


def _peaks(f, P, df):
    from .. import spectra

    return [(p.frequency_hz, p.level_db) for p in spectra.find_peaks(f, P, min_prominence_db=PEAK_PROMINENCE_DB)]


def _designate(freq, model, rpm, df):
    from .. import spectra

    return spectra.designate(freq, model, rpm, df_hz=df)


def find_discrepancies(model, infos, prob: lk.Problem, z_design) -> list[dict]:
    """The discrepancy list of docs/formats.md (`diagnosis.json` → `discrepancies`)."""
    S_all = lk.psd_all(z_design, prob)
    out: list[dict] = []
    moving: dict[tuple[str, str], list] = {}
    for i, info in enumerate(infos):
        f = np.asarray(info.run.freqs)
        df = float(info.run.fs) / info.run.nperseg
        for c, ch in enumerate(info.channels):
            P = np.asarray(info.run.P)[:, c]
            S = np.asarray(S_all[i])[:, c]
            pm, ps = _peaks(f, P, df), _peaks(f, S, df)
            used = set()
            for fm, lm in pm:
                tol = max(0.25 * fm, 3 * df)
                cand = [(abs(fs - fm), j) for j, (fs, _) in enumerate(ps) if abs(fs - fm) <= tol and j not in used]
                des = _designate(fm, model, info.rotor_speed_rpm, df)
                if not cand:
                    k = int(np.argmin(np.abs(f - fm)))
                    size = 10 * math.log10(P[k] / max(S[k], 1e-300))
                    if size > PEAK_PROMINENCE_DB:
                        out.append(dict(measurement=info.name, channel=ch, kind="missing_in_model", frequency_hz=fm,
                                        simulated_hz=None, designation=des, size_db=size))
                    continue
                _, j = min(cand)
                used.add(j)
                fs_, ls_ = ps[j]
                if abs(fs_ - fm) > max(1.5 * df, SHIFT_MIN_REL * fm):
                    out.append(dict(measurement=info.name, channel=ch, kind="shifted_resonance", frequency_hz=fm,
                                    simulated_hz=fs_, designation=_designate(fs_, model, info.rotor_speed_rpm, df),
                                    deviation_pct=100.0 * (fs_ - fm) / fm, size_db=lm - ls_))
                    moving.setdefault((ch, _designate(fs_, model, info.rotor_speed_rpm, df)), []).append((info, fm, fs_))
                elif abs(lm - ls_) > PEAK_PROMINENCE_DB:
                    out.append(dict(measurement=info.name, channel=ch, kind="level_error", frequency_hz=fm,
                                    simulated_hz=fs_, designation=des, size_db=lm - ls_))
            for j, (fs_, ls_) in enumerate(ps):
                if j in used:
                    continue
                k = int(np.argmin(np.abs(f - fs_)))
                size = 10 * math.log10(P[k] / max(S[k], 1e-300))
                if size < -PEAK_PROMINENCE_DB:
                    out.append(dict(measurement=info.name, channel=ch, kind="missing_in_measurement", frequency_hz=None,
                                    simulated_hz=fs_, designation=_designate(fs_, model, info.rotor_speed_rpm, df),
                                    size_db=size))
            # band levels (octaves)
            lo = f[0]
            while lo < f[-1]:
                hi = 2 * lo
                sel = (f >= lo) & (f < hi)
                if sel.sum() >= 4:
                    d = float(np.median(10 * np.log10(P[sel] / np.maximum(S[sel], 1e-300))))
                    if abs(d) > LEVEL_ERROR_DB:
                        out.append(dict(measurement=info.name, channel=ch, kind="band_level_error",
                                        frequency_hz=float(math.sqrt(lo * min(hi, f[-1]))), simulated_hz=None,
                                        band_hz=[float(lo), float(min(hi, f[-1]))], designation="band", size_db=d))
                lo = hi
    # a mode that moves with load: the same designated model peak matched at different measured frequencies
    for (ch, des), items in moving.items():
        if len(items) >= 2:
            fm = [x[1] for x in items]
            if (max(fm) - min(fm)) / min(fm) > SHIFT_MIN_REL:
                out.append(dict(measurement=",".join(x[0].name for x in items), channel=ch, kind="moves_with_load",
                                frequency_hz=float(np.mean(fm)), simulated_hz=float(items[0][2]), designation=des,
                                measured_hz_per_run={x[0].name: x[1] for x in items},
                                torque_Nm_per_run={x[0].name: x[0].motor_torque_Nm for x in items},
                                size_db=0.0))
    return out
