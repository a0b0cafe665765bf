"""`torsion-jax diagnose`: parse the options, call the library, write the outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..diagnose import diagnose, diagnosis_json, summary_text
from ..diagnosis.core import Diagnosis
from ..errors import InputError
from ..outputs import atomic_dir, to_json


def _write_psd_table(d: Diagnosis, out_dir) -> None:
    """`psd.csv` (and `psd.parquet` with pyarrow): the measured PSD and the design and final models' expected PSDs
    (measurement chain included) on the analysis band of each run, tidy (run, channel, frequency_hz, quantity,
    value; see docs/formats.md)."""
    from ..diagnosis import likelihood as lk
    from ..tables import psd_rows, write_psd_table

    S0 = lk.psd_all(d.search.z_design, d.problem)
    S1 = lk.psd_all(d.search.z_final, d.search.problem)
    rows = []
    for i, info in enumerate(d.infos):
        f = np.asarray(info.run.freqs)
        for c, ch in enumerate(info.channels):
            rows += psd_rows(info.name, ch, "psd_measured", f, np.asarray(info.run.P)[:, c])
            rows += psd_rows(info.name, ch, "psd_design_model", f, np.asarray(S0[i])[:, c])
            rows += psd_rows(info.name, ch, "psd_final_model", f, np.asarray(S1[i])[:, c])
    write_psd_table(out_dir, rows)


def run_diagnose(args) -> str:
    """`torsion-jax diagnose [--design DESIGN] MEAS.json… --out DIR` (docs/formats.md)."""
    from ..measurement import read_measurement, resolve_design_for

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; expected an output folder for --out.")
    # validate every input before computing anything
    meas = [read_measurement(p) for p in args.measurements]
    model = resolve_design_for(meas, getattr(args, "design", None))
    from ..problem import ramp_segment_samples

    ramps = getattr(args, "ramps", "auto")

    def usable(m):
        return m.run == "steady" or (ramps != "skip" and m.n_samples >= ramp_segment_samples(float(m.sample_rate_hz)))

    if not any(usable(m) for m in meas):
        m = meas[0]
        need = ramp_segment_samples(float(m.sample_rate_hz)) / float(m.sample_rate_hz)
        raise InputError(
            f"{m.path}: key 'run' is '{m.run}' and the record is {m.duration_s:.3g} s long in every measurement; "
            f"expected at least one steady run or a ramp of at least one segment ({need:.3g} s at "
            f"{float(m.sample_rate_hz):g} Hz)" + (" without --ramps skip." if ramps == "skip" else ".")
        )
    from ..progress import Progress

    bar = Progress("diagnose", total=None, unit="step")

    def progress(msg):
        bar.update(1, now=msg[:60])

    d = diagnose(model, meas, progress=progress, ramps=ramps)
    bar.close()
    obj = diagnosis_json(d)
    with atomic_dir(out) as tmp:
        (tmp / "diagnosis.json").write_text(to_json(obj))
        from ..report.diagnose import write_report

        write_report(d, obj, tmp)
        _write_psd_table(d, tmp)
        # the search's own account, step by step: the current model's likelihood, every candidate's statistics,
        # the optimum of each start of an accepted cause's fit
        (tmp / "search.log").write_text("\n".join(d.search.log) + "\n")
    return summary_text(d) + f"\nwrote {out / 'diagnosis.json'}, {out / 'report.md'} and {out / 'search.log'}"

