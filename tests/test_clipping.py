"""How much clipping shortened the training steps: each epoch's summary of the defense's per-row
ratios (targets.train.clip_summary), the bank's measures (pipeline.job.clipping_measures), and
the training loop counting exactly the released rows of the real training set (not a probe's)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from attacks.audit.whitebox import DiracCanaries
from core import schema
from core.cache import Cache
from defenses.dpsgd import DpSgd, DpSgdConfig
from pipeline.job import clipping_measures
from reports.columns import views
from targets.data.synthetic import SyntheticConfig, generate
from targets.data.windows import build_windows
from targets.model import ModelConfig
from targets.train import TrainConfig, clip_summary, train_model


def test_clip_summary_counts_the_rows_above_one_and_takes_their_median() -> None:
    steps = [torch.tensor([0.5, 2.0, 3.0]), torch.tensor([]), torch.tensor([1.0, 40.0])]
    got = clip_summary(steps)
    # by hand: 5 rows, 3 of them above 1 (1.0 itself is not scaled down), median of 0.5 1 2 3 40
    assert got == {"clip_rows": 5.0, "clipped_frac": 0.6, "clip_ratio_median": 2.0}
    assert clip_summary([]) == {}  # a defense that clips no rows
    empty = clip_summary([torch.tensor([])])  # Poisson sampling drew no row all epoch
    assert empty["clip_rows"] == 0.0 and np.isnan(empty["clipped_frac"])


@dataclasses.dataclass
class _Trained:
    history: list[dict[str, float]]


def test_clipping_measures_weight_each_epoch_by_its_rows_and_summarize_the_bank() -> None:
    a = _Trained([{"clip_rows": 100.0, "clipped_frac": 1.0, "clip_ratio_median": 40.0},
                  {"clip_rows": 300.0, "clipped_frac": 0.5, "clip_ratio_median": 10.0}])
    b = _Trained([{"clip_rows": 200.0, "clipped_frac": 0.25, "clip_ratio_median": 4.0},
                  {"clip_rows": 200.0, "clipped_frac": 0.75, "clip_ratio_median": 2.0}])
    got = {m.metric: m.value for m in clipping_measures([a, b])}
    assert {m.component for m in clipping_measures([a, b])} == {schema.CLIPPING}
    # every clipping column of the table finds its number under the schema's spelling
    assert {metric for comp, metric in views().sources.values() if comp == schema.CLIPPING} <= set(got)
    # model a: (100 + 150) / 400 = 0.625 of its rows clipped; model b: (50 + 150) / 400 = 0.5
    assert got["clipped_frac"] == pytest.approx(0.5625) and got["clipped_frac_sd"] == pytest.approx(0.0884, abs=1e-4)
    assert got["ratio_first"] == pytest.approx(22.0) and got["ratio_last"] == pytest.approx(6.0)
    assert got["ratio_last_sd"] == pytest.approx(np.std([10.0, 2.0], ddof=1))
    assert got["rows"] == 400.0 and got["n_models"] == 2.0
    assert clipping_measures([_Trained([{"train_loss": 1.0}])]) == []  # no clipping, no columns
    # a model whose first epoch sampled no row has no median there: the bank's is the others'
    c = _Trained([{"clip_rows": 0.0, "clipped_frac": float("nan"), "clip_ratio_median": float("nan")},
                  {"clip_rows": 100.0, "clipped_frac": 1.0, "clip_ratio_median": 8.0}])
    got = {m.metric: m.value for m in clipping_measures([a, b, c])}
    assert got["ratio_first"] == pytest.approx(22.0) and got["ratio_last"] == pytest.approx(20.0 / 3)
    assert got["clipped_frac"] == pytest.approx((0.625 + 0.5 + 1.0) / 3)


def test_training_records_the_clipping_of_the_real_rows_only() -> None:
    recs = generate(SyntheticConfig(n_subjects=2, recordings_per_subject=2, duration_s=14.0),
                    rng=np.random.default_rng(0))
    windows = build_windows(recs, stride=40)
    idx = np.arange(len(windows))
    included = np.r_[np.ones(5, bool), np.zeros(5, bool)]
    # canaries shorter than C = 1, unlike every real row: counting one would pull clipped_frac below 1
    probe = DiracCanaries(included, [("stages.3.0.pw2.weight", i * 257) for i in range(10)],
                          {"stages.3.0.pw2.weight": 0.5})
    extras: list[int] = []
    gradients = probe.gradients
    probe.gradients = lambda picked, like, defense: (extras.append(len(picked)), gradients(picked, like, defense))[1]
    released: list[int] = []
    ratios: list[float] = []

    class Counting(DpSgd):  # records how many rows each release gets
        def release(self, grads, *, generator):
            released.append(next(iter(grads.values())).shape[0])
            out = super().release(grads, generator=generator)
            ratios.extend(self.clip_ratios().tolist())
            return out

    trained = train_model(model_cfg=ModelConfig(variant="pico"), train_cfg=TrainConfig(epochs=2, batch_size=16),
                          windows=windows, train_idx=idx, val_idx=idx[:8],
                          defense_factory=lambda plan: Counting(DpSgdConfig(noise_multiplier=1.0), plan),
                          eps=None, delta=1e-5, seed=1, cache=Cache(None), probe=probe)
    history = trained.history
    assert len(history) == 2 and sum(extras) > 0
    assert sum(e["clip_rows"] for e in history) == sum(released) - sum(extras)  # the canaries are left out
    # an untrained pico's per-example gradients are far longer than C = 1: all clipped, by a large
    # factor; the canaries (norm / C = 0.5) are not among them
    assert all(e["clipped_frac"] == 1.0 and e["clip_ratio_median"] > 2.0 for e in history)
    assert min(ratios) == pytest.approx(0.5, abs=1e-3)  # the canaries did reach the defense unclipped
