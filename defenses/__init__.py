"""Defense plug-ins, one file per registry key (docs/defenses.md).

`DEFENSES` is the explicit registry; code looks defenses up here and never branches on names.
`build_defense` is the one place a defense object is made from a name and a settings dict.
`load_plugins` adds a user's defenses from files (docs/plugins.md); `BUILTIN` keeps the names that
`--defense all` means. A key's file is the key with "-" written "_" (`gani-dp` in gani_dp.py).
"""
from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

from core.config import Config
from core.errors import PluginError
from defenses.adaclip import AdaClip
from defenses.base import Defense, Guarantee, TrainingPlan
from defenses.directional import Directional
from defenses.dpsgd import DpSgd
from defenses.dpsgd_user import DpSgdUser
from defenses.gani import Gani
from defenses.gani_dp import GaniDp
from defenses.none import NoDefense

DEFENSES: dict[str, type[Defense]] = {
    cls.name: cls for cls in (NoDefense, DpSgd, AdaClip, Gani, Directional, DpSgdUser, GaniDp)
}
BUILTIN: tuple[str, ...] = tuple(DEFENSES)
_PLUGIN_FILES: dict[str, str] = {}  # registered plug-in name -> the resolved file it came from



def build_defense(name: str, settings: dict[str, Any], plan: TrainingPlan) -> Defense:
    """The registered defense `name` with its config parsed from `settings`, calibrated to `plan`."""
    cls = DEFENSES[name]
    return cls(cls.config_cls.from_dict(settings), plan)


def file_digest(path: str | Path) -> str:
    """SHA-256 prefix of a plug-in file's bytes (part of every cache key that depends on it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:20]


def plugin_digest(cls: type[Defense]) -> str | None:
    """The digest of the file a plug-in defense came from; None for a built-in one."""
    path = _PLUGIN_FILES.get(cls.name)
    return None if path is None or DEFENSES.get(cls.name) is not cls else file_digest(path)


def load_plugins(paths: list[str] | tuple[str, ...]) -> list[str]:
    """Import each file and register the defenses of its module-level dict `DEFENSES` (name ->
    `Defense` subclass). Returns the names added or already registered from the same file.
    PluginError (exit 2) names the file and what is wrong with it."""
    names: list[str] = []
    for raw in paths:
        path = Path(raw).expanduser().resolve()
        if not path.is_file():
            raise PluginError(f"--plugin {raw}: no such file")
        module_name = "defense_plugin_" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
        module = sys.modules.get(module_name)
        if module is None:
            spec = importlib.util.spec_from_file_location(module_name, path)
            if spec is None or spec.loader is None:
                raise PluginError(f"--plugin {raw}: not a Python file")
            module = importlib.util.module_from_spec(spec)
            try:
                spec.loader.exec_module(module)
            except Exception as exc:  # the user's code: report any failure as bad input
                raise PluginError(f"--plugin {raw}: importing it failed ({type(exc).__name__}: {exc})") from exc
            sys.modules[module_name] = module
        found = getattr(module, "DEFENSES", None)
        if not isinstance(found, dict) or not found:
            raise PluginError(f"--plugin {raw}: needs a module-level dict DEFENSES = {{name: Defense subclass}}")
        for name, cls in found.items():
            if not (isinstance(cls, type) and issubclass(cls, Defense)):
                raise PluginError(f"--plugin {raw}: DEFENSES[{name!r}] = {cls!r} is not a subclass of "
                                  "defenses.base.Defense")
            if not isinstance(name, str) or getattr(cls, "name", None) != name:
                raise PluginError(f"--plugin {raw}: DEFENSES[{name!r}] must be the class's own `name` "
                                  f"(it is {getattr(cls, 'name', None)!r})")
            if name in BUILTIN:
                raise PluginError(f"--plugin {raw}: {name!r} clashes with a built-in defense; rename it")
            if name in DEFENSES and _PLUGIN_FILES.get(name) != str(path):
                raise PluginError(f"--plugin {raw}: {name!r} is already registered from {_PLUGIN_FILES[name]}")
            if not (isinstance(getattr(cls, "config_cls", None), type) and issubclass(cls.config_cls, Config)):
                raise PluginError(f"--plugin {raw}: {cls.__name__} needs a `config_cls` (a core.config.Config)")
            DEFENSES[name] = cls
            _PLUGIN_FILES[name] = str(path)
            names.append(name)
    return names


__all__ = ["BUILTIN", "DEFENSES", "Defense", "Guarantee", "TrainingPlan", "build_defense", "load_plugins"]
