"""Click options generated from a settings dataclass: one flag per field.

A field's flag takes its name (`prune_dims` → `--prune-dims`), its type (int, float, str,
bool, a `Literal` of choices, `X | None`; a `tuple[str, ...]` is a repeatable flag), its
default, its bounds (`Field(ge=..., le=...)`) and its help: the `description` of its
`Field` in the `Annotated` metadata, e.g.

    k: Annotated[int, Field(ge=1, description="Matches per modality.")] = 100

so a field added to the dataclass is a flag of every command built from it, with no edit
in the command. The command gets the flags' values as one mapping, to pass to
`collage.settings.validate` (the same checks as the config file).
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Callable, Collection, Mapping
from typing import Any, Literal

import click

from collage.settings import COUNT_MAX


@dataclasses.dataclass(frozen=True)
class FieldInfo:
    """What a flag needs to know about one dataclass field."""

    name: str
    type: Any  # the field's type without Annotated, Optional
    optional: bool  # `X | None`
    default: Any
    description: str
    bounds: Mapping[str, float]  # ge / gt / le / lt


def field_infos(cls: type) -> list[FieldInfo]:
    """Every field of settings dataclass `cls`, in order."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        tp, meta, optional = _split(hints[f.name])
        bounds = {
            k: v for m in meta for k in ("ge", "gt", "le", "lt") if (v := _bound(m, k)) is not None
        }
        description = next((d for m in meta if (d := getattr(m, "description", None))), "")
        out.append(FieldInfo(f.name, tp, optional, default, description, bounds))
    return out


def _split(tp: Any) -> tuple[Any, list[Any], bool]:
    """(base type, Annotated metadata from every level, whether None is allowed)."""
    meta: list[Any] = []
    optional = False
    while True:
        if typing.get_origin(tp) is typing.Annotated:
            tp, *more = typing.get_args(tp)
            meta.extend(more)
            continue
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) == 1:
                optional = True
                tp = args[0]
                continue
        return tp, meta, optional


def _bound(meta: Any, key: str) -> float | None:
    """A bound from pydantic's FieldInfo (its `metadata` list) or an annotated_types one."""
    direct = getattr(meta, key, None)
    if isinstance(direct, int | float) and not isinstance(direct, bool):
        return direct
    for m in getattr(meta, "metadata", ()):
        v = getattr(m, key, None)
        if isinstance(v, int | float) and not isinstance(v, bool):
            return v
    return None


_OPS = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}


def _bound_text(key: str, value: float) -> str:
    """`>= 1`, `<= 0.5`; COUNT_MAX, every count's sanity cap, is left out of help texts."""
    return f"{_OPS[key]} {value if isinstance(value, int) else format(value, 'g')}"


def _click_type(info: FieldInfo) -> Any:
    """The flag's type; bounds are left to `validate`, so a value out of range gets the
    same message as in a config file."""
    tp = info.type
    if typing.get_origin(tp) is Literal and all(isinstance(v, str) for v in typing.get_args(tp)):
        return click.Choice(list(typing.get_args(tp)))
    if tp in (int, float, str):
        return tp
    raise TypeError(
        f"{info.name}: no command-line flag for a field of type {tp!r} "
        "(exclude it; --set reaches it)"
    )


def flag_name(name: str) -> str:
    return "--" + name.replace("_", "-")


def field_option(
    cls: type,
    name: str,
    *,
    help_extra: str = "",
    param: str | None = None,
    override: bool = False,
    aliases: tuple[str, ...] = (),
    metavar: str | None = None,
) -> Callable[[Any], Any]:
    """The click option of one field of `cls` (its value arrives as `param` or the name).

    `override`: the flag overrides a config file, so it defaults to None (unset: the
    file's value, else the field's default, which the help names)."""
    info = next((i for i in field_infos(cls) if i.name == name), None)
    if info is None:
        raise KeyError(f"{cls.__name__} has no field {name!r}")
    bounds = ", ".join(_bound_text(k, v) for k, v in info.bounds.items() if v != COUNT_MAX)
    default = f"[default: {_shown(info.default)}]" if override and info.default is not None else ""
    help_text = " ".join(
        t for t in (info.description, help_extra, f"[{bounds}]" if bounds else "", default) if t
    )
    flag, dest = flag_name(name), param or name
    if typing.get_origin(info.type) is tuple and typing.get_args(info.type) == (str, ...):
        # a list of names: the flag repeats; none given keeps the field's default
        return click.option(
            flag, *aliases, dest, multiple=True, metavar=metavar or "TEXT", help=help_text
        )
    if info.type is bool:
        if override:
            return click.option(f"{flag}/--no-{flag[2:]}", dest, default=None, help=help_text)
        if info.default:
            return click.option(
                f"{flag}/--no-{flag[2:]}", dest, default=True, show_default=True, help=help_text
            )
        return click.option(flag, dest, is_flag=True, default=False, help=help_text)
    return click.option(
        flag,
        *aliases,
        dest,
        type=_click_type(info),
        metavar=metavar,
        default=None if override else info.default,
        show_default=not override and info.default not in (None, ""),
        help=help_text,
    )


def _shown(value: Any) -> str:
    return " ".join(str(v) for v in value) if isinstance(value, tuple) else str(value)


def settings_options(
    cls: type,
    param: str,
    *,
    exclude: Collection[str] = (),
    help_extra: Mapping[str, str] | None = None,
    override: bool = False,
    aliases: Mapping[str, tuple[str, ...]] | None = None,
    metavars: Mapping[str, str] | None = None,
) -> Callable[[Any], Any]:
    """A decorator adding a flag for every field of `cls` (but `exclude`) to a click
    command, which receives their values as one dict in its argument `param`. With
    `override` the flags override a config file's table: the dict holds only the flags
    given. `aliases`: further flag names of a field (an old spelling kept working)."""
    infos = [i for i in field_infos(cls) if i.name not in exclude]
    extra = help_extra or {}
    more, metas = aliases or {}, metavars or {}
    unknown = (set(extra) | set(more) | set(metas)) - {i.name for i in infos}
    if unknown:
        raise KeyError(f"help_extra/aliases name no flag of {cls.__name__}: {sorted(unknown)}")
    dests = {i.name: f"_{param}__{i.name}" for i in infos}

    def decorate(fn: Callable[..., Any]) -> Any:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            values = {name: kwargs.pop(dest) for name, dest in dests.items()}
            if override:
                values = {k: v for k, v in values.items() if v is not None}
            kwargs[param] = values
            return fn(*args, **kwargs)

        # click applies decorators bottom-up: reversed, so --help lists fields in order.
        out: Any = wrapper
        for info in reversed(infos):
            out = field_option(
                cls,
                info.name,
                help_extra=extra.get(info.name, ""),
                param=dests[info.name],
                override=override,
                aliases=more.get(info.name, ()),
                metavar=metas.get(info.name),
            )(out)
        return out

    return decorate
