"""What every backend shares: the task signature and the map that keeps results in item order.

A task is a module-level function `task(context, item) -> result`. `context` is the large shared
part (the windows, a recipe, the cache), sent once per worker process (local) or put once into the
object store (Ray); `item` is the small per-task part (a model index, a job). Results come back
unordered as they finish (`imap_unordered`, for progress and status lines) or in item order (`map`).
"""
from __future__ import annotations

import abc
import logging
import logging.handlers
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import torch

from core.progress import PROGRESS_LOGGER, Progress
from core.tuning import tune_process

if TYPE_CHECKING:  # the config lives beside the registry it names (core/backends/__init__.py)
    from core.backends import BackendConfig

Task = Callable[[Any, Any], Any]
STATUS_LOGGER = "status"  # one-line phase status (the CLI shows it on stderr unless --quiet)


FORWARDED = (PROGRESS_LOGGER, STATUS_LOGGER)  # what a worker sends to the driver instead of printing it


class Sink(Protocol):
    """Where a worker puts its forwarded log records: a multiprocessing queue, or Ray's queue actor."""

    def put_nowait(self, item: Any) -> None: ...


_SINK: list[Sink] = []  # in a worker: the sink its records go to (nested tasks forward to the same one)


def worker_setup(threads: int, levels: dict[str, int], sink: Sink | None = None) -> None:
    """A worker process's torch threads and log levels, as the driver asked (spawned and Ray workers
    start with neither), and with a `sink`, its progress ticks and status lines forwarded to the
    driver, which shows them as its own (`Forwarding`)."""
    torch.set_num_threads(max(1, int(threads)))
    tune_process()
    if not logging.getLogger().handlers:
        logging.basicConfig(level=levels.get("", logging.WARNING), format="%(levelname)s %(name)s: %(message)s")
    apply_levels(levels)
    if sink is not None:
        forward_to(sink)


def forward_to(sink: Sink) -> None:
    """Send this process's progress and status records to `sink` (once per process; a later sink
    replaces the earlier one)."""
    _SINK[:] = [sink]
    for name in FORWARDED:
        logger = logging.getLogger(name)
        for old in [h for h in logger.handlers if isinstance(h, logging.handlers.QueueHandler)]:
            logger.removeHandler(old)
        logger.addHandler(logging.handlers.QueueHandler(sink))  # type: ignore[arg-type]
        logger.propagate = False  # the driver shows it; not also this worker's stderr


def current_sink() -> Sink | None:
    """The sink this process forwards to (inside a worker), else None (the driver)."""
    return _SINK[0] if _SINK else None


def dispatch(record: logging.LogRecord) -> None:
    """In the driver: a worker's record, handled by the driver's logger of the same name as if it had
    been logged here (its level decides; its handlers draw the bar or print the line)."""
    logger = logging.getLogger(record.name)
    if logger.isEnabledFor(record.levelno):
        logger.handle(record)


class Redispatch(logging.Handler):
    """A QueueListener's handler that hands each record to `dispatch`."""

    def handle(self, record: logging.LogRecord) -> bool:  # type: ignore[override]
        dispatch(record)
        return True

    def emit(self, record: logging.LogRecord) -> None:  # handle() does the work
        dispatch(record)


def apply_levels(levels: dict[str, int]) -> None:
    """The driver's log levels (`log_levels`) in this process: at a worker's start, and again for each
    map a long-lived worker serves (the driver's levels may have changed since)."""
    for name, level in levels.items():
        logging.getLogger(name or None).setLevel(level)


def runs_inline(threads: int) -> bool:
    """Whether a task asking for `threads` torch threads may run in this process: only on the count
    it already has. A task's numbers depend on its thread count (it sets the order of float
    reductions), and this process's count is not changed for it, because torch.set_num_threads also
    switches MKL's dynamic threading off for the rest of the process, which made a two-thread
    driver's later small matrix products about a quarter slower (docs/architecture.md section 5)."""
    return torch.get_num_threads() == max(1, int(threads))


def log_levels() -> dict[str, int]:
    """The driver's effective levels of the root, status and progress loggers, for `worker_setup`
    (a worker's ticks are made only where the driver draws them)."""
    return {"": logging.getLogger().getEffectiveLevel(),
            STATUS_LOGGER: logging.getLogger(STATUS_LOGGER).getEffectiveLevel(),
            PROGRESS_LOGGER: logging.getLogger(PROGRESS_LOGGER).getEffectiveLevel()}


class Backend(abc.ABC):
    """Runs independent tasks. `remote` says whether tasks leave this process even with one worker
    (then the caller sends every task to the backend instead of running small batches inline);
    `joins_cluster` whether it can join a running cluster at `BackendConfig.ray_address`."""

    name: ClassVar[str]
    remote: ClassVar[bool] = False
    joins_cluster: ClassVar[bool] = False

    def __init__(self, cfg: BackendConfig) -> None:
        self.cfg = cfg

    @classmethod  # noqa: B027 -- optional hook: only a backend with a dependency overrides it
    def check(cls) -> None:
        """Raise InputError when this backend cannot run here (called before a run writes anything)."""

    @abc.abstractmethod
    def imap_unordered(self, task: Task, context: Any, items: Sequence[Any], *, workers: int,
                       threads: int = 1, job: bool = False) -> Iterator[tuple[int, Any]]:
        """(index, result) pairs as tasks finish. workers: the local process count; threads: torch
        threads per task; job: a whole (defense, eps, seed) job (its own resource request)."""

    def map(self, task: Task, context: Any, items: Sequence[Any], *, workers: int, threads: int = 1,
            desc: str = "") -> list[Any]:
        """Results in item order; one progress tick per finished task (core/progress.py)."""
        out: list[Any] = [None] * len(items)
        done = self.imap_unordered(task, context, items, workers=workers, threads=threads)
        with Progress(desc, len(items)) as progress:  # ends also when a task raises
            for i, result in done:
                out[i] = result
                progress.advance()
        return out

    def close(self) -> None:  # noqa: B027 -- optional hook: only a backend that starts something overrides it
        """Release what the backend started (a local Ray); the local backend holds nothing."""
