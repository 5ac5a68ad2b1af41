"""The package's layout: one import name (diffren.*), no import cycle in the runtime (lazy imports
included), every module importable, no runtime function over 80 lines."""
from __future__ import annotations

import ast
import importlib
import pkgutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOPS = ("runtime", "train", "export", "synth")


def _py_files(top: str):
    return sorted((ROOT / top).rglob("*.py"))


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return "diffren." + ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at module level or inside functions, as absolute names."""
    tree = ast.parse(path.read_text())
    name = _module_name(path)
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def test_code_imports_one_name():
    """No file imports the bare top-level names (runtime, train, export, synth): only diffren.*."""
    bad = []
    for top in TOPS + ("tests", "scripts", "experiments", "diffren"):
        for p in _py_files(top) if (ROOT / top).is_dir() else []:
            for m in _imports(p):
                if m.split(".")[0] in TOPS:
                    bad.append(f"{p.relative_to(ROOT)}: {m}")
    assert not bad, "bare imports:\n" + "\n".join(sorted(set(bad)))


def _runtime_graph() -> dict[str, set[str]]:
    mods = {_module_name(p): p for p in _py_files("runtime")}
    graph = {}
    for m, p in mods.items():
        deps = set()
        for imp in _imports(p):
            # the deepest runtime module the import names
            parts = imp.split(".")
            for k in range(len(parts), 2, -1):
                cand = ".".join(parts[:k])
                if cand in mods:
                    deps.add(cand)
                    break
        deps.discard(m)
        graph[m] = {d for d in deps if not m.startswith(d + ".") and not (d.endswith("runtime") and m != d)}
    return graph


def test_runtime_has_no_import_cycles():
    """Tarjan's strongly connected components of the runtime's import graph (lazy imports
    included; a package's own ``__init__`` excluded from its children's edges) are all single
    modules."""
    g = _runtime_graph()
    index, low, stack, on, sccs = {}, {}, [], set(), []

    def visit(v, counter=[0]):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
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
            sccs.append(comp)

    for v in g:
        if v not in index:
            visit(v)
    cycles = [sorted(c) for c in sccs if len(c) > 1]
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize("top", ["runtime", "export.bench"])
def test_every_module_imports(top):
    pkg = importlib.import_module(f"diffren.{top}")
    for info in pkgutil.walk_packages(pkg.__path__, prefix=pkg.__name__ + "."):
        if info.name.endswith("__main__"):
            continue
        importlib.import_module(info.name)


def test_runtime_functions_are_short():
    """No runtime function or method runs over 80 lines (docstring included)."""
    long = []
    for p in _py_files("runtime"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 80:
                    long.append(f"{p.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "functions over 80 lines:\n" + "\n".join(long)
