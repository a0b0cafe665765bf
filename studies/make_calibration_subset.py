"""Copy the reference-bench calibration units into `tests/data/calibration/`, shortened, for the default test suite.

    python studies/make_calibration_subset.py SOURCE_DIR [--seconds 2] [--units none parameter_error-rotorshaft …]

SOURCE_DIR holds one folder per calibration unit (three steady runs and two run-ups each, `drive-unit-measurement/1`
sidecars with UFF58 data, and a `LABEL.json`). Each steady run keeps its first `--seconds` of samples, each ramp all
of them (its speed range is what it measures) (binary UFF58, doubles: the samples are copied exactly); the sidecar's
`design` reference is dropped (tests name the design) and its notes say what was cut; `LABEL.json` is copied as it
is.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
from pathlib import Path

import torsion_jax as tj
from torsion_jax.measurement import write_measurement

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "calibration"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--units", nargs="*", default=None)
    args = ap.parse_args()
    src = Path(args.source)
    units = args.units or sorted(p.name for p in src.iterdir() if (p / "LABEL.json").exists())
    for unit in units:
        dst = OUT / unit
        dst.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / unit / "LABEL.json", dst / "LABEL.json")
        for side in sorted((src / unit).glob("*.json")):
            if side.name == "LABEL.json":
                continue
            m = tj.read_measurement(side)
            if m.run == "ramp":
                n = m.n_samples
                short = dataclasses.replace(m, design=None, notes=f"{m.notes}; the whole record of the reference bench")
            else:
                n = int(round(args.seconds * m.sample_rate_hz))
                short = dataclasses.replace(
                    m, data=m.data[:n].copy(), design=None,
                    notes=f"{m.notes}; first {args.seconds:g} s of the {m.duration_s:g} s record of the reference bench",
                )
            write_measurement(short, dst / side.name, "uff58", binary=True)
            print(f"{dst / side.name}: {n} samples")
    print(json.dumps({"units": units, "seconds": args.seconds}))


if __name__ == "__main__":
    main()
