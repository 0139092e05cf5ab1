from __future__ import annotations

import platform

import pytest

from core.tuning import keep_freed_memory, tune_process


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_glibc_accepts_the_settings_and_a_second_call_is_a_no_op() -> None:
    assert keep_freed_memory() is True  # mallopt refused a value if this were False
    assert keep_freed_memory() is True


def test_tuning_leaves_numpy_blas_on_one_thread() -> None:
    from threadpoolctl import threadpool_info

    tune_process()
    blas = [d for d in threadpool_info() if d["user_api"] == "blas"]
    assert all(d["num_threads"] == 1 for d in blas), blas
