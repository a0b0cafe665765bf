"""`torsion-jax ladder`: parse the options, call the library, write the outputs."""

from __future__ import annotations

from pathlib import Path

from ..ladder import ladder, table7_last


def run_ladder(args) -> str:
    """`torsion-jax ladder DESIGN MEAS.json --out DIR` (docs/formats.md §4)."""
    from ..design import load_design
    from ..measurement import read_measurement
    from ..model.drive_unit import DOFS
    from ..outputs import atomic_dir, to_json

    model = load_design(args.design)
    meas = read_measurement(args.measurement, dofs=DOFS)
    band = getattr(args, "band_hz", None)
    res = ladder(model, meas, band_hz=band)
    rows = table7_last(res, meas)
    obj = {
        "schema": "torsion-jax/ladder/1",
        "measurement": meas.name,
        "design": model.name,
        "operating_point": {"motor_torque_Nm": float(meas.motor_torque_Nm),
                            "rotor_speed_rpm": float(meas.mean_rotor_speed_rpm)},
        "method": "frequency-domain steady-state PSD of each linearised variant (freqresp); misfit as fit.misfit_db",
        "variants": [{k: v[k] for k in ("name", "description", "misfit_db", "modes_hz")} for v in res["variants"]],
        "table7": {"variant": res["variants"][-1]["name"], "rows": rows},
    }
    out = Path(args.out)
    from ..report.ladder import ladder_last_png, ladder_png

    with atomic_dir(out) as tmp:
        (tmp / "ladder.json").write_text(to_json(obj))
        ladder_png(tmp / "ladder.png", res, title=f"{model.name}: model ladder vs {meas.name}")
        ladder_last_png(tmp / "ladder_last.png", res, title=f"{model.name}: variant G vs {meas.name}")
    op = f"{meas.motor_torque_Nm:g} N m, {meas.mean_rotor_speed_rpm:.0f} rpm"
    lines = [f"{model.name} ladder at {op} vs {meas.name}:"]
    for v in res["variants"]:
        n_modes = len(v["modes_hz"])
        lines.append(f"  {v['name']}  misfit {v['misfit_db']:6.2f} dB  {n_modes:3d} modes  {v['description']}")
    lines.append(f"Table 7 ({res['variants'][-1]['name']}): {len(rows)} paired peaks")
    for r in rows[:20]:
        lines.append(f"  {r['channel']:<18} {r['designation']:<32} {r['measured_hz']:9.1f} {r['simulated_hz']:9.1f} "
                     f"{r['deviation_pct']:+7.2f} %")
    lines.append(f"wrote {out / 'ladder.json'}, {out / 'ladder.png'}, {out / 'ladder_last.png'}")
    return "\n".join(lines)

