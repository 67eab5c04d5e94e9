"""The stage graph: stages as data, nodes whose keys are derived, and the DAG a run is.

A stage kind is a registered frozen dataclass of its parameters with a method
`run(inputs, work)`: `inputs` maps names to the output folders of the stages it depends
on (paths, never live objects), `work` is the folder it writes into. A `Node` is one
stage instance in a run: its parameters, its input nodes, the resources it declares and a
label for progress lines. Its key hashes the stage kind and version, every field of the
parameters, its thread count (torch results depend on it) and its inputs' keys — nothing
is copied by hand, so a new parameter cannot be forgotten, and a changed one changes
this key and every key downstream.

Nodes are picklable and their stages run the same in any process, which is what lets an
executor (collage.experiment.executors) ship them to a process pool or a Ray cluster.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

# A config dataclass of any layer declares keyed_unless_default fields, so the marker and
# what reads it live in settings; stages import it from here too.
from collage.settings import keyed_fields
from collage.settings import keyed_unless_default as keyed_unless_default

S = TypeVar("S", bound="Stage")


@dataclass(frozen=True)
class Resources:
    """What a stage occupies while it runs.

    threads: CPU threads, counting the stage's own worker processes (a rollout stage with
    2 simulator workers takes 2); the executor pins torch/BLAS/numba to it. memory_gb:
    resident memory it may need (0: not declared). gpus: GPUs (fractions allowed on Ray).
    """

    threads: int = 1
    memory_gb: float = 0.0
    gpus: float = 0.0

    def __post_init__(self) -> None:
        if self.threads < 1 or self.memory_gb < 0 or self.gpus < 0:
            raise ValueError(f"invalid resources {self}")


@dataclass(frozen=True)
class Label:
    """What progress lines and the report say about a node."""

    task: str = ""
    method: str = ""
    seed: int | None = None
    detail: str = ""

    def text(self) -> str:
        parts = [
            f"task={self.task}" if self.task else "",
            f"method={self.method}" if self.method else "",
            f"seed={self.seed}" if self.seed is not None else "",
            self.detail,
        ]
        return " ".join(p for p in parts if p)


class Stage:
    """Base of every stage kind (subclasses are made frozen dataclasses by `@stage`)."""

    kind: ClassVar[str] = ""
    version: ClassVar[int] = 1
    # Relative cost, used only to order ready stages (longest remaining path first).
    cost: ClassVar[float] = 1.0

    def run(self, inputs: Mapping[str, Path], work: Path) -> None:
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        """Every field, as plain JSON values: what the key hashes. A field declared with
        `keyed_unless_default` — of the stage, or of a config dataclass inside it (a new
        `[retrieval]` option) — is left out while it holds its default, so adding one
        does not move the keys of stages that do not use it."""
        return _plain(keyed_fields(self))


# The registry of stage kinds: kind name → class.
STAGES: dict[str, type[Stage]] = {}


def stage(kind: str, *, version: int = 1, cost: float = 1.0) -> Callable[[type[S]], type[S]]:
    """Register a stage kind. Bump `version` when its code changes what it writes: old
    outputs then no longer match and are recomputed."""

    def register(cls: type[S]) -> type[S]:
        if kind in STAGES:
            raise ValueError(f"stage kind {kind!r} registered twice")
        made = dataclass(frozen=True)(cls)
        made.kind, made.version, made.cost = kind, version, cost
        STAGES[kind] = made
        return made

    return register


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"stage parameter of type {type(value).__name__} cannot be hashed")


def canonical_json(value: Any) -> str:
    """Deterministic JSON for hashing: sorted keys, no whitespace."""
    return json.dumps(_plain(value), sort_keys=True, separators=(",", ":"))


def stage_key(
    kind: str, version: int, params: Mapping[str, Any], threads: int, inputs: Mapping[str, str]
) -> str:
    """The content address of a stage's output (32 hex digits)."""
    blob = canonical_json(
        {
            "stage": kind,
            "version": version,
            "params": params,
            "threads": threads,
            "inputs": dict(inputs),
        }
    )
    return hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


@dataclass(frozen=True, eq=False)
class Node:
    """One stage of a run: parameters, input nodes, resources, label; the key is derived."""

    stage: Stage
    inputs: tuple[tuple[str, Node], ...] = ()
    resources: Resources = field(default_factory=Resources)
    label: Label = field(default_factory=Label)
    key: str = field(init=False)

    def __post_init__(self) -> None:
        key = stage_key(
            self.stage.kind,
            self.stage.version,
            self.stage.params(),
            self.resources.threads,
            {name: node.key for name, node in self.inputs},
        )
        object.__setattr__(self, "key", key)

    @property
    def kind(self) -> str:
        return self.stage.kind

    def input(self, name: str) -> Node:
        return dict(self.inputs)[name]


class Graph:
    """Nodes in insertion order (inputs always before the nodes that read them).

    Adding a node whose key is already present returns the existing node: two methods
    that need the same retrieval, or two runs of a config, share the stage.
    """

    def __init__(self) -> None:
        self._nodes: dict[str, Node] = {}

    def add(
        self,
        stage: Stage,
        inputs: Mapping[str, Node] | None = None,
        *,
        resources: Resources | None = None,
        label: Label | None = None,
    ) -> Node:
        for name, node in (inputs or {}).items():
            if node.key not in self._nodes:
                raise ValueError(f"input {name!r} of {stage.kind} is not in the graph")
        node = Node(
            stage, tuple(sorted((inputs or {}).items())), resources or Resources(), label or Label()
        )
        return self._nodes.setdefault(node.key, node)

    def __iter__(self) -> Iterator[Node]:
        return iter(self._nodes.values())

    def __len__(self) -> int:
        return len(self._nodes)

    def __getitem__(self, key: str) -> Node:
        return self._nodes[key]

    def upstream_of(self, keys: Iterable[str]) -> Graph:
        """The nodes `keys` and everything they need, in this graph's order."""
        wanted: set[str] = set()
        todo = list(keys)
        while todo:
            key = todo.pop()
            if key not in wanted:
                wanted.add(key)
                todo.extend(dep.key for _, dep in self._nodes[key].inputs)
        sub = Graph()
        sub._nodes = {k: n for k, n in self._nodes.items() if k in wanted}
        return sub

    def dependents(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {k: [] for k in self._nodes}
        for node in self:
            for _, dep in node.inputs:
                out[dep.key].append(node.key)
        return out

    def priorities(self) -> dict[str, float]:
        """Each node's cost plus the costliest path after it: ready nodes with the longest
        remaining chain start first (critical-path list scheduling)."""
        after = self.dependents()
        out: dict[str, float] = {}
        for node in reversed(list(self)):
            tail = max((out[k] for k in after[node.key]), default=0.0)
            out[node.key] = node.stage.cost + tail
        return out
