"""Imports point one way: read from the AST of every module of lidpm_model/, lidpm_data/ and pipelines/ (deferred
imports inside functions count), no package holds an import circle, no private name crosses modules, and the
layering holds (lidpm_data and lidpm_model import nothing of the other packages)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lidpm_model", "lidpm_data", "pipelines")


def modules() -> dict[str, tuple[Path, bool]]:
    """{dotted name: (file, is a package __init__)} of the three packages."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    return out


def imports(name: str, file: Path, is_pkg: bool, known: dict) -> list[tuple[str, str | None, int]]:
    """(module imported, name imported from it or None, line) for every import statement of the module, at any
    depth; only modules of the three packages."""
    here = name if is_pkg else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(file.read_text(), str(file))):
        if isinstance(node, ast.Import):
            found += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] in PACKAGES]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[: len(here.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] not in PACKAGES:
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                found.append((sub, None, node.lineno) if sub in known else (target, a.name, node.lineno))
    return found


def graph() -> dict[str, set[str]]:
    known = modules()
    return {m: {t for t, _, _ in imports(m, f, p, known) if t in known and t != m} for m, (f, p) in known.items()}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges[v]):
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

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_checker_sees_circles_and_deferred_imports():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    known = modules()
    edges = graph()
    assert "lidpm_model.loader" in known and "lidpm_model.checkpoint" in edges["lidpm_model.loader"]
    # pipelines/complete.py imports lidpm_model only inside functions: those count
    assert "lidpm_model.loader" in edges["pipelines.complete"]
    # ``from . import layout`` inside the store package is an edge to that module, not to the package itself
    assert "lidpm_data.store.layout" in edges["lidpm_data.store.scans"]
    assert "lidpm_data.store" not in edges["lidpm_data.store.scans"]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_circle(package):
    edges = graph()
    inside = {m: {t for t in ts if t.split(".")[0] == package} for m, ts in edges.items() if m.split(".")[0] == package}
    assert cycles(inside) == []


def test_no_private_name_is_imported_across_modules():
    known = modules()
    bad = []
    for m, (f, is_pkg) in known.items():
        for target, name, line in imports(m, f, is_pkg, known):
            if name is not None and name.startswith("_") and not name.startswith("__"):
                bad.append(f"{f.relative_to(ROOT)}:{line} imports {name} from {target}")
            private_module = [p for p in target.split(".") if p.startswith("_") and not p.startswith("__")]
            if private_module and not m.startswith(target.rpartition(".")[0] + "."):
                bad.append(f"{f.relative_to(ROOT)}:{line} imports the private module {target} from outside its package")
    assert bad == []


def test_layering():
    edges = graph()
    for m, targets in edges.items():
        top = m.split(".")[0]
        if top in ("lidpm_data", "lidpm_model"):
            assert {t.split(".")[0] for t in targets} <= {top}, (m, sorted(targets))
