"""The diagnosis of a campaign: prepare the spectra, run the extend–fit–measure loop, collect the discrepancies."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from ..problem import FitOptions, fit_measurement_chain, narrow_mode_region
from . import likelihood as lk
from . import parameters as dp
from .campaign import prepare_run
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


def build_problem(model, measurements, *, nperseg=None):
    """The campaign's steady runs as a likelihood `Problem`; ramps and unusable runs are skipped with a reason."""
    infos, skipped = [], []
    for m in measurements:
        if m.run != "steady":
            skipped.append((m.name, "ramp run: used for Campbell/order evidence only, not in the steady-state fit"))
            continue
        info, sk = prepare_run(m, model, nperseg=nperseg, index=len(infos))
        for ch, why in sk:
            skipped.append((f"{m.name}/{ch}", why))
        if info is None:
            skipped.append((m.name, "no channel the torsional model can predict"))
            continue
        infos.append(info)
    smooth_narrow_modes(model, infos)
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
        noise, lf = fit_measurement_chain(model, [i.spectra for i in infos], FitOptions(progress=False))
        noise0 = np.asarray(noise)
        for r, v in enumerate(lf):
            log_floor0[r, : len(infos[r].channels)] = np.asarray(v)
    prob = lk.make_problem([i.run for i in infos], model, ctx, floors, log_floor0, noise0)
    return prob, infos, skipped


def diagnose_campaign(model, measurements, *, progress=None, log=None, nperseg=None,
                      start_jitter: float = 0.0) -> Diagnosis:
    """Diagnose `measurements` (a list of `Measurement`) against the design `model` (see `diagnose.diagnose`)."""
    t0 = time.time()
    prob, infos, skipped = build_problem(model, measurements, nperseg=nperseg)
    if not infos:
        from ..errors import InputError

        raise InputError("no steady run with a usable channel among the measurements; expected at least one steady run.")
    c_bins = float(np.mean([i.c_bins for i in infos]))
    res = run_search(prob, model, c_bins=c_bins, progress=progress, log=log, infos=infos, start_jitter=start_jitter)
    base = lk.misfit_db(res.z_design, prob)
    final = lk.misfit_db(res.z_final, res.problem)
    d = Diagnosis(design_model=model, infos=infos, skipped=skipped, problem=prob, search=res,
                  baseline_misfit_db=base, final_misfit_db=final)
    d.timing = dict(res.timing) | {"total": time.time() - t0}
    return d
