"""Accuracy of the diagnosis on labelled campaigns: a confusion table, exact / missed / false causes, time per campaign.

    python studies/bench_diagnose_accuracy.py CALIBRATION_DIR [--design rdu1] [--units none motor_torque_ripple …]
                                              [--seconds S] [--synthetic-seeds 1 2 3] [--rerecord HZ]
                                              [--benches encoder lowpass] [--bench-seeds 1 2 3] [--json OUT.json]

CALIBRATION_DIR holds one folder per labelled unit: its steady-run sidecars and a `LABEL.json` whose `expected` lists
the causes a correct diagnosis names, as `[cause, location]` pairs (empty for a golden sample). The repository ships
two units, shortened, in `tests/data/calibration/`. Every unit is diagnosed with the default settings (`--seconds`
keeps only the first S seconds of each record, for a quick look); a campaign is *exact* when the accepted causes
equal the expected ones (cause and location), nothing more. The last line is `ratio: N`, N = exact campaigns / all.
`--rerecord HZ` diagnoses the calibration units as another lab would record them: each steady run resampled to HZ
through a polyphase anti-alias filter, written as CSV and read back (`rerecord`), then cut to `--seconds`.

**Estimates against the truth.** For every accepted cause whose size is known — the calibration units' labels
(`SIZES.json` of CALIBRATION_DIR, else the repository's `tests/data/calibration/SIZES.json`: the sizes the labels
state, as the names of the estimates) and the synthetic campaigns' drawn sizes where the generator's parameter is the
estimate's (`ratio`, `half_clearance_m`, `depth` = half the generator's (c_max − c_min)/c̄) — the bench prints
estimate / truth with its standard error and whether the 95 % interval and 3 standard errors cover the truth, and
the coverage over all of them.

**Margins and power.** Every candidate measured (its last measurement) is listed as *true* (its cause and location
are the campaign's) or *false*, with its margins to the three thresholds of acceptance (likelihood ratio, the
model-error guard's Diebold–Mariano z, the gain in dB; all three > 0: significant): the closest true and false
candidates to the guard are printed, which is how far the guard's level sits from a changed decision on these
campaigns. The power is the fraction of true effects accepted, split into effects alone in their campaign and effects
beside another one.

`--benches encoder lowpass` adds campaigns recorded on other benches (`torsion_jax.synthetic.BENCHES`: encoder
speeds by edge timing at 25,600 Hz, other loads, speed and channel names; vibrometers at 10,240 Hz through a declared
8th-order anti-alias filter): each cause alone and one without effect, per `--bench-seeds` (default 1 2 3;
`--bench-causes` picks campaigns). The table then has a column per bench, with the chain's forms found.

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
import sys
import time
from pathlib import Path

import torsion_jax as tj
from torsion_jax.diagnose import diagnose


def rerecord(m, rate_hz: float, folder: Path, data_format: str = "csv"):
    """The measurement `m` as another lab's recorder would give it (`Measurement.resampled`: a polyphase anti-alias
    filter), written as a sidecar with a `data_format` data file into `folder` and read back (the reader's path)."""
    folder.mkdir(parents=True, exist_ok=True)
    return tj.read_measurement(tj.write_measurement(m.resampled(rate_hz), folder / f"{m.name}.json",
                                                    data_format=data_format))


def _campaign(folder: Path, seconds: float | None, rerecord_hz: float | None = None, tmp: Path | None = None,
              runs=None):
    out = []
    for p in sorted(folder.glob("*.json")):
        if p.name == "LABEL.json" or (runs is not None and p.stem not in runs):
            continue
        m = tj.read_measurement(p)
        if rerecord_hz and m.run == "steady":
            m = rerecord(m, rerecord_hz, tmp / folder.name)
        if seconds and m.run == "steady":  # a ramp keeps its speed range
            n = int(round(seconds * m.sample_rate_hz))
            m = dataclasses.replace(m, data=m.data[:n].copy())
        out.append(m)
    return out


# (name, effects): effects as (cause, location[, form]); the location of the stiffness variation alternates with the
# seed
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
    causes = sorted({c for r in rows for c, _ in r["expected"]}
                    | {c for r in rows for c, _ in r["accepted"]} | {"none"})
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
           " " * w0 + "".join(f"{c:>{w}}" for c, w in zip(causes, widths, strict=True))]
    for true, cnt in table.items():
        out.append(f"{true:<{w0}}" + "".join(f"{cnt[c]:>{w}}" for c, w in zip(causes, widths, strict=True)))
    return "\n".join(out)


