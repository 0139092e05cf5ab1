"""Atomic file writes: write to a temporary file in the same folder, then `os.replace`."""
from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

# The process's umask, read once (os.umask can only be read by setting it): files end with the
# permissions a plain open() would give them, not mkstemp's owner-only 0o600.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def atomic_write(path: str | Path, writer: Callable[[Path], None]) -> None:
    """Call `writer(tmp_path)`, then move tmp_path over `path`; `path` is never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        writer(Path(tmp))
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
