"""Benchmark: the full diagnosis of the bundled RDU-1 campaign, cold, warm in the process and warm from the cache,
with the compilations counted and the time split by stage.

Three diagnoses of the same campaign, in two fresh processes that share one new, empty persistent compilation cache:

- **cold**: the first diagnosis of the first process (nothing compiled, nothing cached);
- **warm-process**: a second diagnosis in that process, of new measurement objects read again from the files (the
  same shapes: it should compile nothing);
- **warm-cache**: the first diagnosis of a second process, which finds every program in the persistent cache that
  the first process filled (it should compile nothing either; what it pays is tracing, lowering and loading).

Compilations are counted with `jax.monitoring`: every program that reaches XLA emits
`/jax/core/compile/backend_compile_duration` (a compilation or a persistent-cache load) and a load also emits
`/jax/compilation_cache/cache_hits`; so compiled = programs − hits. A program name compiled more than once in one
diagnosis is listed (the aim is each program once). The stage split is the diagnosis's own `timing` (baseline, each
step's screening, cross-validation, simulated check, full fit, refinement, estimates), with the compilations that
fell inside each stage.

    .venv/bin/python studies/bench_diagnose.py                 # RDU-1, about 10 min on this machine
    .venv/bin/python studies/bench_diagnose.py --campaign tests/data/calibration/none --runs light_load rated

The last line is `ratio: N` with N = 90 s / cold wall time (the issue's aim: RDU-1 under 90 s cold; above 1 the aim
is met). The cache's and the process's gains are printed above it as cold / warm ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

AIM_COLD_S = 90.0


def _child(args):
    """One process: enable the cache at `args.cache`, diagnose `args.repeat` times, write the figures as JSON."""
    from jax._src import monitoring

    os.environ["TORSION_JAX_CACHE_DIR"] = args.cache
    os.environ.pop("TORSION_JAX_NO_CACHE", None)
    import torsion_jax as tj
    from torsion_jax.jaxcache import enable_persistent_cache

    if enable_persistent_cache() is None:  # the parent removed JAX_COMPILATION_CACHE_DIR, so this cannot happen
        raise SystemExit(f"{args.cache}: the persistent compilation cache could not be enabled there")
    from torsion_jax.diagnose import diagnose
    from torsion_jax.measurement import read_measurement

    events: list[tuple[float, str, str, float]] = []  # (time, kind, name, seconds)

    def on_duration(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append((time.time(), "program", kw.get("fun_name", "?"), float(duration)))

    def on_event(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            events.append((time.time(), "hit", "", 0.0))

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)

    files = _campaign_files(args)
    model = tj.load_design(args.design)
    out = []
    for _ in range(args.repeat):
        meas = [read_measurement(p) for p in files]  # new objects each time: nothing reused but the programs
        n0 = len(events)
        t0 = time.time()
        d = diagnose(model, meas)
        wall = time.time() - t0
        mine = events[n0:]
        programs = [e for e in mine if e[1] == "program"]
        hits = sum(e[1] == "hit" for e in mine)
        names = Counter(e[2] for e in programs)
        name_s = Counter()
        for e in programs:
            name_s[e[2]] += e[3]
        # stage boundaries: the diagnosis's timing dict is in stage order and each stage ends where the next begins
        stages, edge = [], t0
        for key, secs in d.timing.items():
            if key == "total":
                continue
            stages.append((key, edge, edge + secs))
            edge += secs
        per_stage = []
        for key, a, b in stages:
            inside = [e for e in programs if a <= e[0] < b]
            per_stage.append({"stage": key, "seconds": b - a, "programs": len(inside),
                              "program_seconds": sum(e[3] for e in inside)})
        out.append({
            "wall_s": wall, "programs": len(programs), "cache_hits": hits, "compiled": len(programs) - hits,
            "program_seconds": sum(e[3] for e in programs),
            "repeated_names": {k: v for k, v in names.items() if v > 1},
            "top_seconds": [[k, names[k], v] for k, v in name_s.most_common(12)],
            "stages": per_stage,
            "accepted": [f"{f.cause}/{f.location}" for f in d.search.accepted] if d.search else [],
        })
    Path(args.child_json).write_text(json.dumps(out, indent=1))


def _campaign_files(args) -> list[Path]:
    """The campaign's measurement sidecars, or one sentence and exit status 2."""
    if args.campaign:
        folder = Path(args.campaign)
    else:
        import torsion_jax as tj

        folder = tj.bundled_path("rdu1/campaign")
    files = sorted(folder.glob("*.json")) if folder.is_dir() else []
    if args.runs:
        files = [p for p in files if p.stem in set(args.runs)]
    if not files:
        print(f"{folder}: no measurement sidecar" + (f" named {' or '.join(args.runs)}" if args.runs else "")
              + "; expected a campaign folder of *.json measurements", file=sys.stderr)
        raise SystemExit(2)
    return files


