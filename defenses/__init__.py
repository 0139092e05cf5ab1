"""Defense plug-ins, one file per registry key (docs/defenses.md).

`DEFENSES` (defenses/registry.py) is the explicit, read-only registry of the built-in defenses; code
looks defenses up there or in a run's `Catalog` and never branches on names. A defense of a run is a
`DefenseSpec` (name, settings, plug-in file), which builds it (`spec.build(plan)`) and gives its cache
key (`spec.key()`); `build_defense` is the shorthand for a built-in. `load_plugins` reads a user's
files (docs/plugins.md) into a `Catalog`; `BUILTIN` keeps the names that `--defense all` means.
"""
from __future__ import annotations

from typing import Any

from defenses.base import Defense, Guarantee, TrainingPlan
from defenses.catalog import BUILTINS, Catalog, DefenseSpec, PluginFile, file_digest, load_plugins, plugin_digest
from defenses.registry import BUILTIN, DEFENSES


def build_defense(name: str, settings: dict[str, Any], plan: TrainingPlan) -> Defense:
    """The built-in defense `name` with its config parsed from `settings`, calibrated to `plan`."""
    return DefenseSpec.builtin(name, settings).build(plan)


__all__ = ["BUILTIN", "BUILTINS", "DEFENSES", "Catalog", "Defense", "DefenseSpec", "Guarantee", "PluginFile",
           "TrainingPlan", "build_defense", "file_digest", "load_plugins", "plugin_digest"]
