"""core/tuning.py: each check runs in a fresh interpreter, since both settings are process-wide and
stick once any test (or the CLI in-process) has called `tune_process()`: checked in this process they
would pass whatever the code does."""
from __future__ import annotations

import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def fresh(code: str) -> None:
    """Run `code` in a new interpreter at the repository root; its assertion errors fail the test."""
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_glibc_accepts_the_settings_and_a_second_call_is_a_no_op() -> None:
    fresh("""
import ctypes
from core import tuning
assert not tuning._done
assert tuning.keep_freed_memory() is True  # mallopt accepted every value (it returns 0 for a refused one)
assert tuning._done
def refuse(*args, **kwargs):
    raise AssertionError("a second call loaded the C library again")
ctypes.CDLL = refuse
assert tuning.keep_freed_memory() is True  # once per process
""")


def test_tuning_leaves_numpy_blas_on_one_thread() -> None:
    fresh("""
import numpy  # noqa: F401  (loads its BLAS)
from threadpoolctl import threadpool_info, threadpool_limits
from core.tuning import tune_process
blas = lambda: [d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"]
assert blas(), "numpy loaded no BLAS that threadpoolctl sees"
threadpool_limits(limits=2, user_api="blas")  # a start that tune_process must change, even on one core
assert all(n == 2 for n in blas()), blas()
assert tune_process()["numpy_blas_threads_1"] is True
assert all(n == 1 for n in blas()), blas()
""")
