"""Design data (TOML, docs/formats.md §1) → validated `DriveUnit`.

This is an I/O edge: every check of the file lives here, and every failure is an `InputError` whose one sentence
names the file, the key, the value found and what was expected.

Bundled examples are reachable by name: `load_design("rdu1")`.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Callable

from .errors import InputError, require_file
from .model.drive_unit import (
    DOFS,
    ELEMENTS,
    RADII,
    Damping,
    DriveUnit,
    Excitation,
    Inertia,
    Motor,
    Radius,
    Stiffness,
    Teeth,
    TestBench,
)

REQUIRED: dict[str, tuple[str, ...]] = {
    "meta": ("name", "description", "units"),
    "inertia": DOFS,
    "radius": RADII,
    "teeth": RADII,
    "stiffness": ELEMENTS,
    "damping": ELEMENTS,
    "motor": ("pole_pairs", "slots"),
    "excitation": (
        "motor_torque_noise_Nm",
        "noise_bandwidth_hz",
        "rotor_order1_torque_rel",
        "transmission_error_mesh1_m",
        "transmission_error_mesh2_m",
        "chain_polygon_m",
    ),
    "test_bench": ("load", "freewheel_locked"),
}
OPTIONAL_KEYS: dict[str, tuple[str, ...]] = {"test_bench": ("load", "freewheel_locked")}


def _optional_section_parsers() -> dict[str, Callable[[dict, "Ctx"], Any]]:
    """Parsers of the optional extension sections: section name → parser(table, ctx) → value for DriveUnit.

    Each extension module owns the validation of its own section; the parser returns `(field_name, value)`.
    """
    parsers: dict[str, Callable] = {}
    from .model import elements, embd

    parsers.update(elements.SECTION_PARSERS)
    parsers.update(embd.SECTION_PARSERS)
    return parsers


BUNDLED = {"rdu1": "rdu1/design.toml", "rdu1-embd": "rdu1/design_embd.toml"}


def bundled_path(name: str) -> Path:
    """Path of a bundled example file, e.g. `bundled_path("rdu1")` or `bundled_path("rdu1/campaign/rated.json")`."""
    rel = BUNDLED.get(name, name)
    return Path(str(resources.files("torsion_jax").joinpath("data", rel)))


def resolve_design_path(design: str | Path) -> Path:
    """A design given as a path or as the name of a bundled example."""
    s = str(design)
    if s in BUNDLED:
        return bundled_path(s)
    return Path(design)


class Ctx:
    """Validation context: knows the file, for messages."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, key: str, value: Any, expected: str) -> InputError:
        return InputError(f"{self.path}: key '{key}' has value {value!r}; expected {expected}.")

    def number(self, table: dict, section: str, key: str, *, positive=False, nonneg=False, below=None,
               expected: str | None = None) -> float:
        """`table[key]` as a finite float; `positive`, `nonneg`: its sign; `below`: an exclusive upper bound, whose
        message says `expected` (default "a number below {below}")."""
        name = f"{section}.{key}"
        if key not in table:
            raise InputError(f"{self.path}: key '{name}' is missing; expected a number.")
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(name, v, "a number")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(name, v, "a finite number")
        if positive and not v > 0:
            raise self.fail(name, v, "a positive number")
        if nonneg and v < 0:
            raise self.fail(name, v, "a non-negative number")
        if below is not None and not v < below:
            raise self.fail(name, v, expected or f"a number below {below:g}")
        return v

    def integer(self, table: dict, section: str, key: str, *, positive=True) -> int:
        name = f"{section}.{key}"
        if key not in table:
            raise InputError(f"{self.path}: key '{name}' is missing; expected an integer.")
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(name, v, "an integer")
        if positive and v <= 0:
            raise self.fail(name, v, "a positive integer")
        return v

    def number_list(self, table: dict, section: str, key: str, *, nonneg=True) -> list[float]:
        name = f"{section}.{key}"
        if key not in table:
            raise InputError(f"{self.path}: key '{name}' is missing; expected a list of numbers.")
        v = table[key]
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, list) or not v:
            raise self.fail(name, v, "a non-empty list of numbers")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
                raise self.fail(name, v, "a list of finite numbers")
            if nonneg and x < 0:
                raise self.fail(name, v, "a list of non-negative numbers")
            out.append(float(x))
        return out

    def check_keys(self, table: Any, section: str, required: tuple[str, ...], optional: tuple[str, ...] = ()):
        if not isinstance(table, dict):
            raise InputError(f"{self.path}: '{section}' is {table!r}; expected a table [{section}].")
        for k in table:
            if k not in required and k not in optional:
                allowed = ", ".join(required + tuple(o for o in optional if o not in required))
                raise InputError(f"{self.path}: unknown key '{section}.{k}'; expected one of: {allowed}.")
        for k in required:
            if k not in table and k not in optional:
                raise InputError(f"{self.path}: key '{section}.{k}' is missing.")