def _run_child(argv, cache, repeat, json_path):
    cmd = [sys.executable, __file__, "--child", "--cache", cache, "--repeat", str(repeat),
           "--child-json", json_path] + argv
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    rc = subprocess.run(cmd, env=env).returncode
    if rc != 0:  # the child said why on its standard error
        raise SystemExit(rc)
    return json.loads(Path(json_path).read_text())


def _show(label, r):
    print(f"{label:>13}: {r['wall_s']:7.1f} s   programs {r['programs']:4d} (compiled {r['compiled']:4d}, "
          f"from the cache {r['cache_hits']:4d}), {r['program_seconds']:6.1f} s in XLA compile/load")
    if r["repeated_names"]:
        top = sorted(r["repeated_names"].items(), key=lambda kv: -kv[1])[:6]
        print(f"{'':>15}program names seen more than once: " + ", ".join(f"{k} ×{v}" for k, v in top)
              + (" …" if len(r["repeated_names"]) > 6 else ""))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--campaign", help="campaign folder (default: the bundled RDU-1 campaign)")
    ap.add_argument("--design", default="rdu1")
    ap.add_argument("--runs", nargs="*", help="file stems to use (default: all)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--child-json", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args)
        return
    _campaign_files(args)
    argv = []
    if args.campaign:
        argv += ["--campaign", args.campaign]
    if args.runs:
        argv += ["--runs", *args.runs]
    argv += ["--design", args.design]
    with tempfile.TemporaryDirectory(prefix="tj-bench-cache-") as tmp:
        cache = str(Path(tmp) / "jax")
        first = _run_child(argv, cache, 2, str(Path(tmp) / "a.json"))
        n_files = sum(1 for _ in Path(cache).glob("*")) if Path(cache).exists() else 0
        second = _run_child(argv, cache, 1, str(Path(tmp) / "b.json"))
    cold, warm_proc, warm_cache = first[0], first[1], second[0]
    print(f"campaign: {args.campaign or 'bundled rdu1/campaign'}; accepted: {', '.join(cold['accepted']) or 'nothing'}")
    if not (cold["accepted"] == warm_proc["accepted"] == warm_cache["accepted"]):
        print(f"  the three diagnoses differ: {warm_proc['accepted']} / {warm_cache['accepted']}")
    _show("cold", cold)
    print(f"{'':>15}the programs taking longest to compile, cold (name ×count: seconds): "
          + ", ".join(f"{k} ×{n}: {v:.1f}" for k, n, v in cold["top_seconds"]))
    _show("warm-process", warm_proc)
    _show("warm-cache", warm_cache)
    print(f"persistent cache after the first process: {n_files} entries")
    print("time split by stage [s] (programs reaching XLA in the stage, their compile/load seconds):")
    print(f"  {'stage':>26} | {'cold':>22} | {'warm-process':>22} | {'warm-cache':>22}")
    for i, st in enumerate(cold["stages"]):
        cells = []
        for r in (cold, warm_proc, warm_cache):
            s = r["stages"][i] if i < len(r["stages"]) else None
            cells.append(f"{s['seconds']:7.1f} ({s['programs']:3d}, {s['program_seconds']:5.1f})" if s else "")
        print(f"  {st['stage']:>26} | {cells[0]:>22} | {cells[1]:>22} | {cells[2]:>22}")
    print(f"cold / warm-process: {cold['wall_s'] / warm_proc['wall_s']:.2f}; "
          f"cold / warm-cache: {cold['wall_s'] / warm_cache['wall_s']:.2f}")
    print(f"cold wall time {cold['wall_s']:.1f} s (aim {AIM_COLD_S:.0f} s)")
    print(f"ratio: {AIM_COLD_S / cold['wall_s']:.2f}")


if __name__ == "__main__":
    main()
