"""Write the hidden-effect campaigns of the diagnosis tests to a folder (default `tests/data/synthetic/`).

Each case is a folder with `design.toml` (the perturbed unit, without the effect), three steady runs (rated 4 N m,
part load 1 N m, light load 0.03 N m at 1680 rpm; rotor_speed and driveshaft_speed) and `truth.txt`. The test
suite makes the same campaigns itself (session fixture); this script is for inspection and for running
`torsion-jax diagnose` on them by hand:

    .venv/bin/python studies/make_synthetic_campaigns.py --out /tmp/synthetic
    torsion-jax diagnose /tmp/synthetic/gear_backlash-mesh1 --out /tmp/diag-backlash
"""

from __future__ import annotations

import argparse
import time

from torsion_jax.synthetic import make_campaign

CASES = {
    "no_effect": [],
    "parameter_error-stiffness.chain": [("parameter_error", "stiffness.chain")],
    "motor_torque_ripple-motor": [("motor_torque_ripple", "motor")],
    "gear_backlash-mesh1": [("gear_backlash", "mesh1")],
    "mesh_stiffness_variation-mesh1": [("mesh_stiffness_variation", "mesh1")],
    "freewheel_nonlinear_stiffness-freewheel": [("freewheel_nonlinear_stiffness", "freewheel")],
    "bearing_compliance-mesh1": [("bearing_compliance", "mesh1")],
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="tests/data/synthetic")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--format", choices=("csv", "uff58"), default="uff58")
    ap.add_argument("--only", nargs="*", default=None)
    a = ap.parse_args()
    for name, effects in CASES.items():
        if a.only and name not in a.only:
            continue
        t = time.time()
        try:
            truth = make_campaign(f"{a.out}/{name}", effects, seed=a.seed, duration_s=a.duration, data_format=a.format)
        except Exception as exc:  # noqa: BLE001 — e.g. the eMBD extension missing
            print(f"{name}: not made ({exc})")
            continue
        print(f"{name}: {truth['effects']} ({time.time() - t:.1f} s)")


if __name__ == "__main__":
    main()
