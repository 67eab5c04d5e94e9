"""One configuration system: typed frozen dataclasses, validated by pydantic.

Every configuration in the project — the experiment config's sections, the policy's
model/optim/train tables, each encoder's options — is a frozen dataclass marked with
`@settings`. `validate(cls, table, where)` builds one from a TOML table: pydantic checks
every key and value (strict types: no "5" for 5, no true for 1; lists become tuples;
unknown keys are refused; `Annotated[..., Field(ge=...)]` bounds), and the first problem
becomes one `UserError` line naming the file, the section and the key, e.g.
`exp.toml: [retrieval].k: must be >= 1, got 0`.

`apply_overrides` is the one `--set TABLE.KEY=VALUE` syntax of every command: dotted keys
into the command's TOML document, values in TOML syntax.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import tomllib
import typing
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, TypeVar

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError, with_config

from collage.errors import UserError

T = TypeVar("T")

# strict: a TOML string never becomes a number, an integer never a bool; no float setting
# is inf or nan (TOML has both; every stage would fail later, not at the config check).
_STRICT = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)

# --- bounds every numeric setting takes (checked at the config check, before any stage) ---

# The largest count (steps, epochs, sizes, episodes): torch and numpy index with 32-bit
# ints in places, and nothing legitimate comes near it.
COUNT_MAX = 2**31 - 1
Positive = Annotated[int, Field(ge=1, le=COUNT_MAX)]
NonNegative = Annotated[int, Field(ge=0, le=COUNT_MAX)]
# numpy's and torch's seeds: numpy refuses anything outside [0, 2^32).
Seed = Annotated[int, Field(ge=0, lt=2**32)]
# An optimizer's learning rate (Adam's diverges long before 10).
LearningRate = Annotated[float, Field(gt=0.0, le=10.0)]
# Resource declarations: a petabyte of memory, a thousand GPUs for one stage.
MEMORY_GB_MAX = 1e6
GPUS_MAX = 1024.0
# A square image side in pixels: 4096² RGB float32 frames are 200 MB each already.
IMAGE_SIZE_MAX = 4096
# Threads of one stage or process, up to this multiple of the machine's cores (so a
# cluster node larger than the checking machine still fits; 100,000 threads segfault).
THREADS_PER_CORE = 8


def max_threads() -> int:
    """The most threads a setting may ask for on this machine."""
    return THREADS_PER_CORE * (os.cpu_count() or 1)


def check_threads(name: str, threads: int | None) -> None:
    """A `__post_init__` check of a thread count against `max_threads()`."""
    if threads is not None and threads > max_threads():
        raise ValueError(
            f"{name}: must be <= {max_threads()} ({THREADS_PER_CORE} x this machine's "
            f"{os.cpu_count() or 1} cores), got {threads}"
        )


def machine_memory_bytes() -> int:
    """This machine's physical memory (0 when the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def check_image_memory(where: str, image_size: int, frames: int, key: str) -> None:
    """Refuse a batch of `frames` square RGB float32 images of side `image_size` larger
    than this machine's memory (a MemoryError of terabytes mid-stage otherwise)."""
    need = frames * 3 * 4 * image_size**2
    have = machine_memory_bytes()
    if have and need > have:
        raise UserError(
            f"{where}.{key}: {image_size}x{image_size} images need {need / 2**30:.1f} GiB "
            f"per batch ({frames} frames), more than this machine's {have / 2**30:.1f} GiB"
        )


# Every @settings class by "module.QualName": what the bounds test walks (each class is
# registered when its module is imported).
SETTINGS: dict[str, type] = {}


