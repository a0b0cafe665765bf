"""JSON Schemas of the file formats (docs/formats.md), shipped with the package.

- `drive-unit-measurement-1`: the measurement sidecar (the reader takes its keys, enums and units from it);
- `design-1`: the design TOML file as parsed by `tomllib`;
- `modes-1`, `spectrum-1`, `ladder-1`, `sweep-1`, `fit-1`, `diagnosis-1`: the JSON outputs of the commands.

`validate(obj, name)` checks an object against one with the `jsonschema` package, when installed; the readers
themselves do not need it (their checks go further: data files, units, plausibility).
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources

NAMES = ("drive-unit-measurement-1", "design-1", "modes-1", "spectrum-1", "ladder-1", "sweep-1", "fit-1", "diagnosis-1")


@cache
def load_schema(name: str) -> dict:
    """The JSON Schema `name` (e.g. `"drive-unit-measurement-1"`) as a dict."""
    if name not in NAMES:
        raise ValueError(f"no schema {name!r}; expected one of: {', '.join(NAMES)}")
    text = resources.files(__name__).joinpath(f"{name}.schema.json").read_text(encoding="utf-8")
    return json.loads(text)


def schema_path(name: str) -> str:
    """The file of schema `name` inside the installed package."""
    load_schema(name)
    return str(resources.files(__name__).joinpath(f"{name}.schema.json"))


def validate(obj, name: str) -> None:
    """Raise `jsonschema.ValidationError` when `obj` does not follow schema `name` (needs `jsonschema`)."""
    try:
        import jsonschema
    except ImportError:
        raise ImportError("validate needs jsonschema, which is not installed; pip install jsonschema") from None
    jsonschema.validate(obj, load_schema(name))
