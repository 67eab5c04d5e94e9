"""The import graph: no module imports itself through others, and layers only look down.

Every import counts: at module level, inside a function (a deferred import hides a
circle, it does not remove it) and under `if TYPE_CHECKING:` (an annotation that names a
module above is the same dependency, only unchecked). The layers, highest first (as
docs/architecture.md lists them): a module may import its own layer and the ones below
it, never one above.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

DOC = SRC.parent / "docs" / "architecture.md"


def _documented_layers() -> tuple[tuple[str, ...], ...]:
    """The layers of docs/architecture.md's table ("| layer, highest first | modules |"),
    highest first: each row's backquoted module names."""
    text = DOC.read_text()
    table = text[text.index("| layer, highest first | modules |") :].split("\n\n")[0]
    rows = [r for r in table.splitlines()[2:] if r.startswith("|")]
    return tuple(tuple(re.findall(r"`([\w.]+)`", r.split("|")[2])) for r in rows)


LAYERS = _documented_layers()


def _name(path: Path) -> str:
    name = ".".join(path.relative_to(SRC).with_suffix("").parts)
    return name.removesuffix(".__init__")


def _imports(path: Path, modules: set[str]) -> set[str]:
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if (
                isinstance(child, ast.ImportFrom)
                and child.level == 0
                and child.module
                and child.module.split(".")[0] == "collage"
            ):
                # `from pkg import submodule` imports the submodule (a parent package's
                # __init__ runs for any import below it, so it is no edge of its own)
                subs = {f"{child.module}.{a.name}" for a in child.names} & modules
                out.update(subs)
                if len(subs) < len(child.names):
                    out.add(child.module)
            elif isinstance(child, ast.Import):
                out.update(a.name for a in child.names if a.name.split(".")[0] == "collage")
            visit(child)

    visit(ast.parse(path.read_text()))
    return out


def _graph() -> dict[str, set[str]]:
    modules = {_name(p): p for p in (SRC / "collage").rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name not in modules and "." in name:
            name = name.rsplit(".", 1)[0]
        return name if name in modules else None

    names = set(modules)
    return {
        m: {t for i in _imports(p, names) if (t := resolve(i)) and t != m}
        for m, p in modules.items()
    }


def _layer(module: str) -> int:
    best = None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            inside = module == prefix or module.startswith(prefix + ".")
            if inside and (best is None or len(prefix) > best[1]):  # the longest prefix
                best = (i, len(prefix))
    assert best is not None, f"{module} is in no layer of docs/architecture.md (Modules and layers)"
    return best[0]


def test_no_import_circles() -> None:
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def connect(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                connect(w)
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
                circles.append(sorted(comp))

    for v in graph:
        if v not in index:
            connect(v)
    assert not circles, circles


def test_layers_only_import_downwards() -> None:
    up = sorted(
        f"{m} imports {t}"
        for m, targets in _graph().items()
        for t in targets
        if m != "collage" and _layer(t) < _layer(m)
    )
    assert not up, up
