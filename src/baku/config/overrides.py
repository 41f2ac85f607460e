"""Dotted overrides (``section.key=value``) parsed against the dataclasses' types, and the dict/JSON round trip.

Unknown keys and values of the wrong type are rejected with a message naming them; every set of
overrides is validated as a whole once applied (:func:`baku.config.validate.validate`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, Literal

from baku.config.schema import Config, ConfigError
from baku.config.validate import validate


def _field_types(obj) -> dict[str, Any]:
    hints = typing.get_type_hints(type(obj))
    return {f.name: hints[f.name] for f in dataclasses.fields(obj)}


def _parse(key: str, raw: Any, typ: Any) -> Any:
    origin = typing.get_origin(typ)
    if origin is Literal:
        choices = typing.get_args(typ)
        if raw not in choices:
            raise ConfigError(f"{key}: {raw!r} is not one of {list(choices)}")
        return raw
    if origin in (list,):
        (inner,) = typing.get_args(typ)
        if isinstance(raw, str):
            raw = [s for s in raw.split(",") if s.strip()]
        return [_parse(key, r, inner) for r in raw]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if raw in (None, "none", "None"):
            return None
        return _parse(key, raw, args[0])
    try:
        if typ is bool:
            if isinstance(raw, bool):
                return raw
            if str(raw).lower() in ("1", "true", "yes", "on"):
                return True
            if str(raw).lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if typ is int:
            if isinstance(raw, float) and not raw.is_integer():
                raise ValueError
            return int(float(raw)) if isinstance(raw, str) and "e" in raw.lower() else int(raw)
        if typ is float:
            return float(raw)
        if typ is str:
            return str(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: {raw!r} is not a valid {typ.__name__}") from None
    raise ConfigError(f"{key}: unsupported type {typ}")


def set_value(cfg: Config, dotted: str, raw: Any) -> None:
    node, parts = cfg, dotted.split(".")
    for i, part in enumerate(parts):
        types_ = _field_types(node)
        if part not in types_:
            where = ".".join(parts[:i]) or "config"
            raise ConfigError(f"unknown config key {dotted!r}: {where} has no field {part!r} "
                              f"(fields: {', '.join(sorted(types_))})")
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(getattr(node, part)):
                raise ConfigError(f"{dotted!r} is a section; set one of its fields, e.g. {dotted}.<field>=...")
            setattr(node, part, _parse(dotted, raw, types_[part]))
        else:
            node = getattr(node, part)
            if not dataclasses.is_dataclass(node):
                raise ConfigError(f"unknown config key {dotted!r}: {'.'.join(parts[:i + 1])} is not a section")


def apply_overrides(cfg: Config, overrides: list[str]) -> Config:
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, value = item.split("=", 1)
        set_value(cfg, key.strip(), value.strip())
    validate(cfg)
    return cfg


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(d: dict) -> Config:
    """Rebuild a Config from ``to_dict`` output; unknown keys are an error (a config from a newer baku)."""
    cfg = Config()

    def fill(node, sub: dict, prefix: str):
        types_ = _field_types(node)
        for k, v in sub.items():
            key = f"{prefix}{k}"
            if k not in types_:
                raise ConfigError(f"unknown config key {key!r}")
            if dataclasses.is_dataclass(getattr(node, k)):
                fill(getattr(node, k), v, key + ".")
            else:
                setattr(node, k, _parse(key, v, types_[k]))

    fill(cfg, d, "")
    validate(cfg)
    return cfg


def dumps(cfg: Config) -> str:
    return json.dumps(to_dict(cfg), indent=2)
