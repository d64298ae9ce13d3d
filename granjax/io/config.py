"""YAML configs loaded into validated frozen dataclasses (capabilities X1–X2).

A job declares its config as a frozen dataclass whose fields use `param` to
state the allowed range, the choices, the unit and a help line::

    @dataclass(frozen=True)
    class Box:
        width: float = param(108.0, gt=0, unit="m", help="inner width")

    @dataclass(frozen=True)
    class PackConfig:
        seed: int = param(0, ge=0)
        box: Box = param(default_factory=Box)
        shapes: tuple[str, ...] = param(("disk",), choices=("disk", "ellipse"))

`load_config(path, PackConfig, overrides=["box.width=64"])` reads the file,
applies ``--set`` style overrides (values parsed with YAML scalar rules) and
validates everything. Any unknown key, wrong type, value out of range or
duplicate key raises `ConfigError` naming the key path, where it came from
(the file or the ``--set`` override) and what is allowed. `dump_config` writes
a resolved config back to YAML that loads to an equal object.

A library parameter dataclass can be a config section as it is: its fields
carry the same `param` metadata, its ``__post_init__`` calls `check_fields`
(the ranges are written once, on the field), and the job that uses it as a
section leaves out the fields it sets itself with ``exclude``::

    setup: Pluviation = param(default_factory=Pluviation, exclude=("dim",))

Accepted types: bool, int, float, str, ``Literal[...]``, ``X | None``,
``tuple[X, ...]``, ``tuple[X, Y]``, ``dict[str, X]``, nested dataclasses and
``Any``. Numbers written like ``1e11`` (which YAML 1.1 reads as a string) are
accepted for int/float fields; an int field accepts an integral float.
Range / choice metadata on a tuple field applies to each element; ``unique`` refuses
a repeated element. A number that is NaN or ±inf is refused (``.inf`` is no size).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping

import yaml

from granjax.io.sources import ConfigError, apply_overrides, parse_override, read_yaml

__all__ = [
    "ConfigError", "apply_overrides", "check_fields", "describe", "dump_config", "from_dict", "load_config",
    "param", "parse_override", "read_yaml", "to_dict", "validate_value",
]


def param(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING,
          ge: float | None = None, gt: float | None = None, le: float | None = None,
          lt: float | None = None, choices: Iterable[Any] | None = None, unit: str = "",
          help: str = "", exclude: Iterable[str] = (), unique: bool = False) -> Any:
    """A dataclass field with validation metadata (range bounds, choices, unit, help text).

    ``unique``: for a tuple / list field, no value may appear twice (e.g. a job's seeds).

    ``exclude``: for a field whose type is a dataclass (a section), the names of
    that dataclass's fields that are not config keys here (the job sets them;
    they keep their defaults when the config is read, and are neither dumped
    nor described).
    """
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "unit": unit, "help": help,
            "choices": None if choices is None else tuple(choices), "exclude": tuple(exclude),
            "unique": bool(unique)}
    if default is not dataclasses.MISSING and default_factory is not dataclasses.MISSING:
        raise ValueError("param(): give default or default_factory, not both")
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _expected(meta: Mapping) -> str:
    """The allowed values of a field as ``> 0``, ``in (0, 1]``, ``one of 2, 3``."""
    lo = [f"{op} {meta[k]:g}" for k, op in (("ge", ">="), ("gt", ">")) if meta.get(k) is not None]
    hi = [f"{op} {meta[k]:g}" for k, op in (("le", "<="), ("lt", "<")) if meta.get(k) is not None]
    parts = [f"in {_range_text(meta)}"] if lo and hi else lo + hi
    if meta.get("choices") is not None:
        parts.append(f"one of {_choices_text(meta)}")
    return " and ".join(parts)


def _outside(v, meta: Mapping) -> bool:
    try:
        return bool((meta.get("ge") is not None and not v >= meta["ge"])
                    or (meta.get("gt") is not None and not v > meta["gt"])
                    or (meta.get("le") is not None and not v <= meta["le"])
                    or (meta.get("lt") is not None and not v < meta["lt"])
                    or (meta.get("choices") is not None and v not in meta["choices"]))
    except TypeError:  # not comparable with the bounds: not an allowed value
        return True


def check_fields(obj) -> None:
    """Check every field of a dataclass instance against its `param` range and choices.

    For the ``__post_init__`` of a parameter dataclass, so that the range written
    on a field is the one both the config loader and direct construction apply.
    None passes (for ``X | None`` fields); each element of a tuple or list is
    checked; a ``unique`` field must not repeat a value. Raises
    ``ValueError("Class.field = value: expected > 0")``.
    """
    for f in dataclasses.fields(obj):
        meta = f.metadata
        if not meta:
            continue
        value = getattr(obj, f.name)
        items = value if isinstance(value, (tuple, list)) else (value,)
        if _expected(meta) and any(v is not None and _outside(v, meta) for v in items):
            raise ValueError(f"{type(obj).__name__}.{f.name} = {value!r}: expected {_expected(meta)}")
        if meta.get("unique") and (dup := _duplicate(items)) is not None:
            raise ValueError(f"{type(obj).__name__}.{f.name} = {value!r}: {dup!r} appears twice "
                             "(expected distinct values)")


def _duplicate(items):
    """The first value that appears twice in ``items`` (None if none does)."""
    seen = []
    for v in items:
        if v in seen:
            return v
        seen.append(v)
    return None


# --------------------------------------------------------------------------- validation


_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _range_text(meta: Mapping) -> str:
    lo = hi = None
    if meta.get("ge") is not None:
        lo = f"[{meta['ge']:g}"
    if meta.get("gt") is not None:
        lo = f"({meta['gt']:g}"
    if meta.get("le") is not None:
        hi = f"{meta['le']:g}]"
    if meta.get("lt") is not None:
        hi = f"{meta['lt']:g})"
    if lo is None and hi is None:
        return ""
    return f"{lo or '(-inf'}, {hi or 'inf)'}"


def _type_name(tp) -> str:
    if typing.get_origin(tp) is None and hasattr(tp, "__name__"):
        return tp.__name__
    return re.sub(r"\b(?:[A-Za-z_]\w*\.)+(\w+)", r"\1", str(tp)).replace("NoneType", "None")


class _Ctx:
    def __init__(self, source: str, sources: Mapping[tuple, str]):
        self.source, self.sources = source, sources

    def fail(self, path: tuple, message: str, allowed: str = "") -> ConfigError:
        src = self.source
        key = tuple(str(p) for p in path)
        for n in range(len(key), 0, -1):  # the override that wrote this key or a section above it
            if key[:n] in self.sources:
                src = self.sources[key[:n]]
                break
        else:  # or, for a section's error (a cross-field rule), an override inside the section
            below = [s for k, s in self.sources.items() if key and k[:len(key)] == key]
            if below:
                src = below[-1]
        return ConfigError(message, key=_key(path), source=src, allowed=allowed)


def _key(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _convert(tp, value, meta: Mapping, path: tuple, ctx: _Ctx, base: Any = None):
    """``value`` validated as ``tp``; ``base``: the field's default, whose values fill a
    section's missing keys (a section's default may differ from its class's defaults)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None:
            if type(None) in args:
                return None
            raise ctx.fail(path, "must not be null", _type_name(tp))
        rest = [a for a in args if a is not type(None)]
        errors = []
        for a in rest:
            try:
                return _convert(a, value, meta, path, ctx, base)
            except ConfigError as err:
                errors.append(err)
        if len(errors) == 1:
            raise errors[0]
        raise ctx.fail(path, f"value {value!r} matches none of the types", " | ".join(map(_type_name, args)))
    if origin is Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise ctx.fail(path, f"value {value!r} is not one of the choices", ", ".join(map(repr, args)))
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ctx.fail(path, f"must be a mapping (section), got {type(value).__name__}",
                           "keys " + ", ".join(f.name for f in dataclasses.fields(tp)
                                               if f.name not in (meta.get("exclude") or ())))
        return _from_mapping(tp, value, path, ctx, meta.get("exclude") or (),
                             base if isinstance(base, tp) else None)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ctx.fail(path, f"must be a list, got {type(value).__name__} {value!r}", _type_name(tp))
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis) and args:
            if len(value) != len(args):
                raise ctx.fail(path, f"must have exactly {len(args)} entries, got {len(value)}", _type_name(tp))
            items = [_convert(a, v, meta, path + (i,), ctx) for i, (a, v) in enumerate(zip(args, value))]
        else:
            elem = args[0] if args else Any
            items = [_convert(elem, v, meta, path + (i,), ctx) for i, v in enumerate(value)]
        if meta.get("unique") and (dup := _duplicate(items)) is not None:
            k = [i for i, v in enumerate(items) if v == dup]
            raise ctx.fail(path, f"{dup!r} appears twice (entries {k[0]} and {k[1]})", "distinct values")
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ctx.fail(path, f"must be a mapping, got {type(value).__name__}", _type_name(tp))
        kt, vt = args if args else (str, Any)
        out = {}
        for k, v in value.items():
            if kt is str and not isinstance(k, str):
                raise ctx.fail(path + (str(k),), "mapping keys must be strings")
            out[k] = _convert(vt, v, {}, path + (str(k),), ctx)
        return out
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.fail(path, f"must be true or false, got {value!r}", "true, false")
        return value
    if tp in (int, float):
        v = value
        if isinstance(v, str) and _NUMBER.fullmatch(v.strip()):
            v = float(v) if tp is float or not re.fullmatch(r"[-+]?\d+", v.strip()) else int(v)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ctx.fail(path, f"must be a number ({tp.__name__}), got {type(value).__name__} {value!r}",
                           (_range_text(meta) + unit).strip() or tp.__name__)
        if isinstance(v, float) and math.isnan(v):
            raise ctx.fail(path, "must not be NaN", (_range_text(meta) + unit).strip())
        if isinstance(v, float) and math.isinf(v):  # no config value is meant to be infinite
            raise ctx.fail(path, f"value {value!r} is not finite",
                           ("finite, " + (_range_text(meta) + unit).strip()).rstrip(", "))
        if tp is int:
            if isinstance(v, float):
                if not v.is_integer():
                    raise ctx.fail(path, f"must be an integer, got {value!r}",
                                   (_range_text(meta) + unit).strip() or "int")
                v = int(v)
        else:
            v = float(v)
        _check_range(v, meta, path, ctx, unit)
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ctx.fail(path, f"must be a string, got {type(value).__name__} {value!r} (quote it in YAML)",
                           _choices_text(meta) or "str")
        if meta.get("choices") is not None and value not in meta["choices"]:
            raise ctx.fail(path, f"value {value!r} is not one of the choices", _choices_text(meta))
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ctx.fail(path, f"must be a path string, got {value!r}")
        return Path(value)
    raise TypeError(f"config schema type {tp!r} at '{_key(path)}' is not supported")


