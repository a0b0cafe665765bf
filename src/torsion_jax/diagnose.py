"""Diagnose: what the simulation gets wrong, which physical cause explains it, the extended model, and the gain.

`diagnose(model, measurements)` compares the design model with a bench campaign run by run and channel by channel
(the discrepancies), then runs the extend–fit–measure loop over the candidate causes of docs/formats.md and accepts
those whose held-out likelihood gain is statistically significant (see `diagnosis.search` for the test).
`commands.diagnose.run_diagnose(args)` is the `torsion-jax diagnose` command: `DIR/diagnosis.json`, `DIR/report.md` and PNGs.

The modules behind it (`torsion_jax.diagnosis`): `parameters` (every candidate cause as parameters of the one
frequency-domain model, `freqresp`), `campaign` (Welch spectra and their statistics), `likelihood` (Whittle likelihood, optax fit),
`candidates`, `search` (the loop and the test), `discrepancies`.
"""

from __future__ import annotations

import math

import numpy as np

from .diagnosis.core import Diagnosis, diagnose_campaign
from .diagnosis.estimates import estimates_text

SCHEMA = "torsion-jax/diagnosis/1"

__all__ = ["diagnose", "diagnosis_json", "summary_text", "Diagnosis"]


def diagnose(model, measurements, *, progress=None, log=None, start_jitter: float = 0.0,
             ramps: str = "auto") -> Diagnosis:
    """Diagnose a campaign against a design model.

    **Arguments:**
    - `model`: the design `DriveUnit` (`load_design`).
    - `measurements`: a sequence of `Measurement` (`read_measurement`): steady runs, ramp runs (each cut into
      quasi-stationary segments, `problem.ramp_segments`) or any mix; a ramp too short for one segment is skipped
      with a stated reason.
    - `ramps`: `"auto"` (ramps used where the campaign has no steady run; beside steady runs not fitted but held
      out as evidence, `Diagnosis.held_out`), `"use"` or `"skip"` (`problem.RAMP_CHOICES`).
    - `progress`, `log`: optional callables taking a message.
    - `start_jitter`: perturb the measurement chain's start by this much (a reproducibility check: the decisions and
      estimates must not move with it; 0 by default).

    **Returns:** a `Diagnosis` (`diagnosis_json` turns it into the object of docs/formats.md).
    """
    import time

    from .diagnosis.discrepancies import find_discrepancies

    d = diagnose_campaign(model, list(measurements), progress=progress, log=log, start_jitter=start_jitter,
                          ramps=ramps)
    t0 = time.time()
    d.discrepancies = find_discrepancies(model, d.infos, d.problem, d.search.z_design)
    # what the final model (accepted causes and measurement chain) still misses: the same detector, and only what
    # lies beyond the Welch noise where it is (`_beyond_noise`)
    from .diagnosis import likelihood as lk

    S_final = lk.psd_all(d.search.z_final, d.search.problem)
    found = find_discrepancies(model, d.infos, d.search.problem, d.search.z_final)
    d.unexplained = [_unexplained_entry(x) for x in found if _beyond_noise(x, d.infos, S_final)]
    total = d.timing.pop("total") + (dt := time.time() - t0)
    d.timing |= {"discrepancies": dt, "total": total}
    return d


# A discrepancy is beyond the noise when the RMS of the bias-corrected log residual over the bins where it is exceeds
# this many times the Welch noise of one bin, (10/ln 10)·√ψ₁(K_eff): for the ≥ 5 bins of a region (≈ 2.6 independent
# ones with the Hann correlation) noise alone passes with a probability of about 1 % (first principles, χ²).
UNEXPLAINED_NOISE_FACTOR = 2.0


def _beyond_noise(x: dict, infos, S_all) -> bool:
    from . import stats

    names = {i.name: k for k, i in enumerate(infos)}
    runs = [r for r in str(x["measurement"]).split(",") if r in names]
    for r in runs:
        info = infos[names[r]]
        if x["channel"] not in info.channels:
            continue
        c = info.channels.index(x["channel"])
        f = np.asarray(info.run.freqs)
        df = float(f[1] - f[0]) if f.size > 1 else 1.0
        if x.get("band_hz"):
            lo, hi = x["band_hz"]
        else:
            f0 = x.get("frequency_hz") or x.get("simulated_hz")
            if f0 is None:
                continue
            half = max(3.0 * df, 0.05 * f0) if x["kind"] in ("shifted_resonance", "moves_with_load") else 3.0 * df
            lo, hi = f0 - half, f0 + half
        sel = (f >= lo) & (f <= hi)
        if sel.sum() < 3:
            continue
        k_eff = float(info.run.k_eff)
        r_log = (np.log(np.asarray(info.run.P)[sel, c]) - np.log(np.asarray(S_all[names[r]])[sel, c])
                 - stats.log_bias(k_eff))
        if stats.rms_db(r_log) > UNEXPLAINED_NOISE_FACTOR * stats.expected_misfit_db(k_eff):
            return True
    return False


