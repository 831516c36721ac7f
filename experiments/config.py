"""Typed configs: the dataclasses are the schema, ``configs/<name>.yaml`` hold the defaults (once).

Every script under ``experiments/`` has a schema ``configs/<name>.py`` (a frozen dataclass ``Config``, nested
dataclasses for groups, no defaults of its own) and its defaults ``configs/<name>.yaml`` (every key, with its
meaning as a comment: ``--help`` prints them). :func:`from_mapping` builds any dataclass from a mapping, checking
each value against the field's annotation (int, float, bool, str, list / tuple, dict, Optional, Literal choices,
unions, nested dataclasses); an unknown key is an error listing the valid ones. Overrides are dotted
``key=value`` strings, the value parsed as YAML (``n=64``, ``drop.solver=cg``, ``classes=[1,2]`` or ``classes=1,2``).

    cfg = load_config("gen_piles", ["n=64", "backend=mujoco"])
    cfg.n, cfg["backend"], cfg.to_dict(), cfg.replace(n=8)
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import pathlib
import types
import typing
from typing import Any, Literal, Mapping, Sequence, Union

import yaml


class ConfigError(ValueError):
    """A config key or value is invalid (a user mistake: scripts report it without a traceback)."""


class Config:
    """Base of the config dataclasses: dict-style access and a plain-dict copy."""

    def __getitem__(self, key: str) -> Any:
        try:
            return getattr(self, key)
        except AttributeError:
            raise KeyError(key) from None

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key, default)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "Config":
        return dataclasses.replace(self, **changes)


# ------------------------------------------------------------------------------------------------ typed values


def _type_name(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is type(None):
        return "null"
    if origin is Literal:
        return " | ".join(str(a) for a in args)
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in args)
    if origin in (list, tuple):
        inner = [a for a in args if a is not Ellipsis]
        return f"list of {_type_name(inner[0])}" if len(set(inner)) == 1 else f"list [{', '.join(map(_type_name, inner))}]"
    if dataclasses.is_dataclass(tp):
        return "group"
    return getattr(tp, "__name__", str(tp))


def _as_list(value: Any) -> list:
    if isinstance(value, (list, tuple)):
        return list(value)
    if isinstance(value, str):  # "1,2" style lists
        return [yaml.safe_load(v) for v in value.split(",")] if value.strip() else []
    return [value]


def coerce(key: str, tp: Any, value: Any) -> Any:
    """``value`` checked against (and converted to) type annotation ``tp``; ConfigError naming ``key`` if it does not fit."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, prefix=key + ".")
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in (a for a in args if a is not type(None)):
            try:
                return coerce(key, a, value)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        for a in args:
            if value == a and type(value) is type(a):
                return a
        raise ConfigError(f"{key}={value!r} is not a valid choice; valid: {', '.join(map(str, args))}")
    if value is None:
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got null")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected a bool (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected an int, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{key}: expected a float, got {value!r}")
    if tp is str:
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    if tp in (list, tuple) or origin in (list, tuple):
        items = _as_list(value)
        if origin is tuple and args and args[-1] is not Ellipsis:  # fixed length
            if len(items) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} values, got {value!r}")
            return tuple(coerce(f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, items)))
        elem = args[0] if args else Any
        out = [coerce(f"{key}[{i}]", elem, v) for i, v in enumerate(items)]
        return tuple(out) if (origin or tp) is tuple else out
    if tp is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of keys, got {value!r}")
        return copy.deepcopy(dict(value))
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")


