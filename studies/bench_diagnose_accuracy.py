"""Accuracy of the diagnosis on labelled campaigns: a confusion table, exact / missed / false causes, time per campaign.

    python studies/bench_diagnose_accuracy.py CALIBRATION_DIR [--design rdu1] [--units none motor_torque_ripple …]
                                              [--seconds S] [--synthetic-seeds 1 2 3] [--json OUT.json]

CALIBRATION_DIR holds one folder per labelled unit: its steady-run sidecars and a `LABEL.json` whose `expected` lists
the causes a correct diagnosis names, as `[cause, location]` pairs (empty for a golden sample). The repository ships
two units, shortened, in `tests/data/calibration/`. Every unit is diagnosed with the default settings (`--seconds`
keeps only the first S seconds of each record, for a quick look); a campaign is *exact* when the accepted causes
equal the expected ones (cause and location), nothing more. The last line is `ratio: N`, N = exact campaigns / all.

`--synthetic-seeds` adds, per seed, the hidden-effect campaigns of `SYNTHETIC` made by `torsion_jax.synthetic` (2 s
records, the design perturbed by the seed, sizes drawn from the documented ranges) in laws that differ from the
diagnosis's candidates (`synthetic.FORMS`: a trapezoidal stiffness variation against the tanh-edged rectangle, a
cubic freewheel against the tangent law), a campaign without effect and one with two effects. `--units` with
`--synthetic-seeds` and no calibration units: pass `--units` with no names.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torsion_jax as tj
from torsion_jax.diagnose import diagnose


def _campaign(folder: Path, seconds: float | None):
    out = []
    for p in sorted(folder.glob("*.json")):
        if p.name == "LABEL.json":
            continue
        m = tj.read_measurement(p)
        if seconds:
            n = int(round(seconds * m.sample_rate_hz))
            m = dataclasses.replace(m, data=m.data[:n].copy())
        out.append(m)
    return out


# (name, effects): effects as (cause, location[, form]); the location of the stiffness variation alternates with the seed
SYNTHETIC = (
    ("synthetic no effect", ()),
    ("synthetic msv trapezoid", (("mesh_stiffness_variation", "{mesh}", "trapezoid"),)),
    ("synthetic freewheel cubic", (("freewheel_nonlinear_stiffness", "freewheel", "cubic"),)),
    ("synthetic trapezoid + cubic", (("mesh_stiffness_variation", "{mesh}", "trapezoid"),
                                     ("freewheel_nonlinear_stiffness", "freewheel", "cubic"))),
)


def confusion_table(rows) -> str:
    """True causes (rows: a campaign's expected causes joined by '+', 'none' for a golden sample; campaigns with the
    same truth summed) × accepted causes (columns; 'none': nothing accepted)."""
    causes = sorted({c for r in rows for c, _ in r["expected"]} | {c for r in rows for c, _ in r["accepted"]} | {"none"})
    table: dict[str, dict[str, int]] = {}
    for r in rows:
        true = " + ".join(sorted(c for c, _ in r["expected"])) or "none"
        cnt = table.setdefault(true, {c: 0 for c in causes})
        for c, _ in r["accepted"]:
            cnt[c] += 1
        if not r["accepted"]:
            cnt["none"] += 1
    w0 = max(len(t) for t in table) + 2
    widths = [max(len(c), 4) + 2 for c in causes]
    out = ["confusion (rows: true causes, campaigns with the same truth summed; columns: accepted causes)",
           " " * w0 + "".join(f"{c:>{w}}" for c, w in zip(causes, widths))]
    for true, cnt in table.items():
        out.append(f"{true:<{w0}}" + "".join(f"{cnt[c]:>{w}}" for c, w in zip(causes, widths)))
    return "\n".join(out)


def _synthetic_campaigns(seeds, root: Path):
    """(name, measurements, design model, expected) of the synthetic set, made in `root`."""
    from torsion_jax.measurement import resolve_design_for
    from torsion_jax.synthetic import make_campaign

    for seed in seeds:
        mesh = "mesh1" if seed % 2 else "mesh2"
        for name, effects in SYNTHETIC:
            eff = [tuple(x.format(mesh=mesh) for x in e) for e in effects]
            truth = make_campaign(root / f"{name.replace(' ', '_')}-{seed}", eff, seed=seed, duration_s=2.0)
            meas = [tj.read_measurement(p) for p in truth["sidecars"]]
            yield f"{name} (seed {seed})", meas, resolve_design_for(meas, None), {(e[0], e[1]) for e in eff}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("calibration")
    ap.add_argument("--design", default="rdu1")
    ap.add_argument("--units", nargs="*", default=None)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--synthetic-seeds", type=int, nargs="*", default=())
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    root = Path(args.calibration)
    units = args.units if args.units is not None else sorted(
        p.name for p in root.iterdir() if (p / "LABEL.json").exists())
    model = tj.load_design(args.design)

    def campaigns():
        for unit in units:
            label = json.loads((root / unit / "LABEL.json").read_text())
            yield unit, _campaign(root / unit, args.seconds), model, {tuple(e) for e in label["expected"]}
        if args.synthetic_seeds:
            import tempfile

            with tempfile.TemporaryDirectory() as tmp:
                yield from _synthetic_campaigns(args.synthetic_seeds, Path(tmp))

    rows = []
    for unit, meas, design, expected in campaigns():
        t0 = time.perf_counter()
        d = diagnose(design, meas)
        wall = time.perf_counter() - t0
        accepted = [(f.cause, f.location) for f in d.search.accepted]
        acc = set(accepted)
        row = dict(unit=unit, expected=sorted(expected), accepted=accepted, exact=acc == expected,
                   missed=sorted(expected - acc), false=sorted(acc - expected), seconds=round(wall, 1),
                   misfit_db=[round(d.baseline_misfit_db, 2), round(d.final_misfit_db, 2)],
                   findings=[f.as_json() for f in d.search.findings])
        rows.append(row)
        print(f"{unit:<36} expected {sorted(expected)}  accepted {accepted}  {'EXACT' if row['exact'] else ''}"
              f"  ({wall:.0f} s, misfit {row['misfit_db'][0]} → {row['misfit_db'][1]} dB)", flush=True)
    print("\n" + confusion_table(rows))
    n_exact = sum(r["exact"] for r in rows)
    n_missed = sum(len(r["missed"]) for r in rows)
    n_false = sum(len(r["false"]) for r in rows)
    mean_t = sum(r["seconds"] for r in rows) / max(len(rows), 1)
    print(f"\ncampaigns {len(rows)}, exact {n_exact}, missed causes {n_missed}, false causes {n_false}, "
          f"mean time per campaign {mean_t:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"ratio: {n_exact / max(len(rows), 1):.3f}")


if __name__ == "__main__":
    main()
