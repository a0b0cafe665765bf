"""The diagnosis report: `report.md` with the discrepancy table, the findings table with gains, Table 7 before and
after, PNG overlays of measured vs design model vs final model per steady run and channel, and for each run-up its
Campbell diagrams and order cuts (`report.runup`) (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..diagnosis.estimates import estimates_text
from ._layout import db, model_db


def _fmt(x, spec=".1f"):
    if x is None:
        return "–"
    if isinstance(x, float):
        return format(x, spec)
    return str(x)


def _table7_rows(d, z, prob=None):
    """Table 7 (measured vs simulated peaks) of each run and channel under the model `z` (of the problem `prob`,
    by default the design's)."""
    from .. import spectra
    from ..diagnosis import likelihood as lk

    S_all = lk.psd_all(z, d.problem if prob is None else prob)
    rows = []
    for i, info in enumerate(d.infos):
        if info.spectra.segment is not None:  # Table 7 compares steady spectra (a run-up's are in its Campbell)
            continue
        f = np.asarray(info.run.freqs)
        df = float(info.run.fs) / info.run.nperseg
        for c, ch in enumerate(info.channels):
            pm = spectra.find_peaks(f, np.asarray(info.run.P)[:, c], min_prominence_db=10.0)
            ps = spectra.find_peaks(f, np.asarray(S_all[i])[:, c], min_prominence_db=10.0)
            des = lambda p: spectra.designate(p.frequency_hz, d.design_model, info.rotor_speed_rpm, df_hz=df)  # noqa: E731,B023
            t = spectra.table7([(p.frequency_hz, p.level_db, des(p)) for p in pm],
                               [(p.frequency_hz, p.level_db, des(p)) for p in ps])
            for r in t:
                rows.append(dict(measurement=info.name, channel=ch) | r)
    return rows


def _final_problem(d):
    """The final model's problem: the design's, with the power that accepted simulated extensions add."""
    p = getattr(d.search, "problem", None)
    return d.problem if p is None else p


def _significance(f: dict) -> str:
    """The findings table's column: yes / no, or that another cause of the same step was accepted instead."""
    if f.get("superseded_by"):
        return f"passed at step {f['step']}; {f['superseded_by']} accepted instead"
    return "yes" if f["significant"] else "no"


def write_report(d, obj: dict, out: Path) -> None:
    """Write `report.md` and its PNGs into `out`. Long by nature: one section after another, in the order the report
    shows them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..diagnosis import likelihood as lk

    S0 = lk.psd_all(d.search.z_design, d.problem)
    S1 = lk.psd_all(d.search.z_final, _final_problem(d))
    pngs = []
    for i, info in enumerate(d.infos):
        if info.spectra.segment is not None:  # a run-up's segments: its Campbell diagrams and order cuts below
            continue
        f = np.asarray(info.run.freqs)
        fig, axes = plt.subplots(len(info.channels), 1, figsize=(9, 3.2 * len(info.channels)), squeeze=False)
        for c, ch in enumerate(info.channels):
            ax = axes[c, 0]
            Lm = db(np.asarray(info.run.P)[:, c])
            ax.semilogx(f, Lm, color="0.3", lw=0.8, label="measured")
            # the models are not drawn where they fall far below the measurement (beyond their excitation band)
            ax.semilogx(f, model_db(np.asarray(S0[i])[:, c], Lm), color="tab:blue", lw=1.0, label="design model")
            ax.semilogx(f, model_db(np.asarray(S1[i])[:, c], Lm), color="tab:red", lw=1.0, ls="--",
                        label="final model")
            qs = getattr(info, "quantities", ())
            unit = "rad²/Hz" if (c < len(qs) and qs[c] == "angle") else "(rad/s)²/Hz"
            ax.set_ylabel(f"{ch}\nPSD [dB re 1 {unit}]")
            ax.set_title(f"{info.name}: {info.motor_torque_Nm:g} N m, {info.rotor_speed_rpm:.0f} rpm — {ch}", fontsize=9)
            lo = np.nanpercentile(Lm, 1) - 15
            ax.set_ylim(bottom=lo)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8, loc="lower left")
        axes[-1, 0].set_xlabel("frequency [Hz]")
        fig.tight_layout()
        name = f"overlay_{info.name}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        pngs.append(name)

    from .runup import ramp_groups, write_runup_figures

    ramps = ramp_groups(d.infos)
    n_seg = sum(len(v) for v in ramps.values())
    runup_png, runup_text = write_runup_figures(d.infos, d.design_model, out, obj["accepted"],
                                                (d.problem, d.search.z_design), (_final_problem(d), d.search.z_final))
    ho = getattr(d, "held_out", None)
    held_png, held_text = ([], []) if ho is None else write_runup_figures(
        ho.infos, d.design_model, out, obj["accepted"], (ho.problem, ho.z_design), (ho.problem, ho.z_final),
        prefix="held_out_")
    what = f"{len(d.infos) - n_seg} steady run(s)" + (f", {len(ramps)} run-up(s) in {n_seg} segments" if ramps else "")
    L = ["# Diagnosis report", "",
         f"Design **{obj.get('design', '')}**; {what}. Campaign misfit (RMS of the log-PSD "
         f"difference): **{obj['baseline_misfit_db']:.2f} dB** with the design model, **{obj['final_misfit_db']:.2f} dB** "
         "with the final model.", ""]
    if d.skipped:
        L += ["Skipped: " + "; ".join(f"{a} ({b})" for a, b in d.skipped), ""]
    L += ["## Discrepancies (design model vs measurement)", "",
          "| measurement | channel | kind | measured Hz | simulated Hz | designation | deviation % | size dB |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for x in obj["discrepancies"]:
        L.append(f"| {x['measurement']} | {x['channel']} | {x['kind']} | {_fmt(x.get('frequency_hz'))} | "
                 f"{_fmt(x.get('simulated_hz'))} | {x.get('designation', '')} | {_fmt(x.get('deviation_pct'))} | "
                 f"{_fmt(x.get('size_db'))} |")
    L += ["", "## Findings (all candidates measured, ranked by held-out gain)", "",
          "| cause | location | gain dB | size dB²/series | Λ | threshold | params | significant | parameters |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for f in obj["findings"]:
        par = ", ".join(f"{k}={_fmt(v, '.3g') if isinstance(v, float) else v}" for k, v in f["parameters"].items()
                        if not isinstance(v, list)).replace("|", "\\|")
        L.append(f"| {f['cause']} | {f['location']} | {f['gain_db']:.2f} | {f.get('size_db2_per_series', 0.0):.0f} | "
                 f"{f['statistic']:.1f} | {f['threshold']:.1f} | "
                 f"{f['n_params']} | {_significance(f)} | {par} |")
    L += ["", "## Accepted causes, in order", ""]
    unexplained = obj.get("unexplained", [])
    if not obj["accepted"]:
        L.append("None: no candidate gains significantly" + (
            "; the design model explains the campaign." if not unexplained else
            "; what the model misses is listed below as not explained."))
    for k, a in enumerate(obj["accepted"], 1):
        L.append(f"{k}. `{a['cause']}` at `{a['location']}`: gain {a['gain_db']:.2f} dB "
                 f"({a.get('size_db2_per_series', 0.0):.0f} dB² per series) — {a['parameters']}")
        if a.get("estimates"):
            L.append(f"   Estimates (± standard error, 95 % interval): {estimates_text(a['estimates'])}.")
        if a.get("gained_in"):
            L.append("   Gained most in: " + ", ".join(f"{g['measurement']} ({g['size_db2_per_channel']:.0f} dB²)"
                                                   for g in a["gained_in"]) + ".")
    L += ["", "## Not explained (final model vs measurement, same detector as the discrepancies)", ""]
    if not unexplained:
        L.append("Nothing: the final model leaves no discrepancy beyond the detector's thresholds.")
    else:
        L += ["| measurement | channel | kind | Hz | designation | size dB |", "| --- | --- | --- | --- | --- | --- |"]
        for x in unexplained:
            L.append(f"| {x['measurement']} | {x['channel']} | {x['kind']} | {_fmt(x.get('frequency_hz'))} | "
                     f"{x.get('designation', '')} | {_fmt(x.get('size_db'))} |")
    chain = obj.get("measurement_chain", {})
    if chain:
        ex = obj.get("excitation_nuisance", {})
        L += ["", "## Measurement chain (nuisance parameters, fitted in every step; never causes)", ""]
        if ex:
            L.append(f"Motor noise ×{ex['noise_level_factor']:.3f} of the design's level, upper edge at "
                     f"{ex['noise_corner_hz']:.0f} Hz, order {ex['noise_order']:.2f}.")
            L.append("")
        L += ["Sensor floor: its PSD at the band's top bin (everywhere for a white floor); the form chosen by held-out "
              "likelihood or declared, with the next form's score behind it [nats].", "",
              "| measurement | channel | form | sensor floor [unit²/Hz] | dB | angle noise [rad RMS] | evidence |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
        for run, chans in chain.items():
            for ch, v in chans.items():
                form = v.get("form", "white") + (" (declared)" if v.get("chosen_by") == "declared" else "")
                ang = f"{v['angle_noise_rms_rad']:.3g}" if "angle_noise_rms_rad" in v else "—"
                ev = {k: x for k, x in (v.get("evidence_nats") or {}).items() if x > 0}
                if "white" in ev:  # another form chosen: how far white (the vibrometer's floor) is behind
                    evid = f"white +{ev['white']:.0f}"
                elif ev:
                    evid = f"next: {min(ev, key=ev.get)} +{min(ev.values()):.0f}"
                else:
                    evid = v.get("forms_not_tested", "—")
                if v.get("upper_bound"):
                    L.append(f"| {run} | {ch} | {form} | under the response: ≤ {v['noise_floor']:.2g} (not resolved) | "
                             f"≤ {v['noise_floor_db']:.1f} | {ang} | {evid} |")
                else:
                    L.append(f"| {run} | {ch} | {form} | {v['noise_floor']:.3g} | {v['noise_floor_db']:.1f} | {ang} | "
                             f"{evid} |")
    for title, z, prob in (("design model", d.search.z_design, d.problem),
                           ("final model", d.search.z_final, _final_problem(d))):
        rows = _table7_rows(d, z, prob)
        L += ["", f"## Table 7 — measured vs simulated peaks, {title}", "",
              "| measurement | channel | designation | measured Hz | simulated Hz | deviation % |",
              "| --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            L.append(f"| {r['measurement']} | {r['channel']} | {r['designation']} | {_fmt(r.get('measured_hz'))} | "
                     f"{_fmt(r.get('simulated_hz'))} | {_fmt(r.get('deviation_pct'))} |")
    L += ["", "## Spectra: measured, design model, final model", ""]
    L += [f"![{p}]({p})" for p in pngs]
    if runup_png:
        L += ["", "## Run-ups: Campbell diagrams (measured | design model | final model) and order cuts", "",
              "Each diagram is the spectrogram of the ramp's Welch segments (10 Hz bins, 50 % overlap) against the "
              "rotor speed measured on the record; the models are evaluated at each Welch segment's speed with the "
              "same colour scale. Order cuts: each segment's power within the band its order line sweeps "
              "(± 3 bins), measured against both models, for the orders the accepted causes act on.", ""]
        L += runup_text + [""] + [f"![{p}]({p})" for p in runup_png]
    if held_png:
        L += ["", "## Held-out run-ups: Campbell diagrams (measured | design model | final model) and order cuts", "",
              "The ramps beside the steady runs were left out of the diagnosis (`--ramps auto`; `--ramps use` fits "
              "them too): here they are the evidence on data it did not fit — each cut into segments as a run-up "
              "campaign is, its sensor floors and measurement chain fitted at the design, and the design's and the "
              "final model's unit and excitation evaluated on them. Misfit of the held-out segments (RMS of the "
              f"log-PSD difference): **{ho.design_misfit_db:.2f} dB** with the design model, "
              f"**{ho.final_misfit_db:.2f} dB** with the final model."
              + (" The power of the simulated " + ", ".join(ho.simulated_left_out) + " is not in the final model "
                 "here." if ho.simulated_left_out else ""), ""]
        L += held_text + [""] + [f"![{p}]({p})" for p in held_png]
    (out / "report.md").write_text("\n".join(L) + "\n")
