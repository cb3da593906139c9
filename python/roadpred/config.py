"""Typed configs: one dataclass per stage, each option defined once.

Every field carries its help text in ``metadata["help"]``; :func:`cli_options` turns a config
class into command-line options (``--field-name``), so the CLI never restates an option.
Units live in the field names (``radius_m``, ``max_gap_s``).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import typer

from roadpred._errors import ConfigError

T = TypeVar("T")


def option(default: Any, help: str, **kw: Any) -> Any:
    """A dataclass field with a help text (shown by ``--help``)."""
    if isinstance(default, list | dict | set):
        return dataclasses.field(
            default_factory=lambda: type(default)(default), metadata={"help": help}, **kw
        )
    return dataclasses.field(default=default, metadata={"help": help}, **kw)


def check(cond: bool, field: str, value: Any, rule: str) -> None:
    """Raise :class:`ConfigError` naming the field and the bad value unless ``cond`` holds."""
    if not cond:
        raise ConfigError(f"{field} = {value!r} is invalid: {rule}")


def _cli_type(tp: Any) -> Any:
    """The type typer should parse for a field annotation (``X | None`` -> ``X``)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _cli_type(args[0]) if len(args) == 1 else str
    if origin in (list, tuple):
        return str  # comma-separated on the command line
    return tp


def _parse_value(tp: Any, raw: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if raw is None:
            return None
        return _parse_value(args[0], raw) if len(args) == 1 else raw
    if origin in (list, tuple) and isinstance(raw, str):
        (item,) = typing.get_args(tp)[:1] or (str,)
        vals = [item(x.strip()) for x in raw.split(",") if x.strip()]
        return vals if origin is list else tuple(vals)
    return raw


def cli_options(
    cls: type[T], *, param: str = "config"
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a typer command so that each field of ``cls`` becomes a ``--option``.

    The decorated function receives one argument ``param`` holding a validated ``cls`` instance.
    """
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]  # type: ignore[arg-type]

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        sig = inspect.signature(fn)
        params = [p for p in sig.parameters.values() if p.name != param]
        extra = []
        for f in fields:
            default: Any = f.default
            if default is dataclasses.MISSING:
                default = f.default_factory()  # type: ignore[operator]
            tp = hints[f.name]
            shown = default
            if isinstance(default, list | tuple):
                shown = ",".join(str(x) for x in default)
            opt = typer.Option(
                shown, f"--{f.name.replace('_', '-')}", help=f.metadata.get("help", "")
            )
            if _cli_type(tp) is bool:
                opt = typer.Option(
                    shown,
                    f"--{f.name.replace('_', '-')}/--no-{f.name.replace('_', '-')}",
                    help=f.metadata.get("help", ""),
                )
            extra.append(
                inspect.Parameter(
                    f"_{param}__{f.name}",
                    inspect.Parameter.KEYWORD_ONLY,
                    default=opt,
                    annotation=_cli_type(tp) if _cli_type(tp) is not Path else Path,
                )
            )

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            values = {
                f.name: _parse_value(hints[f.name], kwargs.pop(f"_{param}__{f.name}"))
                for f in fields
            }
            cfg = cls(**values)
            validate = getattr(cfg, "validate", None)
            if validate is not None:
                validate()
            kwargs[param] = cfg
            return fn(*args, **kwargs)

        # Resolve the command's own (string) annotations so typer sees Annotated[...] options.
        fn_hints = typing.get_type_hints(fn, include_extras=True)
        params = [p.replace(annotation=fn_hints.get(p.name, p.annotation)) for p in params]
        all_params = params + extra
        wrapper.__signature__ = sig.replace(parameters=all_params)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in all_params}
        del wrapper.__wrapped__
        return wrapper

    return deco


def from_dict(cls: type[T], data: dict[str, Any], *, where: str = "config") -> T:
    """Build ``cls`` from a mapping (a config file), rejecting unknown keys by name."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown option(s) {unknown}; known: {sorted(names)}")
    cfg = cls(**data)
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
