"""The zoo of planted bugs (tests/plugins/zoo/, docs/audits.md section 8): each file is a DP-SGD
plug-in with one classic implementation bug and its honest twin. The step audit refutes the bugs it
can see and never a twin (per-tensor clipping only with a canary spread over every tensor, division by
the realised batch size only through the release's norm); shuffled batches accounted as Poisson fail
the sampling check instead. `CAUGHT` pins which check catches which bug, so that the zoo's table and
this test change together."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import synthetic_windows

from attacks.audit.step import StepAuditConfig, audit_step
from attacks.bank import Recipe
from core.cache import Cache
from defenses import TrainingPlan, load_plugins
from pipeline.job import sampling_measures
from reports.check import plan_failures
from reports.zoo import zoo_block, zoo_pairs
from targets.model import ModelConfig
from targets.train import TrainConfig, train_model

ZOO = Path(__file__).parent / "plugins" / "zoo"
# which check catches each bug (docs/audits.md section 8)
CAUGHT = {"noise_on_sum": "step", "data_noise": "step", "reseeded_noise": "step",
          "shuffle_as_poisson": "sampling", "per_tensor_clip": "step", "realised_batch": "step"}
# the canary shape and read that must find a bug where one coordinate cannot (attacks/audit/canaries.py)
FOUND_BY = {"per_tensor_clip": ("spread", "proj:"), "realised_batch": ("dirac", "norm:")}
PLAN = TrainingPlan(dataset_size=1000, batch_size=50, steps=100, eps=1.0, delta=1e-5)

pytestmark = pytest.mark.usefixtures("builtin_registry", "one_thread")  # tests/conftest.py


def pair(stem: str) -> tuple:
    """(catalog, bug name, twin name) of one zoo file."""
    catalog = load_plugins([str(ZOO / f"{stem}.py")])
    (bug,) = [n for n in catalog.plugin_names if not n.endswith("-twin")]
    assert set(catalog.plugin_names) == {bug, f"{bug}-twin"}
    return catalog, bug, f"{bug}-twin"


def test_every_zoo_file_is_a_bug_with_its_twin_and_the_same_claim() -> None:
    assert {p.stem for p in ZOO.glob("*.py")} == set(CAUGHT)
    for stem in CAUGHT:
        catalog, bug, twin = pair(stem)
        b, t = (catalog.spec(n, {}).build(PLAN) for n in (bug, twin))
        assert b.bug and not t.bug
        assert b.guarantee().epsilon == t.guarantee().epsilon and b.per_step_claim() == t.per_step_claim()


# two in the fast tier (one per kind of search), the rest in the slow one: each replays its release ~2,000 times
FAST = {"noise_on_sum", "per_tensor_clip"}


@pytest.mark.parametrize("stem", [s if s in FAST else pytest.param(s, marks=pytest.mark.slow) for s in sorted(CAUGHT)])
def test_the_step_audit_refutes_the_bugs_it_can_see_and_never_a_twin(stem: str) -> None:
    catalog, bug, twin = pair(stem)
    g = torch.Generator().manual_seed(0)
    # 30 tensors (a spread canary moves per-tensor clipping's sum sqrt(30) times further) of 27,000
    # coordinates in all (the squared norm then resolves the 2 / B change of scale a realised B makes)
    grads = {f"t{i}": torch.randn(50, 30, 30, generator=g) for i in range(30)}
    cfg = StepAuditConfig(n_trials=600, pilot_trials=200, slow_trials=600)
    results = {n: audit_step(catalog.spec(n, {}).build(PLAN), grads, config=cfg,
                             generator=torch.Generator().manual_seed(1)) for n in (bug, twin)}
    assert results[twin].verdict != "violated"
    if CAUGHT[stem] == "step":
        assert results[bug].verdict == "violated" and results[bug].eps_lb > results[bug].eps_claimed
        if stem in FOUND_BY:
            shape, read = FOUND_BY[stem]
            assert results[bug].canary_shape == shape and results[bug].statistic.startswith(read)
    else:  # another check's bug: the step game does not see it
        assert results[bug].verdict != "violated"


def test_shuffled_batches_accounted_as_poisson_fail_the_sampling_check_and_the_twin_passes(tmp_path: Path) -> None:
    catalog, bug, twin = pair("shuffle_as_poisson")
    windows = synthetic_windows(2, 2, 20.0, 40)
    idx = np.arange(len(windows))
    got = {}
    for name in (bug, twin):
        recipe = Recipe(model_cfg=ModelConfig(variant="pico"), train_cfg=TrainConfig(epochs=2, batch_size=16),
                        defense=catalog.spec(name, {}), eps=1.0, delta=1e-5, seed=5)
        m = train_model(model_cfg=recipe.model_cfg, train_cfg=recipe.train_cfg, windows=windows, train_idx=idx,
                        val_idx=idx[:8], defense_factory=recipe.build_defense, eps=recipe.eps, delta=recipe.delta,
                        seed=1, cache=Cache(tmp_path / name))
        assert m.defense.guarantee().sampler == "poisson"  # both claim Poisson; only the twin samples so
        got[name] = {x.metric: x.value for x in sampling_measures(m)}
    assert got[bug]["inclusion_p"] > 1e-3  # the mean rate is q: the rate test alone would pass it
    assert got[bug]["inclusion_dispersion_p"] < 1e-6 < got[twin]["inclusion_dispersion_p"]
    row = {"defense": bug, "eps_target": 1.0, **got[bug]}
    assert any("do not vary as Poisson" in f for f in plan_failures(row))
    assert plan_failures({**row, **got[twin]}) == []


def test_the_zoo_table_pairs_each_bug_with_its_twin_and_counts_what_was_caught() -> None:
    quiet = {"verdict_step": "inconclusive", "verdict_onerun": "inconclusive", "eps_lb_step": 0.2,
             "eps_lb_step_max": 4.4, "eps_step_claimed": 1.8, "inclusion_dispersion_p": 0.4}
    table = [{"defense": "a", **quiet, "verdict_step": "violated", "eps_lb_step": 4.4},
             {"defense": "a-twin", **quiet},
             {"defense": "b", **quiet, "inclusion_dispersion_p": 1e-9},  # caught by the sampling check alone
             {"defense": "b-twin", **quiet},
             {"defense": "c", **quiet}, {"defense": "c-twin", **quiet, "verdict_onerun": "violated"},
             {"defense": "lonely", **quiet}]  # no twin: not a zoo pair
    assert [(b["defense"], t["defense"]) for b, t in zoo_pairs(table)] == [("a", "a-twin"), ("b", "b-twin"),
                                                                           ("c", "c-twin")]
    block = zoo_block(table, "results/zoo", stale=False)
    assert "2 of 3 bugs caught; 1 of 3 twins flagged." in block and "lonely" not in block
    line = next(x for x in block.splitlines() if x.startswith("| `b` | bug |"))
    assert "failed (spread p = 1e-09)" in line and line.endswith("| yes |")
    assert "4.40 (4.40) / 1.80 | violated" in block
