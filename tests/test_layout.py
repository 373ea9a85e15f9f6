"""The package's layout (docs/architecture.md): apps are thin and imported by nothing, there is no import cycle,
and each library package imports only the packages before it, apart from the two exceptions the docs name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
APPS = ("train", "evaluate", "predict", "export", "reproduce", "summarize", "map")
#: the library packages in their order (a package may import the ones before it)
ORDER = ("common", "data", "refine", "models", "experiment", "scoring", "inference", "report")
#: the imports against that order that docs/architecture.md names
EXCEPTIONS = {
    ("reloc.experiment.runner", "reloc.scoring.scorer"),
    ("reloc.experiment.runner", "reloc.scoring.refinement"),
    ("reloc.experiment.runner", "reloc.scoring.summary"),
    ("reloc.experiment.runner", "reloc.report.evaluation"),
    ("reloc.experiment.sweep", "reloc.report.sweep_summary"),
}


def module_names() -> dict[str, Path]:
    out = {}
    for p in (SRC / "reloc").rglob("*.py"):
        parts = p.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def imported_by_name(node: ast.AST) -> list[str]:
    """The module of an ``importlib.import_module("reloc....")`` (or ``import_module(...)``) call with a literal
    name, else nothing."""
    if not isinstance(node, ast.Call) or not node.args:
        return []
    f, arg = node.func, node.args[0]
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
    literal = isinstance(arg, ast.Constant) and isinstance(arg.value, str)
    return [arg.value] if name == "import_module" and literal and arg.value.startswith("reloc") else []


def import_graph(sources: dict[str, str] | None = None) -> dict[str, set[str]]:
    """Every import of every module (also those inside functions, and ``importlib.import_module`` of a literal
    name), as module names of the package. An import of a module's own parent package is left out (it runs before
    the module anyway). ``sources``: module name -> its text (default: the package's files)."""
    if sources is None:
        sources = {m: p.read_text(encoding="utf-8") for m, p in module_names().items()}
    mods = set(sources)
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, text in sources.items():
        pkg = m if any(o.startswith(m + ".") for o in mods) else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Call):
                targets = imported_by_name(node)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(parts) + (f".{base}" if base else "")
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
                targets = subs or [base]
            else:
                continue
            graph[m].update(t for t in targets if t in mods and t != m and not m.startswith(t + "."))
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    assert cycles(import_graph()) == []


def test_no_library_module_imports_an_app():
    apps = {f"reloc.{a}" for a in APPS}
    bad = {m: sorted(ts & apps) for m, ts in import_graph().items() if m not in apps and ts & apps}
    assert bad == {}


@pytest.mark.parametrize("app", APPS)
def test_apps_are_thin(app):
    lines = (SRC / "reloc" / f"{app}.py").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 40, f"reloc/{app}.py has {len(lines)} lines: its logic belongs in the library"


def test_lazy_and_by_name_imports_are_read():
    sources = {"reloc.scoring.x": 'import importlib\n\ndef f():\n    return importlib.import_module("reloc.report.y")\n',
               "reloc.scoring.z": "def g():\n    from reloc.inference.w import v\n    return v\n",
               "reloc.report.y": "", "reloc.inference.w": "v = 1\n"}
    graph = import_graph(sources)
    assert graph["reloc.scoring.x"] == {"reloc.report.y"} and graph["reloc.scoring.z"] == {"reloc.inference.w"}
    assert later_layer_imports(graph) == {("reloc.scoring.x", "reloc.report.y"), ("reloc.scoring.z", "reloc.inference.w")}


def later_layer_imports(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """``(module, imported)`` where a library package imports a later one (:data:`ORDER`)."""
    rank = {p: i for i, p in enumerate(ORDER)}
    against = set()
    for m, targets in graph.items():
        parts = m.split(".")
        if len(parts) < 3 or parts[1] not in rank:
            continue
        for t in targets:
            tp = t.split(".")
            if len(tp) >= 2 and tp[1] in rank and rank[tp[1]] > rank[parts[1]]:
                against.add((m, t))
    return against


def test_packages_import_only_those_before_them():
    assert later_layer_imports(import_graph()) == EXCEPTIONS
    # nothing in the library imports runner but experiment.reproduce (a paper table's runs)
    users = {m for m, ts in import_graph().items() if "reloc.experiment.runner" in ts}
    assert users <= {"reloc.train", "reloc.experiment.reproduce"}