def _synthetic_sizes(effects) -> dict:
    """{(cause, location): {estimate name: (size, about)}} of a synthetic campaign's drawn effects, where the
    generator's parameter is the estimate's (`torsion_jax.synthetic.add_effect`)."""
    out = {}
    for e in effects:
        p = e["parameters"]
        key = (e["cause"], e["location"])
        if e["cause"] == "parameter_error":
            out[key] = {"ratio": (p["ratio"], False)}
        elif e["cause"] == "gear_backlash":
            out[key] = {"half_clearance_m": (p["half_clearance_m"], False)}
        elif e["cause"] == "mesh_stiffness_variation":
            out[key] = {"depth": (0.5 * p["depth"], False)}  # ± about the mean: half the step
    return out


def margin_rows(unit: str, findings, expected, accepted) -> list[dict]:
    """Each measured candidate of a campaign: true (cause and location expected) or false, accepted or not, its
    margins to the thresholds (`Finding.as_json()['margins']`)."""
    rows = []
    for f in findings:
        j = f.as_json()
        m = j["margins"]
        rows.append(dict(unit=unit, cause=f.cause, location=f.location, true=(f.cause, f.location) in expected,
                         accepted=(f.cause, f.location) in accepted, step=f.step,
                         lr=m["likelihood_ratio"], dm=m["dm_z"], size=m["size_db2"], gain_db=j["gain_db"],
                         size_db2=j["size_db2_per_series"], dm_z=j["dm_z"], dm_threshold=j["dm_threshold"]))
    return rows


def margin_report(rows: list[dict], campaigns: list[dict]) -> str:
    """The candidates nearest the model-error guard (true ones that pass the likelihood-ratio test, false ones that
    pass it too), and the power alone / beside another effect."""
    out = ["margins to the model-error guard (dm_z − level) of the candidates that pass the likelihood-ratio test "
           "(true: the campaign's cause; * accepted)"]
    passing = sorted((r for r in rows if r["lr"] > 0), key=lambda r: (not r["true"], r["dm"]))
    for r in passing:
        out.append(f"  {'true ' if r['true'] else 'false'}{'*' if r['accepted'] else ' '} {r['unit']:<36} "
                   f"{r['cause']} {r['location']:<10} step {r['step']}  dm_z {r['dm_z']:.2f} (level "
                   f"{r['dm_threshold']:.2f}, margin {r['dm']:+.2f})  LR margin {r['lr']:+.1f}  size "
                   f"{r['size_db2']:.0f} dB² per series (margin {r['size']:+.0f}; gain {r['gain_db']:.3f} dB)")
    t = [r["dm"] for r in passing if r["true"]]
    f = [r["dm"] for r in passing if not r["true"]]
    out.append(f"closest true candidate to the guard: margin {min(t):+.2f}" if t else "no true candidate passes")
    out.append(f"closest false candidate to the guard: margin {max(f):+.2f}" if f
               else "no false candidate passes the likelihood-ratio test")
    alone = [c for c in campaigns if len(c["expected"]) == 1]
    beside = [c for c in campaigns if len(c["expected"]) > 1]

    def power(cs):
        n = sum(len(c["expected"]) for c in cs)
        k = sum(len(set(map(tuple, c["expected"])) & set(map(tuple, c["accepted"]))) for c in cs)
        return f"{k}/{n}" + (f" = {k / n:.2f}" if n else "")

    out.append(f"power: effects alone {power(alone)}, effects beside another {power(beside)}")
    return "\n".join(out)


