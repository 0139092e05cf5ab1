"""Defenses as values: a `DefenseSpec` is one defense of a run (its key, its complete settings and the
plug-in file its class comes from), a `Catalog` is every defense a run knows (docs/plugins.md).

`load_plugins(paths)` reads the user's files once, when the run's config is built, and returns the
`Catalog`; nothing is registered in a module global. Both values pickle as plain data (paths, digests,
JSON text): a fresh worker process that unpickles a catalog or builds a defense from a spec imports
the plug-in file itself, after checking that its bytes still have the digest the run started with.
A plug-in module is imported once per process, by path and digest (Python's own `sys.modules`), and
carries its `PluginFile` as `__defense_plugin__`, so a model's cache key can name its code
(`plugin_digest`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import sys
import types
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from core.config import Config
from core.errors import ConfigError, PluginError
from defenses.base import Defense, TrainingPlan
from defenses.registry import BUILTIN, DEFENSES

PLUGIN_ATTR = "__defense_plugin__"  # the PluginFile a plug-in module was imported from


def digest_bytes(data: bytes) -> str:
    """SHA-256 prefix of a plug-in file's bytes (part of every cache key that depends on it)."""
    return hashlib.sha256(data).hexdigest()[:20]


def file_digest(path: str | Path) -> str:
    return digest_bytes(Path(path).read_bytes())


@dataclasses.dataclass(frozen=True)
class PluginFile:
    """A plug-in file as the run read it: its resolved path and the digest of its bytes."""

    path: str
    digest: str


