"""bench/compare_runs.py: equal runs compare equal, and any moved number or missing row is found."""
from __future__ import annotations

import importlib.util
from pathlib import Path

from core.results import Row, write_rows

SPEC = importlib.util.spec_from_file_location("compare_runs", Path(__file__).resolve().parents[1] / "bench" /
                                              "compare_runs.py")
compare_runs = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(compare_runs)


def _rows(auc: float, wall: float) -> list[Row]:
    base = {"defense": "dpsgd", "eps_target": 1.0, "seed": 0}
    return [Row(**base, component="mia.best", metric="auc", value=auc),
            Row(**base, component="run", metric="wall_s", value=wall),
            Row(**base, component="run", metric="time_bank_s", value=wall / 2),
            Row(**base, component="audit.step", metric="verdict", value="not refuted")]


def test_times_aside_equal_runs_are_equal(tmp_path: Path) -> None:
    for name, wall in (("a", 10.0), ("b", 99.0)):
        (tmp_path / name).mkdir()
        write_rows(tmp_path / name / "results.jsonl", _rows(0.61, wall))
    assert compare_runs.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert compare_runs.compare(_rows(0.61, 1.0), _rows(0.61, 2.0)) == (2, [])


def test_a_moved_number_or_a_missing_row_is_a_difference() -> None:
    n, diffs = compare_runs.compare(_rows(0.61, 1.0), _rows(0.61 + 1e-12, 1.0))
    assert n == 2 and len(diffs) == 1 and diffs[0].startswith("differs:")
    n, diffs = compare_runs.compare(_rows(0.61, 1.0), _rows(0.61, 1.0)[1:])
    assert n == 1 and diffs == ["only in A: ('dpsgd', 1.0, 0, 'mia.best', 'auc', None)"]
