"""`torsion-jax sweep`: parse the options, call the library, write the outputs."""

from __future__ import annotations

from pathlib import Path

from ..sweep import maybe_initialize_distributed, parse_operating_points, parse_param_ranges, parse_rpm, sweep


def run_sweep(args) -> str:
    """`torsion-jax sweep` (docs/formats.md): validate, sweep chunk by chunk with a progress bar, write DIR."""
    from ..design import load_design

    maybe_initialize_distributed()
    model = load_design(args.design)
    ranges = parse_param_ranges(args.param, model)
    rpm = parse_rpm(getattr(args, "rpm", None), model)
    ops = parse_operating_points(getattr(args, "op", None))
    show = getattr(args, "progress", None)
    show = True if show is None else show
    path, s = sweep(model, ranges, int(args.samples), method=args.method, seed=int(args.seed), rpm=rpm,
                    chunk=int(args.chunk), out=args.out, operating_points=ops, progress=show)
    best = s.get("best_design") or {}
    lines = [
        f"{s['design']}: {s['designs']} designs ({s['method']}) over {', '.join(r.name for r in ranges)}, "
        f"rotor speed {rpm[0]:.0f}-{rpm[1]:.0f} rpm, {s['devices']} device(s)",
        f"  designs with a Campbell crossing: {100 * s['fraction_with_crossings']:.1f} %",
        f"  best min_margin_pct {best.get('min_margin_pct', float('nan')):.2f} at "
        + ", ".join(f"{r.name}={best.get(r.name, float('nan')):.4g}" for r in ranges),
        f"  wrote {Path(args.out) / str(s['table'])} and {Path(args.out) / 'summary.json'}",
    ]
    return "\n".join(lines)

