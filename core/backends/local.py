"""The local backend: tasks in this process, or in a pool of spawned processes on this machine.

With `workers` > 1 and more than one item, a spawned multiprocessing pool runs them, one torch
thread per process unless asked otherwise: a small ConvXformer uses a second thread poorly, two
processes well (bench/shadows.py). One worker or one item runs in this process when it already has
the thread count the task asks for, and in one spawned process otherwise, so where a task ran never
changes its numbers (`runs_inline`). Spawn, not fork: forking after torch's thread pools have started
can deadlock. Leaving the iteration early (an error, Ctrl-C) terminates the pool, so nothing is
orphaned; finished tasks have already written their results to the cache.
"""
from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator, Sequence
from typing import Any

from core.backends.base import Backend, Task, log_levels, runs_inline, worker_setup

_WORKER: dict[str, Any] = {}


def _init(task: Task, context: Any, threads: int, levels: dict[str, int]) -> None:
    worker_setup(threads, levels)
    _WORKER.update(task=task, context=context)


def _call(numbered: tuple[int, Any]) -> tuple[int, Any]:
    i, item = numbered
    return i, _WORKER["task"](_WORKER["context"], item)


class LocalBackend(Backend):
    name = "local"

    def imap_unordered(self, task: Task, context: Any, items: Sequence[Any], *, workers: int,
                       threads: int = 1, job: bool = False) -> Iterator[tuple[int, Any]]:
        if not items:  # nothing to run: no process to spawn
            return
        if (workers <= 1 or len(items) <= 1) and runs_inline(threads):  # this process, no pickling
            for i, item in enumerate(items):
                yield i, task(context, item)
            return
        ctx = mp.get_context("spawn")  # a pool of one when only the thread count keeps a task out
        with ctx.Pool(max(1, min(workers, len(items))), initializer=_init,
                      initargs=(task, context, threads, log_levels())) as pool:
            yield from pool.imap_unordered(_call, list(enumerate(items)))
            pool.close()  # a clean shutdown on success: terminate() (Pool.__exit__) is for interrupts
            pool.join()
