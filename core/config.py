"""Frozen, keyword-only config dataclasses with validation, JSON round trip and overrides.

Every component owns a config class deriving from `Config`; `__post_init__` runs `validate()` so
that no invalid config object can exist. `from_dict` refuses unknown keys (naming them) so that a
typo fails before any training starts, and a key the class renamed (`RENAMED`, old -> new) with one
line naming the new one; `renamed_keys` rewrites old keys in saved data that must still be read (a
kept run folder). `with_overrides` implements `--set key.sub=value`. A field marked `derived(...)`
is not configuration but a value the config computes from its other fields (it is never
serialised, never read from JSON and never compared).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, TypeVar

from core.errors import ConfigError

C = TypeVar("C", bound="Config")


def require(ok: bool, cls_or_obj: object, field: str, value: object, why: str) -> None:
    """Raise ConfigError naming `Class.field`, the bad value and the rule when `ok` is false."""
    if not ok:
        name = cls_or_obj.__name__ if isinstance(cls_or_obj, type) else type(cls_or_obj).__name__
        raise ConfigError(f"{name}.{field}={value!r}: {why}")


DERIVED = "derived"  # dataclass field metadata key of a derived field


def derived(default: Any = None) -> Any:
    """A field computed from the config's other fields (set in `__post_init__`): not part of the
    JSON form, not compared, but kept by `dataclasses.replace`."""
    return dataclasses.field(default=default, compare=False, repr=False, metadata={DERIVED: True})


def config_fields(cls_or_obj: Any) -> list[dataclasses.Field]:
    """The fields that are configuration: init fields that are not derived."""
    return [f for f in dataclasses.fields(cls_or_obj) if f.init and not f.metadata.get(DERIVED)]


def renamed_message(cls: type[Config], key: str) -> str:
    return f"{cls.__name__}.{key}: renamed; use {cls.RENAMED[key]}"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Config:
    """Base class: subclasses are `@dataclasses.dataclass(frozen=True, kw_only=True)`."""

    RENAMED: ClassVar[Mapping[str, str]] = {}  # an old key -> the field that replaced it

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check field values; raise ConfigError (via `require`) naming the bad one."""

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in config_fields(self):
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
        names = {f.name for f in config_fields(cls)}
        renamed = sorted(set(data) & set(cls.RENAMED))
        if renamed:
            raise ConfigError("; ".join(renamed_message(cls, k) for k in renamed))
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
                if strict and p in tp.RENAMED:
                    raise ConfigError(f"--set {key}: {renamed_message(tp, p)}")
                if strict and p not in (known := {f.name for f in config_fields(tp)}):
                    raise ConfigError(f"--set {key}: unknown key {p!r}; known: {sorted(known)}")
                if i == len(parts) - 1:
                    node[p] = value
                    break
                tp = typing.get_type_hints(tp)[p] if strict else dict  # below a strict one: a free-form dict
                node = node.setdefault(p, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"--set {key}: {p!r} is not a config section")
        return data

    @classmethod
    def renamed_keys(cls, data: Any) -> tuple[Any, list[str]]:
        """Saved `data` (the JSON form of a `cls`, as an older version wrote it) with the keys this
        class and its nested config sections renamed (`RENAMED`) under their new names, and one note
        per key moved. A key given under both names is left for `from_dict` to refuse."""
        if not isinstance(data, dict):
            return data, []
        out, notes = dict(data), []
        for old, new in cls.RENAMED.items():
            if old in out and new not in out:
                out[new] = out.pop(old)
                notes.append(f"{cls.__name__}.{old} -> {new}")
        hints = typing.get_type_hints(cls)
        for f in config_fields(cls):
            tp = hints[f.name]
            if f.name in out and isinstance(tp, type) and issubclass(tp, Config):
                out[f.name], inner = tp.renamed_keys(out[f.name])
                notes += inner
        return out, notes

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
