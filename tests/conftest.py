"""Fixtures shared by test files."""
from __future__ import annotations

import pytest
import torch

from defenses import BUILTIN, DEFENSES
from targets.model import ModelConfig, build_model


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of tiny tensors and double-backprop graphs: more threads only
    contend on a shared 2-core machine. Restored after the module; use it with
    `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def model():
    """The gradient-inversion tests' model: pico with DropPath 0.1, initialized from seed 0."""
    return build_model(ModelConfig(variant="pico", drop_path=0.1), generator=torch.Generator().manual_seed(0))


@pytest.fixture
def builtin_registry():
    """The test leaves the built-in defense registry as it was: plug-ins live in a run's Catalog,
    never in `DEFENSES` (read-only)."""
    yield
    assert tuple(DEFENSES) == BUILTIN
