"""The package's layers (docs/ARCHITECTURE.md), checked on the source: no import cycle, module-level or inside a
function, and no module importing a higher layer — except the command functions, `run_*` and their `_write_*` steps,
which parse, call the library and write its report (they may reach the report layer)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "torsion_jax"

# the layers, lowest first (docs/ARCHITECTURE.md): a module may import its own layer and those below it
LAYERS: list[tuple[str, ...]] = [
    ("errors", "names", "outputs", "progress", "jaxcache", "linalg", "schemas", "craig_bampton",
     "measurement_chain"),
    ("model", "model.drive_unit", "model.elements", "model.excitation", "model.orders", "model.bodies", "model.embd",
     "design"),
    ("measurement", "importer"),
    ("modal", "batched", "freqresp", "simulate", "labelled"),
    ("spectra", "tables"),
    ("fit", "synthetic", "sweep", "tolerance", "ladder"),
    ("diagnosis", "diagnosis.parameters", "diagnosis.likelihood", "diagnosis.candidates", "diagnosis.campaign",
     "diagnosis.simulated", "diagnosis.search", "diagnosis.discrepancies", "diagnosis.core", "diagnose"),
    ("report", "report._layout", "report.spectra", "report.fit", "report.ladder", "report.sweep",
     "report.diagnose"),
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
            if func is not None and func.startswith(("run_", "_write_")) and t.startswith("report"):
                continue  # a command function writes its report
            bad.append(f"{m} ({func or 'module level'}) imports {t}")
    assert bad == []
