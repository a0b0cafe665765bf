"""`torsion-jax import`: parse the options, call the library, write the outputs."""

from __future__ import annotations

from ..importer import import_export


def run_import(args) -> str:
    """`torsion-jax import DATA --channel COLUMN=DOF:UNIT… --torque NM --rpm RPM --out RUN.json`."""
    path = import_export(
        args.data,
        args.channel,
        motor_torque_Nm=args.torque,
        rotor_speed_rpm=args.rpm,
        out=args.out,
        design=args.design,
        sample_rate_hz=args.sample_rate,
        time_column=args.time_column,
        data_format=args.format,
        unit_under_test=args.unit_under_test,
        sensor_models=args.sensor_model or (),
        anti_alias_filter=args.anti_alias_filter,
    )
    from ..measurement import read_measurement

    m = read_measurement(path)
    chans = ", ".join(f"{c.name} ({c.dof}, mean {m.channel(c.name).mean():.4g} {c.unit})" for c in m.channels)
    return f"import: {m.n_samples} samples at {m.sample_rate_hz:g} Hz ({m.duration_s:g} s), {chans} -> {path}"

