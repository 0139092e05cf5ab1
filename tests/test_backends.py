"""Backends (core/backends) and the device flag (core/device.py): results do not depend on where
tasks run, an absent GPU is bad input, and a CPU run keeps the cache keys it had before devices."""
from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import table

import run_audit
from attacks.bank import Recipe
from core.backends import BACKENDS, BackendConfig, build_backend
from core.backends.base import STATUS_LOGGER
from core.device import DeviceError, resolve_device, valid_spec
from core.errors import ConfigError, TrainingDiverged
from core.progress import PROGRESS_LOGGER, Progress, Tick
from defenses import DefenseSpec
from pipeline.config import AuditConfig, RunConfig, job_key
from targets.model import ModelConfig
from targets.train import TrainConfig


def _task(context: int, item: int) -> tuple[int, int]:
    """A backend task: module level, so spawned and Ray workers can import it."""
    if item < 0:
        raise TrainingDiverged(f"item {item}")
    return context * item, os.getpid()


def _diverged(context: None, item: int) -> TrainingDiverged:
    """What a bank task returns for a diverged model (attacks/bank.py::_train_task)."""
    return TrainingDiverged(f"model {item}", f"shadow {item}", 5, 115 + item, float("inf"))


def _fields(errors: list[TrainingDiverged]) -> list[tuple]:
    return [(type(e), str(e), e.model, e.epoch, e.step, e.loss) for e in errors]


EXPECTED_DIVERGED = [(TrainingDiverged, f"model {i}", f"shadow {i}", 5, 115 + i, float("inf")) for i in (3, 4)]


def _sleep_then_touch(context: str, seconds: float) -> float:
    time.sleep(seconds)
    Path(context, f"{seconds}").touch()
    return seconds


def _threads(context: None, item: int) -> tuple[int, int]:
    return torch.get_num_threads(), os.getpid()


def _ticking(context: None, item: int) -> int:
    """A task that reports progress (3 units) and a status line, as a bank's training does."""
    with Progress(f"task {item}", 3) as p:
        for _ in range(3):
            p.advance(note="working")
    logging.getLogger(STATUS_LOGGER).info("task %d done", item)
    return os.getpid()


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture()
def listening():
    """The driver listening as the CLI does on a terminal: ticks at DEBUG and status lines at INFO,
    each caught by a handler (restored afterwards)."""
    saved = {}
    capture = _Capture()
    for name, level in ((PROGRESS_LOGGER, logging.DEBUG), (STATUS_LOGGER, logging.INFO)):
        logger = logging.getLogger(name)
        saved[name] = (logger.level, logger.propagate)
        logger.setLevel(level)
        logger.propagate = False
        logger.addHandler(capture)
    yield capture
    for name, (level, propagate) in saved.items():
        logger = logging.getLogger(name)
        logger.removeHandler(capture)
        logger.setLevel(level)
        logger.propagate = propagate


def _check_forwarded(capture: _Capture, pids: list[int], items: int) -> None:
    mine = [r for r in capture.records if not isinstance(getattr(r, "tick", None), Tick) or r.tick.desc]
    ticks = [r.tick for r in mine if isinstance(getattr(r, "tick", None), Tick)]  # (the map's own bar aside)
    assert {t.desc for t in ticks} == {f"task {i}" for i in range(items)}
    assert sorted(t.done for t in ticks if t.desc == "task 0") == [0, 1, 2, 3, 3]  # start, 3 steps, end
    senders = {r.process for r in mine}
    assert os.getpid() not in senders and senders <= set(pids)  # the workers', shown by the driver
    lines = sorted(r.getMessage() for r in capture.records if r.name == STATUS_LOGGER)
    assert lines == sorted(f"task {i} done" for i in range(items))


def test_backend_config_names_the_bad_value() -> None:
    with pytest.raises(ConfigError, match="BackendConfig.backend='slurm'"):
        BackendConfig(backend="slurm")
    with pytest.raises(ConfigError, match="ray_address.*--backend ray"):
        BackendConfig(ray_address="10.0.0.1:6379")
    with pytest.raises(ConfigError, match="task_cpus"):
        BackendConfig(task_cpus=0)
    assert set(BACKENDS) == {"local", "ray"}


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_local_map_keeps_item_order(workers: int) -> None:
    backend = build_backend(BackendConfig())
    here = torch.get_num_threads()  # a task on this process's thread count may run inline
    out = backend.map(_task, 3, [5, 1, 4, 2], workers=workers, threads=here)
    assert [v for v, _ in out] == [15, 3, 12, 6]
    pids = {p for _, p in out}
    assert (pids == {os.getpid()}) == (workers == 1)  # inline with one worker, spawned processes otherwise
    with pytest.raises(TrainingDiverged, match="item -1"):
        backend.map(_task, 3, [1, -1], workers=workers, threads=here)
    # a returned divergence keeps where it happened across processes (the bank reports it)
    assert _fields(backend.map(_diverged, None, [3, 4], workers=workers, threads=here)) == EXPECTED_DIVERGED
    backend.close()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_local_pool_serves_later_maps_with_their_own_context() -> None:
    """One pool per (workers, threads) until close: the second map's tasks see the second context,
    in the same worker processes; close shuts them down."""
    backend = build_backend(BackendConfig())
    first = backend.map(_task, 3, [1, 2, 3, 4], workers=2)
    second = backend.map(_task, 10, [1, 2, 3, 4], workers=2)
    assert [v for v, _ in first] == [3, 6, 9, 12] and [v for v, _ in second] == [10, 20, 30, 40]
    pids = {p for _, p in first + second}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2  # the same two workers, not four
    assert backend.pools() == [(2, 1)]
    backend.close()
    assert backend.pools() == []
    deadline = time.monotonic() + 10.0
    while any(_pid_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_pid_alive(p) for p in pids)


