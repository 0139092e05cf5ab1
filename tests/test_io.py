"""Atomic writes (core/io.py): a file is either the old one or the whole new one, and gets the
permissions a plain open() would give it."""
from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from core.io import atomic_write, atomic_write_text


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_a_written_file_has_the_umask_permissions_not_mkstemps(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "results.jsonl"
    atomic_write_text(path, "one\n")
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    mode = stat.S_IMODE(path.stat().st_mode)
    assert mode == stat.S_IMODE(plain.stat().st_mode) == 0o666 & ~_umask()
    assert path.read_text() == "one\n"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "table.csv"
    atomic_write_text(path, "old\n")

    def half(p: Path) -> None:
        p.write_text("half of the new")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        atomic_write(path, half)
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv"]