def estimate_rows(accepted, sizes: dict) -> list[dict]:
    """estimate / truth of each accepted cause's estimates that `sizes` ({(cause, location): {name: (size, about)}})
    knows."""
    rows = []
    for f in accepted:
        known = sizes.get((f.cause, f.location), {})
        for e in f.estimates or []:
            if e["name"] not in known:
                continue
            truth, about = known[e["name"]]
            se = e["std_error"]
            lo, hi = e["interval_95"]
            rows.append(dict(cause=f.cause, location=f.location, name=e["name"], value=e["value"], std_error=se,
                             truth=truth, about=about, ratio=e["value"] / truth, in_95=bool(lo <= truth <= hi),
                             within_3se=bool(se is not None and abs(e["value"] - truth) <= 3 * se)))
    return rows


def _synthetic_campaigns(seeds, root: Path):
    """(name, measurements, design model, expected, sizes) of the synthetic set, made in `root`."""
    from torsion_jax.measurement import resolve_design_for
    from torsion_jax.synthetic import make_campaign

    for seed in seeds:
        mesh = "mesh1" if seed % 2 else "mesh2"
        for name, effects in SYNTHETIC:
            eff = [tuple(x.format(mesh=mesh) for x in e) for e in effects]
            truth = make_campaign(root / f"{name.replace(' ', '_')}-{seed}", eff, seed=seed, duration_s=2.0)
            meas = [tj.read_measurement(p) for p in truth["sidecars"]]
            yield (f"{name} (seed {seed})", meas, resolve_design_for(meas, None), {(e[0], e[1]) for e in eff},
                   _synthetic_sizes(truth["effects"]))


# the campaigns of `--benches`: each cause alone (the default forms) and one without effect, per seed
BENCH_CAMPAIGNS = (
    ("none", ()),
    ("parameter_error", (("parameter_error", "stiffness.driveshaft"),)),
    ("motor_torque_ripple", (("motor_torque_ripple", "motor"),)),
    ("gear_backlash", (("gear_backlash", "{mesh}"),)),
    ("mesh_stiffness_variation", (("mesh_stiffness_variation", "{mesh}"),)),
    ("freewheel_nonlinear_stiffness", (("freewheel_nonlinear_stiffness", "freewheel"),)),
)


def _bench_campaigns(benches, seeds, causes, root: Path):
    """(name, measurements, design model, expected, sizes, bench) of the campaigns recorded on each bench of
    `synthetic.BENCHES` named in `benches` (`synthetic.make_bench_campaign`), made in `root`."""
    from torsion_jax.measurement import resolve_design_for
    from torsion_jax.synthetic import make_bench_campaign

    for bench in benches:
        for seed in seeds:
            mesh = "mesh1" if seed % 2 else "mesh2"
            for name, effects in BENCH_CAMPAIGNS:
                if causes and name not in causes:
                    continue
                eff = [tuple(x.format(mesh=mesh) for x in e) for e in effects]
                truth = make_bench_campaign(root / f"{bench}-{name}-{seed}", bench, eff, seed=seed)
                meas = [tj.read_measurement(p) for p in truth["sidecars"]]
                yield (f"{name} (seed {seed})", meas, resolve_design_for(meas, None), {(e[0], e[1]) for e in eff},
                       _synthetic_sizes(truth["effects"]), bench)


