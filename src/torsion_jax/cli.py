"""The `torsion-jax` command line (docs/formats.md §4). Thin: parse, call the library, print.

Exit status: 0 done; 2 bad input or usage (one sentence on stderr, no traceback); 1 internal failure.
Set `TORSION_JAX_DEBUG=1` to see the traceback of an internal failure. Run as the program, it uses JAX's persistent
compilation cache (`jaxcache`; `TORSION_JAX_NO_CACHE=1` switches it off). Every command imports what it needs inside its
handler, so `modes` loads neither diffrax nor matplotlib.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import traceback
from pathlib import Path

from .errors import InputError


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' line breaks and shows each option's default (where it has a meaningful one)."""

    def _get_help_string(self, action):
        h = action.help or ""
        d = action.default
        shown = d is not None and d is not False and d != "" and d is not argparse.SUPPRESS  # 0 is a default too
        if "(default" not in h and shown and (action.option_strings or action.nargs in ("?", "*")):
            h += " (default: %(default)s)"
        return h


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2 (argparse's own convention, kept short)
        self.exit(2, f"{self.prog}: {message}\n")


FILE_OUTPUTS = ("simulate", "import")  # commands whose --out is a sidecar path; the others write a folder

# One example per command, shown at the end of its --help.
EXAMPLES = {
    "modes": "torsion-jax modes rdu1\n  torsion-jax modes rdu1 --json > modes.json",
    "simulate": "torsion-jax simulate rdu1 --torque 4 --rpm 1680 --duration 1 --out runs/sim.json\n"
    "  torsion-jax simulate rdu1 --torque 4 --rpm 600:1800 --duration 4 --out runs/ramp.json",
    "spectrum": "torsion-jax spectrum rdu1/campaign/rated.json --out spec\n"
    "  (writes spec/spectrum.json, spec/psd.csv and PNGs; python -c \"import pandas; "
    "print(pandas.read_csv('spec/psd.csv'))\")",
    "fit": "torsion-jax fit --design rdu1 rdu1/campaign/rated.json --params 'stiffness.*' --out fit-out",
    "diagnose": "torsion-jax diagnose --design rdu1 rdu1/campaign --out diag",
    "ladder": "torsion-jax ladder rdu1-embd rdu1/campaign/rated.json --out ladder",
    "sweep": "torsion-jax sweep rdu1 --param stiffness.chain=5e5:2e6 --samples 256 --rpm 600:2400 --out sweep",
    "import": "torsion-jax import bench.csv --channel 'Motor speed [rpm]=rotor:rpm' "
    "--channel 'Output shaft speed [rpm]=driveshaft:rpm' --torque 4 --rpm 1680 --design rdu1 --out runs/rated.json\n"
    "  torsion-jax import bench.uff --channel 'Motor speed=rotor:rpm' --channel 3=driveshaft:rad/s "
    "--torque 4 --rpm 1680 --out runs/rated.json",
}


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("torsion-jax")
    except Exception:  # not installed (a source checkout on sys.path)
        return "0.1.0"


def _design_arg(p, optional=False):
    if optional:
        p.add_argument("--design", help="design TOML file or bundled name (rdu1); wins over the sidecar's 'design'")
    else:
        p.add_argument("design", help="design TOML file or bundled name (rdu1)")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every sub-command. Long by nature: one declaration per option, in the order `--help` shows."""
    ap = _Parser(
        prog="torsion-jax",
        description="Structural dynamics of e-bike drive units.",
        epilog="Each command's --help shows an example. Formats: docs/formats.md.",
    )
    ap.add_argument("--version", action="version", version=f"torsion-jax {_version()}")
    ap.add_argument(
        "--quiet", action="store_true", help="no progress lines on stderr (also: TORSION_JAX_QUIET=1)"
    )
    sub = ap.add_subparsers(dest="command", parser_class=_Parser, required=True)

    p = sub.add_parser("modes", help="undamped and damped modes, modal energy, eigenfrequency sensitivities")
    _design_arg(p)
    p.add_argument("--json", action="store_true", help="print the torsion-jax/modes/1 object on stdout")

    p = sub.add_parser("simulate", help="transient run at an operating point, written as a measurement")
    _design_arg(p)
    p.add_argument("--torque", type=float, required=True, help="mean motor torque [N m]")
    p.add_argument("--rpm", type=str, required=True, help="rotor speed [rpm]; START:END for a ramp-up")
    p.add_argument("--duration", type=float, required=True, help="record length [s]")
    p.add_argument("--seed", type=int, default=0, help="seed of the motor torque noise")
    p.add_argument("--sample-rate", type=float, default=20480.0, help="output sample rate [Hz]")
    p.add_argument("--format", choices=("csv", "uff58"), default="csv", help="data file format")
    p.add_argument("--out", required=True, help="sidecar path RUN.json (data file written beside it)")

    p = sub.add_parser("spectrum", help="PSDs, peak tables, simulated vs measured (Table 7)")
    p.add_argument("measurements", nargs="+", help="measurement sidecars MEAS.json")
    _design_arg(p, optional=True)
    p.add_argument("--sim-duration", type=float, default=None, help="length of the simulated twin [s] (default: as measured)")
    p.add_argument("--out", required=True, help="output folder")

    p = sub.add_parser("fit", help="fit parameters to measured spectra")
    _design_arg(p, optional=True)
    p.add_argument("measurements", nargs="+", help="measurement sidecars MEAS.json")
    p.add_argument("--params", nargs="+", default=None,
                   help="parameter names or patterns (default: stiffness.* damping.*)")
    p.add_argument("--out", required=True, help="output folder")

    p = sub.add_parser("diagnose", help="what the model gets wrong, the causes, the extended model, the gain")
    _design_arg(p, optional=True)
    p.add_argument("measurements", nargs="+", help="measurement sidecars MEAS.json")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--ramps", choices=("auto", "use", "skip"), default="auto",  # problem.RAMP_CHOICES
                   help="ramp runs (run-ups): auto (default) diagnoses them where the campaign has no steady run and "
                        "holds them out beside steady runs (not fitted: evaluated as evidence in the report); use: "
                        "always fitted, cut into segments; skip: never")

    p = sub.add_parser("ladder", help="the model ladder of the paper's Table 6 (variants A–G)")
    _design_arg(p)
    p.add_argument("measurement", help="measurement sidecar MEAS.json")
    p.add_argument("--out", required=True, help="output folder")

    p = sub.add_parser("sweep", help="batched design sweep: modes, sensitivities, resonance margins")
    _design_arg(p)
    p.add_argument("--param", action="append", required=True, help="NAME=LO:HI, repeatable")
    p.add_argument("--samples", type=int, required=True, help="number of designs")
    p.add_argument("--method", choices=("lhs", "random", "grid"), default="lhs",
                   help="sampling of the ranges: Latin hypercube, uniform random, or a full grid")
    p.add_argument("--rpm", default=None, help="speed range RPM_LO:RPM_HI for the resonance margins")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling")
    p.add_argument("--chunk", type=int, default=2048, help="designs per batch (larger suits GPUs)")
    p.add_argument(
        "--op", action="append", default=None, dest="op",
        help="operating point TORQUE@RPM for the steady-state response level, repeatable",
    )
    p.add_argument("--out", required=True, help="output folder")

    p = sub.add_parser(
        "import",
        help="turn a bench export (CSV or UFF58) into a measurement sidecar",
        description="Turn a bench export into a drive-unit-measurement/1 sidecar and its data file (SI units). "
        "CSV: any header names, delimiter ',' ';' tab or '|', decimal point or comma, preamble lines above the "
        "header, a time column ('Time ...', in s or ms) or --sample-rate. UFF: datasets 58 picked by id1 or "
        "1-based number. Unmapped columns and datasets are ignored.",
    )
    p.add_argument("data", help="the bench export: CSV (.csv, .txt, .tsv) or UFF (.uff, .unv)")
    p.add_argument(
        "--channel", action="append", required=True, metavar="COLUMN=DOF:UNIT",
        help="map a column (header name, UFF id1 or 1-based number) to a DOF, in rpm, rad/s, deg/s, rad or deg; "
        "repeatable, one must be the rotor",
    )
    p.add_argument("--torque", type=float, required=True, help="mean motor torque of the run [N m]")
    p.add_argument("--rpm", required=True, help="rotor speed of the run [rpm]; START:END for a ramp")
    p.add_argument("--design", default=None, help="design TOML file or bundled name (rdu1), written to the sidecar")
    p.add_argument("--sample-rate", type=float, default=None, help="sample rate [Hz] (required without a time column)")
    p.add_argument("--time-column", default=None, help="the time column's name (default: the first 'Time...' column)")
    p.add_argument("--format", choices=("csv", "uff58"), default="csv", help="data file format written")
    p.add_argument("--unit-under-test", default="", help="free text for the sidecar's unit_under_test")
    p.add_argument(
        "--sensor-model", action="append", default=None, metavar="DOF=TYPE[:KEY=VALUE]",
        help="the sensor of a DOF's channels: vibrometer or encoder, optionally :counts_per_rev=N "
        ":timer_resolution_s=S; repeatable (default: not declared, the diagnosis chooses the floor's form)",
    )
    p.add_argument(
        "--anti-alias-filter", default=None, metavar="ORDER:CORNER_HZ[:KIND]",
        help="the recorder's Butterworth low-pass, KIND analog (default) or digital (default: none declared)",
    )
    p.add_argument("--out", required=True, help="sidecar path RUN.json (data file written beside it)")

    for name, sp in sub.choices.items():
        sp.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress lines on stderr")
        if name in EXAMPLES:
            sp.epilog = "example:\n  " + EXAMPLES[name]
    return ap


# --- commands --------------------------------------------------------------------------------------------------------


def _command(name: str):
    """The `run_<name>` function of `commands/<module>.py`, imported when the command runs (a lazy CLI)."""
    import importlib

    module = {"import": "import_"}.get(name, name)
    return getattr(importlib.import_module(f".commands.{module}", __package__), f"run_{name}")


def _is_sidecar(path: Path) -> bool:
    """A JSON file in a measurement folder is a sidecar when its `format` names the measurement format; other JSON
    files there (a unit's LABEL.json, notes) are not measurements and are skipped. Unreadable JSON counts as a
    sidecar, so that its reader reports the error."""
    import json

    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError):
        return True
    return not isinstance(obj, dict) or "format" in obj or "channels" in obj


def expand_measurement_args(items: list[str]) -> list[str]:
    """MEAS arguments: a sidecar path, a folder (all its `*.json` sidecars, sorted; JSON files without a `format` or
    `channels` key, such as a LABEL.json, are skipped), or a bundled name such as
    `rdu1/campaign` or `rdu1/campaign/rated.json` (the example data shipped inside the package)."""
    from .design import bundled_path

    out: list[str] = []
    for item in items:
        p = Path(item)
        if not p.exists():
            b = bundled_path(item)
            if b.exists():
                p = b
        if p.is_dir():
            found = sorted(str(f) for f in p.glob("*.json") if _is_sidecar(f))
            if not found:
                raise InputError(f"{p}: folder holds no measurement sidecar (*.json); expected MEAS.json files.")
            out += found
        else:
            out.append(str(p))
    return out


_NUMPY_SCALAR = re.compile(r"\bnp\.(?:float|int|uint|complex|bool_?)\w*\(([^()]*)\)")


def plain_numbers(text: str) -> str:
    """`text` with NumPy scalar reprs written as plain numbers (`np.float64(nan)` → `nan`): a message is read by a
    person, whatever type the value had where it was formatted."""
    return _NUMPY_SCALAR.sub(r"\1", text)


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # the program itself; calls with explicit arguments (tests, scripts) leave JAX's config alone
        from .jaxcache import enable_persistent_cache

        enable_persistent_cache()
    args = build_parser().parse_args(argv)
    if getattr(args, "quiet", False):
        from .progress import set_quiet

        set_quiet(True)
    try:
        if hasattr(args, "measurements"):
            args.measurements = expand_measurement_args(args.measurements)
        if hasattr(args, "measurement"):
            found = expand_measurement_args([args.measurement])
            if len(found) != 1:
                raise InputError(
                    f"{args.measurement}: names {len(found)} measurement sidecars; expected exactly one MEAS.json."
                )
            (args.measurement,) = found
        if getattr(args, "out", None) is not None:  # before any work: an output that cannot be written fails now
            from .outputs import check_output_path

            check_output_path(args.out, folder=args.command not in FILE_OUTPUTS)
        print(_command(args.command)(args))
        return 0
    except InputError as exc:
        print(f"torsion-jax {args.command}: {plain_numbers(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"torsion-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # internal failure: short message, traceback only on request
        if os.environ.get("TORSION_JAX_DEBUG"):
            traceback.print_exc()
        print(
            f"torsion-jax {args.command}: internal error: {type(exc).__name__}: {plain_numbers(str(exc))} "
            "(set TORSION_JAX_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1


def _entry() -> None:  # pragma: no cover
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