def _choices_text(meta):
    ch = meta.get("choices")
    return "" if ch is None else ", ".join(map(str, ch))


def _check_range(v, meta, path, ctx, unit):
    bad = ((meta.get("ge") is not None and not v >= meta["ge"])
           or (meta.get("gt") is not None and not v > meta["gt"])
           or (meta.get("le") is not None and not v <= meta["le"])
           or (meta.get("lt") is not None and not v < meta["lt"]))
    if bad:
        raise ctx.fail(path, f"value {v!r} is out of range", _range_text(meta) + unit)
    if meta.get("choices") is not None and v not in meta["choices"]:
        raise ctx.fail(path, f"value {v!r} is not one of the choices", _choices_text(meta))


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _from_mapping(schema, data: Mapping, path: tuple, ctx: _Ctx, exclude: Iterable[str] = (), base: Any = None):
    hints = typing.get_type_hints(schema)
    fields = {f.name: f for f in dataclasses.fields(schema) if f.init and f.name not in exclude}
    for k in data:
        if k not in fields:
            if k in exclude:
                raise ctx.fail(path + (str(k),), "is not a config key here (the job sets it)",
                               "keys " + ", ".join(fields))
            close = difflib.get_close_matches(str(k), list(fields), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ctx.fail(path + (str(k),), f"unknown key{hint}", "keys " + ", ".join(fields))
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            sub = getattr(base, name) if base is not None else _field_default(f)
            kwargs[name] = _convert(hints[name], data[name], f.metadata, path + (name,), ctx, sub)
        elif base is not None:
            kwargs[name] = getattr(base, name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ctx.fail(path + (name,), "missing required key", _type_name(hints[name]))
    if base is not None:  # the fields the job sets keep the section default's values
        kwargs.update({n: getattr(base, n) for n in exclude if hasattr(base, n)})
    try:
        return schema(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:
        raise ctx.fail(path, f"invalid section: {err}") from err


def from_dict(schema, data: Mapping, *, source: str = "<dict>", sources: Mapping[tuple, str] | None = None):
    """Validate a nested dict against a dataclass schema and build the frozen config.

    ``source`` names the file in error messages; ``sources`` maps key paths to the
    ``--set`` override that wrote them (from `apply_overrides`).
    """
    if not dataclasses.is_dataclass(schema):
        raise TypeError(f"schema must be a dataclass type, got {schema!r}")
    if not isinstance(data, Mapping):
        raise ConfigError(f"config must be a mapping, got {type(data).__name__}", source=source)
    return _from_mapping(schema, data, (), _Ctx(source, sources or {}))


def validate_value(tp, value, *, key: str, source: str = "", **meta):
    """Validate and convert one value against a type (and ``ge``/``gt``/``le``/``lt``/``choices``/``unit``).

    Raises ConfigError naming ``key`` and ``source``; TypeError if ``tp`` is not a
    supported config type.
    """
    full = {"ge": None, "gt": None, "le": None, "lt": None, "choices": None, "unit": "", "exclude": (),
            "unique": False, **meta}
    return _convert(tp, value, full, (key,), _Ctx(source, {}))


def load_config(path: str | Path, schema, overrides: Iterable[str] = (), *, ignore: Iterable[str] = ()):
    """Read a YAML file, apply ``key=value`` overrides, validate into ``schema``.

    ``ignore`` lists top-level keys that are not part of the schema (such as ``job``).
    """
    data = read_yaml(path)
    data, sources = apply_overrides(data, overrides)
    for k in ignore:
        data.pop(k, None)
    return from_dict(schema, data, source=str(path), sources=sources)


# --------------------------------------------------------------------------- dumping


def to_dict(cfg, exclude: Iterable[str] = ()) -> Any:
    """A config dataclass (or nested value) as plain YAML-safe Python data.

    Fields named in ``exclude`` (and in a section field's ``param(exclude=...)``) are left out.
    """
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name), f.metadata.get("exclude", ()))
                for f in dataclasses.fields(cfg) if f.name not in exclude}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v, exclude) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def dump_config(cfg, *, job: str | None = None) -> str:
    """YAML text of a resolved config (``job:`` first when given); loads back to an equal config."""
    data = to_dict(cfg)
    if job is not None:
        data = {"job": job, **data}
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def describe(schema, indent: int = 0, exclude: Iterable[str] = (), defaults: Any = None) -> str:
    """Human-readable listing of a schema: key, type, default, range / choices, unit, help.

    ``defaults``: an instance whose values are the defaults shown (a section's
    default, which may differ from its class's field defaults); fields in
    ``exclude`` are left out.
    """
    lines = []
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        if f.name in exclude or not f.init:
            continue
        tp = hints[f.name]
        meta = f.metadata
        value = dataclasses.MISSING
        if defaults is not None:
            value = getattr(defaults, f.name)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        default = "(required)" if value is dataclasses.MISSING else repr(value)
        extra = " ".join(x for x in (_range_text(meta), _choices_text(meta) and f"{{{_choices_text(meta)}}}",
                                     meta.get("unit", "")) if x)
        text = f"{' ' * indent}{f.name}: {_type_name(tp) if not dataclasses.is_dataclass(tp) else ''}"
        text += f" = {default}" if not dataclasses.is_dataclass(tp) else ""
        if extra:
            text += f"  [{extra}]"
        if meta.get("help"):
            text += f"  # {meta['help']}"
        lines.append(text.rstrip())
        if dataclasses.is_dataclass(tp):
            section = None if value is dataclasses.MISSING else value
            lines.append(describe(tp, indent + 2, meta.get("exclude", ()), section))
        elif typing.get_origin(tp) in (tuple, list) and typing.get_args(tp) \
                and dataclasses.is_dataclass(typing.get_args(tp)[0]):
            lines.append(f"{' ' * (indent + 2)}each entry:")
            lines.append(describe(typing.get_args(tp)[0], indent + 4, meta.get("exclude", ())))
    return "\n".join(lines)