_KIND_WORDS = {
    "missing_in_model": "a line or peak", "shifted_resonance": "a resonance shifted", "level_error": "a peak level",
    "missing_in_measurement": "a model peak absent from the measurement", "band_level_error": "a band level",
    "moves_with_load": "a peak that moves with load",
}


def _unexplained_entry(x: dict) -> dict:
    keys = ("measurement", "channel", "kind", "frequency_hz", "designation", "size_db")
    out = {k: x.get(k) for k in keys}
    if out["frequency_hz"] is None:
        out["frequency_hz"] = x.get("simulated_hz")
    for k in ("band_hz", "simulated_hz"):
        if x.get(k) is not None:
            out[k] = x[k]
    return out


def _unexplained_words(u: dict) -> str:
    f = u.get("frequency_hz")
    where = f"at {f:.0f} Hz" if f is not None else ""
    if u.get("band_hz"):
        where = f"in the band {u['band_hz'][0]:.0f}–{u['band_hz'][1]:.0f} Hz"
    des = u.get("designation") or ""
    des = f" ({des})" if des and des != "band" else ""
    return (f"{_KIND_WORDS.get(u['kind'], u['kind'])} {where}{des} in the {u['measurement']} {u['channel']} channel, "
            f"{u['size_db']:+.0f} dB")


def diagnosis_json(d: Diagnosis) -> dict:
    """The `torsion-jax/diagnosis/1` object (docs/formats.md)."""
    return {
        "schema": SCHEMA,
        "design": d.design_model.name,
        "baseline_misfit_db": round(d.baseline_misfit_db, 3),
        "final_misfit_db": round(d.final_misfit_db, 3),
        "discrepancies": d.discrepancies,
        "findings": [f.as_json() for f in d.search.findings],
        "accepted": [{"cause": f.cause, "location": f.location, "gain_db": round(f.gain_db, 3),
                      "size_db2_per_series": round(f.size_db2, 1), "parameters": f.parameters,
                      "estimates": list(f.estimates or []), "gained_in": gained_in(d, f)}
                     for f in d.search.accepted],
        "runs": [run_json(i) for i in d.infos],
        "held_out": held_out_json(d),
        "skipped": [{"what": a, "reason": b} for a, b in d.skipped],
        "timing_s": {k: round(v, 2) for k, v in d.timing.items()},
        "unexplained": list(getattr(d, "unexplained", [])),
        "measurement_chain": measurement_chain_json(d),
        "excitation_nuisance": excitation_nuisance_json(d),
    }


def run_json(info) -> dict:
    """A prepared run of `diagnosis.json`'s `runs`; a run-up's segment also names its ramp, its times [s] and the
    measured rate of its rotor speed [rpm/s]."""
    out = {"measurement": info.name, "motor_torque_Nm": info.motor_torque_Nm, "rotor_speed_rpm": info.rotor_speed_rpm,
           "channels": list(info.channels), "band_hz": list(info.band), "welch_segments": info.K,
           "nperseg": info.run.nperseg}
    seg = info.spectra.segment
    if seg is not None:
        out["ramp_segment"] = {"ramp": seg["ramp"], "t0_s": round(seg["t0_s"], 4), "t1_s": round(seg["t1_s"], 4),
                               "rotor_rate_rpm_per_s": round(seg["rotor_accel_rad_s2"] * 30.0 / math.pi, 2)}
    return out


def held_out_json(d: Diagnosis) -> dict | None:
    """`diagnosis.json`'s `held_out`: the ramps left out beside the steady runs, evaluated as evidence
    (`diagnosis.core.HeldOut`: their segments, the design's and the final model's misfit on them [dB]); None
    without such ramps."""
    ho = getattr(d, "held_out", None)
    if ho is None:
        return None
    return {"runs": [run_json(i) for i in ho.infos], "design_misfit_db": round(ho.design_misfit_db, 3),
            "final_misfit_db": round(ho.final_misfit_db, 3), "simulated_left_out": list(ho.simulated_left_out)}


