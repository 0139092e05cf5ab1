"""What every plot module of reports/ shares: the file-only backend, the atomic PNG write, a row's label."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

from core.io import atomic_write  # noqa: E402
from reports.table import row_label  # noqa: E402


def save(fig: plt.Figure, path: Path) -> None:
    """The figure as a PNG at `path`, written atomically; the figure is closed."""
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, bbox_inches="tight", format="png"))
    plt.close(fig)


def key_label(key: tuple[str, Any]) -> str:
    """The table's label of a (defense, eps) key."""
    return row_label(*key)
