"""The Ray backend: tasks as Ray tasks on a local Ray or on an existing cluster (`--ray-address`).

Without an address the first use starts a local Ray (`ray_cpus` CPUs, 0 for every core) and
`close` stops it; with one it joins that cluster and leaves it running. The context is put into the
object store once per map, and each task asks for `task_cpus` / `task_gpus` (a whole job for
`job_cpus`); a job's own bank and attack tasks are nested Ray tasks, and Ray lends a job's CPUs to
them while it waits. Workers must import this project: install it on every node, and keep the
cache (`--cache`) on a path every node sees, so that a re-run after a crash or Ctrl-C retrains
nothing that finished. Leaving the iteration early cancels the pending tasks and their children.
Every task, nested ones included, forwards its progress ticks and status lines to one queue actor
that a thread of the driver drains, so a user sees each model's epochs as bars and lines of the
driver (core/backends/base.py `forward_to`).
"""
from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from core.backends.base import Backend, Task, current_sink, dispatch, log_levels, worker_setup
from core.errors import InputError

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[2]  # this checkout: a local Ray's workers import the driver's code
CANCEL_WITHIN_S = 10.0  # how long a stop keeps cancelling tasks that have not ended
CANCEL_POLL_S = 0.5  # between two rounds of cancels


def _ray_call(task: Task, context: Any, item: Any, threads: int, levels: dict[str, int], sink: Any) -> Any:
    worker_setup(threads, levels, sink)
    return task(context, item)


def _drain(queue: Any, stop: threading.Event) -> None:
    """The driver's thread: every record the workers put into Ray's queue, shown as the driver's own,
    until `stop` is set and the queue is empty."""
    from ray.util.queue import Empty

    while True:
        try:
            record = queue.get(block=True, timeout=0.2)
        except Empty:
            if stop.is_set():  # asked to stop, and nothing left
                return
            continue
        except BaseException:  # noqa: BLE001 -- the queue's actor is gone (Ray shut down, which raises
            return  # SystemExit in this thread): nothing more comes
        dispatch(record)


def _cancel(ray: Any, refs: list[Any], *, within_s: float = CANCEL_WITHIN_S) -> list[Any]:
    """Cancel `refs` (and their children) and return those still unresolved after `within_s`.

    One `ray.cancel` can be lost: a cancel that reaches a task while Ray is handing it to a worker is
    dropped, and the task then runs to its end (seen on CI: a task cancelled before it started still
    wrote its file). So the cancel is repeated for every task that has not ended, cancelled or
    finished, until all have or the time is up; cancelling an ended task does nothing."""
    deadline = time.monotonic() + within_s
    left = list(refs)
    while left:
        for r in left:
            ray.cancel(r, force=True, recursive=True)
        _, left = ray.wait(left, num_returns=len(left), timeout=CANCEL_POLL_S)
        if time.monotonic() >= deadline:
            break
    if left:
        log.warning("ray: %d task(s) did not stop within %.0f s of being cancelled", len(left), within_s)
    return left


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise InputError("--backend ray: Ray is not installed; install the extra with pip install -e '.[ray]'") from exc
    return ray


class RayBackend(Backend):
    name = "ray"
    remote = True
    joins_cluster = True

    def __init__(self, cfg: Any) -> None:
        super().__init__(cfg)
        self._started = False
        self._queue: Any = None
        self._drainer: tuple[threading.Thread, threading.Event] | None = None

    @classmethod
    def check(cls) -> None:
        _import_ray()

    def __getstate__(self) -> dict[str, Any]:
        # a copy inside a task never shuts Ray down, and forwards to the sink its worker already has
        return {"cfg": self.cfg, "_started": False, "_queue": None, "_drainer": None}

    def _ray(self) -> Any:
        ray = _import_ray()
        if not ray.is_initialized():
            local = self.cfg.ray_address is None
            env = {"env_vars": {"PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}}
            try:
                ray.init(address=self.cfg.ray_address, num_cpus=(self.cfg.ray_cpus or None) if local else None,
                         runtime_env=env if local else None, include_dashboard=False,
                         logging_level=logging.WARNING)
            except ConnectionError as exc:
                raise InputError(f"--ray-address {self.cfg.ray_address}: cannot join that Ray cluster ({exc})") from exc
            self._started = local
            log.info("ray: %s, resources %s", "started locally" if local else f"joined {self.cfg.ray_address}",
                     ray.cluster_resources())
        return ray

    def imap_unordered(self, task: Task, context: Any, items: Sequence[Any], *, workers: int,
                       threads: int = 1, job: bool = False) -> Iterator[tuple[int, Any]]:
        if not items:
            return
        ray = self._ray()
        cpus = self.cfg.job_cpus if job else self.cfg.task_cpus
        call = ray.remote(_ray_call).options(num_cpus=cpus, num_gpus=0 if job else self.cfg.task_gpus,
                                             max_retries=0)
        ref = ray.put(context)  # once per map: tasks receive the object, not a copy per task
        levels = log_levels()
        sink = self._sink()
        index = {call.remote(task, ref, item, threads, levels, sink): i for i, item in enumerate(items)}
        pending = list(index)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for r in done:
                    yield index[r], ray.get(r)
        except BaseException:  # Ctrl-C, an error, or the caller stopped early: stop the rest
            _cancel(ray, pending)
            raise

    def _sink(self) -> Any:
        """Where the tasks' records go: the sink of this worker (a nested map inside a task), else a
        queue actor this driver drains on a thread until `close`."""
        if (inherited := current_sink()) is not None:
            return inherited
        if self._queue is None:
            from ray.util.queue import Queue

            self._queue = Queue(actor_options={"num_cpus": 0})
            stop = threading.Event()
            thread = threading.Thread(target=_drain, args=(self._queue, stop), name="ray-progress", daemon=True)
            thread.start()
            self._drainer = (thread, stop)
        return self._queue

    def close(self) -> None:
        if self._drainer is not None:  # what the tasks sent is shown before Ray goes
            thread, stop = self._drainer
            stop.set()
            thread.join()
            self._drainer = None
            self._queue.shutdown()
            self._queue = None
        if self._started:
            _import_ray().shutdown()
            self._started = False
