"""reports/cost.py: the `cost FOLDER` block puts each job's phase times side by side, folder by folder,
with the commit that made each; a job held by two folders (before and after a change) is allowed
there and nowhere else; a job from the job cache and a phase that did not run are marked."""
from __future__ import annotations

import pytest

from core import schema
from core.errors import InputError
from core.results import Row
from pipeline.notes import render_block
from reports.cost import PHASES, cost_block, job_times
from reports.notes import KeptFolder


def folder(path: str, commit: str, times: dict[str, float], *, cached: bool = False) -> KeptFolder:
    rows = [Row(defense="none", eps_target=None, seed=0, component=schema.RUN, metric=schema.phase_metric(p),
                value=v, unit="s") for p, v in times.items() if p != "wall"]
    rows.append(Row(defense="none", eps_target=None, seed=0, component=schema.WALL_S[0],
                    metric=schema.WALL_S[1], value=times["wall"], unit="s"))
    if cached:
        rows.append(Row(defense="none", eps_target=None, seed=0, component=schema.JOB_FROM_CACHE[0],
                        metric=schema.JOB_FROM_CACHE[1], value=1.0))
    return KeptFolder(path=path, config={"profile": "default"}, provenance={"commit": commit}, rows=tuple(rows),
                      differs=())


BEFORE = {"bank": 300.4, "target_training": 40.0, "utility": 2.0, "mia": 90.0, "gia": 250.0, "tra": 60.0,
          "audit": 80.0, "wall": 830.2}


def test_each_job_is_one_line_with_its_commit_and_phases_in_order() -> None:
    after = {"bank": 410.0, "audit": 30.0, "wall": 445.0}  # a diverged bank: no utility, no attack but the audit
    text = cost_block([folder("results/cost/before/none", "7e20771aaaa", BEFORE),
                       folder("results/cost/after/none", "1f77e19bbbb", after, cached=True)], "results/cost")
    lines = [x for x in text.splitlines() if x.startswith("| `")]
    assert lines[0] == ("| `results/cost/before/none` | `7e20771` | default | none, seed 0 | 300 | 40 | 2 | 90 | 250 "
                        "| 60 | 80 | 830 |")
    assert lines[1] == ("| `results/cost/after/none` | `1f77e19` | default | none, seed 0 (from the job cache) | 410 "
                        "| -- | -- | -- | -- | -- | 30 | 445 |")


def test_job_times_reads_every_declared_phase() -> None:
    (times,) = job_times(folder("x", "c", BEFORE).rows).values()
    assert times == BEFORE and set(PHASES) <= set(times)


def test_the_same_job_in_two_folders_is_refused_except_by_the_cost_block() -> None:
    folders = [folder("results/cost/before/none", "a" * 7, BEFORE), folder("results/cost/after/none", "b" * 7, BEFORE)]
    assert render_block("cost results/cost", folders).count("| `results/cost/") == 2
    with pytest.raises(InputError, match="is in both"):
        render_block("grid results/cost", folders)
