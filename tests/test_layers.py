"""The layers of the tree, read from its source: the method (``fapc``) imports neither the
server nor the client, the client never imports the server, no module imports another's
private names (or a name through a module that only imported it), and no import cycle,
not even through an import inside a function.

``python tests/test_layers.py`` prints every finding (the test asserts there are none).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"fapc": "fapc", "fapc.server": "server", "fapc.client": "client"}
GENERATED = ("fapc.v1.",)  # protoc's output imports what it imports


class Import(NamedTuple):
    module: str  # the importing module
    line: int
    target: str  # the module imported (or the one a name is imported from)
    name: str | None  # the name imported from ``target`` (None: ``import target``)


def modules() -> dict[str, Path]:
    """Every module of the three packages: dotted name -> file."""
    found = {}
    for package, folder in FOLDERS.items():
        base = ROOT / folder
        for path in base.rglob("*.py"):
            parts = path.relative_to(base).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join((package, *parts))
            if name.startswith(GENERATED) or ".venv" in path.parts:
                continue
            found[name] = path
    return found


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join([*base, *([node.module] if node.module else [])])


def imports(name: str, path: Path) -> Iterator[Import]:
    """Every import of the file, wherever it stands (functions included), of fapc names."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("fapc"):
                    yield Import(name, node.lineno, alias.name, None)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(name, path.name == "__init__.py", node)
            if target.startswith("fapc"):
                for alias in node.names:
                    yield Import(name, node.lineno, target, alias.name)


def defined_names(path: Path) -> set[str]:
    """Names a module defines itself (not those it imports), and those in its __all__."""
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign | ast.AugAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for target in targets:
                names |= {n.id for n in ast.walk(target) if isinstance(n, ast.Name)}
                if isinstance(target, ast.Name) and target.id == "__all__":
                    names |= {c.value for c in ast.walk(node.value)
                              if isinstance(c, ast.Constant) and isinstance(c.value, str)}
        elif isinstance(node, ast.If | ast.Try):  # e.g. a guarded definition
            for sub in ast.walk(node):
                if isinstance(sub, ast.FunctionDef | ast.ClassDef):
                    names.add(sub.name)
    return names


def private_attributes(name: str, path: Path, mods: dict[str, Path]) -> Iterator[str]:
    """``module._name`` uses of another module's private names (through its import)."""
    tree = ast.parse(path.read_text())
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            aliases |= {a.asname or a.name.split(".")[0]: a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(name, path.name == "__init__.py", node)
            aliases |= {a.asname or a.name: f"{target}.{a.name}" for a in node.names
                        if f"{target}.{a.name}" in mods}
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and node.attr.startswith("_")
                and not node.attr.startswith("__")):
            yield f"{path.relative_to(ROOT)}:{node.lineno}: private name {node.attr} of " \
                  f"{aliases[node.value.id]}"


def _edges(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the modules it imports (a name of a package that is a submodule counts as
    that submodule; a package's own __init__ only when a name is taken from it)."""
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for module, path in mods.items():
        for imp in imports(module, path):
            sub = f"{imp.target}.{imp.name}" if imp.name else None
            dest = sub if sub in mods else imp.target
            if dest in mods and dest != module:
                graph[module].add(dest)
    return graph


def cycles(mods: dict[str, Path]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    graph = _edges(mods)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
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
                out.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _layer(module: str) -> str:
    return next((p for p in ("fapc.server", "fapc.client") if module.startswith(p)), "fapc")


ALLOWED = {"fapc": {"fapc"}, "fapc.server": {"fapc", "fapc.server"},
           "fapc.client": {"fapc", "fapc.client"}}


def findings() -> list[str]:
    """Every breach of the rules in the module docstring, one line each."""
    mods = modules()
    defined = {m: defined_names(p) for m, p in mods.items()}
    out = []
    for module, path in mods.items():
        rel = path.relative_to(ROOT)
        for imp in imports(module, path):
            if _layer(imp.target) not in ALLOWED[_layer(module)]:
                out.append(f"{rel}:{imp.line}: {_layer(module)} imports {imp.target}")
            sub = f"{imp.target}.{imp.name}"
            if imp.name is None or imp.target == module or sub in mods or imp.name == "*":
                continue
            if imp.name.startswith("_") and not imp.name.startswith("__"):
                out.append(f"{rel}:{imp.line}: private name {imp.name} from {imp.target}")
            elif (imp.target in mods and mods[imp.target].name != "__init__.py"
                  and imp.name not in defined[imp.target]):
                out.append(f"{rel}:{imp.line}: {imp.name} imported through {imp.target}, "
                           "which does not define it")
        out += private_attributes(module, path, mods)
    out += [f"import cycle: {' -> '.join(c)}" for c in cycles(mods)]
    return list(dict.fromkeys(out))


def test_layers_private_names_and_cycles():
    assert findings() == []


if __name__ == "__main__":
    for line in findings():
        print(line)
