"""The package's layers (docs/ARCHITECTURE.md), checked on the source: no import cycle, module-level or inside a
function, no module importing a higher layer, no analysis asking which model class it has."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "torsion_jax"

# the layers, lowest first (docs/ARCHITECTURE.md): a module may import its own layer and those below it
LAYERS: list[tuple[str, ...]] = [
    ("errors", "names", "outputs", "progress", "jaxcache", "linalg", "schemas", "craig_bampton",
     "stats", "measurement_chain"),
    ("model", "model.base", "model.chain", "model.drive_unit", "model.elements", "model.excitation", "model.orders",
     "model.bodies", "model.bearings", "model.embd", "model.linearisation", "design"),
    ("measurement", "measurement.channels", "measurement.validate", "measurement.data", "measurement.formats",
     "importer"),
    ("modal", "batched", "freqresp", "freqresp.kernels", "freqresp.lines", "freqresp.operator", "freqresp.tones",
     "freqresp.psd", "simulate", "labelled"),
    ("spectra", "spectra.segments", "spectra.estimation", "spectra.peaks", "spectra.designations", "spectra.orders",
     "spectra.record", "tables"),
    ("problem", "problem.options", "problem.runs", "problem.programs", "problem.spectrum"),
    ("fit", "fit.objective", "fit.optimise", "fit.uncertainty", "fit.result", "synthetic", "sweep", "sweep.ranges",
     "sweep.sampling", "sweep.margins", "sweep.evaluate", "sweep.devices", "sweep.io", "sweep.run", "sweep.improve",
     "tolerance", "ladder"),
    ("diagnosis", "diagnosis.parameters", "diagnosis.likelihood", "diagnosis.candidates", "diagnosis.campaign",
     "diagnosis.simulated", "diagnosis.estimates", "diagnosis.search", "diagnosis.discrepancies", "diagnosis.core", "diagnose"),
    ("report", "report._layout", "report.spectra", "report.fit", "report.ladder", "report.sweep",
     "report.runup", "report.diagnose"),
    ("commands", "commands.modes", "commands.simulate", "commands.spectrum", "commands.fit", "commands.diagnose",
     "commands.ladder", "commands.import_", "commands.sweep"),
    ("cli",),
]


def _modules() -> dict[str, Path]:
    out = {}
    for p in SRC.rglob("*.py"):
        rel = p.relative_to(SRC).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out[".".join(parts) or "torsion_jax"] = p
    return out


def _imports(name: str, path: Path, known) -> list[tuple[str, str | None]]:
    """(imported module, enclosing function name or None) of every import in `path` that names a package module."""
    tree = ast.parse(path.read_text())
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = []

    def visit(node, func):
        for child in ast.iter_child_nodes(node):
            f = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) and func is None else func
            if isinstance(child, ast.ImportFrom) and child.level:
                base = pkg[: len(pkg) - child.level + 1] if child.level > 1 else pkg
                mod = ".".join([*base, *([child.module] if child.module else [])])
                for cand in [mod] + [f"{mod}.{a.name}".lstrip(".") for a in child.names]:
                    if cand in known and cand != name:
                        found.append((cand, f))
            elif isinstance(child, ast.ImportFrom) and (child.module or "").startswith("torsion_jax"):
                mod = child.module.removeprefix("torsion_jax").lstrip(".")
                if mod in known and mod != name:
                    found.append((mod, f))
            visit(child, f)

    visit(tree, None)
    return found


def _graph():
    mods = _modules()
    known = set(mods)
    return mods, {m: _imports(m, p, known) for m, p in mods.items()}


def test_every_module_has_a_layer():
    mods, _ = _graph()
    layered = {m for layer in LAYERS for m in layer}
    assert set(mods) - {"torsion_jax"} == layered, (set(mods) - layered - {"torsion_jax"}, layered - set(mods))


def test_no_import_cycle():
    """Tarjan's strongly connected components of the import graph (function-level imports included)."""
    _, g = _graph()
    edges = {m: {t for t, _ in v if t != "torsion_jax"} for m, v in g.items()}
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in edges:
        if v not in index:
            strong(v)
    assert comps == []


def test_no_module_imports_a_higher_layer():
    _, g = _graph()
    level = {m: i for i, layer in enumerate(LAYERS) for m in layer}
    bad = []
    for m, imps in g.items():
        if m == "torsion_jax":
            continue
        for t, func in imps:
            if t == "torsion_jax" or level[t] <= level[m]:
                continue
            bad.append(f"{m} ({func or 'module level'}) imports {t}")
    assert bad == []