def settings(cls: type[T]) -> type[T]:
    """Mark a frozen dataclass as a validated configuration (strict, no unknown keys)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"@settings expects a dataclass, got {cls!r}")
    SETTINGS[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return with_config(_STRICT)(cls)  # type: ignore[return-value]


@functools.cache
def _adapter(cls: type) -> TypeAdapter[Any]:
    return TypeAdapter(cls)


def validate(cls: type[T], table: Any, where: str) -> T:
    """`cls` built from a TOML table, or a `UserError` naming `where` and the key.

    `where` is the location of the table, e.g. "exp.toml: [retrieval]"; errors append the
    key path to it.
    """
    if not isinstance(table, Mapping):
        raise UserError(f"{where}: expected a table, got {table!r}")
    try:
        # JSON mode: strict checks that still take lists for tuples (TOML has no tuples).
        blob = json.dumps(table, default=str)
        return _adapter(cls).validate_json(blob, strict=True)
    except ValidationError as err:
        raise UserError(describe(err, cls, where)) from None
    except ValueError as err:  # a __post_init__ check outside pydantic's wrapping
        raise UserError(f"{where}: {err}") from None


def describe(err: ValidationError, cls: type, where: str) -> str:
    """The first validation problem as one line: `<where>.<key path>: <what is wrong>`."""
    first = err.errors(include_url=False)[0]
    loc = tuple(str(p) for p in first["loc"])
    kind = first["type"]
    got = first.get("input")
    ctx = first.get("ctx") or {}
    if kind in ("unexpected_keyword_argument", "extra_forbidden"):
        known = _field_names(cls, loc[:-1])
        return f"{_at(where, loc[:-1])}: unknown key {loc[-1]!r}" + (
            f" (known: {', '.join(known)})" if known else ""
        )
    if kind in ("missing", "missing_argument", "missing_keyword_only_argument"):
        return f"{_at(where, loc[:-1])}: missing key {loc[-1]!r}"
    text = _message(kind, got, ctx, first["msg"])
    # A check across fields (__post_init__) that names its field: "steps: must be ..."
    field, sep, rest = text.partition(": ")
    if kind == "value_error" and sep and field in _field_names(cls, loc):
        return f"{_at(where, (*loc, field))}: {rest}"
    return f"{_at(where, loc)}: {text}"


def _at(where: str, loc: Sequence[str]) -> str:
    return where + "".join(f"[{p}]" if p.isdigit() else f".{p}" for p in loc)


def _field_names(cls: type, loc: Sequence[str]) -> list[str]:
    """Field names of the dataclass found at `loc` inside `cls` (empty when unknown)."""
    tp: Any = cls
    for part in loc:
        if part.isdigit() and typing.get_origin(tp) in (tuple, list):
            tp = typing.get_args(tp)[0]  # an item of a list of tables
            continue
        tp = _unwrap(tp)
        if not dataclasses.is_dataclass(tp):
            return []
        hints = typing.get_type_hints(tp)
        if part not in hints:
            return []
        tp = hints[part]
    tp = _unwrap(tp)
    if not dataclasses.is_dataclass(tp):
        return []
    # in the order of the constructor: a base's keyword-only fields after the class's own
    return [f.name for f in sorted(dataclasses.fields(tp), key=lambda f: f.kw_only is True)]


def _unwrap(tp: Any) -> Any:
    """The dataclass inside Annotated[...] / Optional[...], else `tp`."""
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    args = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)]
    return args[0] if args else tp


_TYPE_WORDS = {
    "int_type": "an integer",
    "int_from_float": "an integer",
    "float_type": "a number",
    "bool_type": "true or false",
    "string_type": "a string",
    "tuple_type": "a list",
    "list_type": "a list",
    "dict_type": "a table",
    "mapping_type": "a table",
    "dataclass_type": "a table",
    "dataclass_exact_type": "a table",
    "model_type": "a table",
}

_BOUNDS = {
    "greater_than": (">", "gt"),
    "greater_than_equal": (">=", "ge"),
    "less_than": ("<", "lt"),
    "less_than_equal": ("<=", "le"),
}


def _message(kind: str, got: Any, ctx: Mapping[str, Any], fallback: str) -> str:
    if kind in _TYPE_WORDS:
        return f"expected {_TYPE_WORDS[kind]}, got {got!r}"
    if kind in _BOUNDS:
        op, key = _BOUNDS[kind]
        return f"must be {op} {ctx.get(key)}, got {got!r}"
    if kind == "literal_error":
        return f"must be {ctx.get('expected', '?')}, got {got!r}"
    if kind in ("value_error", "assertion_error"):
        error = ctx.get("error")
        return str(error) if error is not None else fallback.removeprefix("Value error, ")
    if kind == "finite_number":
        return f"must be a finite number, got {got!r}"
    return f"{fallback[:1].lower()}{fallback[1:]} (got {got!r})"


def plain(value: Any) -> Any:
    """JSON/TOML-friendly values of a config (dataclasses as dicts, tuples as lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    return value


# --- --set TABLE.KEY=VALUE ---------------------------------------------------------------


def parse_value(text: str) -> Any:
    """A `--set` value in TOML syntax (numbers, booleans, lists, "strings"); a bare word
    that is not TOML (a path, a name) is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if text[:1] in "[{\"'" or not text:
            raise UserError(f"--set: {text!r} is not a TOML value") from None
        return text


def apply_overrides(doc: dict[str, Any], items: Sequence[str]) -> dict[str, Any]:
    """Apply `--set TABLE.KEY=VALUE` items to a parsed TOML document, in order.

    Keys are dotted paths into the document (tables are created as needed); values use
    TOML syntax. Returns `doc`, changed in place.
    """
    for item in items:
        key, sep, value = item.partition("=")
        path = [p.strip() for p in key.split(".")]
        if not sep or not all(path):
            raise UserError(f"--set {item}: expected TABLE.KEY=VALUE (e.g. retrieval.k=50)")
        node = doc
        for i, part in enumerate(path[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise UserError(f"--set {item}: {'.'.join(path[: i + 1])} is not a table")
        node[path[-1]] = parse_value(value.strip())
    return doc


_OMIT_DEFAULT = "collage.keyed_unless_default"


def keyed_unless_default(default: Any) -> Any:
    """A field of a stage, or of a config dataclass a stage holds, that enters the stage
    key only when set to something other than `default` (for a new field whose default
    reproduces what the stage did before it existed; collage.experiment.graph reads the
    mark). Here, below every config, so a config of any layer can declare one."""
    return dataclasses.field(default=default, metadata={_OMIT_DEFAULT: True})


def keyed_fields(value: Any) -> Any:
    """`dataclasses.asdict`, at every depth, without the `keyed_unless_default` fields that
    hold their defaults: what a stage key hashes, and what files describing a config
    record (so a new option at its default changes neither)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: keyed_fields(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if not (f.metadata.get(_OMIT_DEFAULT) and getattr(value, f.name) == f.default)
        }
    if isinstance(value, Mapping):
        return {k: keyed_fields(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [keyed_fields(v) for v in value]
    return value


# The help text of every command's --set option (the syntax is documented once, in
# docs/configuration.md, "Configuration reference").
SET_HELP = (
    "Override a value of {root}: dotted TABLE.KEY=VALUE with a TOML value, e.g. "
    "--set {example} (repeatable; docs/configuration.md: Configuration reference)."
)
