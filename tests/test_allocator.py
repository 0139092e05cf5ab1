from __future__ import annotations

import platform

import pytest

from core.allocator import keep_freed_memory


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_glibc_accepts_the_settings_and_a_second_call_is_a_no_op() -> None:
    assert keep_freed_memory() is True  # mallopt refused a value if this were False
    assert keep_freed_memory() is True