def bench_table(rows) -> str:
    """Per bench: campaigns, exact, missed and false causes, and the chain's forms found (a column per bench)."""
    benches = []
    for r in rows:
        if r["bench"] not in benches:
            benches.append(r["bench"])
    lines = ["| | " + " | ".join(benches) + " |", "| --- |" + " --- |" * len(benches)]
    def col(fn):
        return " | ".join(str(fn([r for r in rows if r["bench"] == b])) for b in benches)
    lines.append("| campaigns | " + col(len) + " |")
    lines.append("| exact | " + col(lambda rs: sum(r["exact"] for r in rs)) + " |")
    lines.append("| missed causes | " + col(lambda rs: sum(len(r["missed"]) for r in rs)) + " |")
    lines.append("| false causes | " + col(lambda rs: sum(len(r["false"]) for r in rs)) + " |")
    def forms(rs):
        out = {}
        for r in rs:
            for ch, f in r["chain_forms"].items():
                out.setdefault(ch, {}).setdefault(f, 0)
                out[ch][f] += 1
        return "; ".join(f"{ch}: " + ", ".join(f"{f} {n}" for f, n in fs.items()) for ch, fs in out.items())
    lines.append("| chain forms (channel: form × campaigns) | " + col(forms) + " |")
    lines.append("| mean s per campaign | " + col(lambda rs: round(sum(r["seconds"] for r in rs) / max(len(rs), 1)))
                 + " |")
    return "\n".join(lines)