@pytest.mark.slow
def test_local_pool_is_terminated_when_the_caller_stops(tmp_path: Path) -> None:
    """What Ctrl-C does locally: leaving the iteration terminates the pool, so the task still running
    never finishes, and the next map gets a fresh pool."""
    backend = build_backend(BackendConfig())
    done = backend.imap_unordered(_sleep_then_touch, str(tmp_path), [0.0, 4.0], workers=2)
    assert next(done) == (0, 0.0)
    done.close()  # as KeyboardInterrupt inside the loop would
    assert backend.pools() == []
    time.sleep(5.0)
    assert (tmp_path / "0.0").exists() and not (tmp_path / "4.0").exists()
    assert [v for v, _ in backend.map(_task, 2, [1, 2], workers=2)] == [2, 4]
    backend.close()


@pytest.mark.slow
def test_a_task_runs_inline_only_on_the_threads_it_asks_for() -> None:
    """A task's numbers depend on its thread count; this process's is never changed for a task (it
    would turn MKL's dynamic threading off), so a task asking for another count runs in a worker."""
    here = torch.get_num_threads()
    backend = build_backend(BackendConfig())
    assert backend.map(_threads, None, [0], workers=1, threads=here) == [(here, os.getpid())]
    (other,) = backend.map(_threads, None, [0], workers=1, threads=here + 1)
    assert other[0] == here + 1 and other[1] != os.getpid()  # one spawned process
    assert [t for t, _ in backend.map(_threads, None, [0, 1, 2], workers=2)] == [1, 1, 1]
    assert torch.get_num_threads() == here
    backend.close()


def test_ray_backend_without_ray_exits_2_writing_nothing(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    out = tmp_path / "run"
    code = run_audit.main(["--profile", "smoke", "--quiet", "--backend", "ray", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "Ray is not installed" in err and "pip install -e '.[ray]'" in err
    assert not out.exists()


def test_device_spelling_and_resolution() -> None:
    assert all(valid_spec(s) for s in ("auto", "cpu", "cuda", "cuda:3"))
    assert not any(valid_spec(s) for s in ("gpu", "cuda:", "CPU", "cuda:x"))
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda:0" if torch.cuda.is_available() else "cpu")
    with pytest.raises(DeviceError, match="expected auto, cpu, cuda or cuda:N"):
        resolve_device("tpu")
    with pytest.raises(ConfigError, match="RunConfig.device='gpu'"):
        RunConfig(device="gpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_asked_for_and_absent_exits_2_writing_nothing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    code = run_audit.main(["--profile", "smoke", "--quiet", "--device", "cuda", "--out", str(out),
                           "--cache", str(tmp_path / "cache")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: --device cuda: this machine has no usable CUDA device")
    assert not out.exists() and not (tmp_path / "cache").exists()


def test_cpu_keeps_the_keys_and_another_device_changes_them() -> None:
    cfg = AuditConfig()
    on_gpu = AuditConfig(run=RunConfig(device="cuda:1"))
    assert job_key(cfg, "dpsgd", 1.0, 0) != job_key(on_gpu, "dpsgd", 1.0, 0)
    assert job_key(on_gpu, "dpsgd", 1.0, 0) == job_key(AuditConfig(run=RunConfig(device="cuda")), "dpsgd", 1.0, 0)
    # where jobs run is not what they compute
    on_ray = AuditConfig(compute=BackendConfig(backend="ray", ray_address="auto"))
    assert job_key(on_ray, "dpsgd", 1.0, 0) == job_key(cfg, "dpsgd", 1.0, 0)
    recipe = Recipe(model_cfg=ModelConfig(), train_cfg=TrainConfig(), defense=DefenseSpec.builtin("dpsgd"),
                    eps=1.0, delta=1e-5, seed=0)
    assert recipe.key() == Recipe(**{**recipe.__dict__, "device": "cpu"}).key()
    assert recipe.key() != Recipe(**{**recipe.__dict__, "device": "cuda:0"}).key()


@pytest.mark.slow
def test_device_is_written_resolved_into_config_json(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert run_audit.main(["--profile", "smoke", "--quiet", "--device", "auto", "--defense", "none",
                           "--attacks", "audit", "--shadows", "2", "--set", "audit.onerun_canaries=0",
                           "--out", str(out), "--cache", str(tmp_path / "cache")]) == 0
    run = json.loads((out / "config.json").read_text())["run"]
    assert run["device"] == resolve_device("auto")


HERE = Path(__file__).resolve().parent  # Ray workers import the project and this module
try:
    import ray
except ImportError:  # only the tests that need Ray skip; the local backend and the device tests run
    ray = None
needs_ray = pytest.mark.skipif(ray is None, reason="the ray extra is not installed (pip install -e '.[ray]')")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING",
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(HERE.parent), str(HERE)])}})
    yield
    ray.shutdown()


