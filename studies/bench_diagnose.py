"""Benchmark: the full diagnosis of the bundled RDU-1 campaign (4 steady runs + the ramp, which is skipped with a
stated reason), wall time on this machine, and where the time goes (baseline, screening and cross-validation per
step of the loop). The target is 5 minutes on 2 cores; the last line is `ratio: N` with N = 300 s / wall time
(above 1: the target is met).

    .venv/bin/python studies/bench_diagnose.py
"""

from __future__ import annotations

import time

import torsion_jax as tj
from torsion_jax.diagnose import diagnose, summary_text
from torsion_jax.measurement import read_measurement


def main():
    folder = tj.bundled_path("rdu1/campaign")
    meas = [read_measurement(p) for p in sorted(folder.glob("*.json"))]
    model = tj.load_design("rdu1")
    t0 = time.time()
    d = diagnose(model, meas, log=lambda m: print("  " + m, flush=True))
    wall = time.time() - t0
    print(summary_text(d))
    print("time per phase [s]:")
    for k, v in d.timing.items():
        print(f"  {k:>20}: {v:8.1f}")
    per = {}
    for f in d.search.findings:
        per.setdefault(f.step, []).append(f"{f.cause}/{f.location}")
    for step, names in sorted(per.items()):
        print(f"  step {step} cross-validated: {', '.join(names)}")
    print(f"wall time: {wall:.1f} s (target 300 s)")
    print(f"ratio: {300.0 / wall:.2f}")


if __name__ == "__main__":
    main()
