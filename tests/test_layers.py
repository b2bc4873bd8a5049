"""The package's layers, read from the source (AST, nothing imported): ``casp_hloc/utils``
imports nothing of the package above it but ``casp_hloc.conf``, and no two modules import each
other in a circle (imports inside functions count too)."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "casp_hloc"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str) -> set[str]:
    """The package modules ``name`` imports (``from pkg import mod`` names the module)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(base + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES]
            targets = subs if len(subs) == len(node.names) else subs + [base]
        else:
            continue
        for t in targets:
            while t and t not in MODULES:  # import a.b.c of a module a.b: the module
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


GRAPH = {name: imports_of(name) for name in MODULES}


def test_graph_is_read():
    assert "casp_hloc.utils.io" in GRAPH["casp_hloc.utils.records"]
    assert "casp_hloc.colmap" in GRAPH["casp_hloc.localize_common"]


def test_utils_import_only_utils_and_conf():
    bad = {name: sorted(t for t in targets
                        if not (t.startswith("casp_hloc.utils") or t == "casp_hloc.conf"))
           for name, targets in GRAPH.items() if name.startswith("casp_hloc.utils")}
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, bad


def test_no_import_cycles():
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(GRAPH[node]):
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name, [name])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)