def import_plugin(source: PluginFile, shown: str | None = None) -> types.ModuleType:
    """The module of a plug-in file, imported once per process. PluginError (exit 2), naming the file
    as the user gave it (`shown`), when it is gone, changed since the run read it, or fails to import."""
    shown = source.path if shown is None else shown
    try:
        data = Path(source.path).read_bytes()
    except OSError as exc:
        raise PluginError(f"--plugin {shown}: no such file") from exc
    if (digest := digest_bytes(data)) != source.digest:
        raise PluginError(f"--plugin {shown}: the file changed since the run read it (digest {digest}, "
                          f"the run's {source.digest}); re-run")
    module_name = f"defense_plugin_{hashlib.sha256(source.path.encode()).hexdigest()[:12]}_{digest}"
    if (module := sys.modules.get(module_name)) is not None:
        return module
    spec = importlib.util.spec_from_file_location(module_name, source.path)
    if spec is None or spec.loader is None:
        raise PluginError(f"--plugin {shown}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    setattr(module, PLUGIN_ATTR, source)
    # registered before it runs: dataclasses (under `from __future__ import annotations`) and pickle
    # look a class's module up in sys.modules while the module is still executing
    sys.modules[module_name] = module
    try:
        exec(compile(data, source.path, "exec"), module.__dict__)  # the bytes that were digested
    except Exception as exc:  # the user's code: report any failure as bad input
        del sys.modules[module_name]
        raise PluginError(f"--plugin {shown}: importing it failed ({type(exc).__name__}: {exc})") from exc
    return module


def plugin_digest(cls: type) -> str | None:
    """The digest of the plug-in file a defense class was defined in; None for a built-in (or any
    class not defined in a file `load_plugins` read)."""
    source = getattr(sys.modules.get(cls.__module__), PLUGIN_ATTR, None)
    return source.digest if isinstance(source, PluginFile) else None


def _defenses_of(module: types.ModuleType, shown: str) -> dict[str, type[Defense]]:
    """The module's `DEFENSES` dict, checked: PluginError naming the file and what is wrong."""
    found = getattr(module, "DEFENSES", None)
    if not isinstance(found, dict) or not found:
        raise PluginError(f"--plugin {shown}: needs a module-level dict DEFENSES = {{name: Defense subclass}}")
    for name, cls in found.items():
        if not (isinstance(cls, type) and issubclass(cls, Defense)):
            raise PluginError(f"--plugin {shown}: DEFENSES[{name!r}] = {cls!r} is not a subclass of "
                              "defenses.base.Defense")
        if not isinstance(name, str) or getattr(cls, "name", None) != name:
            raise PluginError(f"--plugin {shown}: DEFENSES[{name!r}] must be the class's own `name` "
                              f"(it is {getattr(cls, 'name', None)!r})")
        if name in BUILTIN:
            raise PluginError(f"--plugin {shown}: {name!r} clashes with a built-in defense; rename it")
        if not (isinstance(getattr(cls, "config_cls", None), type) and issubclass(cls.config_cls, Config)):
            raise PluginError(f"--plugin {shown}: {cls.__name__} needs a `config_cls` (a core.config.Config)")
    return dict(found)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DefenseSpec:
    """One defense of a run as a value: its registry key, its complete settings (canonical JSON, so
    the value is immutable and hashable) and the plug-in file of its class (None: a built-in).

    `build(plan)` makes the defense, `key()` is its part of every cache key. Picklable; a process that
    does not know a plug-in's class imports it from `plugin` (digest checked)."""

    name: str
    settings_json: str = "{}"
    plugin: PluginFile | None = None

    def __post_init__(self) -> None:
        if self.plugin is None and self.name not in DEFENSES:
            raise ConfigError(f"DefenseSpec.name={self.name!r}: unknown defense; known {sorted(DEFENSES)}")
        if not isinstance(json.loads(self.settings_json), dict):
            raise ConfigError(f"DefenseSpec.settings_json={self.settings_json!r}: expected a JSON object")

    @classmethod
    def builtin(cls, name: str, settings: Mapping[str, Any] | None = None) -> DefenseSpec:
        """A built-in defense with `settings` (validated, completed with the defaults)."""
        return BUILTINS.spec(name, settings or {})

    @property
    def settings(self) -> dict[str, Any]:
        """The complete settings, as a fresh dict (the JSON form of the config)."""
        return json.loads(self.settings_json)

    def defense_cls(self) -> type[Defense]:
        if self.plugin is None:
            return DEFENSES[self.name]
        return _defenses_of(import_plugin(self.plugin), self.plugin.path)[self.name]

    def config(self) -> Config:
        return self.defense_cls().config_cls.from_dict(self.settings)

    def build(self, plan: TrainingPlan) -> Defense:
        """A fresh defense object with these settings, calibrated to `plan`."""
        cls = self.defense_cls()
        return cls(cls.config_cls.from_dict(self.settings), plan)

    def key(self) -> dict[str, Any]:
        """This defense's part of a cache key: name, complete settings, plug-in file content."""
        return {"name": self.name, "settings": self.settings,
                "plugin": None if self.plugin is None else self.plugin.digest}


@dataclasses.dataclass(frozen=True, eq=False)
class Catalog:
    """Every defense a run knows: the built-ins (`DEFENSES`) and the plug-ins of its files, read once.

    requested: the paths as the run gave them; files: what was read (resolved path, digest);
    plugins: name -> (class, its file). Immutable; pickles as its files, re-imported where unpickled."""

    requested: tuple[str, ...] = ()
    files: tuple[PluginFile, ...] = ()
    plugins: Mapping[str, tuple[type[Defense], PluginFile]] = dataclasses.field(
        default_factory=lambda: types.MappingProxyType({}))

    def __reduce__(self) -> tuple:
        return _reload, (self.requested, self.files)

    @property
    def names(self) -> tuple[str, ...]:
        """Built-in names in registry order, then the plug-ins in the order their files gave them."""
        return BUILTIN + tuple(self.plugins)

    @property
    def plugin_names(self) -> tuple[str, ...]:
        return tuple(self.plugins)

    def __contains__(self, name: object) -> bool:
        return name in DEFENSES or name in self.plugins

    def defense_cls(self, name: str) -> type[Defense]:
        if name in DEFENSES:
            return DEFENSES[name]
        if name in self.plugins:
            return self.plugins[name][0]
        raise ConfigError(f"defense {name!r}: unknown; known {sorted(self.names)}")

    def spec(self, name: str, settings: Mapping[str, Any]) -> DefenseSpec:
        """The spec of defense `name` with `settings` parsed by its config class (ConfigError naming a
        bad key) and completed with the defaults."""
        config = self.defense_cls(name).config_cls.from_dict(dict(settings))
        source = self.plugins[name][1] if name in self.plugins else None
        return DefenseSpec(name=name, settings_json=json.dumps(config.to_dict(), sort_keys=True), plugin=source)


BUILTINS = Catalog()  # the built-ins only: a run without plug-ins


def _collect(sources: Sequence[tuple[str, PluginFile]], requested: tuple[str, ...]) -> Catalog:
    plugins: dict[str, tuple[type[Defense], PluginFile]] = {}
    files: list[PluginFile] = []
    for shown, source in sources:
        if source in files:
            continue
        found = _defenses_of(import_plugin(source, shown), shown)
        for name, cls in found.items():
            if name in plugins:
                raise PluginError(f"--plugin {shown}: {name!r} is already registered from {plugins[name][1].path}")
            plugins[name] = (cls, source)
        files.append(source)
    return Catalog(requested=requested, files=tuple(files), plugins=types.MappingProxyType(plugins))


def load_plugins(paths: Sequence[str]) -> Catalog:
    """The catalog of the built-ins and the defenses of each file's module-level dict `DEFENSES`
    (name -> `Defense` subclass). PluginError (exit 2) names the file and what is wrong with it."""
    sources = []
    for raw in paths:
        path = Path(raw).expanduser().resolve()
        if not path.is_file():
            raise PluginError(f"--plugin {raw}: no such file")
        sources.append((raw, PluginFile(str(path), file_digest(path))))
    return _collect(sources, tuple(paths))


def _reload(requested: tuple[str, ...], files: tuple[PluginFile, ...]) -> Catalog:
    """A catalog unpickled in another process: the same files, their digests checked."""
    return _collect([(f.path, f) for f in files], requested)
