"""`torsion-jax spectrum`: parse the options, call the library, write the outputs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..spectra import (
    TWIN_SEED,
    TWO_PI,
    campbell,
    default_nperseg,
    format_table7,
    model_lines,
    order_spectrum,
    peaks_json,
    reference_speed_rad_s,
    simulate_side,
    spectrum_of,
    speed_stats,
    table7,
    unpaired,
)


def run_spectrum(args) -> str:
    """`torsion-jax spectrum MEAS.json… [--design D] --out DIR` (docs/formats.md §4).

    Reads and validates every measurement first, then per run and channel: the Welch PSD (`default_nperseg`), the
    peaks with designations, and — when a design is known (`--design`, else the sidecars' `design`) — the simulated
    twin of the run (`spectra.simulate_side`: `simulate.simulate_like`, seed `TWIN_SEED`), its peaks, and the Table 7
    comparison (steady runs). Writes `DIR/spectrum.json`, `DIR/psd.csv` (+ `psd.parquet`) and PNGs atomically;
    returns the printed Table 7.
    """
    from ..outputs import atomic_dir, to_json

    model, meas_list = _read_inputs(args)
    specs = [default_nperseg(m.sample_rate_hz, m.duration_s, where=str(m.path)) for m in meas_list]
    sim_duration = getattr(args, "sim_duration", None)
    runs, figures = [], []
    t7 = dict(comparison=[], unmatched=[], texts=[])
    from ..progress import Progress

    bar = Progress("spectrum", total=len(meas_list), unit="run")
    modes_hz = None
    if model is not None:
        from ..modal import damped_modes, frequencies_hz

        modes_hz = np.asarray(frequencies_hz(model))
    for k, (m, nper) in enumerate(zip(meas_list, specs, strict=True)):
        bar.note(f"run {k + 1}/{len(meas_list)} {m.name}: Welch PSD ({nper} samples per segment) and peaks"
                 + ("; its simulated twin" if model is not None else ""))
        fs = float(m.sample_rate_hz)
        df = fs / nper
        rpm, spread, src = speed_stats(m, model, nper)
        lines = sim_lines = None
        # a ramp's PSD smears every order line: its peaks get no designations (those are in its Campbell data)
        if model is not None and m.run != "ramp":
            from ..model.drive_unit import load_damping

            b = float(load_damping(model, m.motor_torque_Nm, rpm * TWO_PI / 60.0))
            _, zeta = damped_modes(model, b)
            lines = model_lines(model, rpm, df, modes_hz=modes_hz, damping_ratios=zeta, speed_spread_rel=2 * spread)
            sim_lines = model_lines(model, m.mean_rotor_speed_rpm, df, modes_hz=modes_hz, damping_ratios=zeta)
        chans = spectrum_of(m, nper, lines)
        run = dict(
            measurement=m.name,
            run=m.run,
            rotor_speed_rpm=rpm,
            speed_source=src,
            nperseg=nper,
            df_hz=df,
            channels=[dict(name=c.name, peaks=peaks_json(c)) for c in chans],
        )
        sim_chans = sim = None
        if model is not None:
            sim = simulate_side(model, m, sim_duration)
            snper = min(nper, default_nperseg(sim.sample_rate_hz, sim.duration_s, where="simulated run"))
            sim_chans = spectrum_of(sim, snper, sim_lines)
            run["simulated"] = dict(
                source="simulate.simulate_like", seed=TWIN_SEED, duration_s=sim.duration_s, nperseg=snper
            )
            run["simulated"]["channels"] = [dict(name=c.name, peaks=peaks_json(c)) for c in sim_chans]
            if m.run != "ramp":
                _add_table7(t7, m, chans, sim_chans, rpm)
        figures.append((m, chans, sim_chans, sim))
        runs.append(run)
        bar.update(measurement=m.name)
    bar.close()

    obj: dict[str, Any] = {"schema": "torsion-jax/spectrum/1", "runs": runs}
    if model is not None:
        obj["design"] = model.name
        obj["comparison"] = t7["comparison"]
        obj["unmatched"] = t7["unmatched"]
    bar.note(f"writing {args.out} (spectrum.json, psd.csv, PNGs)")
    with atomic_dir(args.out) as tmp:
        from ..outputs import write_text_atomic

        pngs = _write_figures(tmp, figures, model, modes_hz)
        obj["figures"] = pngs
        obj["tables"] = _write_psd_tables(tmp, figures)
        write_text_atomic(tmp / "spectrum.json", to_json(obj))
    head = f"spectrum: {len(meas_list)} run(s) -> {Path(args.out) / 'spectrum.json'}, {len(pngs)} PNG(s)"
    if model is None:
        return head + "\n(no design given: peaks without designations and no Table 7; use --design)"
    return head + "\n\n" + "\n\n".join(t7["texts"]) if t7["texts"] else head


def _add_table7(t7: dict, m, chans, sim_chans, rpm: float) -> None:
    """Pair each channel's measured and simulated peaks (Table 7) into `t7`'s comparison rows, unpaired peaks and
    printed tables."""
    for c, s in zip(chans, sim_chans, strict=True):
        pm, ps = peaks_json(c), peaks_json(s)
        rows = table7(pm, ps)
        m_only, s_only = unpaired(pm, ps, rows)
        for r in rows:
            t7["comparison"].append(dict(measurement=m.name, channel=c.name) | r)
        for side, peaks in (("measured", m_only), ("simulated", s_only)):
            t7["unmatched"].extend(dict(measurement=m.name, channel=c.name, side=side) | p for p in peaks)
        title = f"{m.name} / {c.name} (rotor {rpm:.1f} rpm)"
        t7["texts"].append(format_table7(rows, title, m_only, s_only))


def _read_inputs(args):
    """(design model or None, measurements), every sidecar read and validated before anything is computed; the
    design from `--design`, else the sidecars' `design` (found before their data are read: its DOFs are what a
    channel may name)."""
    from ..measurement import read_measurement, resolve_design_for

    paths = [Path(p) for p in args.measurements]
    if not paths:
        raise InputError("no measurement given; expected one or more MEAS.json sidecars.")
    design_arg = getattr(args, "design", None)
    model = None
    meas_list = []
    if design_arg is not None:
        model = resolve_design_for([], design_arg)
    else:  # the sidecars' design, found before their data are read: its DOFs are what a channel may name
        from types import SimpleNamespace

        from ..measurement import sidecar_design

        named = [SimpleNamespace(path=p, design=sidecar_design(p)) for p in paths]
        if any(n.design is not None for n in named):
            model = resolve_design_for(named, None)
    from ..model.drive_unit import dof_names

    dofs = dof_names(model) if model is not None else None
    for p in paths:
        meas_list.append(read_measurement(p, dofs=dofs))
    names = [m.name for m in meas_list]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(
            f"{paths[names.index(dup)]}: two measurements are named {dup!r}; expected distinct sidecar names."
        )
    return model, meas_list


def _write_psd_tables(tmp: Path, figures) -> list[str]:
    """The PSDs the figures plot, as the tidy table `psd.csv` (+ `psd.parquet`): `tables.write_psd_table`."""
    from ..tables import psd_rows, write_psd_table

    rows = []
    for m, chans, sim_chans, _ in figures:
        for j, c in enumerate(chans):
            rows += psd_rows(m.name, c.name, "psd_measured", c.f, c.P)
            if sim_chans is not None:
                s = sim_chans[j]
                rows += psd_rows(m.name, c.name, "psd_design_model", s.f, s.P)
    return write_psd_table(tmp, rows)


def _write_figures(tmp: Path, figures, model, modes_hz) -> list[str]:
    from ..report import spectra as rep

    names = []
    for m, chans, sim_chans, sim in figures:
        for j, c in enumerate(chans):
            s = sim_chans[j] if sim_chans is not None else None
            fn = f"psd_{m.name}_{c.name}.png"
            rep.psd_overlay(tmp / fn, c, s, title=f"{m.name}: {c.name}")
            names.append(fn)
        if m.run == "ramp":
            for c in m.channels:
                cb = campbell(m, c.name, model, modes_hz=modes_hz)
                fn = f"campbell_{m.name}_{c.name}.png"
                unit = "(rad/s)²/Hz" if c.quantity == "angular_velocity" else "rad²/Hz"
                rep.campbell_png(tmp / fn, cb, title=f"{m.name}: {c.name} (measured)", unit=unit)
                names.append(fn)
                if sim is not None and c.name in sim.channel_names:
                    cb = campbell(sim, c.name, model, modes_hz=modes_hz)
                    fn = f"campbell_{m.name}_{c.name}_simulated.png"
                    rep.campbell_png(tmp / fn, cb, title=f"{m.name}: {c.name} (simulated)", unit=unit)
                    names.append(fn)
        speed, src = reference_speed_rad_s(m, model)
        if speed.min() > 0:
            for j, c in enumerate(m.channels):
                x = m.data[:, j]
                if c.quantity == "angle":
                    x = np.gradient(x, 1.0 / m.sample_rate_hz)
                try:
                    o, Po = order_spectrum(x, m.sample_rate_hz, speed, where=str(m.path))
                except InputError:
                    continue
                fn = f"orders_{m.name}_{c.name}.png"
                lines = []
                if model is not None:
                    from ..model.orders import excitation_orders

                    lines = [(ol.name, ol.order) for ol in excitation_orders(model)]
                rep.order_spectrum_png(
                    tmp / fn, np.asarray(o), np.asarray(Po), lines, title=f"{m.name}: {c.name} ({src})"
                )
                names.append(fn)
    return names

