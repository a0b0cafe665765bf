"""Accuracy of the diagnosis on labelled campaigns: a confusion table, exact / missed / false causes, time per campaign.

    python studies/bench_diagnose_accuracy.py CALIBRATION_DIR [--design rdu1] [--units none motor_torque_ripple …]
                                              [--seconds S] [--json OUT.json]

CALIBRATION_DIR holds one folder per labelled unit: its steady-run sidecars and a `LABEL.json` whose `expected` lists
the causes a correct diagnosis names, as `[cause, location]` pairs (empty for a golden sample). The repository ships
two units, shortened, in `tests/data/calibration/`. Every unit is diagnosed with the default settings (`--seconds`
keeps only the first S seconds of each record, for a quick look); a campaign is *exact* when the accepted causes
equal the expected ones (cause and location), nothing more. The last line is `ratio: N`, N = exact campaigns / all.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("calibration")
    ap.add_argument("--design", default="rdu1")
    ap.add_argument("--units", nargs="*", default=None)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    root = Path(args.calibration)
    units = args.units or sorted(p.name for p in root.iterdir() if (p / "LABEL.json").exists())
    model = tj.load_design(args.design)
    rows = []
    for unit in units:
        label = json.loads((root / unit / "LABEL.json").read_text())
        expected = {tuple(e) for e in label["expected"]}
        t0 = time.perf_counter()
        d = diagnose(model, _campaign(root / unit, args.seconds))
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
    # confusion table: true cause (row) × accepted cause (column)
    causes = sorted({c for r in rows for c, _ in r["expected"]} | {c for r in rows for c, _ in r["accepted"]} | {"none"})
    print("\nconfusion (rows: true causes of the unit, 'none' for a golden sample; columns: accepted causes)")
    print(f"{'':<32}" + "".join(f"{c[:14]:>16}" for c in causes))
    for r in rows:
        true = ",".join(c for c, _ in r["expected"]) or "none"
        cnt = {c: 0 for c in causes}
        for c, _ in r["accepted"]:
            cnt[c] += 1
        if not r["accepted"]:
            cnt["none"] += 1
        print(f"{true[:32]:<32}" + "".join(f"{cnt[c]:>16}" for c in causes))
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
