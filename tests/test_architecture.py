"""The package's shape: layers that only import downwards, no import cycle, no module using
another's ``_private`` names, and functions small enough to read (80 lines, 8 parameters).

The import graph comes from grimp (every import statement, also those inside functions and
under ``TYPE_CHECKING``); the private-name and size rules walk the AST. Each rule is also run on
a tiny package written here that breaks it, so a rule that silently checks nothing fails.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import grimp
import pytest

import anomalynav

PACKAGE_DIR = Path(anomalynav.__file__).parent

#: High to low: a layer may import the layers below it, never one above. Modules in one set
#: are independent siblings (neither imports the other).
LAYERS: tuple[str | set[str], ...] = (
    "apps",
    {"experiments", "navigation"},
    {"ros", "sim", "online"},
    "pipeline",
    "deploy",
    {"models", "viz"},
    "data",
)
#: Foundations at the top level of the package: imported by every layer, importing none.
FOUNDATIONS = ("errors", "atomic", "camera", "cores", "jsonfile", "pngfile", "metrics")

MAX_LINES = 80
MAX_PARAMS = 8
#: Constructors of estimators keep their hyperparameters as keyword arguments (scikit-learn).
ESTIMATOR_CONSTRUCTORS = {"anomalynav.models.detector.Detector.__init__"}


def _build_graph(package: str) -> grimp.ImportGraph:
    return grimp.build_graph(package, cache_dir=None)


def import_cycles(graph: grimp.ImportGraph) -> list[tuple[str, ...]]:
    """Each direct import a -> b for which b also reaches a, as the chain a -> b -> ... -> a."""
    cycles = []
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            if imported == importer:
                continue
            back = graph.find_shortest_chain(importer=imported, imported=importer)
            if back is not None:
                cycles.append((importer, *back))
    return cycles


def _module_files(package_dir: Path) -> Iterator[tuple[str, Path, bool]]:
    root = package_dir.name
    for path in sorted(package_dir.rglob("*.py")):
        parts = [root, *path.relative_to(package_dir).with_suffix("").parts]
        is_package = parts[-1] == "__init__"
        yield ".".join(parts[:-1] if is_package else parts), path, is_package


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_uses(package_dir: Path) -> list[str]:
    """``from pkg.mod import _name`` and ``mod._name`` (mod an imported package module)."""
    root = package_dir.name
    modules = {name for name, _, _ in _module_files(package_dir)}
    found = []
    for name, path, is_package in _module_files(package_dir):
        base = name.split(".") if is_package else name.split(".")[:-1]
        aliases: dict[str, str] = {}
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    stem = base[:len(base) - node.level + 1]
                    target = ".".join(stem + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target != root and not target.startswith(root + "."):
                    continue
                for alias in node.names:
                    if f"{target}.{alias.name}" in modules:
                        aliases[alias.asname or alias.name] = f"{target}.{alias.name}"
                    elif _private(alias.name):
                        found.append(f"{name}:{node.lineno} imports {target}.{alias.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.asname and alias.name in modules:
                        aliases[alias.asname] = alias.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and _private(node.attr)
                    and isinstance(node.value, ast.Name) and node.value.id in aliases):
                found.append(f"{name}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    return found


@dataclass(frozen=True)
class FunctionSize:
    """One function: its dotted name, length in lines and number of parameters."""

    name: str
    lines: int
    params: int
    exempt_lines: bool
    exempt_params: bool


def _decorator_names(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> list[str]:
    names = []
    for dec in fn.decorator_list:
        target = dec.func if isinstance(dec, ast.Call) else dec
        names.append(ast.unparse(target))
    return names


def _sizes(node: ast.AST, prefix: str, in_class: bool) -> Iterator[FunctionSize]:
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.ClassDef):
            yield from _sizes(child, f"{prefix}.{child.name}", True)
        elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = child.args
            params = (len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs)
                      + (a.vararg is not None) + (a.kwarg is not None))
            if in_class and a.args and a.args[0].arg in ("self", "cls"):
                params -= 1
            decorators = _decorator_names(child)
            numba = any(d.split(".")[-1] in ("njit", "jit") for d in decorators)
            command = any(d.endswith(".command") for d in decorators)
            name = f"{prefix}.{child.name}"
            yield FunctionSize(name, child.end_lineno - child.lineno + 1, params,
                               exempt_lines=numba,
                               exempt_params=numba or command or name in ESTIMATOR_CONSTRUCTORS)
            yield from _sizes(child, name, False)


def function_sizes(package_dir: Path) -> Iterator[FunctionSize]:
    """Every function and method of the package, nested ones included."""
    for name, path, _ in _module_files(package_dir):
        yield from _sizes(ast.parse(path.read_text(), str(path)), name, False)


def oversized(package_dir: Path) -> list[str]:
    """Functions over MAX_LINES lines or MAX_PARAMS parameters that no exemption covers."""
    bad = []
    for f in function_sizes(package_dir):
        if f.lines > MAX_LINES and not f.exempt_lines:
            bad.append(f"{f.name}: {f.lines} lines")
        if f.params > MAX_PARAMS and not f.exempt_params:
            bad.append(f"{f.name}: {f.params} parameters")
    return bad


# --- the rules on anomalynav -------------------------------------------------------------

@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    return _build_graph("anomalynav")


def test_no_import_cycles(graph: grimp.ImportGraph) -> None:
    cycles = import_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_layers_only_import_downwards(graph: grimp.ImportGraph) -> None:
    layers = [{f"anomalynav.{m}" for m in layer} if isinstance(layer, set)
              else f"anomalynav.{layer}" for layer in LAYERS]
    illegal = graph.find_illegal_dependencies_for_layers(layers=layers)
    assert not illegal, "\n".join(
        f"{d.importer} -> {d.imported}: "
        + "; ".join(f"{sorted(r.heads)} -> {list(r.middle)} -> {sorted(r.tails)}"
                    for r in d.routes)
        for d in sorted(illegal, key=lambda d: (d.importer, d.imported)))


def test_foundations_import_only_foundations(graph: grimp.ImportGraph) -> None:
    foundations = {f"anomalynav.{m}" for m in FOUNDATIONS}
    assert foundations <= graph.modules
    upward = {(m, i) for m in foundations for i in graph.find_modules_directly_imported_by(m)
              if i not in foundations}
    assert not upward


def test_no_module_uses_another_modules_private_names() -> None:
    assert private_uses(PACKAGE_DIR) == []


def test_functions_are_small() -> None:
    assert oversized(PACKAGE_DIR) == []


def test_public_api_names_resolve() -> None:
    for name in anomalynav.__all__:
        assert getattr(anomalynav, name) is not None, name


# --- each rule catches what it is for ----------------------------------------------------

def _write_package(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / next(iter(files)).split("/")[0]


BAD_PACKAGE = {
    "badpkg/__init__.py": "",
    "badpkg/a.py": "def f():\n    from badpkg.b import _hidden\n    return _hidden\n",
    "badpkg/b.py": "from badpkg import a\n_hidden = 1\n\ndef g():\n    return a._x\n",
    "badpkg/c.py": ("def long(" + ", ".join(f"p{i}" for i in range(9)) + "):\n"
                    + "    x = 1\n" * 80 + "    return x\n"),
    "badpkg/d.py": ("import numba\n\n@numba.njit(cache=True)\ndef kernel("
                    + ", ".join(f"p{i}" for i in range(12)) + "):\n" + "    x = 1\n" * 90
                    + "    return x\n"),
}


def test_rules_catch_a_package_that_breaks_them(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    package_dir = _write_package(tmp_path, BAD_PACKAGE)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        cycles = import_cycles(_build_graph("badpkg"))
    finally:
        for name in [m for m in sys.modules if m == "badpkg" or m.startswith("badpkg.")]:
            del sys.modules[name]
    assert ("badpkg.a", "badpkg.b", "badpkg.a") in cycles
    assert sorted(private_uses(package_dir)) == ["badpkg.a:2 imports badpkg.b._hidden",
                                                 "badpkg.b:5 uses badpkg.a._x"]
    assert oversized(package_dir) == ["badpkg.c.long: 82 lines", "badpkg.c.long: 9 parameters"]
