"""Typed configs: one dataclass per stage, each option defined once.

Every field carries its help text in ``metadata["help"]``; :func:`cli_options` turns a config
class into command-line options (``--field-name``) and :func:`from_dict` reads it from a config
file, so neither the CLI nor the files restate an option. Units live in the field names
(``radius_m``, ``max_gap_s``).

A *preset* (``DemoConfig``, ``ExperimentConfig``) is a dataclass whose fields include stage
configs (declared with :func:`stage`): its differing defaults are the stage configs it builds;
on the command line a stage's field is ``--stage-field`` (and ``--field`` when unambiguous), in
TOML a ``[stage]`` table; see :func:`cli_options`, :func:`from_dict`, :func:`share_fields`.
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


def option(
    default: Any, help: str, *, cli: bool = True, aliases: tuple[str, ...] = (), **kw: Any
) -> Any:
    """A dataclass field with a help text (shown by ``--help``).

    ``cli=False`` keeps a field out of the command line and config files (a value filled in by
    the code, such as a model's vocabulary size); ``aliases`` are further option names.
    """
    meta = {"help": help, "cli": cli, "aliases": aliases}
    if isinstance(default, list | dict | set):
        return dataclasses.field(
            default_factory=lambda: type(default)(default), metadata=meta, **kw
        )
    return dataclasses.field(default=default, metadata=meta, **kw)


def stage(factory: Callable[[], Any], help: str) -> Any:
    """A stage config nested in a preset (``ExperimentConfig.train``), with the preset's values."""
    return dataclasses.field(default_factory=factory, metadata={"help": help})


def check(cond: bool, field: str, value: Any, rule: str) -> None:
    """Raise :class:`ConfigError` naming the field and the bad value unless ``cond`` holds."""
    if not cond:
        raise ConfigError.invalid(field, value, rule)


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


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _stages(cls: type) -> list[tuple[str, type]]:
    """``(name, class)`` of the stage configs nested in the preset ``cls``."""
    hints = typing.get_type_hints(cls)
    return [(f.name, hints[f.name]) for f in dataclasses.fields(cls) if _is_config(hints[f.name])]


def _own_names(cls: type) -> set[str]:
    hints = typing.get_type_hints(cls)
    return {f.name for f in dataclasses.fields(cls) if f.init and not _is_config(hints[f.name])}


@dataclasses.dataclass
class _Leaf:
    """One option of a (possibly nested) config: ``path`` = ``(field,)`` or ``(stage, field)``."""

    path: tuple[str, ...]
    field: dataclasses.Field[Any]
    type: Any
    default: Any

    @property
    def key(self) -> str:
        return "__".join(self.path)


def _leaves(cls: type) -> list[_Leaf]:
    """Every option of ``cls``: its own fields, then each stage's, in field order.

    Left out: fields with ``cli=False``; in a stage, the fields named in the preset's
    ``fixed`` (``"model.kind"``: set by the preset's code) and the fields the preset has
    itself (its ``seed`` goes to every stage with a ``seed``, see :func:`share_fields`).
    """
    hints = typing.get_type_hints(cls)
    base = cls()
    own = _own_names(cls)
    fixed = set(getattr(cls, "fixed", ()))
    out: list[_Leaf] = []
    for f in dataclasses.fields(cls):
        if not f.init or not f.metadata.get("cli", True):
            continue
        tp = hints[f.name]
        if not _is_config(tp):
            out.append(_Leaf((f.name,), f, tp, getattr(base, f.name)))
            continue
        sub_hints = typing.get_type_hints(tp)
        sub = getattr(base, f.name)
        for g in dataclasses.fields(tp):
            if (
                g.init
                and g.metadata.get("cli", True)
                and g.name not in own
                and f"{f.name}.{g.name}" not in fixed
            ):
                out.append(_Leaf((f.name, g.name), g, sub_hints[g.name], getattr(sub, g.name)))
    return out


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _option_names(leaf: _Leaf, counts: dict[str, int]) -> list[str]:
    """``--field`` for a preset's own field; ``--stage-field`` for a stage's, plus ``--field``
    when no other option of the command has that name. Aliases likewise when unambiguous."""
    names = [
        leaf.path[-1],
        *(a.lstrip("-").replace("-", "_") for a in leaf.field.metadata.get("aliases", ())),
    ]
    if len(leaf.path) == 1:
        return [_flag(n) for n in names]
    return [_flag(n) for n in names if counts[n] == 1] + [_flag("_".join(leaf.path))]


def build(cls: type[T], values: dict[str, Any]) -> T:
    """``cls`` from flat option values keyed by :attr:`_Leaf.key`, over the preset's defaults."""
    base = cls()
    own = {k: v for k, v in values.items() if "__" not in k}
    for name, _ in _stages(cls):
        prefix = f"{name}__"
        sub = {k[len(prefix) :]: v for k, v in values.items() if k.startswith(prefix)}
        own[name] = dataclasses.replace(getattr(base, name), **sub)
    cfg = cls(**own)
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return cfg


def share_fields(preset: Any) -> None:
    """Copy each of ``preset``'s own fields into every stage config of it with a field of that
    name, except the stage fields in ``preset.fixed`` (call from the preset's
    ``__post_init__``): one ``seed`` seeds every stage."""
    own = {n: getattr(preset, n) for n in _own_names(type(preset))}
    fixed = set(getattr(preset, "fixed", ()))
    for name, tp in _stages(type(preset)):
        names = {f.name for f in dataclasses.fields(tp) if f"{name}.{f.name}" not in fixed}
        over = {k: v for k, v in own.items() if k in names}
        if over:
            object.__setattr__(preset, name, dataclasses.replace(getattr(preset, name), **over))


def cli_options(
    cls: type[T], *, param: str = "config"
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a typer command so that each option of ``cls`` becomes a ``--option``.

    ``cls`` is a stage config or a preset of stage configs (a field whose type is a dataclass).
    Naming rule: a field of ``cls`` itself is ``--field-name``; a field of a stage ``train`` is
    ``--train-field-name`` and also ``--field-name`` when no other option of ``cls`` has that
    name (``roadpred demo --epochs 2``). Stage options are listed under the stage's heading in
    ``--help``. The decorated function receives one argument ``param`` holding a validated
    ``cls`` instance.
    """
    leaves = _leaves(cls)
    counts: dict[str, int] = {}
    for leaf in leaves:
        for n in (
            leaf.path[-1],
            *(a.lstrip("-").replace("-", "_") for a in leaf.field.metadata.get("aliases", ())),
        ):
            counts[n] = counts.get(n, 0) + 1

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        sig = inspect.signature(fn)
        params = [p for p in sig.parameters.values() if p.name != param]
        extra = []
        for leaf in leaves:
            shown = leaf.default
            if isinstance(shown, list | tuple):
                shown = ",".join(str(x) for x in shown)
            names = _option_names(leaf, counts)
            if _cli_type(leaf.type) is bool:
                names = [f"{n}/--no-{n[2:]}" for n in names]
            panel = leaf.path[0] if len(leaf.path) > 1 else None
            opt = typer.Option(
                shown, *names, help=leaf.field.metadata.get("help", ""), rich_help_panel=panel
            )
            tp = _cli_type(leaf.type)
            extra.append(
                inspect.Parameter(
                    f"_{param}__{leaf.key}",
                    inspect.Parameter.KEYWORD_ONLY,
                    default=opt,
                    annotation=tp if tp is not Path else Path,
                )
            )

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            values = {
                leaf.key: _parse_value(leaf.type, kwargs.pop(f"_{param}__{leaf.key}"))
                for leaf in leaves
            }
            kwargs[param] = build(cls, values)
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
    """Build ``cls`` from a mapping (a config file), rejecting unknown keys by name.

    A preset's stage configs are nested tables (``[model] d_model = 128`` in TOML).
    """
    leaves = _leaves(cls)
    stages = {name for name, _ in _stages(cls)}
    known = {leaf.path[0] for leaf in leaves if len(leaf.path) == 1}
    unknown = sorted(k for k in data if k not in known and k not in stages)
    if unknown:
        hint = ""
        homes = sorted(
            {
                f"[{leaf.path[0]}] {leaf.path[1]}"
                for leaf in leaves
                if len(leaf.path) == 2 and leaf.path[1] in unknown
            }
        )
        if homes:
            hint = f" (stage options go in their table: {', '.join(homes)})"
        raise ConfigError(f"{where}: unknown option(s) {unknown}; known: {sorted(known)}{hint}")
    values = {k: v for k, v in data.items() if k in known}
    for name in stages:
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: [{name}] must be a table of options, not {table!r}")
        sub_known = {
            leaf.path[1] for leaf in leaves if leaf.path[0] == name and len(leaf.path) == 2
        }
        bad = sorted(set(table) - sub_known)
        if bad:
            raise ConfigError(
                f"{where}: unknown option(s) {bad} in [{name}]; known: {sorted(sub_known)}"
            )
        values.update({f"{name}__{k}": v for k, v in table.items()})
    return build(cls, values)
