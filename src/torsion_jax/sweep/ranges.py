"""What a sweep varies and over which speeds: parameter ranges, the rotor speed range, operating points.

Every parser validates against the design and raises `InputError` with one sentence naming the option, the value
and what was expected (docs/sweeps.md).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from ..model.drive_unit import get_param, param_names
from ..model.orders import shaft_speed_ratios

# Default speed range when no --rpm is given: a crank cadence of 30–120 rpm at the driveshaft (the pedal shaft of a
# mid-mounted drive unit, docs/physics.md §1), converted to rotor speed through the tooth numbers. A generic e-bike
# range, not a property of any one unit; pass --rpm for the unit's real operating range.
DEFAULT_CADENCE_RPM = (30.0, 120.0)
# Swept radii must keep each stage's radius ratio within this fraction of its teeth ratio (docs/formats.md): the
# excitation orders follow the static tooth numbers.
RADIUS_RATIO_TOL = 0.02
_POSITIVE_SECTIONS = ("inertia", "radius", "stiffness")
# the (driving, driven) radius of each stage, whose ratio the teeth fix
_RADIUS_PAIRS = (("pinion1", "wheel1"), ("pinion2", "wheel2"), ("chainring", "sprocket"))


@dataclasses.dataclass(frozen=True)
class ParamRange:
    """A swept parameter: `name` (`section.key`), bounds `lo`, `hi` [SI], sampled linearly or in ln p (`log`)."""

    name: str
    lo: float
    hi: float
    log: bool = False

    def scale(self, u):
        """Map unit samples u ∈ [0, 1] onto the range."""
        if self.log:
            return np.exp(np.log(self.lo) + u * (np.log(self.hi) - np.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)

    def to_dict(self) -> dict:
        return {"name": self.name, "lo": self.lo, "hi": self.hi, "scale": "log" if self.log else "linear"}


def sweepable_names(model) -> list[str]:
    """Every scalar parameter of `model` a sweep may vary: inertia, radius, stiffness, damping, extension sections."""
    secs = ["inertia", "radius", "stiffness", "damping"]
    for f in dataclasses.fields(model):
        v = getattr(model, f.name, None)
        if f.name not in secs and f.name not in ("teeth", "motor", "test_bench", "excitation"):
            if v is not None and dataclasses.is_dataclass(v):
                secs.append(f.name)
    return param_names(model, tuple(secs))


def parse_float(text: str, spec: str, source: str, what: str) -> float:
    """`text` as a finite float; an `InputError` naming `source`, `spec` and `what` otherwise."""
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{source}: '{spec}' has {what} {text!r}; expected a number.") from None
    if not math.isfinite(v):
        raise InputError(f"{source}: '{spec}' has {what} {text!r}; expected a finite number.")
    return v


def parse_param_range(spec: str, model, source: str = "--param") -> ParamRange:
    """Parse `NAME=LO:HI` or `NAME=LO:HI:log` and validate it against `model` (raises `InputError`)."""
    if "=" not in spec:
        raise InputError(f"{source}: '{spec}' is not of the form NAME=LO:HI; expected e.g. stiffness.mesh1=6e6:1e7.")
    name, rng = spec.split("=", 1)
    name = name.strip()
    allowed = sweepable_names(model)
    if name not in allowed:
        raise InputError(
            f"{source}: parameter '{name}' in '{spec}' is not a parameter of the design; expected one of: "
            f"{', '.join(allowed)}."
        )
    parts = rng.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2].strip() not in ("log", "lin", "linear")):
        raise InputError(f"{source}: range '{rng}' of '{name}' is not LO:HI or LO:HI:log; expected e.g. 6e6:1e7.")
    lo = parse_float(parts[0], spec, source, "lower bound")
    hi = parse_float(parts[1], spec, source, "upper bound")
    log = len(parts) == 3 and parts[2].strip() == "log"
    if not lo < hi:
        raise InputError(f"{source}: range of '{name}' is {lo:g}:{hi:g}; expected LO < HI.")
    sec = name.split(".")[0]
    if (sec in _POSITIVE_SECTIONS or log) and lo <= 0:
        raise InputError(f"{source}: lower bound of '{name}' is {lo:g}; expected a positive value.")
    if lo < 0:
        raise InputError(f"{source}: lower bound of '{name}' is {lo:g}; expected a non-negative value.")
    return ParamRange(name, lo, hi, log)


def parse_param_ranges(specs: Sequence[str], model, source: str = "--param") -> list[ParamRange]:
    """Parse and validate all ranges: names unique; swept radii keep the teeth ratio within `RADIUS_RATIO_TOL`."""
    if not specs:
        raise InputError(f"{source}: no parameter given; expected at least one NAME=LO:HI.")
    ranges = [parse_param_range(s, model, source) for s in specs]
    names = [r.name for r in ranges]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{source}: parameter '{dup[0]}' is given more than once; expected each name once.")
    by = {r.name: r for r in ranges}
    for a, b in _RADIUS_PAIRS:
        ra, rb = by.get(f"radius.{a}"), by.get(f"radius.{b}")
        if ra is None and rb is None:
            continue
        a_lo, a_hi = (ra.lo, ra.hi) if ra else (float(get_param(model, f"radius.{a}")),) * 2
        b_lo, b_hi = (rb.lo, rb.hi) if rb else (float(get_param(model, f"radius.{b}")),) * 2
        tr = getattr(model.teeth, b) / getattr(model.teeth, a)
        for ratio in (b_lo / a_hi, b_hi / a_lo):
            if abs(ratio / tr - 1.0) > RADIUS_RATIO_TOL:
                raise InputError(
                    f"{source}: the swept radii give radius.{b}/radius.{a} = {ratio:.4g}, which disagrees with the "
                    f"teeth ratio {tr:.4g} by {100 * abs(ratio / tr - 1):.1f} %; expected within "
                    f"{100 * RADIUS_RATIO_TOL:g} % (the orders follow the static tooth numbers)."
                )
    return ranges


def parse_rpm(spec: str | None, model, source: str = "--rpm") -> tuple[float, float]:
    """Rotor speed range [rpm] from `LO:HI` (or one value); `None` → `DEFAULT_CADENCE_RPM` at the driveshaft."""
    if spec is None:
        s = shaft_speed_ratios(model)["driveshaft"]
        return DEFAULT_CADENCE_RPM[0] / s, DEFAULT_CADENCE_RPM[1] / s
    parts = str(spec).split(":")
    if len(parts) not in (1, 2):
        raise InputError(f"{source}: '{spec}' is not RPM_LO:RPM_HI; expected e.g. 1000:3000.")
    vals = [parse_float(p, spec, source, "speed") for p in parts]
    lo, hi = vals[0], vals[-1]
    if lo <= 0 or hi < lo:
        raise InputError(f"{source}: speed range '{spec}' [rpm]; expected 0 < RPM_LO <= RPM_HI.")
    return lo, hi


def parse_operating_points(specs: Sequence[str] | None, source: str = "--op") -> tuple[tuple[float, float], ...]:
    """`TORQUE_NM@RPM` strings → ((T [N m], rotor speed [rpm]), …)."""
    out = []
    for s in specs or ():
        if "@" not in s:
            raise InputError(f"{source}: '{s}' is not TORQUE_NM@RPM; expected e.g. 4.0@1680.")
        t, r = s.split("@", 1)
        tq = parse_float(t, s, source, "torque")
        rpm = parse_float(r, s, source, "speed")
        if rpm <= 0:
            raise InputError(f"{source}: speed in '{s}' is {rpm:g} rpm; expected a positive speed.")
        out.append((tq, rpm))
    return tuple(out)
