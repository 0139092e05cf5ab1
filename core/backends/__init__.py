"""Backends that run the bank's trainings, the attack jobs and the (defense, eps, seed) jobs
(docs/architecture.md section 8): `local` (this machine's processes) and `ray` (a local Ray or a
cluster). `BACKENDS` is the registry; `build_backend` makes one from its config.
"""
from __future__ import annotations

from core.backends.base import STATUS_LOGGER, Backend, BackendConfig, Task, runs_inline
from core.backends.local import LocalBackend
from core.backends.ray import RayBackend

BACKENDS: dict[str, type[Backend]] = {cls.name: cls for cls in (LocalBackend, RayBackend)}

__all__ = ["BACKENDS", "LOCAL", "STATUS_LOGGER", "Backend", "BackendConfig", "Task", "build_backend", "runs_inline"]


def build_backend(cfg: BackendConfig) -> Backend:
    """The backend of a validated config (its name is a registry key)."""
    return BACKENDS[cfg.backend](cfg)


# The default of every caller that passes no backend. Nothing closes it: its pools live until the process exits,
# when multiprocessing's exit handler terminates their workers.
LOCAL = build_backend(BackendConfig())
