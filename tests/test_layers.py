"""The import graph: no module imports itself through others, and layers only look down.

Every import counts, at module level or inside a function (a deferred import hides a
circle, it does not remove it), except those under `if TYPE_CHECKING:` (annotations
only, never executed). The layers, highest first: a module may import its own layer and
the ones below it, never one above.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS: tuple[tuple[str, ...], ...] = (
    ("collage", "collage.cli", "collage.commands"),  # the command line
    ("collage.experiment", "collage.cache_verify"),  # configs, the stage graph, results
    # reference policies; simulators; serving a policy to a robot; the mixture export
    ("collage.weighting", "collage.envs", "collage.serve", "collage.export"),
    ("collage.policy",),
    # the vocabulary (modalities name encoder families and retrieval kinds) and both
    ("collage.modalities", "collage.features", "collage.retrieval"),
    ("collage.data",),
    (
        "collage.integrity",
        "collage.settings",
        "collage.progress",
        "collage.cputime",
        "collage.policy_api",
        "collage.devices",
    ),
    ("collage.atomic", "collage.errors", "collage.hashing"),
)


def _name(path: Path) -> str:
    name = ".".join(path.relative_to(SRC).with_suffix("").parts)
    return name.removesuffix(".__init__")


def _imports(path: Path, modules: set[str]) -> set[str]:
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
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
    assert best is not None, f"{module} is in no layer of tests/test_layers.py"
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