def test_local_workers_forward_their_progress_and_status_to_the_driver(listening) -> None:
    backend = build_backend(BackendConfig(backend="local"))
    try:
        pids = backend.map(_ticking, None, [0, 1, 2], workers=2)
    finally:
        backend.close()  # the listener stops after the workers, so nothing they sent is lost
    _check_forwarded(listening, pids, 3)


@pytest.mark.slow
@needs_ray
def test_ray_tasks_forward_their_progress_and_status_to_the_driver(local_ray, listening) -> None:
    backend = build_backend(BackendConfig(backend="ray"))
    try:
        pids = backend.map(_ticking, None, [0, 1, 2], workers=1)
    finally:
        backend.close()
    _check_forwarded(listening, pids, 3)


@pytest.mark.slow
@needs_ray
def test_ray_map_keeps_item_order_and_the_error_type(local_ray) -> None:
    backend = build_backend(BackendConfig(backend="ray"))
    out = backend.map(_task, 3, [5, 1, 4, 2], workers=1)
    assert [v for v, _ in out] == [15, 3, 12, 6]
    assert os.getpid() not in {p for _, p in out}  # Ray workers, not this process
    with pytest.raises(TrainingDiverged, match="item -1"):  # a task's error keeps its type through Ray
        backend.map(_task, 3, [1, -1], workers=1)
    assert _fields(backend.map(_diverged, None, [3, 4], workers=1)) == EXPECTED_DIVERGED
    backend.close()  # joined, not started: the fixture's Ray keeps running
    assert ray.is_initialized()


@pytest.mark.slow
@needs_ray
def test_ray_cancels_pending_tasks_when_the_caller_stops(local_ray, tmp_path: Path) -> None:
    """What Ctrl-C does: the interrupt leaves the iteration, and the tasks still pending are cancelled."""
    backend = build_backend(BackendConfig(backend="ray"))
    done = backend.imap_unordered(_sleep_then_touch, str(tmp_path), [0.0, 4.0], workers=1)
    assert next(done) == (0, 0.0)
    done.close()  # as KeyboardInterrupt inside the loop would
    time.sleep(6.0)
    assert (tmp_path / "0.0").exists() and not (tmp_path / "4.0").exists()


@pytest.mark.slow
@needs_ray
def test_smoke_table_is_the_same_under_ray_and_local(tmp_path: Path, local_ray) -> None:
    """Two jobs as Ray tasks, their bank trainings and GIA jobs as nested tasks, on a 2-CPU local Ray."""
    # GIA and the step audit need no shadow models (MIA's signals use the same prediction code as utility)
    args = ["--profile", "smoke", "--quiet", "--defense", "none,dpsgd", "--eps", "1", "--shadows", "3",
            "--attacks", "gia,audit", "--set", "audit.onerun_canaries=0", "--set", "gia.n_windows=2",
            "--set", "gia.multi_batch_size=0", "--set", "gia.n_detail=2", "--set", "audit.step.n_trials=20000",
            "--set", "audit.step.pilot_trials=4000", "--set", "train.epochs=1"]
    assert run_audit.main([*args, "--out", str(tmp_path / "local"), "--cache", str(tmp_path / "c1")]) == 0
    # a Ray job's own phases get the local run's thread count, so float reductions run in the same order
    assert run_audit.main([*args, "--backend", "ray", "--set", f"compute.job_cpus={torch.get_num_threads()}",
                           "--out", str(tmp_path / "ray"), "--cache", str(tmp_path / "c2")]) == 0
    local, on_ray = (table(tmp_path / name, drop=("wall_s",)) for name in ("local", "ray"))
    assert [r["defense"] for r in on_ray] == ["none", "dpsgd"]
    assert on_ray == local
    cfg = json.loads((tmp_path / "ray" / "config.json").read_text())
    assert cfg["compute"]["backend"] == "ray"
    assert len(list((tmp_path / "c2" / "model").glob("*.pt"))) == 6  # every model trained by Ray tasks
