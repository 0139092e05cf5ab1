"""Progress as log records (core/progress.py) and the CLI's bars (run_audit.py): a phase's ticks
start at 0, count every unit and end once, also when their block raises; the CLI draws one bar
per phase and removes it when the phase ends."""
from __future__ import annotations

import io
import logging

import pytest

import run_audit
from core.progress import PROGRESS_LOGGER, Progress, Tick


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.ticks: list[Tick] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.ticks.append(record.tick)  # type: ignore[attr-defined]


@pytest.fixture
def listen():
    logger = logging.getLogger(PROGRESS_LOGGER)
    handler, level, propagate = _Collect(), logger.level, logger.propagate
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)  # ticks are DEBUG records
    logger.propagate = False
    yield handler.ticks
    logger.removeHandler(handler)
    logger.setLevel(level)
    logger.propagate = propagate


def test_a_phase_reports_its_start_each_unit_and_its_end(listen) -> None:
    with Progress("train target", 3) as p:
        p.advance(note="train 0.5 val 0.6")
        p.advance(2)
    assert [(t.done, t.total, t.ended) for t in listen] == [(0, 3, False), (1, 3, False), (3, 3, False), (3, 3, True)]
    assert listen[1].note == "train 0.5 val 0.6" and {t.desc for t in listen} == {"train target"}
    assert len({t.phase for t in listen}) == 1
    p.end()  # ending twice sends nothing more
    assert len(listen) == 4


def test_a_phase_ends_when_its_block_raises(listen) -> None:
    with pytest.raises(RuntimeError), Progress("gia jobs", 5) as p:
        p.advance()
        raise RuntimeError("a task failed")
    assert [(t.done, t.ended) for t in listen] == [(0, False), (1, False), (1, True)]


def test_the_cli_draws_one_bar_per_phase_and_removes_it_at_the_end(monkeypatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr("sys.stderr", err)
    run_audit.show_progress(True)
    logger = logging.getLogger(PROGRESS_LOGGER)
    bars = [h for h in logger.handlers if isinstance(h, run_audit._Bars)]
    try:
        assert len(bars) == 1 and logger.propagate is False
        run_audit.show_progress(True)  # main() may run many times in one process: still one handler
        bars = [h for h in logger.handlers if isinstance(h, run_audit._Bars)]
        assert len(bars) == 1
        a, b = Progress("models [dpsgd]", 4), Progress("gia jobs", 2)
        a.advance()
        assert len(bars[0].bars) == 2  # two phases at once, two bars
        a.advance(note="3 cached")
        a.end()
        assert len(bars[0].bars) == 1
        b.advance(2)
        b.end()
        assert bars[0].bars == {}
        assert "models [dpsgd]" in err.getvalue() and "3 cached" in err.getvalue()
    finally:
        run_audit.show_progress(False)
    assert not [h for h in logger.handlers if isinstance(h, run_audit._Bars)] and logger.propagate is True


def test_without_bars_no_cli_level_shows_a_tick(caplog) -> None:
    """--verbose (INFO) already logs one line per epoch; the ticks would repeat it, so they sit below it."""
    run_audit.show_progress(False)
    caplog.set_level(logging.INFO)
    with Progress("train target", 2) as p:
        p.advance()
    assert not [r for r in caplog.records if r.name == PROGRESS_LOGGER]
    caplog.set_level(logging.DEBUG)  # a caller who wants them asks for DEBUG
    Progress("train target", 2).end()
    assert [r.levelno for r in caplog.records if r.name == PROGRESS_LOGGER] == [logging.DEBUG] * 2