GAINED_IN_MAX = 8  # `gained_in` lists at most this many runs


def gained_in(d: Diagnosis, f) -> list[dict]:
    """Where an accepted cause gained: the runs (a run-up's segments by name, `<ramp>@<t0>s`) in which it removes
    held-out squared misfit, `[{measurement, size_db2_per_channel}]`, largest first, at most `GAINED_IN_MAX`."""
    by_run = getattr(f, "size_by_run", None)
    if by_run is None:
        return []
    rows = [(d.infos[i].name, float(v)) for i, v in enumerate(np.asarray(by_run)) if v > 0]
    rows.sort(key=lambda x: -x[1])
    return [{"measurement": n, "size_db2_per_channel": round(v, 1)} for n, v in rows[:GAINED_IN_MAX]]


# a floor is seen when it raises the model PSD by more than half a bin's Welch scatter (`search.LOCAL_CHANGE` ·
# √ψ₁(K), the rule by which a candidate "acts" on a bin) in at least this many bins of its channel
FLOOR_SEEN_BINS = 3


def measurement_chain_json(d: Diagnosis) -> dict:
    """The fitted sensor floors of the final model: `{run: {channel: {noise_floor, noise_floor_db, resolved, form,
    …}}}` [unit²/Hz, dB re 1 unit²/Hz] (nuisance parameters of the measurement, fitted in every step; never causes).
    `noise_floor` is the floor's PSD at the band's top bin (everywhere for a white floor); the chain's form, its
    evidence and its physical sizes are `measurement_chain.chain_entry`'s.

    A floor is `resolved` when it raises the final model's PSD by more than half a bin's Welch scatter,
    ln(1 + floor/S) > ½√ψ₁(K), in at least `FLOOR_SEEN_BINS` bins of the band. Otherwise it lies under the unit's
    response everywhere and its fitted value means nothing (it drifts to any small number): `noise_floor` is then
    the upper bound, the largest floor that would still stay under that change in all but `FLOOR_SEEN_BINS − 1`
    bins, with `upper_bound: true` and the value the fit left as `fitted_floor`."""
    from . import stats
    from .diagnosis import likelihood as lk
    from .diagnosis.search import LOCAL_CHANGE
    from .measurement_chain import chain_entry

    th = d.search.z_final
    lf = np.asarray(th.log_floor)
    S_all = lk.psd_all(th, d.search.problem)
    out = {}
    for r, info in enumerate(d.infos):
        run = d.search.problem.runs[r]
        lim = math.expm1(LOCAL_CHANGE * math.sqrt(stats.log_variance(float(run.k_eff))))  # floor/S_response
        S = np.asarray(S_all[r])
        out[info.name] = {}
        shape = np.ones(S.shape) if run.floor_shape is None else np.asarray(run.floor_shape)
        for c, ch in enumerate(info.channels):
            floor = float(np.exp(lf[r, c]))  # the floor at the band's top bin (its shape is 1 there)
            fl = floor * shape[:, c]
            resp = np.maximum(S[:, c] - fl, 1e-300)  # the unit's response (and the fixed floor) without it
            seen = int(np.sum(fl / resp > lim))
            if seen >= FLOOR_SEEN_BINS:
                entry = {"noise_floor": floor, "resolved": True}
            else:
                ratio = resp / np.maximum(shape[:, c], 1e-300)  # the largest level each bin leaves unseen
                ub = float(np.sort(ratio)[min(FLOOR_SEEN_BINS - 1, ratio.size - 1)] * lim)
                entry = {"noise_floor": ub, "resolved": False, "upper_bound": True, "fitted_floor": floor}
            entry["noise_floor_db"] = float(10.0 * math.log10(entry["noise_floor"]))
            sp = info.spectra
            if sp.chain is not None:
                entry = entry | chain_entry(sp.chain[c], float(sp.sample_rate_hz), float(sp.freqs_hz[-1]),
                                            entry["noise_floor"], sp.quantities[c])
            out[info.name][ch] = entry
    return out


def excitation_nuisance_json(d: Diagnosis) -> dict:
    """The fitted motor-noise level factor and edge (corner [Hz], order) of the final model (nuisances)."""
    from .diagnosis.parameters import noise_params

    nz = np.asarray(noise_params(d.search.z_final))  # within the family's range (`measurement_chain.NOISE_UPPER`)
    B = float(d.design_model.excitation.noise_bandwidth_hz)
    return {
        "noise_level_factor": float(np.exp(float(nz[0]))),
        "noise_corner_hz": B * float(np.exp(float(nz[1]))),
        "noise_order": float(np.exp(float(nz[2]))),
        "design_noise_bandwidth_hz": B,
    }


