"""The model ladder of the paper's Table 6 (§2.8 steps a–f, §5.1, Figures 23–24): one effect added at a time.

| variant | gears | shafts | bearings | freewheel | torque | structure |
| --- | --- | --- | --- | --- | --- | --- |
| A | flexible teeth | rigid | revolute joints | none (rigid) | constant | — |
| B | flexible teeth | rigid | revolute joints | torsional rigidity | constant | — |
| C | flexible teeth | flexible | joints (rigid) | torsional rigidity | constant | — (the 8-DOF model) |
| D | flexible teeth | flexible | flexible (gear-centre lateral DOFs, seats on ground) | rigidity | constant | — |
| E | as D | | | | + EMAG torque ripple | — |
| F | as E | | | | | + test-rig structure (Craig–Bampton) |
| G | as E | | | | | + housing (Craig–Bampton), replacing the test rig |

"Constant torque" means no electromagnetic torque ripple; the broadband motor-torque noise and the known order
excitations of `[excitation]` act in every variant (they are what makes a spectrum). The chain stays flexible
throughout (it is a line-of-action contact like the teeth). Nonlinear sections of the design (backlash, mesh
variation, freewheel law) are kept in every variant where their element is flexible.

Where the design lacks what a step adds — `[bearings]`, `[test_rig]`, `[housing]`, `[torque_ripple]` — the
step uses the package defaults (`model/embd.py`: catalogue-range bearing stiffness, disc-equivalent lateral masses,
the shipped bodies) or, for a missing torque-ripple table, adds nothing; the variant's description says so. Nothing
is fitted to a measurement.

`commands.ladder.run_ladder(args)`: each variant's spectrum at the measurement's operating point by the frequency-domain fast path
(`freqresp` — the exact steady-state PSD of the linearised model; no transient), its misfit against the measurement
(`fit.misfit_db`, RMS of the log-PSD difference over the band [dB]) and its modes; `DIR/ladder.json`
(docs/formats.md §4, schema `torsion-jax/ladder/1`), `DIR/ladder.png` (every step against the measurement, like
Figure 23), `DIR/ladder_last.png` (the last step against the measurement, like Figure 24) and a Table 7 for the last
step.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .errors import InputError

VARIANTS: dict[str, str] = {
    "A": "flexible teeth, rigid shafts, revolute joints, no freewheel, constant torque",
    "B": "flexible teeth, rigid shafts, revolute joints, freewheel torsional rigidity, constant torque",
    "C": "flexible teeth, flexible shafts, rigid bearing joints, freewheel rigidity, constant torque (8-DOF model)",
    "D": "flexible teeth, flexible shafts, flexible bearings, freewheel rigidity, constant torque",
    "E": "flexible teeth, flexible shafts, flexible bearings, freewheel rigidity, EMAG torque",
    "F": "as E, with the flexible test-rig structure carrying the bearing seats",
    "G": "as E, with the flexible housing structure carrying the bearing seats",
}
RIGID_SHAFTS = ("rotorshaft", "intermediate_shaft", "driveshaft")


def _without_ripple(drive):
    import equinox as eqx

    if drive.torque_ripple is None:
        return drive
    return eqx.tree_at(lambda m: m.torque_ripple, drive, None, is_leaf=lambda x: x is None)


def ladder_model(model, name: str, *, analysis_band_hz: float | None = None):
    """The ladder variant `name` (A–G) of `model` (a `DriveUnit` or an `ExtendedDriveUnit`).

    **Returns:** `(variant_model, notes)` where `notes` lists what came from package defaults (empty when everything
    came from the design).
    """
    from .model.embd import (
        BODY_KINDS,
        ExtendedDriveUnit,
        build_structure,
        make_bearings,
        stage_geometry,
    )

    if name not in VARIANTS:
        raise ValueError(f"ladder variant {name!r}; expected one of {', '.join(VARIANTS)}")
    drive = model.drive
    bearings = model.lateral_bearings()  # an eMBD model's own bearings, if any
    notes: list[str] = []
    if name in "ABCD":
        drv = _without_ripple(drive)
    else:
        drv = drive
        if drive.torque_ripple is None:
            notes.append("no [torque_ripple] in the design: no EMAG ripple added")
    if name == "A":
        return ExtendedDriveUnit(drive=drv, rigid_elements=RIGID_SHAFTS + ("freewheel",)), notes
    if name == "B":
        return ExtendedDriveUnit(drive=drv, rigid_elements=RIGID_SHAFTS), notes
    if name == "C":
        return drv, notes
    if bearings is None:
        bearings = make_bearings(drive, defaults=True)
        notes.append("no [bearings] in the design: package-default bearings")
    seats = {"D": "ground", "E": "ground", "F": "test_rig", "G": "housing"}[name]
    bearings = dataclasses.replace(bearings, seats=seats)
    bodies = {}
    if seats in BODY_KINDS:
        body = model.elastic_body(seats)  # an eMBD model's own body, if any
        if body is None:
            centres, _ = stage_geometry(drive, bearings)
            band = float(drive.excitation.noise_bandwidth_hz) if analysis_band_hz is None else analysis_band_hz
            body = build_structure(seats, centres, {}, band, defaults=True)
            notes.append(f"no [{seats}] in the design: the package's {seats.replace('_', ' ')} body")
        bodies[seats] = body
    return ExtendedDriveUnit(drive=drv, bearings=bearings, **bodies), notes


def _variant_modes(model) -> list[float]:
    from .modal import frequencies_hz

    return [float(f) for f in np.asarray(frequencies_hz(model))]


def ladder(model, measurement, *, variants: str = "ABCDEFG", band_hz: float | None = None):
    """Every variant's misfit, modes and spectrum against one steady measurement (frequency-domain fast path).

    **Returns:** dict with `variants` (list of {name, description, misfit_db, modes_hz, notes, psd}), `freqs_hz`,
    `measured_psd` (band bins, channels), `channels`, `runs` (the prepared measured spectra, fit.RunSpectra).
    """
    from . import fit

    if measurement.run != "steady":
        raise InputError(
            f"{measurement.path or measurement.name}: key 'run' has value {measurement.run!r}; expected 'steady' "
            "(the ladder compares steady-state spectra at one operating point)."
        )
    opts = fit.FitOptions() if band_hz is None else fit.FitOptions(bands=((1.0, float(band_hz)),))
    base_runs, _ = fit.prepare_runs(ladder_model(model, "C")[0], [measurement], opts)
    out = []
    from .progress import Progress

    bar = Progress("ladder", total=len(variants), unit="variant")
    for name in variants:
        bar.update(0, variant=name)
        vm, notes = ladder_model(model, name)
        try:
            runs, _ = fit.prepare_runs(vm, [measurement], opts)
        except InputError:
            runs = base_runs  # variants with merged DOFs read the same measured spectra (prepared on the 8-DOF model)
        # each variant with its own best measurement chain (sensor floors, excitation edge: nuisances, not effects)
        chain = fit.fit_measurement_chain(vm, runs, opts) if opts.measurement_chain else None
        mis = fit.misfit_db(vm, runs, options=opts, chain=chain)
        psd = np.asarray(fit.model_psd(vm, runs[0], opts.include_tones, None, chain, 0))
        out.append(dict(name=name, description=VARIANTS[name] + ("" if not notes else " (" + "; ".join(notes) + ")"),
                        misfit_db=float(mis), modes_hz=_variant_modes(vm), notes=notes, psd=psd, model=vm,
                        freqs_hz=np.asarray(runs[0].freqs_hz)))
        bar.update(1, variant=name, misfit_db=float(mis))
    bar.close()
    run = base_runs[0]
    return dict(variants=out, freqs_hz=np.asarray(run.freqs_hz), measured_psd=np.asarray(run.psd),
                channels=run.channels, runs=base_runs)


def table7_last(result, measurement, *, min_prominence_db: float = 6.0) -> list[dict]:
    """Table 7 of the last step: measured and simulated peaks (per channel) paired by designation, with deviation %."""
    from . import spectra

    last = result["variants"][-1]
    model = last["model"]
    f = result["freqs_hz"]
    rpm = float(measurement.mean_rotor_speed_rpm)
    modes = last["modes_hz"]
    rows = []
    for c, ch in enumerate(result["channels"]):
        pm = spectra.find_peaks(f, result["measured_psd"][:, c], min_prominence_db=min_prominence_db)
        ps = spectra.find_peaks(f, last["psd"][:, c], min_prominence_db=min_prominence_db)
        df = float(result["runs"][0].df_hz)

        def des(p, df=df):
            return (p.frequency_hz, p.level_db, spectra.designate(p.frequency_hz, model, rpm, modes_hz=modes, df_hz=df))

        for r in spectra.table7([des(p) for p in pm], [des(p) for p in ps]):
            rows.append(dict(channel=ch, **r))
    return rows


