"""The local backend: tasks in this process, or in pools of spawned processes on this machine.

With `workers` > 1 and more than one item, a spawned multiprocessing pool runs them, one torch
thread per process unless asked otherwise: a small ConvXformer uses a second thread poorly, two
processes well (bench/shadows.py). One worker or one item runs in this process when it already has
the thread count the task asks for, and in a spawned process otherwise, so where a task ran never
changes its numbers (`runs_inline`). Spawn, not fork: forking after torch's thread pools have started
can deadlock.

A pool outlives the map that started it: one pool per (workers, threads) serves every later map of
this backend (the bank of each job, then its attack jobs, then the next job's bank) until `close`.
A spawned worker pays seconds before its first task (the interpreter, torch, the driver's module,
Opacus for a DP defense's calibration: docs/architecture.md section 5), so a run pays that once
instead of twice per job. Each map's context is pickled once to a file that every worker reads on
its first task of that map; the items travel with the tasks. Leaving the iteration early (an
error, Ctrl-C) terminates the pool, so nothing is orphaned and the next map starts a fresh one;
finished tasks have already written their results to the cache. The workers forward their
progress ticks and status lines to the driver through one queue, which a listener thread hands to
the driver's loggers (core/backends/base.py `forward_to`), so each model's epochs show as bars.
"""
from __future__ import annotations

import itertools
import logging.handlers
import multiprocessing as mp
import pickle
import tempfile
from collections.abc import Iterator, Sequence
from multiprocessing.pool import Pool
from pathlib import Path
from typing import Any

from core.backends.base import Backend, Redispatch, Task, apply_levels, log_levels, runs_inline, worker_setup

_WORKER: dict[str, Any] = {}  # in a worker: the map whose context it holds, and that context


def _call(message: tuple[str, Task, dict[str, int], int, Any]) -> tuple[int, Any]:
    """One task in a worker; the map's context is read from its file on the worker's first task of that map."""
    path, task, levels, i, item = message
    if _WORKER.get("path") != path:
        _WORKER.clear()  # the previous map's context goes before the next one is read
        apply_levels(levels)
        with open(path, "rb") as f:
            _WORKER.update(path=path, context=pickle.load(f))
    return i, task(_WORKER["context"], item)


class LocalBackend(Backend):
    name = "local"

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self._pools: dict[tuple[int, int], Pool] = {}
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._maps = itertools.count()
        self._listener: logging.handlers.QueueListener | None = None
        self._queue: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {"cfg": self.cfg}  # a copy sent to another process starts its own pools

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["cfg"])  # type: ignore[misc]

    def pools(self) -> list[tuple[int, int]]:
        """The (workers, threads) of the pools this backend holds open."""
        return sorted(self._pools)

    def _pool(self, workers: int, threads: int) -> Pool:
        key = (workers, threads)
        if key not in self._pools:
            ctx = mp.get_context("spawn")
            if self._listener is None:  # the workers' ticks and status lines come back through one queue
                self._queue = ctx.Queue()
                self._listener = logging.handlers.QueueListener(self._queue, Redispatch())
                self._listener.start()
            self._pools[key] = ctx.Pool(workers, initializer=worker_setup,
                                        initargs=(threads, log_levels(), self._queue))
        return self._pools[key]

    def _context_file(self, context: Any) -> Path:
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="imu-audit-backend-")
        path = Path(self._tmp.name) / f"context-{next(self._maps)}.pkl"
        with open(path, "wb") as f:
            pickle.dump(context, f, protocol=pickle.HIGHEST_PROTOCOL)
        return path

    def imap_unordered(self, task: Task, context: Any, items: Sequence[Any], *, workers: int,
                       threads: int = 1, job: bool = False) -> Iterator[tuple[int, Any]]:
        if not items:  # nothing to run: no process to spawn
            return
        if (workers <= 1 or len(items) <= 1) and runs_inline(threads):  # this process, no pickling
            for i, item in enumerate(items):
                yield i, task(context, item)
            return
        # a pool of one when only the thread count keeps a task out of this process
        size = max(1, workers if len(items) > 1 else 1)
        pool = self._pool(size, threads)
        path = self._context_file(context)
        levels = log_levels()
        finished = False
        try:
            yield from pool.imap_unordered(_call, [(str(path), task, levels, i, item) for i, item in enumerate(items)])
            finished = True
        finally:
            path.unlink(missing_ok=True)  # workers that read it keep their copy until the next map
            if not finished:  # an error, Ctrl-C, or the caller stopped early: stop the tasks still running
                self._pools.pop((size, threads)).terminate()

    def close(self) -> None:
        """Shut the pools down (their workers exit) and remove the context files."""
        for pool in self._pools.values():
            pool.close()
            pool.join()
        self._pools.clear()
        if self._listener is not None:  # after the workers exit: what they sent is shown first
            self._listener.stop()
            self._listener, self._queue = None, None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
