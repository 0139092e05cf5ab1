"""Fixtures shared by test files."""
from __future__ import annotations

import pytest

from defenses import BUILTIN, DEFENSES


@pytest.fixture
def builtin_registry():
    """The test leaves the built-in defense registry as it was: plug-ins live in a run's Catalog,
    never in `DEFENSES` (read-only)."""
    yield
    assert tuple(DEFENSES) == BUILTIN