def read_toml(path: Path) -> dict:
    require_file(path, not_found=f"design file not found; expected a TOML design file or a bundled name "
                 f"({', '.join(BUNDLED)}).", expected="a TOML design file")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc}); expected a design file as in docs/formats.md §1.") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file; expected a TOML design file.") from None


def load_design(design: str | Path) -> DriveUnit:
    """Read and validate a design file (or a bundled example by name) into a `DriveUnit`.

    **Raises:** `InputError` with one sentence naming file, key, value and expectation.
    """
    path = resolve_design_path(design)
    data = read_toml(path)
    return design_from_dict(data, path)


def design_from_dict(data: dict, path: Path | str = "<design>") -> DriveUnit:
    """Validate a parsed design table (see `load_design`)."""
    ctx = Ctx(Path(path))
    parsers = _optional_section_parsers()
    for sec in data:
        if sec not in REQUIRED and sec not in parsers:
            allowed = ", ".join(list(REQUIRED) + list(parsers))
            raise InputError(f"{ctx.path}: unknown section [{sec}]; expected one of: {allowed}.")
    for sec in REQUIRED:
        if sec not in data:
            raise InputError(f"{ctx.path}: section [{sec}] is missing.")
        ctx.check_keys(data[sec], sec, REQUIRED[sec], OPTIONAL_KEYS.get(sec, ()))

    meta = data["meta"]
    for k in ("name", "description", "units"):
        if not isinstance(meta[k], str):
            raise ctx.fail(f"meta.{k}", meta[k], "a string")
    if meta["units"] != "SI":
        raise ctx.fail("meta.units", meta["units"], '"SI"')

    inertia = {k: ctx.number(data["inertia"], "inertia", k, positive=True) for k in DOFS}
    radius = {k: ctx.number(data["radius"], "radius", k, positive=True) for k in RADII}
    teeth = {k: ctx.integer(data["teeth"], "teeth", k) for k in RADII}
    stiffness = {k: ctx.number(data["stiffness"], "stiffness", k, positive=True) for k in ELEMENTS}
    damping = {k: ctx.number(data["damping"], "damping", k, nonneg=True) for k in ELEMENTS}
    for a, b in (("pinion1", "wheel1"), ("pinion2", "wheel2"), ("chainring", "sprocket")):
        rr = radius[b] / radius[a]
        tr = teeth[b] / teeth[a]
        if abs(rr / tr - 1.0) > 0.02:
            raise InputError(
                f"{ctx.path}: radius ratio radius.{b}/radius.{a} = {rr:.4g} disagrees with the teeth ratio "
                f"teeth.{b}/teeth.{a} = {tr:.4g} by {100 * abs(rr / tr - 1):.1f} %; expected within 2 %."
            )
    motor = {k: ctx.integer(data["motor"], "motor", k) for k in ("pole_pairs", "slots")}
    ex = data["excitation"]
    excitation = dict(
        motor_torque_noise_Nm=ctx.number(ex, "excitation", "motor_torque_noise_Nm", nonneg=True),
        noise_bandwidth_hz=ctx.number(ex, "excitation", "noise_bandwidth_hz", positive=True),
        rotor_order1_torque_rel=ctx.number(ex, "excitation", "rotor_order1_torque_rel", nonneg=True),
        transmission_error_mesh1_m=ctx.number_list(ex, "excitation", "transmission_error_mesh1_m"),
        transmission_error_mesh2_m=ctx.number_list(ex, "excitation", "transmission_error_mesh2_m"),
        chain_polygon_m=ctx.number(ex, "excitation", "chain_polygon_m", nonneg=True),
    )
    tb = data["test_bench"]
    load = tb.get("load", "viscous")
    if load != "viscous":
        raise ctx.fail("test_bench.load", load, '"viscous"')
    locked = tb.get("freewheel_locked", True)
    if not isinstance(locked, bool):
        raise ctx.fail("test_bench.freewheel_locked", locked, "true or false")

    model = DriveUnit(
        name=meta["name"],
        description=meta["description"],
        inertia=Inertia(**inertia),
        radius=Radius(**radius),
        teeth=Teeth(**teeth),
        stiffness=Stiffness(**stiffness),
        damping=Damping(**damping),
        motor=Motor(**motor),
        excitation=Excitation(**excitation),
        test_bench=TestBench(load=load, freewheel_locked=locked),
    )
    extras = {}
    for sec, parser in parsers.items():
        if sec in data:
            field, value = parser(data[sec], ctx, model)
            extras[field] = value
    if extras:
        model = attach_extensions(model, extras)
    return model


def attach_extensions(model, extras: dict[str, Any]):
    """Attach parsed optional sections to the model. The eMBD extension may turn the model into an extended one."""
    import equinox as eqx

    embd_builder = extras.pop("__embd__", None)
    for field, value in extras.items():
        model = eqx.tree_at(lambda m, f=field: getattr(m, f), model, value, is_leaf=lambda x: x is None)
    if embd_builder is not None:
        model = embd_builder(model)
    return model
