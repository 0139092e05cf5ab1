"""Frozen, keyword-only config dataclasses with validation, JSON round trip and overrides.

Every component owns a config class deriving from `Config`; `__post_init__` runs `validate()` so
that no invalid config object can exist. `from_dict` refuses unknown keys (naming them) so that a
typo fails before any training starts. `with_overrides` implements `--set key.sub=value`.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import types
import typing
from typing import Any, TypeVar

from core.errors import ConfigError

C = TypeVar("C", bound="Config")


def require(ok: bool, cls_or_obj: object, field: str, value: object, why: str) -> None:
    """Raise ConfigError naming `Class.field`, the bad value and the rule when `ok` is false."""
    if not ok:
        name = cls_or_obj.__name__ if isinstance(cls_or_obj, type) else type(cls_or_obj).__name__
        raise ConfigError(f"{name}.{field}={value!r}: {why}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Config:
    """Base class: subclasses are `@dataclasses.dataclass(frozen=True, kw_only=True)`."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check field values; raise ConfigError (via `require`) naming the bad one."""

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, Config) else _plain(v)
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls: type[C], data: dict[str, Any]) -> C:
        if not isinstance(data, dict):
            raise ConfigError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{cls.__name__}: unknown key(s) {unknown}; known keys: {sorted(names)}")
        kwargs = {k: _coerce(hints[k], v, f"{cls.__name__}.{k}") for k, v in data.items()}
        try:
            return cls(**kwargs)
        except TypeError as exc:  # wrong types that the dataclass itself rejects
            raise ConfigError(f"{cls.__name__}: {exc}") from exc

    def with_overrides(self: C, assignments: typing.Sequence[str]) -> C:
        """Apply `key.sub=value` strings (value parsed as JSON, else taken as a string)."""
        return type(self).from_dict(type(self).overridden(self.to_dict(), assignments))

    @classmethod
    def overridden(cls, data: dict[str, Any], assignments: typing.Sequence[str]) -> dict[str, Any]:
        """`data`, the JSON form of a `cls` (whole or partial, e.g. a profile), with `key.sub=value`
        assignments applied and their keys checked against the fields, before anything validates:
        a rule across sections then sees every override at once."""
        data = copy.deepcopy(data)  # the caller's dict is left as it was
        for item in assignments:
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected key=value")
            key, raw = item.split("=", 1)
            try:
                value: Any = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
            node, tp = data, cls
            parts = key.strip().split(".")
            for i, p in enumerate(parts):
                strict = isinstance(tp, type) and issubclass(tp, Config)
                if strict and p not in (known := {f.name for f in dataclasses.fields(tp) if f.init}):
                    raise ConfigError(f"--set {key}: unknown key {p!r}; known: {sorted(known)}")
                if i == len(parts) - 1:
                    node[p] = value
                    break
                tp = typing.get_type_hints(tp)[p] if strict else dict  # below a strict one: a free-form dict
                node = node.setdefault(p, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"--set {key}: {p!r} is not a config section")
        return data

    def digest(self) -> str:
        """Short content hash of the config, for run folder names and cache keys."""
        import hashlib

        return hashlib.sha256(self.to_json().encode()).hexdigest()[:12]


def _plain(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _coerce(tp: Any, v: Any, where: str) -> Any:
    """Turn JSON values into the annotated type: nested configs, tuples, floats from ints."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if v is None:
            return None
        return _coerce(args[0], v, where) if len(args) == 1 else v
    if isinstance(tp, type) and issubclass(tp, Config):
        return tp.from_dict(v)
    if origin is tuple:
        if not isinstance(v, list | tuple):
            raise ConfigError(f"{where}={v!r}: expected a list")
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        return tuple(_coerce(inner, x, where) for x in v)
    if tp is float and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if tp in (int, float, str, bool) and not isinstance(v, tp) or (tp is int and isinstance(v, bool)):
        raise ConfigError(f"{where}={v!r}: expected {tp.__name__}")
    return v