def _fields(cls) -> dict[str, tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return {f.name: (f, hints[f.name]) for f in dataclasses.fields(cls) if f.init}


def _group_type(tp: Any) -> Any:
    """The dataclass inside ``tp`` (``X`` or ``Optional[X]``), else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    for a in typing.get_args(tp) if typing.get_origin(tp) in (Union, types.UnionType) else ():
        if dataclasses.is_dataclass(a):
            return a
    return None


def valid_keys(cls, prefix: str = "") -> list[str]:
    """Dotted names of every key of dataclass ``cls`` (groups and their members)."""
    out = []
    for name, (_, tp) in _fields(cls).items():
        out.append(prefix + name)
        if (g := _group_type(tp)) is not None:
            out.extend(valid_keys(g, f"{prefix}{name}."))
    return out


def from_mapping(cls, mapping: Mapping[str, Any], *, prefix: str = ""):
    """An instance of dataclass ``cls`` from ``mapping`` (nested mappings for nested dataclasses), every value
    type-checked against its annotation. Unknown keys and missing keys (fields without a default) raise
    ConfigError; the dataclass's own checks (``__post_init__``) run as usual."""
    where = prefix[:-1] or cls.__name__
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{where} is a group; set its members with {where}.<name>=value (got {mapping!r})")
    fields = _fields(cls)
    unknown = [k for k in mapping if k not in fields]
    if unknown:
        raise ConfigError(f"unknown config key {prefix + str(unknown[0])!r}; valid keys: {', '.join(valid_keys(cls, prefix))}")
    missing = [prefix + n for n, (f, _) in fields.items()
               if n not in mapping and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{where}: missing config keys {missing}")
    return cls(**{k: coerce(prefix + k, fields[k][1], v) for k, v in mapping.items()})


def apply_overrides(cls, raw: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of ``raw`` with dotted ``key=value`` strings applied; keys are checked against dataclass ``cls``."""
    cfg = copy.deepcopy(dict(raw))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"argument {item!r} is not key=value (see --help); valid keys: {', '.join(valid_keys(cls))}")
        key, text = item.split("=", 1)
        key = key.strip().lstrip("-")
        parts, node, group = key.split("."), cfg, cls
        for i, p in enumerate(parts):
            last = i == len(parts) - 1
            if group is not None:
                fields = _fields(group)
                if p not in fields:
                    raise ConfigError(f"unknown config key {key!r}; valid keys: {', '.join(valid_keys(cls))}")
                tp = fields[p][1]
                sub = _group_type(tp)
                if last and sub is not None:
                    raise ConfigError(f"{key} is a group; set its members with {key}.<name>=value")
                free = tp is dict or typing.get_origin(tp) is dict  # a free-form mapping: any member keys
                group = sub
                if not last and sub is None and not free:
                    raise ConfigError(f"unknown config key {key!r}: {'.'.join(parts[:i + 1])} is not a group; "
                                      f"valid keys: {', '.join(valid_keys(cls))}")
            if last:
                node[p] = yaml.safe_load(text) if text.strip() else ""
            else:
                if not isinstance(node.get(p), dict):
                    node[p] = {}
                node = node[p]
    return cfg


# ------------------------------------------------------------------------------------------------ loading


def schema(name: str):
    """The config dataclass of script ``name`` (``configs/<name>.py``: ``Config``)."""
    try:
        return importlib.import_module(f"configs.{name}").Config
    except ModuleNotFoundError as e:
        if e.name != f"configs.{name}":
            raise
        import configs

        raise ConfigError(f"no config named {name!r}; known: {', '.join(configs.names())}") from None


def load_yaml(name_or_path: str | pathlib.Path) -> tuple[dict[str, Any], str]:
    """(defaults, text) of ``configs/<name>.yaml`` (package data, found by importlib.resources) or a YAML path."""
    import configs

    path = pathlib.Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            raise ConfigError(f"config file {path} does not exist")
        text = path.read_text()
    else:
        text = configs.read_text(str(name_or_path))
    return yaml.safe_load(text) or {}, text


def load(cls, name_or_path: str | pathlib.Path, overrides: Sequence[str] = ()):
    """Dataclass ``cls`` from the YAML defaults ``name_or_path`` with ``overrides`` applied."""
    raw, _ = load_yaml(name_or_path)
    return from_mapping(cls, apply_overrides(cls, raw, overrides))


def load_config(name: str, overrides: Sequence[str] = ()):
    """Config of script ``name``: its schema (``configs/<name>.py``) filled from ``configs/<name>.yaml`` + overrides."""
    return load(schema(name), name, overrides)


# ------------------------------------------------------------------------------------------------ lever tables


def _merge(a: dict, b: Mapping[str, Any]) -> dict:
    """``a`` updated with ``b``; dict values are merged key by key (recursively), other values replaced."""
    for k, v in b.items():
        a[k] = _merge(dict(a.get(k) or {}), v) if isinstance(v, Mapping) else v
    return a


def combine_levers(table: Mapping[str, tuple[dict, str]], name: str) -> tuple[dict, str]:
    """(overrides, prediction) of lever ``name`` of ``table`` (name -> (overrides, prediction)).

    ``a+b`` combines levers: their overrides are merged in order (later ones win; nested dicts merge key by
    key). Raises ValueError naming unknown levers.
    """
    parts = name.split("+")
    unknown = [p for p in parts if p not in table]
    if unknown:
        raise ValueError(f"unknown levers {unknown}; valid: {list(table)} (combine with '+') or 'all'")
    if len(parts) == 1:
        return table[name]
    over: dict = {}
    for p in parts:
        _merge(over, table[p][0])
    return over, "combination of " + ", ".join(parts)


def lever_file(out: str | pathlib.Path, name: str) -> pathlib.Path:
    """``<out>/<lever>.json`` of a lever benchmark row; "+" of combined levers becomes "_and_" (the device refused
    to return a file named with "+")."""
    return pathlib.Path(out) / f"{name.replace('+', '_and_')}.json"
