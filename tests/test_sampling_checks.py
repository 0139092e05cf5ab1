"""Whether a training ran as its claim was accounted: every epoch records the steps it ran and how
many units its sampler drew; the job turns them into `steps_run`, `inclusion_rate` and an exact
binomial test against the plan's q, and a test of the batch sizes' spread (a shuffle's fixed batches
accounted as Poisson fail it); the gate fails a row whose steps, rate or spread are off."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import pico_recipe, synthetic_windows

from core.cache import Cache
from pipeline.job import sampling_measures
from reports.check import check, plan_failures
from targets.train import train_model

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("name", ["dpsgd", "none"])
def test_a_training_records_its_steps_and_draws_and_passes_its_own_plan(name: str, tmp_path) -> None:
    windows = synthetic_windows(2, 2, 20.0, 40)
    recipe = pico_recipe(name, epochs=2)
    idx = np.arange(len(windows))
    m = train_model(model_cfg=recipe.model_cfg, train_cfg=recipe.train_cfg, windows=windows, train_idx=idx,
                    val_idx=idx[:8], defense_factory=recipe.build_defense, eps=recipe.eps, delta=recipe.delta,
                    seed=1, cache=Cache(tmp_path))
    got = {x.metric: x.value for x in sampling_measures(m)}
    assert got["steps_run"] == m.plan.steps == sum(e["steps"] for e in m.history)
    if name == "dpsgd":  # Poisson: the rate is q up to binomial noise, and the test says so
        assert got["inclusion_rate"] == pytest.approx(m.plan.sample_rate, rel=0.2) and got["inclusion_p"] > 1e-3
        assert got["inclusion_dispersion_p"] > 1e-3  # ... and so do the batch sizes' spread
    else:  # shuffled fixed-size batches, and no claim that they are Poisson: no random rate to test
        assert got["inclusion_p"] is None and got["inclusion_dispersion_p"] is None
    doubled = dataclasses.replace(m, history=[{**e, "sampled": 2 * e["sampled"]} for e in m.history])
    if name == "dpsgd":  # a sampler drawing at 2q is caught
        assert {x.metric: x.value for x in sampling_measures(doubled)}["inclusion_p"] < 1e-6
        # batches of one fixed size at the same mean rate (a shuffle) pass the rate test and fail the spread test
        fixed = dataclasses.replace(m, history=[{**e, "sampled_sq": e["sampled"] ** 2 / e["steps"]}
                                                for e in m.history])
        spread = {x.metric: x.value for x in sampling_measures(fixed)}
        assert spread["inclusion_p"] == got["inclusion_p"] and spread["inclusion_dispersion_p"] < 1e-6
        # ... and so do batches alternating between twice the mean and none (too much spread)
        lumpy = dataclasses.replace(m, history=[{**e, "sampled_sq": 2 * e["sampled"] ** 2 / e["steps"]}
                                                for e in m.history])
        assert {x.metric: x.value for x in sampling_measures(lumpy)}["inclusion_dispersion_p"] < 1e-6


def base_of(row: dict) -> dict:
    return {"rows": [{"defense": row["defense"], "eps_target": row["eps_target"], "metrics": {}, "verdicts": {}}]}


def test_the_gate_fails_a_row_that_skipped_steps_or_sampled_at_another_rate() -> None:
    ok = {"defense": "dpsgd", "eps_target": 1.0, "steps": 100.0, "steps_run": 100.0, "inclusion_p": 0.4,
          "inclusion_rate": 0.01}
    assert plan_failures(ok) == []
    short = {**ok, "steps_run": 90.0}
    fast = {**ok, "inclusion_p": 1e-9, "inclusion_rate": 0.02}
    assert "ran 90 of its 100 planned steps" in plan_failures(short)[0]
    assert "not the plan's q" in plan_failures(fast)[0]
    flat = {**ok, "inclusion_dispersion_p": 1e-12}
    assert "do not vary as Poisson sampling" in plan_failures(flat)[0] and not check([flat], base_of(flat)).passed
    assert plan_failures({**ok, "inclusion_dispersion_p": 0.3}) == []
    base = base_of(ok)
    assert check([ok], base).passed and not check([short], base).passed and not check([fast], base).passed
