"""reports/ablation.py: the `ablation FOLDER` block, each step beside the one before it. Its intervals
are checked against a by-hand Student t and Welch computation, and the block is rendered from kept
folders that share one job, which the other blocks refuse."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
from scipy import stats

import run_audit
from pipeline.notes import render_all
from reports.ablation import ablation_block, command_settings
from reports.notes import KeptFolder

ROOT = Path(__file__).resolve().parents[1]


def _folder(path: str, argv: list[str]) -> KeptFolder:
    return KeptFolder(path=path, config={}, provenance={"argv": argv}, rows=(), differs=())


def _row(ate: float, sd: float | None, n: float, **extra) -> dict:
    return {"defense": "dpsgd", "eps_target": 1.0, "ate": ate, "ate_sd": sd, "ate_n": n, "seeds": 1.0, **extra}


def test_the_command_shows_what_it_runs_not_where_it_writes() -> None:
    argv = ["--defense", "dpsgd", "--eps", "1", "--tune", "off", "--set", "train.lr=0.01", "--out", "/tmp/x",
            "--cache", "/tmp/c", "--quiet"]
    assert command_settings(argv) == "`--defense dpsgd --eps 1 --tune off --set train.lr=0.01`"
    assert command_settings(None) == "--"


def test_each_step_is_beside_the_one_before_with_welch_and_t_intervals() -> None:
    # step 1 is another job (none): a step of one job still follows a step of one job
    steps = [(_folder("results/abl/1-a", ["--defense", "none"]),
              [_row(6.0, 1.0, 4, clipped_frac=0.0, defense="none", eps_target=None)]),
             (_folder("results/abl/2-b", ["--defense", "dpsgd"]),
              [_row(9.0, 2.0, 5, clipped_frac=1.0, eps_claimed=math.inf)]),
             (_folder("results/abl/3-c", ["--defense", "dpsgd"]), [_row(12.0, None, 4, eps_claimed=1.0)])]
    lines = [x for x in ablation_block(steps, "results/abl", stale=False).splitlines() if x.startswith("| ")][1:]
    cells = [[c.strip() for c in x.strip("|").split("|")] for x in lines]
    half = stats.t.ppf(0.975, 3) * 1.0 / math.sqrt(4)  # step 1: t interval over 4 models
    assert cells[0][6] == f"6.00 [{6 - half:.2f}, {6 + half:.2f}]" and cells[0][8] == "--"
    va, vb = 1.0 / 4, 4.0 / 5  # step 2 minus step 1: Welch-Satterthwaite dof
    dof = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 4)
    w = stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
    assert cells[1][8] == f"{3.0:+.2f} [{3 - w:+.2f}, {3 + w:+.2f}]"
    assert cells[1][4] == "none (no noise)" and cells[1][5] == "100 %" and cells[0][5] == "0 %"
    assert cells[2][6] == "12.00" and cells[2][8] == "--"  # no sd: no interval, no change
    assert [c[0] for c in cells] == ["1", "2", "3"] and [c[3] for c in cells] == ["none", "dpsgd eps=1", "dpsgd eps=1"]


def test_the_block_renders_from_folders_that_share_a_job(tmp_path: Path) -> None:
    """Two kept folders holding the same job: the `ablation` block shows both; the `grid` block refuses."""
    repo = tmp_path
    for name in ("1-untuned", "2-tuned"):  # the same job (dpsgd eps 1, seed 0) at two settings
        src = ROOT / "results" / "frontier" / ("dpsgd-untuned" if name == "1-untuned" else "tuned")
        shutil.copytree(src, repo / "results" / "abl" / name)
    (repo / "docs").mkdir()
    findings = repo / "docs" / "findings.md"
    findings.write_text("<!-- begin generated: ablation results/abl -->\n<!-- end generated -->\n")
    text = render_all(repo, run_audit.resolve_command)[findings]
    assert "`results/abl/1-untuned`" in text and "`results/abl/2-tuned`" in text
    assert "--tune off" in text and "--tune public" in text
    rows = [[c.strip() for c in x.strip("|").split("|")] for x in text.splitlines() if x.startswith("| 2 |")]
    changed = {r[3] for r in rows if r[8] != "--"}
    assert changed == {"dpsgd eps=1"}  # only the job the step before also held is compared
    findings.write_text("<!-- begin generated: grid results/abl -->\n<!-- end generated -->\n")
    with pytest.raises(Exception, match="is in both"):
        render_all(repo, run_audit.resolve_command)
