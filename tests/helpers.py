"""Plain helpers shared by test files (fixtures live in tests/conftest.py): the CLI on the smoke
profile and its table, small synthetic window sets, and a training recipe for the audit tests."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

import run_audit
from attacks.bank import Recipe
from defenses import DefenseSpec
from targets.data.synthetic import SyntheticConfig, generate
from targets.data.windows import WindowSet, build_windows
from targets.model import ModelConfig
from targets.train import TrainConfig


def smoke(tmp_path: Path, *args: str) -> tuple[int, Path]:
    """The CLI on the smoke profile, quiet, writing to tmp_path/run with its cache in tmp_path/cache:
    (exit code, run folder)."""
    out = tmp_path / "run"
    code = run_audit.main(["--profile", "smoke", "--quiet", "--out", str(out), "--cache", str(tmp_path / "cache"),
                           *args])
    return code, out


def table(out: Path, *, drop: tuple[str, ...] = ()) -> list[dict[str, str]]:
    """The rows of a run folder's table.csv, without the columns in `drop` (e.g. wall_s, which no
    two runs share)."""
    with open(out / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def synthetic_windows(n_subjects: int, recordings_per_subject: int, duration_s: float, stride: int) -> WindowSet:
    """Windows of a small synthetic population (generator seed 0)."""
    recs = generate(SyntheticConfig(n_subjects=n_subjects, recordings_per_subject=recordings_per_subject,
                                    duration_s=duration_s), rng=np.random.default_rng(0))
    return build_windows(recs, stride=stride)


def pico_recipe(defense: str, *, epochs: int = 2, **settings) -> Recipe:
    """A built-in defense with `settings` on the pico model, batch 16, eps 1, delta 1e-5, seed 5."""
    return Recipe(model_cfg=ModelConfig(variant="pico"), train_cfg=TrainConfig(epochs=epochs, batch_size=16),
                  defense=DefenseSpec.builtin(defense, settings), eps=1.0, delta=1e-5, seed=5)
