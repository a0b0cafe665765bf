"""`torsion-jax fit`: parse the options, call the library, write the outputs."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..fit import expand_params, fit
from ..problem import FitOptions, prepare_runs


def _load_measurements(paths, model_dofs=None):
    from ..measurement import read_measurement

    return [read_measurement(p, dofs=model_dofs) for p in paths]


def run_fit(args) -> str:
    """`torsion-jax fit [--design D] MEAS.json… [--params …] --out DIR`: fit, write `DIR/fit.json` and PNG overlays,
    return the printed table. Validates everything before computing; writes atomically."""
    from ..measurement import resolve_design_for
    from ..outputs import atomic_dir, to_json

    paths = list(args.measurements)
    design_arg = getattr(args, "design", None)
    meas = _load_measurements(paths, None)
    if design_arg is None:
        units = {m.unit_under_test for m in meas}
        if len(units) > 1:
            first = meas[0]
            other = next(m for m in meas if m.unit_under_test != first.unit_under_test)
            raise InputError(
                f"{other.path}: key 'unit_under_test' is {other.unit_under_test!r} but {first.path} is "
                f"{first.unit_under_test!r}; expected one unit per campaign, or --design to fit them to one design."
            )
    model = resolve_design_for(meas, design_arg)
    names = expand_params(model, getattr(args, "params", None))
    opts = FitOptions(progress=True)  # a bar on a terminal, periodic lines otherwise; --quiet silences it
    runs, skipped = prepare_runs(model, meas, opts)
    res = fit(model, None, names, opts, runs=runs)
    res.skipped = skipped
    out = Path(args.out)
    with atomic_dir(out) as tmp:
        (tmp / "fit.json").write_text(to_json(res.to_json()))
        from ..report.fit import plot_fit

        pngs = plot_fit(res, tmp)
    text = res.format_table()
    text += f"\nwrote {out / 'fit.json'} and {len(pngs)} overlay plot(s) in {out}"
    return text

