"""CLI settings shared by the end-to-end tests that check files, columns and the cache, not attack
strength (the smoke gate of .ci/run runs the profile as it is)."""
from __future__ import annotations

# GIA at a tenth of smoke's optimisation budget, on fewer windows
LIGHT_GIA = ("--set", "gia.attack_settings.invertgrad.steps=10", "--set", "gia.n_windows=2",
             "--set", "gia.n_detail=2", "--set", "gia.n_multi_windows=4")
