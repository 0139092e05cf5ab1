"""Fixtures shared by test files."""
from __future__ import annotations

import pytest

import defenses
from defenses import DEFENSES


@pytest.fixture
def builtin_registry():
    """The test starts from the built-in defense registry and leaves it so (plug-ins add to it)."""
    saved, files = dict(DEFENSES), dict(defenses._PLUGIN_FILES)
    yield
    DEFENSES.clear()
    DEFENSES.update(saved)
    defenses._PLUGIN_FILES.clear()
    defenses._PLUGIN_FILES.update(files)