def _bad_input(msg: str):
    """One sentence on standard error and exit status 2 (bad input), nothing run."""
    print(msg, file=sys.stderr)
    raise SystemExit(2)

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("calibration")
    ap.add_argument("--design", default="rdu1")
    ap.add_argument("--units", nargs="*", default=None)
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--synthetic-seeds", type=int, nargs="*", default=())
    ap.add_argument("--rerecord", type=float, default=None, metavar="HZ",
                    help="re-record each calibration unit's steady runs at HZ as CSV (another lab's bench)")
    ap.add_argument("--benches", nargs="*", default=(), metavar="BENCH",
                    help="add campaigns recorded on these benches of torsion_jax.synthetic.BENCHES (encoder, "
                         "lowpass, reference): each cause and none, per --bench-seeds")
    ap.add_argument("--bench-seeds", type=int, nargs="*", default=(1, 2, 3))
    ap.add_argument("--bench-causes", nargs="*", default=(), help="only these campaigns of BENCH_CAMPAIGNS")
    ap.add_argument("--runs", nargs="*", default=None, metavar="STEM",
                    help="only these measurements of each unit (sidecar stems, e.g. runup_high_load runup_low_load)")
    ap.add_argument("--ramps", choices=("auto", "use", "skip"), default="auto",
                    help="the diagnosis's ramps option (auto: run-ups used where a unit has no steady run)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    root = Path(args.calibration)
    import tempfile

    rec_tmp = Path(tempfile.mkdtemp(prefix="rerecord-"))
    if not root.is_dir():
        _bad_input(f"{root}: no such folder; expected the calibration folder (one sub-folder per unit with its "
                   "LABEL.json)")
    units = args.units if args.units is not None else sorted(
        p.name for p in root.iterdir() if (p / "LABEL.json").exists())
    missing = [u for u in units if not (root / u / "LABEL.json").exists()]
    if missing:
        known = sorted(p.name for p in root.iterdir() if (p / "LABEL.json").exists())
        _bad_input(f"--units {' '.join(missing)}: no such unit in {root}; expected one of {', '.join(known)}")
    model = tj.load_design(args.design)

    sizes_file = root / "SIZES.json"
    if not sizes_file.exists():
        sizes_file = Path(__file__).resolve().parents[1] / "tests" / "data" / "calibration" / "SIZES.json"
    label_sizes = json.loads(sizes_file.read_text())["units"] if sizes_file.exists() else {}

    def campaigns():
        for unit in units:
            label = json.loads((root / unit / "LABEL.json").read_text())
            expected = {tuple(e) for e in label["expected"]}
            sizes = {k: {n: tuple(v) for n, v in label_sizes.get(unit, {}).items()} for k in expected}
            meas = _campaign(root / unit, args.seconds, args.rerecord, rec_tmp, args.runs)
            yield (unit, meas, model, expected, sizes,
                   ("calibration" if args.rerecord is None else f"calibration {args.rerecord:g} Hz")
                   + ("" if args.runs is None else " (" + " + ".join(args.runs) + ")"))
        if args.synthetic_seeds:
            import tempfile

            with tempfile.TemporaryDirectory() as tmp:
                for c in _synthetic_campaigns(args.synthetic_seeds, Path(tmp)):
                    yield c + ("synthetic reference",)
        if args.benches:
            import tempfile

            with tempfile.TemporaryDirectory() as tmp:
                yield from _bench_campaigns(args.benches, args.bench_seeds, args.bench_causes, Path(tmp))

    rows, est_rows, mrows = [], [], []
    for unit, meas, design, expected, sizes, bench in campaigns():
        t0 = time.perf_counter()
        d = diagnose(design, meas, ramps=args.ramps)
        wall = time.perf_counter() - t0
        accepted = [(f.cause, f.location) for f in d.search.accepted]
        acc = set(accepted)
        row = dict(unit=unit, expected=sorted(expected), accepted=accepted, exact=acc == expected,
                   missed=sorted(expected - acc), false=sorted(acc - expected), seconds=round(wall, 1),
                   misfit_db=[round(d.baseline_misfit_db, 2), round(d.final_misfit_db, 2)],
                   findings=[f.as_json() for f in d.search.findings], bench=bench,
                   chain_forms={ch: cc.form for i in d.infos
                                for ch, cc in zip(i.channels, i.spectra.chain or (), strict=False)},
                   forms_not_tested={ch: cc.not_tested for i in d.infos
                                     for ch, cc in zip(i.channels, i.spectra.chain or (), strict=False)
                                     if cc.not_tested})
        row["estimates"] = estimate_rows(d.search.accepted, sizes)
        est_rows += [dict(unit=unit) | r for r in row["estimates"]]
        mrows += margin_rows(unit, d.search.findings, expected, acc)
        rows.append(row)
        print(f"[{bench}] {unit:<36} expected {sorted(expected)}  accepted {accepted}  "
              f"{'EXACT' if row['exact'] else ''}"
              f"  ({wall:.0f} s, misfit {row['misfit_db'][0]} → {row['misfit_db'][1]} dB)", flush=True)
    print("\n" + confusion_table(rows))
    print("\n" + bench_table(rows))
    n_exact = sum(r["exact"] for r in rows)
    n_missed = sum(len(r["missed"]) for r in rows)
    n_false = sum(len(r["false"]) for r in rows)
    mean_t = sum(r["seconds"] for r in rows) / max(len(rows), 1)
    print(f"\ncampaigns {len(rows)}, exact {n_exact}, missed causes {n_missed}, false causes {n_false}, "
          f"mean time per campaign {mean_t:.0f} s")
    print("\n" + margin_report(mrows, rows))
    if est_rows:
        print("\nestimates of accepted causes whose size is known (estimate / truth; 95 % interval and 3 SE cover it?)")
        for r in est_rows:
            se = "—" if r["std_error"] is None else f"{r['std_error']:.3g}"
            about = " (about)" if r["about"] else ""
            print(f"  {r['unit']:<36} {r['name']:<26} {r['value']:.4g} ± {se} / {r['truth']:.4g}{about}"
                  f" = {r['ratio']:.3f}  in 95 %: {'yes' if r['in_95'] else 'no'}  within 3 SE: "
                  f"{'yes' if r['within_3se'] else 'no'}")
        n = len(est_rows)
        print(f"coverage: 95 % intervals {sum(r['in_95'] for r in est_rows)}/{n}, 3 SE "
              f"{sum(r['within_3se'] for r in est_rows)}/{n}, within 15 % "
              f"{sum(abs(r['ratio'] - 1) <= 0.15 for r in est_rows)}/{n}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    print(f"ratio: {n_exact / max(len(rows), 1):.3f}")


if __name__ == "__main__":
    main()
