"""The server's modules import each other without cycles (function-level imports counted)
and without taking another module's private names; fapc itself never imports the server."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SERVER = ROOT / "server"


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, names) of every import in ``path``, at any depth (``import x``: names [])."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names]
    return found


def _server_edges() -> dict[str, set[str]]:
    """Server module -> the server modules it imports."""
    names = {p.stem for p in SERVER.glob("*.py")}
    edges: dict[str, set[str]] = {}
    for path in SERVER.glob("*.py"):
        deps = set()
        for module, imported in _imports(path):
            if module == "fapc.server":
                deps |= {n for n in imported if n in names}
            elif module.startswith("fapc.server."):
                deps.add(module.split(".")[2])
        edges[path.stem] = deps - {path.stem}
    return edges


def test_the_server_modules_import_each_other_without_a_cycle():
    edges, done, path = _server_edges(), set(), []

    def visit(module: str) -> None:
        assert module not in path, f"import cycle: {' -> '.join([*path, module])}"
        if module in done:
            return
        path.append(module)
        for dep in sorted(edges.get(module, ())):
            visit(dep)
        path.pop()
        done.add(module)

    for module in sorted(edges):
        visit(module)


def test_no_module_imports_another_modules_private_names():
    private = [f"{path.relative_to(ROOT)}: {name} from {module}"
               for folder in (SERVER, ROOT / "client", ROOT / "fapc")
               for path in folder.rglob("*.py")
               for module, names in _imports(path) if module.startswith("fapc.server")
               for name in names if name.startswith("_")]
    assert private == []


def test_the_method_never_imports_the_server():
    assert [str(p.relative_to(ROOT)) for p in (ROOT / "fapc").rglob("*.py")
            if any(m.startswith("fapc.server") for m, _ in _imports(p))] == []
