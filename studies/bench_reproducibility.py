"""Reproducibility of the diagnosis's decisions: the same campaign diagnosed three ways must give the same accepted
causes and every estimate within 1 %.

    python studies/bench_reproducibility.py CAMPAIGN_DIR … [--design D] [--seconds S] [--synthetic-seeds 1 2 3]
                                            [--rel 0.01] [--json OUT.json]

Each campaign (a folder of measurement sidecars, e.g. the bundled RDU-1 campaign, `torsion_jax.bundled_path(
"rdu1/campaign")`, or a calibration unit's folder) is diagnosed

1. in this process, as `torsion-jax diagnose` does (XLA's threading as this process has it);
2. in this process from the measurement chain's start perturbed by 10⁻⁹ (`diagnose(…, start_jitter=1e-9)`);
3. by the command line (`python -m torsion_jax.cli diagnose`) in a process whose XLA runs the other way:
   single-threaded Eigen where this process is multi-threaded, and the reverse.

`--synthetic-seeds` adds, per seed, the synthetic campaigns of `bench_diagnose_accuracy.SYNTHETIC` (2 s records,
written to a temporary folder). A campaign *reproduces* when (2) and (3) accept the causes (1) accepts and every
estimate of (2) and (3) lies within `--rel` of (1)'s. The largest relative difference of each campaign is printed,
with the smallest margin to a threshold of any accepted cause (how near a decision sits to moving). The last line is
`ratio: N`, N = reproduced campaigns / all (1 when every decision holds).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torsion_jax as tj
from torsion_jax.diagnose import diagnose, diagnosis_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_diagnose_accuracy import SYNTHETIC, _campaign  # noqa: E402

SINGLE = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def decision(obj) -> tuple[set, dict]:
    """(accepted (cause, location), {(cause, location, estimate): value}) of a diagnosis.json object."""
    acc = {(a["cause"], a["location"]) for a in obj["accepted"]}
    est = {(a["cause"], a["location"], e["name"]): e["value"] for a in obj["accepted"] for e in a["estimates"]}
    return acc, est


def compare(a, b) -> tuple[bool, float, str]:
    """(same accepted causes and estimate names, the largest relative difference of the estimates, its estimate)."""
    (acc_a, est_a), (acc_b, est_b) = a, b
    if acc_a != acc_b or set(est_a) != set(est_b):
        return False, float("inf"), ""
    rel = {k: abs(est_b[k] - v) / max(abs(v), 1e-300) for k, v in est_a.items()}
    if not rel:
        return True, 0.0, ""
    k = max(rel, key=rel.get)
    return True, rel[k], f"{k[0]} {k[1]} {k[2]}: {est_a[k]:.4g} / {est_b[k]:.4g}"


def other_threading_env() -> dict:
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    if "multi_thread_eigen=false" in flags:
        env["XLA_FLAGS"] = flags.replace(SINGLE, "").replace("--xla_cpu_multi_thread_eigen=false", "").strip()
    else:
        env["XLA_FLAGS"] = f"{flags} {SINGLE}".strip()
    return env


def via_cli(sidecars: list[Path], design: str, out: Path) -> dict:
    cmd = [sys.executable, "-m", "torsion_jax.cli", "diagnose", "--design", design, *map(str, sidecars),
           "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd, env=other_threading_env(), capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads((out / "diagnosis.json").read_text())


def min_margin(obj) -> float | None:
    """The smallest margin to a threshold (likelihood ratio, guard z, gain in dB) of the accepted causes' findings."""
    acc = decision(obj)[0]
    ms = [min(f["margins"].values()) for f in obj["findings"]
          if (f["cause"], f["location"]) in acc and f["significant"]]
    return min(ms) if ms else None


def write_short(meas, folder: Path) -> list[Path]:
    """The (possibly shortened) measurements written as sidecars for the command line."""
    from torsion_jax.measurement import write_measurement

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for m in meas:
        p = folder / f"{m.name}.json"
        write_measurement(m, p)
        paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaigns", nargs="*")
    ap.add_argument("--design", default="rdu1")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--synthetic-seeds", type=int, nargs="*", default=())
    ap.add_argument("--rel", type=float, default=0.01)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        items = []
        for c in args.campaigns:
            folder = Path(c)
            meas = [m for m in _campaign(folder, args.seconds) if m.run == "steady"]
            items.append((folder.name, meas, args.design))
        for seed in args.synthetic_seeds:
            from torsion_jax.synthetic import make_campaign

            mesh = "mesh1" if seed % 2 else "mesh2"
            for name, effects in SYNTHETIC:
                eff = [tuple(x.format(mesh=mesh) for x in e) for e in effects]
                folder = tmp / f"{name.replace(' ', '_')}-{seed}"
                truth = make_campaign(folder, eff, seed=seed, duration_s=2.0)
                items.append((f"{name} (seed {seed})", [tj.read_measurement(p) for p in truth["sidecars"]],
                              str(folder / "design.toml")))
        for i, (name, meas, design) in enumerate(items):
            model = tj.load_design(design)
            t0 = time.perf_counter()
            base = diagnosis_json(diagnose(model, meas))
            jit = diagnosis_json(diagnose(model, meas, start_jitter=1e-9))
            sidecars = write_short(meas, tmp / f"cli-in-{i}")
            cli = via_cli(sidecars, design, tmp / f"cli-out-{i}")
            ok_j, rel_j, worst_j = compare(decision(base), decision(jit))
            ok_c, rel_c, worst_c = compare(decision(base), decision(cli))
            same = ok_j and ok_c and max(rel_j, rel_c) <= args.rel
            row = dict(campaign=name, accepted=sorted(decision(base)[0]), jitter_same_causes=ok_j,
                       jitter_max_rel=rel_j, jitter_worst=worst_j, threading_same_causes=ok_c,
                       threading_max_rel=rel_c, threading_worst=worst_c, reproduces=same,
                       min_margin=min_margin(base), seconds=round(time.perf_counter() - t0, 1),
                       diagnosis=base)
            rows.append(row)
            print(f"{name:<40} accepted {row['accepted']}  1e-9 start: {'same' if ok_j else 'DIFFERENT'} "
                  f"(max rel {rel_j:.2e}, {worst_j})  other threading: {'same' if ok_c else 'DIFFERENT'} "
                  f"(max rel {rel_c:.2e}, {worst_c})  smallest margin {row['min_margin']}  "
                  f"{'REPRODUCES' if same else 'MOVES'}  ({row['seconds']} s)", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    n = sum(r["reproduces"] for r in rows)
    print(f"\ncampaigns {len(rows)}, reproduced {n}")
    print(f"ratio: {n / max(len(rows), 1):.3f}")


if __name__ == "__main__":
    main()