def _plain(f) -> str:
    p = f.parameters
    if f.cause == "parameter_error":
        r = p["ratio"]
        word = "stiffer" if f.location.startswith("stiffness") else "more damped"
        if r < 1:
            word = "softer" if f.location.startswith("stiffness") else "less damped"
        what = f.location.split(".")[1].replace("_", " ")
        pct = abs(r - 1) * 100
        return f"the {what} is {pct:.0f} % {word} than designed ({f.location} × {r:.2f})"
    if f.cause == "motor_torque_ripple":
        # the orders the data resolve from zero (`estimates`), where the estimates are made
        resolved = None if f.estimates is None else {float(e["name"].split("_")[1]) for e in f.estimates}
        keep = (lambda o, a: a > 1e-4) if resolved is None else (lambda o, a: float(o) in resolved)  # noqa: E731
        if p.get("law") == "proportional_to_torque":
            amps = ", ".join(f"order {o:g}: {100 * a:.2f} %" for o, a in zip(p["orders"], p["amplitude_rel"])
                             if keep(o, a))
            return f"the motor has torque ripple proportional to its torque ({amps} of the mean torque)"
        amps = ", ".join(f"order {o:g}: {a * 1000:.1f} mN m" for o, a in zip(p["orders"], p["amplitude_Nm"])
                         if keep(o, a))
        return f"the motor has torque ripple independent of load ({amps})"
    if f.cause == "gear_backlash":
        return f"{f.location} has backlash (half clearance {p['half_clearance_m'] * 1e6:.0f} µm)"
    if f.cause == "mesh_stiffness_variation":
        lo, hi = sorted((p["contact_ratio"], p["contact_ratio_mirror"]))
        return (f"the {f.location} stiffness varies over the mesh cycle (single/double-contact step "
                f"{p['depth_rel']:.2f} of the mean, contact ratio {lo:.2f} or {hi:.2f})")
    if f.cause == "freewheel_nonlinear_stiffness":
        return f"the freewheel stiffens with load (k0 {p['k0_Nm_per_rad']:.0f} N m/rad, T_ref {p['torque_ref_Nm']:.1f} N m)"
    if f.cause == "bearing_compliance":
        return f"the {f.location} stage bearings are compliant ({p['bearing_stiffness_N_per_m']:.2e} N/m)"
    return f"{f.cause} at {f.location}"


def summary_text(d: Diagnosis) -> str:
    """The plain-words summary printed at the end of `torsion-jax diagnose`."""
    lines = [f"{d.design_model.name}: {len(d.infos)} steady run(s), misfit "
             f"{d.baseline_misfit_db:.2f} dB (design) → {d.final_misfit_db:.2f} dB (final model)"]
    unexplained = list(getattr(d, "unexplained", []))
    if not d.search.accepted:
        lines.append("no cause gains significantly" + (": the design model explains the data." if not unexplained
                                                       else "; what the model misses is listed below as not explained."))
    for f in d.search.accepted:
        lines.append(f"- {_plain(f)}; gain {f.gain_db:.1f} dB")
        if f.estimates:
            lines.append(f"    {estimates_text(f.estimates)}")
    big = sorted(unexplained, key=lambda u: -abs(u["size_db"] or 0.0))
    for u in big[:6]:
        lines.append(f"- not explained: {_unexplained_words(u)}")
    if len(big) > 6:
        lines.append(f"- not explained: {len(big) - 6} more (diagnosis.json, report.md)")
    forms = {}
    for info in d.infos:
        for ch, cc in zip(info.channels, info.spectra.chain or (), strict=False):
            forms.setdefault(ch, cc)
    if forms:
        lines.append("measurement chain: " + "; ".join(
            f"{ch} {cc.form}" + (" (declared)" if cc.declared else "") for ch, cc in forms.items()))
    for a, b in d.skipped:
        lines.append(f"(skipped {a}: {b})")
    ho = getattr(d, "held_out", None)
    if ho is not None:
        ramps = sorted({i.spectra.segment["ramp"] for i in ho.infos})
        lines.append(f"held out: {', '.join(ramps)} ({len(ho.infos)} segments, not fitted): misfit "
                     f"{ho.design_misfit_db:.2f} dB (design) → {ho.final_misfit_db:.2f} dB (final model); "
                     "Campbell diagrams in report.md")
    return "\n".join(lines)


