"""The house's rules, read from the code's own imports: layers import only downward, no import circle,
the product never imports the training package, and neither the product nor the training command imports the
experiments (experiments/README.md) or reads a file of theirs."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# lowest first; a module may import its own layer and those before it
LAYERS = ("service.core", "service.solvers", "service.edge", "service.tools", "service.cli")


def _modules(package: str) -> dict[str, Path]:
    base = ROOT / package.replace(".", "/")
    out = {}
    for path in sorted(base.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(path: Path, module: str) -> set[str]:
    """Every module named by an import anywhere in the file (function-level imports too)."""
    names: set[str] = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # `from service.core import libm`
    return names


def _graph() -> dict[str, set[str]]:
    modules = {**_modules("service"), **_modules("training"), **_modules("schemas")}
    return {m: {n for n in _imports(p, m) if n in modules and n != m} for m, p in modules.items()}


def _layer(module: str) -> int | None:
    for i, layer in enumerate(LAYERS):
        if module == layer or module.startswith(layer + "."):
            return i
    return None


def test_the_product_never_imports_the_training_package() -> None:
    offenders = {m: sorted(n for n in deps if n.split(".")[0] == "training")
                 for m, deps in _graph().items() if m.startswith("service")}
    assert {m: d for m, d in offenders.items() if d} == {}


def _strings(path: Path) -> set[str]:
    """The string constants of the code, docstrings left out (a docstring may cite a study)."""
    tree = ast.parse(path.read_text())
    docs = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    return {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in docs}


def test_neither_the_product_nor_training_imports_or_opens_the_experiments() -> None:
    modules = {**_modules("service"), **_modules("training"), **_modules("schemas")}
    importing = sorted(m for m, p in modules.items() if any(n.split(".")[0] == "experiments" for n in _imports(p, m)))
    opening = sorted(m for m, p in modules.items() if any("experiments" in s for s in _strings(p)))
    assert (importing, opening) == ([], [])


def test_each_layer_imports_only_its_own_layer_and_those_below() -> None:
    upward = []
    for module, deps in _graph().items():
        mine = _layer(module)
        if mine is None:
            continue
        upward += [f"{module} -> {d}" for d in deps if (_layer(d) or 0) > mine]
    assert upward == []


def test_no_import_circle() -> None:
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert circles == []


def test_the_rules_see_the_imports_they_judge() -> None:
    """The reader itself: a known downward import and a function-level one are found."""
    graph = _graph()
    assert "service.core.kinematics" in graph["service.solvers.result"]
    assert "service.solvers.acceptance" in graph["service.solvers.registry"]  # imported inside a function
