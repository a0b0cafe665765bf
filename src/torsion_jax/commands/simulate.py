"""`torsion-jax simulate`: parse the options, call the library, write the outputs."""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..simulate import simulate


def _parse_rpm_arg(text: str):
    parts = str(text).split(":")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise InputError(
            f"--rpm {text!r}; expected a rotor speed RPM or a ramp START:END in rpm (positive numbers)."
        ) from None
    if len(vals) not in (1, 2) or not all(math.isfinite(v) and v > 0 for v in vals):
        raise InputError(f"--rpm {text!r}; expected a rotor speed RPM or a ramp START:END in rpm (positive numbers).")
    if len(vals) == 2 and vals[1] == vals[0]:
        raise InputError(f"--rpm {text!r}; expected a ramp with different start and end speeds (or one speed).")
    return vals[0] if len(vals) == 1 else (vals[0], vals[1])


def run_simulate(args) -> str:
    """`torsion-jax simulate DESIGN --torque NM --rpm RPM[:END] --duration S [--seed N] [--sample-rate HZ]
    [--format csv|uff58] --out RUN.json`: validates, simulates, writes the run atomically, returns a summary."""
    from pathlib import Path

    from ..design import load_design
    from ..measurement import write_measurement

    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise InputError(f"--out {args.out!r}; expected a sidecar path ending in .json.")
    if out.exists() and out.is_dir():
        raise InputError(f"--out {args.out!r} is a directory; expected a sidecar path RUN.json.")
    torque = float(args.torque)
    if not (math.isfinite(torque) and torque > 0):
        raise InputError(f"--torque {args.torque!r}; expected a positive motor torque in N m.")
    rpm = _parse_rpm_arg(args.rpm)
    dur = float(args.duration)
    if not (math.isfinite(dur) and 0 < dur <= 600):
        raise InputError(f"--duration {args.duration!r}; expected a record length in seconds, 0 < S ≤ 600.")
    fs = float(getattr(args, "sample_rate", 20480.0))
    if not (math.isfinite(fs) and 0 < fs <= 1e6):
        raise InputError(f"--sample-rate {fs!r}; expected a positive rate in Hz up to 1e6.")
    seed = int(getattr(args, "seed", 0))
    if seed < 0:
        raise InputError(f"--seed {seed!r}; expected a non-negative integer.")
    fmt = getattr(args, "format", "csv") or "csv"
    if fmt not in ("csv", "uff58"):
        raise InputError(f"--format {fmt!r}; expected csv or uff58.")
    model = load_design(args.design)
    bw = float(model.excitation.noise_bandwidth_hz)
    from ..progress import Progress

    bar = Progress("simulate", total=None, unit="run")
    what = f"ramp {rpm[0]:g} -> {rpm[1]:g} rpm" if isinstance(rpm, tuple) else f"{rpm:g} rpm"
    bar.note(f"{model.name}: {torque:g} N m, {what}, {dur:g} s at {fs:g} Hz: solving the transient (diffrax; "
             "a fresh compilation cache adds its compilation, tens of seconds)")
    meas = simulate(model, torque, rpm, dur, sample_rate_hz=fs, seed=seed, name=out.stem)
    bar.note(f"solved in {bar.elapsed_s:.0f} s ({meas.provenance['num_steps']} solver steps); writing {out}")
    bar.close()
    from ..design import resolve_design_path

    meas.design = resolve_design_path(args.design).resolve()
    path = write_measurement(meas, out, data_format=fmt)
    rms = np.sqrt(np.mean((meas.data - meas.data.mean(axis=0)) ** 2, axis=0))
    lines = [
        f"simulated {meas.unit_under_test}: {torque:g} N m, "
        + (f"ramp {rpm[0]:g} -> {rpm[1]:g} rpm" if isinstance(rpm, tuple) else f"{rpm:g} rpm")
        + f", {dur:g} s at {fs:g} Hz (seed {seed}, {meas.provenance['num_steps']} solver steps, "
        f"{meas.provenance['settle_s']:.3f} s settling discarded)",
    ]
    if fs < 2 * bw:
        lines.append(
            f"note: the sample rate {fs:g} Hz is below twice the noise bandwidth {bw:g} Hz "
            "(no anti-alias filter is applied)."
        )
    for c, m, s in zip(meas.channels, meas.data.mean(axis=0), rms, strict=True):
        lines.append(f"  {c.name:<20} mean {m:10.4f} {c.unit}  rms fluctuation {s:.4g} {c.unit}")
    lines.append(f"wrote {path}")
    return "\n".join(lines)