def test_no_analysis_asks_which_model_class_it_has():
    """Outside the model layer, no `isinstance(…, DriveUnit | ExtendedDriveUnit)`, no `type(x) is C`, no
    `model.drive is model`, no `hasattr(model, …)` and no `getattr(model, "name", default)` (also on attributes that
    hold a model, `d.design_model`): the analyses use the `AbstractDriveModel` interface."""
    bad = []
    for name, path in _modules().items():
        if name.startswith("model"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            bad += _class_comparisons(name, node)
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and len(node.args) in (2, 3)):
                continue
            a0, a1 = node.args[:2]
            modelish = _modelish(a0)
            if node.func.id == "isinstance" and any(
                isinstance(n, ast.Name) and n.id in ("DriveUnit", "ExtendedDriveUnit") for n in ast.walk(a1)
            ):
                bad.append(f"{name}:{node.lineno} isinstance(…, {ast.unparse(a1)})")
            if node.func.id == "hasattr" and modelish:
                bad.append(f"{name}:{node.lineno} hasattr({ast.unparse(a0)}, {ast.unparse(a1)})")
            if (node.func.id == "getattr" and modelish and len(node.args) == 3 and isinstance(a1, ast.Constant)):
                bad.append(f"{name}:{node.lineno} getattr({ast.unparse(a0)}, {a1.value!r}, default)")
    assert bad == []


MODEL_NAMES = ("model", "design", "m", "mdl", "design_model", "drive")


def _modelish(node) -> bool:
    """A name or attribute that holds a model: `model`, `d.design_model`, `self.model`, `model.drive`."""
    if isinstance(node, ast.Name):
        return node.id in MODEL_NAMES
    return isinstance(node, ast.Attribute) and node.attr in MODEL_NAMES


def _class_comparisons(module: str, node) -> list[str]:
    """`type(x) is C`, `type(x) == C` (any x: a class test is a class test) and `model.drive is model` (the 8-DOF
    model's way of saying which class it is)."""
    if not isinstance(node, ast.Compare) or not any(isinstance(o, ast.Is | ast.IsNot | ast.Eq | ast.NotEq)
                                                   for o in node.ops):
        return []
    sides = [node.left, *node.comparators]
    if any(isinstance(s, ast.Call) and isinstance(s.func, ast.Name) and s.func.id == "type" for s in sides):
        return [f"{module}:{node.lineno} {ast.unparse(node)}"]
    if any(isinstance(s, ast.Attribute) and s.attr == "drive" for s in sides) and any(_modelish(s) for s in sides):
        texts = {ast.unparse(s) for s in sides}
        if any(f"{t}.drive" in texts for t in texts):
            return [f"{module}:{node.lineno} {ast.unparse(node)}"]
    return []


def test_class_checks_are_caught():
    """The checks above can fail: each pattern they forbid, in a snippet, is reported."""
    snippets = ["type(model) is DriveUnit", "type(x) == Foo", "model.drive is model", "model.drive is not model"]
    for src in snippets:
        node = ast.parse(src).body[0].value
        assert _class_comparisons("snippet", node), src
    assert not _class_comparisons("snippet", ast.parse("model.drive is None").body[0].value)
    assert _modelish(ast.parse("d.design_model").body[0].value)


def test_no_private_module_of_a_dependency():
    """No import of a private module of another package (`diffrax._solver...`, `equinox.internal`), and no module
    object of another package looked up to be patched (`sys.modules.get("diffrax._integrate")`)."""
    bad = []
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            mods = []
            if isinstance(node, ast.ImportFrom) and not node.level:
                mods = [node.module or ""]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                mods = [node.value] if node.value.split(".")[0] in ("diffrax", "equinox", "optax", "jax") else []
            for mod in mods:
                parts = mod.split(".")
                if parts[0] == "torsion_jax" or len(parts) < 2:
                    continue
                if any(q.startswith("_") for q in parts[1:]) or parts[:2] == ["equinox", "internal"]:
                    bad.append(f"{name}:{node.lineno} {mod}")
    assert bad == []


def test_both_models_implement_the_interface():
    """Equinox refuses to build a model that leaves an abstract method of `AbstractDriveModel` out."""
    import equinox as eqx
    import pytest

    from torsion_jax.model.base import AbstractDriveModel
    from torsion_jax.model.drive_unit import DriveUnit
    from torsion_jax.model.embd import ExtendedDriveUnit

    assert issubclass(DriveUnit, AbstractDriveModel) and issubclass(ExtendedDriveUnit, AbstractDriveModel)

    class Incomplete(AbstractDriveModel):
        drive: eqx.Module | None = None

    with pytest.raises(TypeError, match="abstract"):
        Incomplete()


def test_no_private_name_imported_across_modules():
    """`from .x import _name` would tie a module to another's internals: make the name public or move it."""
    bad = []
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("torsion_jax")):
                bad += [f"{name}:{node.lineno} {a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    assert bad == []


def test_the_diagnosis_does_not_import_the_fit():
    """The fit and the diagnosis are two strategies on the one spectral problem (`problem/`): neither reaches into
    the other (the layers alone would let the diagnosis, one layer up, import the fit)."""
    _, g = _graph()
    bad = [f"{m} ({func or 'module level'}) imports {t}" for m, imps in g.items()
           if m == "diagnose" or m.startswith("diagnosis") for t, func in imps if t == "fit" or t.startswith("fit.")]
    assert bad == []
