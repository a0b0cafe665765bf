"""The diagnosis of a campaign: prepare the spectra, run the extend–fit–measure loop, collect the discrepancies."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from ..problem import (
    FitOptions,
    ramps_used,
    choose_forms_at,
    choose_measurement_chain,
    fit_measurement_chain,
    narrow_mode_region,
)
from . import likelihood as lk
from . import parameters as dp
from .campaign import RunInfo, prepare_run, with_chain
from .search import SearchResult, run_search

FLOOR_REL = 1e-6  # numerical floor of the log-PSD, relative to the channel's median level (60 dB below it)


@dataclass
class Diagnosis:
    """Everything the diagnosis found, for the JSON, the report and the summary."""

    design_model: object
    infos: list
    skipped: list
    problem: lk.Problem
    search: SearchResult
    baseline_misfit_db: float
    final_misfit_db: float
    discrepancies: list = field(default_factory=list)
    unexplained: list = field(default_factory=list)  # discrepancies the final model still shows
    timing: dict = field(default_factory=dict)
    held_out: HeldOut | None = None  # ramps left out beside the steady runs, as evidence (`held_out_ramps`)


@dataclass
class HeldOut:
    """The ramps a diagnosis left out beside its steady runs, as its evidence on data it did not fit: their
    segments prepared (`infos`, `problem.ramp_segments`), their likelihood problem (`problem`: the measurement
    chain's forms, floors and excitation start fitted at the design, as for any campaign) and the design's and the
    final model's parameters on it (`z_design`, `z_final`: the diagnosis's unit and excitation, each segment's
    sensor floors its own start), with the misfits [dB] of both (`lk.misfit_db`). The power of an accepted simulated
    extension (a clearance) is not in the final model here (`simulated_left_out`: its causes)."""

    infos: list
    problem: lk.Problem
    z_design: dp.Theta
    z_final: dp.Theta
    design_misfit_db: float
    final_misfit_db: float
    simulated_left_out: tuple = ()


def held_out_ramps(model, measurements, d: Diagnosis) -> HeldOut | None:
    """The ramps of `measurements` the diagnosis `d` left out beside its steady runs, under its design and final
    models (`HeldOut`); None when there is none long enough for one segment."""
    ramps = [m for m in measurements if m.run == "ramp" and m.segment is None]
    if not ramps:
        return None
    infos, _ = prepare_infos(model, ramps, ramps="use")
    if not infos:
        return None
    prob, infos = problem_of(model, infos)

    def on_segments(theta):
        return dp.replace(theta, log_floor=prob.log_floor0)

    z_design, z_final = on_segments(d.search.z_design), on_segments(d.search.z_final)
    simulated = tuple(f"{a.cause} at {a.location}" for a in d.search.accepted if a.excess is not None)
    return HeldOut(infos=infos, problem=prob, z_design=z_design, z_final=z_final,
                   design_misfit_db=lk.misfit_db(z_design, prob), final_misfit_db=lk.misfit_db(z_final, prob),
                   simulated_left_out=simulated)


def smooth_narrow_modes(model, infos) -> None:
    """Set each run's kernel quadrature (`RunData.fine_bins`, `oversample`) from the narrow resonances of the whole
    campaign (`problem.narrow_mode_region` over every run's operating point, at the run's bin width): at light load
    the freewheel mode near 20 Hz is narrower than a bin (ζf ≈ 0.4 Hz at df = 2.5 Hz), and the response at a bin's
    centre misses what the Hann kernel's main lobe gathers from it two bins away (15 Hz on the golden sample:
    −43 dB at the centre, −27 dB through the kernel, −28 dB measured). One setting for the campaign keeps its runs
    of one shape one compiled group."""
    import dataclasses

    ops = [(float(i.motor_torque_Nm), float(i.rotor_speed_rpm)) for i in infos]
    region: dict[float, tuple[float, int]] = {}  # per bin width: the campaign's modes are computed once for each
    for info in infos:
        r = info.run
        df = float(r.fs) / r.nperseg
        if df not in region:
            region[df] = narrow_mode_region(model, ops, df)
        f_fine, over = region[df]
        n_fine = int(np.sum(np.asarray(r.freqs) < f_fine))
        info.run = dataclasses.replace(r, fine_bins=n_fine, oversample=over if n_fine else 1)


def build_problem(model, measurements, *, nperseg=None, ramps: str = "auto"):
    """The campaign's steady runs and run-up segments (`problem.ramp_segments`) as a likelihood `Problem`; unusable
    runs are skipped with a reason."""
    infos, skipped = prepare_infos(model, measurements, nperseg=nperseg, ramps=ramps)
    prob, infos = problem_of(model, infos)
    return prob, infos, skipped


def prepare_infos(model, measurements, *, nperseg=None, ramps: str = "auto"):
    """The campaign's steady runs and run-up segments prepared (`RunInfo`s, kernel quadrature set) and the runs
    skipped with a reason; `ramps` one of `problem.RAMP_CHOICES` (`problem.ramps_used`)."""
    from ..problem import expand_ramps, ramps_used

    use = ramps_used(measurements, ramps)
    left_out = ("ramp run: left out (`--ramps skip`)" if ramps == "skip" else
                "ramp run beside steady runs: not fitted, held out as the diagnosis's evidence (`--ramps use` fits "
                "it with them)")
    skipped = [(m.name, left_out) for m in measurements if m.run == "ramp" and m.segment is None and not use]
    runs, short = expand_ramps(model, [m for m in measurements if use or m.run != "ramp" or m.segment is not None])
    skipped += [(m.name, f"ramp of {m.duration_s:.3g} s: shorter than one segment ({need:.3g} s)") for m, need in short]
    infos = []
    for m in runs:
        info, sk = prepare_run(m, model, nperseg=None if m.segment else nperseg, index=len(infos),
                               series_share=1.0 / m.segment["n_segments"] if m.segment else 1.0)
        for ch, why in sk:
            skipped.append((f"{m.name}/{ch}", why))
        if info is None:
            skipped.append((m.name, "no channel the torsional model can predict"))
            continue
        infos.append(info)
    smooth_narrow_modes(model, infos)
    return infos, skipped


def problem_of(model, infos, *, forms_chosen: bool = False):
    """The likelihood `Problem` of prepared runs: the measurement chain's forms chosen at the design (unless
    `forms_chosen`: the infos carry them) and its start fitted. **Returns:** `(problem, infos)`."""
    infos = list(infos)
    n_ch = max((len(i.channels) for i in infos), default=0)
    floor_shape = (len(infos), n_ch)
    if infos:
        ctx = dp.make_context(model, f_max_hz=max(float(np.max(np.asarray(i.run.freqs))) for i in infos),
                              rotor_speed_min=min(float(i.run.rotor_speed) for i in infos), floor_shape=floor_shape)
    else:
        ctx = dp.make_context(model)
    floors = []
    for info in infos:
        floors.append(jnp.asarray(FLOOR_REL * np.median(np.asarray(info.run.P), axis=0)))
    # start of the measurement chain: the nuisance-only fit of the design model on the same prepared runs
    # (`problem.fit_measurement_chain`: floors and the motor-noise edge, SciPy least squares on one compiled
    # evaluation, from the data's lowest running median for each floor), so that every diagnosis fit starts its
    # nuisances near their optimum
    log_floor0 = np.full(floor_shape, -60.0)
    noise0 = None
    if infos:
        # the floor's form per channel (white, encoder, both; a declared low-pass), chosen once at the design
        if not forms_chosen:
            # at the design only declared forms: an undeclared channel's form is tested at the final model
            chosen = choose_measurement_chain(model, [i.spectra for i in infos], FitOptions(progress=False),
                                              undeclared="white")
            infos = [with_chain(i, sp) for i, sp in zip(infos, chosen, strict=True)]
        noise, lf = fit_measurement_chain(model, [i.spectra for i in infos], FitOptions(progress=False))
        noise0 = np.asarray(noise)
        for r, v in enumerate(lf):
            log_floor0[r, : len(infos[r].channels)] = np.asarray(v)
    prob = lk.make_problem([i.run for i in infos], model, ctx, floors, log_floor0, noise0)
    return prob, infos


def forms_at_final(model, infos, prob, theta):
    """The infos with the chain's forms chosen again at the search's final model `theta` (its PSD without floors
    and transfer, `lk.psd_all`): where the design did not explain a channel its form was not tested, and the
    explained unit lets it be. **Returns:** `(infos, changed)`."""
    S_all = lk.psd_all(theta, prob)
    lf = np.asarray(theta.log_floor)
    S_unit = []
    for r in range(len(infos)):
        run = prob.runs[r]
        S = np.asarray(S_all[r])
        nc = S.shape[1]
        fl = np.exp(lf[r, :nc])[None, :] * np.asarray(run.floor_shape)
        S_unit.append(np.maximum(S - fl, 1e-300) / np.asarray(run.gain))
    spectra = choose_forms_at(model, [i.spectra for i in infos], [np.zeros_like(u) for u in S_unit], S_unit,
                              at="the final model")
    changed = any(a.form != b.form for i, sp in zip(infos, spectra, strict=True)
                  for a, b in zip(i.spectra.chain, sp.chain, strict=True))
    return [with_chain(i, sp) for i, sp in zip(infos, spectra, strict=True)], changed


def diagnose_campaign(model, measurements, *, progress=None, log=None, nperseg=None,
                      start_jitter: float = 0.0, ramps: str = "auto") -> Diagnosis:
    """Diagnose `measurements` (a list of `Measurement`) against the design `model` (see `diagnose.diagnose`)."""
    t0 = time.time()
    prob, infos, skipped = build_problem(model, measurements, nperseg=nperseg, ramps=ramps)
    if not infos:
        from ..errors import InputError

        raise InputError("no steady run or ramp segment with a usable channel among the measurements; expected at "
                         "least one steady run or a ramp of at least one segment.")
    c_bins = float(np.mean([i.c_bins for i in infos]))
    timing = {"set-up": time.time() - t0}  # segments, spectra, the measurement chain's start
    res = run_search(prob, model, c_bins=c_bins, progress=progress, log=log, infos=infos, start_jitter=start_jitter)
    # the chain's forms again at the final model; where one changed, the search once more with them
    t1 = time.time()
    infos2, changed = forms_at_final(model, infos, res.problem, res.z_final)
    if changed:
        moved = {ch: (a.form, b.form) for i, j in zip(infos, infos2, strict=True)
                 for ch, a, b in zip(i.channels, i.spectra.chain, j.spectra.chain, strict=True) if a.form != b.form}
        msg = ("measurement chain at the final model: " + ", ".join(f"{ch} {a} → {b}" for ch, (a, b) in moved.items())
               + "; the search again with these forms")
        for fn in (progress, log):
            if fn is not None:
                fn(msg)
        first_log = list(res.log)
        timing |= {f"first search: {k}": v for k, v in res.timing.items()}
        prob, infos = problem_of(model, infos2, forms_chosen=True)
        timing["forms at the final model"] = time.time() - t1
        res = run_search(prob, model, c_bins=c_bins, progress=progress, log=log, infos=infos,
                         start_jitter=start_jitter)
        res.log[:0] = first_log + [msg]
    else:  # the same forms: report the test at the final model (its evidence, φ), the arrays unchanged
        import dataclasses

        forms_s = time.time() - t1
        infos = [RunInfo(spectra=dataclasses.replace(i.spectra, chain=j.spectra.chain), run=i.run)
                 if all(a.corner_hz == b.corner_hz for a, b in zip(i.spectra.chain, j.spectra.chain, strict=True))
                 else i for i, j in zip(infos, infos2, strict=True)]

    base = lk.misfit_db(res.z_design, prob)
    final = lk.misfit_db(res.z_final, res.problem)
    d = Diagnosis(design_model=model, infos=infos, skipped=skipped, problem=prob, search=res,
                  baseline_misfit_db=base, final_misfit_db=final)
    if not ramps_used(measurements, ramps) and ramps != "skip":  # the ramps left out are the diagnosis's evidence
        t1 = time.time()
        d.held_out = held_out_ramps(model, measurements, d)
        held = {"held-out ramps": time.time() - t1}
    else:
        held = {}
    # the stages in the order they ran (`studies/bench_diagnose.py` splits its compilations on them)
    d.timing = (timing | dict(res.timing) | ({} if changed else {"forms at the final model": forms_s}) | held
                | {"total": time.time() - t0})
    return d
