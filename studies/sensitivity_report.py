"""Sensitivity report of a design: Campbell diagram, sensitivity heat map, tolerance study, margin-buying changes.

    python studies/sensitivity_report.py DESIGN --out DIR [--rpm LO:HI] [--tolerances FILE.toml]
                                         [--samples N] [--band-pct X]

Writes `DIR/report.md`, `DIR/report.json` and the PNGs it shows. Uses only the public API of `torsion_jax`
(the package and its public modules `sweep`, `tolerance`, `report.sweep`). Exit status 2 with one sentence on bad
input, as the CLI.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import torsion_jax as tj
from torsion_jax import sweep as sw
from torsion_jax import tolerance as tol
from torsion_jax.outputs import atomic_dir, to_json


def build_report(design: str, out: str | Path, rpm: str | None = None, tolerances: str | None = None,
                 samples: int | None = None, band_pct: float | None = None) -> Path:
    from torsion_jax.report import sweep as plots

    model = tj.load_design(design)
    rpm_range = sw.parse_rpm(rpm, model)
    spec = tol.load_tolerances(tolerances, model) if tolerances else tol.generic_tolerances(model)
    if samples is not None and samples < 8:
        raise tj.InputError(f"--samples: {samples}; expected at least 8 base samples.")
    m = tj.modes(model)
    freq = np.asarray(m.frequency_hz)
    names = tj.param_names(model, ("inertia", "stiffness"))
    sens = np.asarray(tj.sensitivity_closed_form(model, names, m))
    frac = np.asarray(tj.energy_fractions(model, m))
    elements = list(tj.ELEMENTS) if frac.shape[0] == len(tj.ELEMENTS) else [f"e{k}" for k in range(frac.shape[0])]
    orders = sw.excitation_orders(model)
    lo, hi = rpm_range
    _, mode_margin, nearest, min_margin, n_cross = (np.asarray(x) for x in sw.resonance_margins(
        freq[None], np.array([o.order for o in orders]), lo / 60.0, hi / 60.0))
    crossings = []
    for i, f in enumerate(freq):
        for o in orders:
            r = sw.crossing_speeds_rpm(float(f), o.order, lo, hi)
            if r is not None:
                crossings.append({"mode": i + 1, "frequency_hz": float(f), "order": o.name, "rotor_speed_rpm": r})
    study = tol.tolerance_study(model, spec, samples=samples, band_pct=band_pct, rpm=rpm_range)
    base, changes = sw.margin_improvements(model, rpm_range)

    with atomic_dir(out) as tmp:
        plots.campbell_diagram(freq, orders, rpm_range, tmp / "campbell.png", title=f"{model.name}: Campbell diagram")
        plots.sensitivity_heatmap(sens, freq, names, tmp / "sensitivities.png")
        plots.tolerance_histograms(study, tmp / "tolerance_histograms.png")
        plots.sobol_bars(study, tmp / "sobol.png")
        plots.margin_gain_bars(changes, base["score_pct"], tmp / "margin_changes.png")
        summary = study.summary()
        obj = {
            "schema": "torsion-jax/sensitivity-report/1", "design": model.name, "rpm_range": list(rpm_range),
            "modes": [{"mode": i + 1, "frequency_hz": float(freq[i]),
                       "dominant_element": elements[int(np.argmax(frac[:, i]))],
                       "margin_pct": float(mode_margin[0, i]), "nearest_order": orders[int(nearest[0, i])].name,
                       "sensitivity": dict(zip(names, sens[i].tolist(), strict=True))} for i in range(len(freq))],
            "min_margin_pct": float(min_margin[0]), "crossings": crossings,
            "tolerance": summary, "margin_changes": {"baseline": base, "changes": changes},
        }
        (tmp / "report.json").write_text(to_json(obj))
        (tmp / "report.md").write_text(_markdown(model, freq, elements, frac, sens, names, orders, mode_margin[0],
                                                 nearest[0], crossings, rpm_range, study, summary, base, changes,
                                                 tolerances))
    return Path(out) / "report.md"


def _markdown(model, freq, elements, frac, sens, names, orders, mode_margin, nearest, crossings, rpm, study, summary,
              base, changes, tol_file) -> str:
    L = [f"# Sensitivity report — {model.name}", ""]
    L += [f"{model.description}", "",
          f"Rotor speed range of the margins: {rpm[0]:.0f}–{rpm[1]:.0f} rpm. A mode at f *crosses* order k when "
          "f/k is a rotor speed of the range; otherwise its margin is the distance to the order line over the range "
          "in % of f (`min_margin_pct`, docs/sweeps.md).", ""]
    L += ["## Modes and resonance margins", "", "| mode | f [Hz] | dominant element | energy share | margin [%] | "
          "nearest order |", "|---:|---:|---|---:|---:|---|"]
    for i, f in enumerate(freq):
        j = int(np.argmax(frac[:, i]))
        L.append(f"| {i + 1} | {f:.1f} | {elements[j]} | {frac[j, i]:.0%} | {mode_margin[i]:.1f} | "
                 f"{orders[int(nearest[i])].name} |")
    L += ["", "![Campbell diagram](campbell.png)", ""]
    if crossings:
        L += ["Crossings inside the speed range:", "", "| mode | f [Hz] | order | at rotor speed [rpm] |",
              "|---:|---:|---|---:|"]
        L += [f"| {c['mode']} | {c['frequency_hz']:.1f} | {c['order']} | {c['rotor_speed_rpm']:.0f} |"
              for c in crossings]
    else:
        L.append("No mode crosses an excitation order inside the speed range.")
    L += ["", "## Sensitivities", "",
          "Normalised sensitivities ∂ln f_i/∂ln p (Eq. 9, closed form): +0.5 for a stiffness means that mode's "
          "frequency scales with √k; a stiffness's value is half its strain-energy share in the mode.", "",
          "![sensitivities](sensitivities.png)", ""]
    L += ["| mode | largest sensitivities |", "|---:|---|"]
    for i in range(len(freq)):
        top = np.argsort(-np.abs(sens[i]))[:3]
        L.append(f"| {i + 1} | " + ", ".join(f"{names[k]} {sens[i, k]:+.3f}" for k in top) + " |")
    src = f"`{tol_file}`" if tol_file else ("a generic assumption (normal, 5 % relative std on every stiffness, 2 % "
                                            "on every inertia) — pass `--tolerances FILE` for the unit's own")
    L += ["", "## Tolerances", "",
          f"Monte Carlo over {summary['samples']} designs from the tolerances of {src}; Sobol indices from "
          f"{study.sobol.samples * (len(study.names) + 2)} evaluations (Saltelli/Jansen estimators; error bars: "
          "bootstrap standard errors), beside the linearised estimate (∂f/∂p σ)²/Var f.", "",
          "![tolerance histograms](tolerance_histograms.png)", "",
          f"Probability that a mode lies within ±{study.band_pct:g} % of an excitation order in the speed range:", "",
          "| mode | mean [Hz] | std [Hz] | 5–95 % [Hz] | P(near order) | top tolerance (S_i / linearised) |",
          "|---:|---:|---:|---|---:|---|"]
    for md in summary["modes"]:
        i = md["mode"] - 1
        j = int(np.nanargmax(np.nan_to_num(study.sobol.first[i], nan=-1)))
        L.append(f"| {md['mode']} | {md['mean_hz']:.1f} | {md['std_hz']:.2f} | {md['p05_hz']:.1f}–{md['p95_hz']:.1f} "
                 f"| {md['p_near_order']:.2f} | {study.names[j]} ({study.sobol.first[i, j]:.2f} / "
                 f"{study.linear[i, j]:.2f}) |")
    L += ["", f"P(any mode within ±{study.band_pct:g} % of an order) = {study.p_any:.2f}.", "",
          "Ranking of the tolerances (share of the summed relative frequency variance of the modes, by total Sobol "
          "index):", "",
          "| rank | parameter | score | most affected mode | S_i | S_Ti | linearised |",
          "|---:|---|---:|---:|---:|---:|---:|"]
    for k, r in enumerate(study.ranking[:10], 1):
        L.append(f"| {k} | {r['parameter']} | {r['score']:.3f} | {r['most_affected_mode']} | {r['sobol_first']:.3f} "
                 f"| {r['sobol_total']:.3f} | {r['linearised']:.3f} |")
    L += ["", "![Sobol indices](sobol.png)", ""]
    L += ["## Five design changes that buy the most margin", "",
          "Method: every inertia and stiffness is scaled by 0.8, 0.9, 1.1 and 1.25 in turn. Each change is scored by "
          "the margin summed over the modes with each mode capped at 10 % (J = Σ min(margin_i, 10 %): margin counts "
          "only where it is lacking). The prediction uses the sensitivities (f_i' = f_i a^(∂ln f_i/∂ln p)); the "
          "exact value re-solves the changed design. The best factor per parameter is kept and the five largest "
          "exact gains are listed.", "",
          f"Current design: J = {base['score_pct']:.2f} %, min_margin_pct = {base['min_margin_pct']:.2f}, "
          f"{base['n_crossings']} crossing(s).", "",
          "| change | J [%] | gain [%] | predicted gain [%] | min_margin_pct | crossings |",
          "|---|---:|---:|---:|---:|---:|"]
    for c in changes:
        L.append(f"| {c['change']} | {c['score_pct']:.2f} | {c['gain_pct']:+.2f} | {c['predicted_gain_pct']:+.2f} | "
                 f"{c['min_margin_pct']:.2f} | {c['n_crossings']} |")
    if base["n_crossings"] and all(c["n_crossings"] >= base["n_crossings"] for c in changes):
        L += ["", "No single change of ±25 % removes a crossing: the crossing modes sit inside the speed band of "
              "their order; moving them out needs a larger redesign (see the sweep)."]
    L += ["", "![margin changes](margin_changes.png)", ""]
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("design", help="design TOML file or bundled name (rdu1)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--rpm", default=None, help="rotor speed range RPM_LO:RPM_HI (default: 30–120 rpm cadence)")
    ap.add_argument("--tolerances", default=None, help="tolerance TOML file (docs/sweeps.md)")
    ap.add_argument("--samples", type=int, default=None, help="Monte Carlo base sample size N (power of two)")
    ap.add_argument("--band-pct", type=float, default=None, help="'near an order' band [%%] (default 5)")
    a = ap.parse_args(argv)
    try:
        path = build_report(a.design, a.out, a.rpm, a.tolerances, a.samples, a.band_pct)
    except tj.InputError as exc:
        print(f"sensitivity_report: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
