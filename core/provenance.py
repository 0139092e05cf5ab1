"""Where a run folder came from: the command, the code's commit, the machine (docs/results.md).

A run writes `provenance.json` beside its `config.json` before any work starts, so that the folder's
generated notes (`NOTES.md`, reports/notes.py) can say how it was made without anyone copying a
number or a commit into prose. Nothing here changes what a run computes: provenance is not part of
any cache key or config digest.
"""
from __future__ import annotations

import os
import platform
import shlex
import subprocess
from pathlib import Path
from typing import Any

import torch

FORMAT = 1
REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str | None:
    """One git answer about this checkout, or None where there is no git or no repository."""
    try:
        out = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def commit() -> tuple[str | None, bool | None]:
    """(HEAD's commit, whether tracked code differs from it), or (None, None) outside a git checkout."""
    head = _git("rev-parse", "HEAD")
    if not head:
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return head, None if status is None else bool(status)


def collect(argv: list[str], *, device: str, merged_from: list[dict[str, Any] | None] | None = None
            ) -> dict[str, Any]:
    """The provenance of a run started now with the CLI arguments `argv` on `device` (this machine's);
    `merged_from`: for a `--report-only` merge, the provenance of each source folder (None where a
    source has none), since the numbers are theirs."""
    head, dirty = commit()
    return {
        "format": FORMAT,
        "recorded": True,  # written by the run itself (a backfilled record says False and why)
        "command": "python run_audit.py " + shlex.join(argv) if argv else "python run_audit.py",
        "argv": list(argv),
        "commit": head,
        "dirty": dirty,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "device": device,
        "gpu": torch.cuda.get_device_name(device) if device.startswith("cuda") and torch.cuda.is_available() else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        **({"merged_from": list(merged_from)} if merged_from is not None else {}),
    }
