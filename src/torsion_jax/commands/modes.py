"""`torsion-jax modes`: the design's eigenfrequencies, damping, dominant element and sensitivities (table or JSON).

Imports only the design and modal layers: no diffrax, no matplotlib (a fast start, docs/performance.md)."""

from __future__ import annotations

from ..design import load_design
from ..labelled import mode_shapes
from ..modal import modal_summary
from ..outputs import to_json


def modes_json(model, s: dict) -> dict:
    """The `torsion-jax/modes/1` object of a `modal_summary` `s` of `model` (docs/formats.md)."""
    obj = {"schema": "torsion-jax/modes/1", "design": s["design"], "rigid_body_modes": s["rigid_body_modes"]}
    obj["modes"] = [
        {k: m[k] for k in ("frequency_hz", "damping_ratio", "dominant_element", "energy_fraction", "sensitivity")}
        | {"damped_frequency_hz": m["damped_frequency_hz"]}
        for m in s["modes"]
    ]
    obj["shape_normalisation"] = "largest |amplitude| of each mode is 1 (dimensionless)"
    for m, shape in zip(obj["modes"], mode_shapes(model), strict=True):
        m["shape"] = shape
    if s["degenerate_pairs"]:
        obj["degenerate_pairs"] = s["degenerate_pairs"]
    return obj


def modes_table(s: dict) -> str:
    """The human-readable table of a `modal_summary`: one line per elastic mode with its three largest sensitivities."""
    lines = [
        f"{s['design']}: {len(s['modes'])} elastic modes, {s['rigid_body_modes']} rigid-body mode(s)",
        f"{'mode':>4} {'f [Hz]':>10} {'zeta':>7}  {'dominant element':<20} {'share':>6}  largest sensitivities d ln f / d ln p",
    ]
    for i, m in enumerate(s["modes"], 1):
        dom = m["dominant_element"]
        top = sorted(m["sensitivity"].items(), key=lambda kv: -abs(kv[1]))[:3]
        tops = ", ".join(f"{k} {v:+.3f}" for k, v in top)
        lines.append(
            f"{i:>4} {m['frequency_hz']:>10.2f} {m['damping_ratio']:>7.4f}  {dom:<20} {m['energy_fraction'][dom]:>6.1%}  {tops}"
        )
    return "\n".join(lines)


def run_modes(args) -> str:
    """`torsion-jax modes DESIGN [--json]`."""
    model = load_design(args.design)
    s = modal_summary(model)
    return to_json(modes_json(model, s)) if args.json else modes_table(s)
