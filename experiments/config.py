"""Typed YAML configs with dotted ``key=value`` overrides.

Every script under ``experiments/`` has one default config ``configs/<name>.yaml``. The types of the
defaults are the schema: an override is parsed as YAML and must match the default's type (an int is
accepted where a float is expected; ``null`` defaults accept anything). Unknown keys are an error that
lists the valid ones.

    cfg = load_config("gen_piles", ["n=64", "backend=mujoco"])
    cfg.n, cfg["backend"], cfg.to_dict()
"""

from __future__ import annotations

import copy
import pathlib
from typing import Any, Mapping, Sequence

import yaml

CONFIG_DIR = pathlib.Path(__file__).resolve().parent.parent / "configs"


class ConfigError(ValueError):
    """A config key or value is invalid."""


class Config(Mapping[str, Any]):
    """Read-only nested mapping with attribute access."""

    def __init__(self, data: Mapping[str, Any]):
        object.__setattr__(self, "_data", {k: Config(v) if isinstance(v, Mapping) else v for k, v in data.items()})

    def __getattr__(self, name: str) -> Any:
        try:
            return self._data[name]
        except KeyError:
            raise AttributeError(f"config has no key {name!r}; valid keys: {sorted(self._data)}") from None

    def __setattr__(self, name, value):
        raise AttributeError("Config is read-only; pass overrides to load_config")

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def to_dict(self) -> dict[str, Any]:
        return {k: v.to_dict() if isinstance(v, Config) else copy.deepcopy(v) for k, v in self._data.items()}

    def __repr__(self) -> str:
        return f"Config({self.to_dict()!r})"


def _flat_keys(d: Mapping[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.append(key)
        if isinstance(v, Mapping):
            out.extend(_flat_keys(v, key + "."))
    return out


def _coerce(key: str, default: Any, value: Any) -> Any:
    if default is None or value is None:
        return value
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected a bool (true/false), got {value!r}")
    if isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected an int, got {value!r}")
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{key}: expected a float, got {value!r}")
    if isinstance(default, str):
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    if isinstance(default, list):
        if not isinstance(value, list):
            # "1,2" style lists
            value = [yaml.safe_load(v) for v in str(value).split(",")] if isinstance(value, str) else [value]
        if default:
            value = [_coerce(f"{key}[{i}]", default[0], v) for i, v in enumerate(value)]
        return value
    if isinstance(default, Mapping):
        raise ConfigError(f"{key} is a group; set its members with {key}.<name>=value")
    return value


def parse_overrides(defaults: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``key=value`` strings (dotted keys for nested groups) to a copy of ``defaults``."""
    cfg = copy.deepcopy(dict(defaults))
    valid = _flat_keys(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value; valid keys: {', '.join(valid)}")
        key, raw = item.split("=", 1)
        key = key.strip().lstrip("-")
        parts = key.split(".")
        node = cfg
        for i, p in enumerate(parts):
            if not isinstance(node, dict) or p not in node:
                raise ConfigError(f"unknown config key {key!r}; valid keys: {', '.join(valid)}")
            if i < len(parts) - 1:
                node = node[p]
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
        node[parts[-1]] = _coerce(key, node[parts[-1]], value)
    return cfg


def load_config(name_or_path: str | pathlib.Path, overrides: Sequence[str] = ()) -> Config:
    """Load ``configs/<name>.yaml`` (or a path) and apply overrides. Raises ConfigError on bad keys."""
    path = pathlib.Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    defaults = yaml.safe_load(path.read_text()) or {}
    return Config(parse_overrides(defaults, overrides))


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
