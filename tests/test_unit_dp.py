"""The unit-level defense `dpsgd-user` and the post-processed low-rank `gani-dp`
(docs/defenses.md sections 3.7 and 3.8): unit sampling in the training loop, one clipped row per
unit, the guarantee in units, the step audit's unit pool, and gani-dp against a slow reference."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import pico_recipe, synthetic_windows
from scipy import stats

from attacks.audit.run import gradient_pool
from attacks.bank import Recipe
from core.cache import Cache
from defenses import DEFENSES, TrainingPlan, build_defense
from defenses.accounting import calibrate
from defenses.base import UnitSampling
from targets.grads import group_means
from targets.train import TrainConfig, make_plan, train_model
from targets.units import draw_unit_windows, make_unit_plan, unit_ids

PLAN = TrainingPlan(dataset_size=400, batch_size=8, steps=50, eps=1.0, delta=1e-5)
SHAPES = {"w": (24, 30), "b": (30,), "c": (6, 4, 3)}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def rows(batch: int, seed: int = 0, scale: float = 1.0) -> dict[str, torch.Tensor]:
    g = gen(seed)
    return {k: scale * torch.randn((batch, *s), generator=g) for k, s in SHAPES.items()}


@pytest.fixture(scope="module")
def data():
    windows = synthetic_windows(3, 2, duration_s=6.0, stride=40)
    return windows, np.arange(len(windows))


def recipe(defense: str, **settings) -> Recipe:
    return pico_recipe(defense, epochs=1, **settings)


# -- the pieces ----------------------------------------------------------------------------------
def test_group_means_match_a_loop():
    g = rows(9, seed=1)
    groups = torch.tensor([2, 0, 0, 1, 2, 2, 1, 0, 3])
    fast = group_means(g, groups, 4)
    for name, v in g.items():
        slow = torch.stack([v[groups == j].mean(0) for j in range(4)])
        torch.testing.assert_close(fast[name], slow)
    with pytest.raises(ValueError, match="needs a row"):
        group_means(g, groups, 5)


def test_unit_draw_takes_at_most_m_windows_of_each_unit_without_replacement():
    members = [np.arange(0, 10), np.arange(10, 12), np.arange(12, 30)]
    pos, group = draw_unit_windows(members, np.array([2, 0, 1]), 4, gen(0))
    for j, u in enumerate([2, 0, 1]):
        mine = pos[group == j]
        assert len(mine) == min(4, len(members[u])) and len(set(mine)) == len(mine)
        assert set(mine) <= set(members[u])
    empty_pos, empty_group = draw_unit_windows(members, np.array([], dtype=int), 4, gen(0))
    assert empty_pos.size == 0 and empty_group.size == 0


def test_unit_ids_by_recording_and_by_subject(data):
    windows, idx = data
    by_rec = unit_ids(windows, idx, "recording")
    by_subject = unit_ids(windows, idx, "subject")
    assert by_rec.max() + 1 == len(windows.recordings) == 6 and by_subject.max() + 1 == 3
    subject = np.array([windows.recordings[r].subject for r in windows.rec[idx]])
    for u in range(3):  # one id per subject, and a subject's windows all carry it
        assert len(set(subject[by_subject == u])) == 1
        assert set(by_rec[by_subject == u]) == set(by_rec[subject == subject[by_subject == u][0]])


# -- dpsgd-user ----------------------------------------------------------------------------------
def test_one_whole_unit_moves_the_clipped_sum_by_at_most_c():
    d = DEFENSES["dpsgd-user"](DEFENSES["dpsgd-user"].config_cls(noise_multiplier=0.0, max_grad_norm=0.7), PLAN)
    base = group_means(rows(12, seed=2), torch.arange(12) % 4, 4)  # 4 units of 3 windows: (4, *s)
    unit = group_means(rows(6, seed=3, scale=1e3), torch.zeros(6, dtype=torch.long), 1)  # one unit, 6 huge windows
    with_unit = {k: torch.cat([base[k], unit[k]]) for k in base}
    a, b = d.release(base, generator=gen(0)), d.release(with_unit, generator=gen(0))
    diff = torch.cat([(b[k] - a[k]).reshape(-1) for k in SHAPES]) * PLAN.batch_size
    assert float(diff.norm()) == pytest.approx(0.7, rel=1e-4)  # clipped to C, no more


def test_user_level_training_samples_units_and_claims_them():
    # 24 recordings of 4 windows, 12 units a step: Poisson sampling at rate 1/2, 16 steps
    windows = synthetic_windows(8, 3, duration_s=5.0, stride=200)
    idx = np.arange(len(windows))
    r = dataclasses.replace(recipe("dpsgd-user"), train_cfg=TrainConfig(epochs=1, batch_size=6))
    seen: list[int] = []
    cls = DEFENSES["dpsgd-user"]

    class Counting(cls):  # records how many rows (units) each release gets
        def release(self, grads, *, generator):
            seen.append(next(iter(grads.values())).shape[0])
            return super().release(grads, generator=generator)

    trained = train_model(model_cfg=r.model_cfg, train_cfg=r.train_cfg, windows=windows, train_idx=idx,
                          val_idx=idx[:8], defense_factory=lambda plan: Counting(cls.config_cls(
                              units_per_step=12, windows_per_unit=1), plan),
                          eps=1.0, delta=1e-5, seed=1, cache=Cache(None))
    plan = trained.plan
    assert plan.unit == "recording" and plan.dataset_size == 24 and plan.batch_size == 12
    assert plan.steps == make_plan(r.train_cfg, n_train=len(idx), eps=1.0, delta=1e-5).steps == len(seen) == 16
    # Each step includes each of the 24 units with probability q = 1/2, independently (seed fixed): the
    # total over the 16 steps is Binomial(384, 1/2), inside its central 99.9% interval (about 192 +- 32;
    # a rate of 0.35 would be centred at 134). A step's count is Binomial(24, 1/2), variance 6: the
    # steps' sample variance lies in its 99.9% chi-square interval (15 dof), about [1.2, 15.9], where
    # a fixed-size draw of 12 units a step (variance 0) does not.
    lo, hi = stats.binom.interval(0.999, 24 * len(seen), 0.5)
    assert lo <= sum(seen) <= hi, (sum(seen), lo, hi)
    dof = len(seen) - 1
    var_lo, var_hi = (6.0 * stats.chi2.ppf(a, dof) / dof for a in (0.0005, 0.9995))
    assert var_lo <= np.var(seen, ddof=1) <= var_hi, (np.var(seen, ddof=1), var_lo, var_hi)
    g = trained.defense.guarantee()
    assert g.kind == "(eps,delta)-DP" and g.privacy_unit == "recording" and g.sampler == "poisson"
    sigma, eps = calibrate(who="t", eps=1.0, delta=1e-5, sample_rate=0.5, steps=plan.steps, accountant="rdp",
                           override=None)
    assert trained.defense.sigma == sigma and g.epsilon == eps <= 1.0


def test_a_window_plan_makes_every_window_a_unit():
    d = build_defense("dpsgd-user", {}, PLAN)
    assert d.guarantee().privacy_unit == "window" and d.unit_sampling() == UnitSampling(
        unit="recording", units_per_step=16, windows_per_unit=4)
    assert build_defense("dpsgd", {}, PLAN).unit_sampling() is None


def test_a_plan_serialises_every_field_and_round_trips():
    # no field is hidden for old cache keys: the cache's format version separates old entries
    assert PLAN.to_dict()["unit"] == "window" and TrainingPlan.from_dict(PLAN.to_dict()) == PLAN
    steps = make_plan(TrainConfig(epochs=2, batch_size=16), n_train=100, eps=1.0, delta=1e-5).steps
    unit_plan = make_unit_plan(UnitSampling(unit="subject", units_per_step=4, windows_per_unit=3), steps=steps,
                               n_units=3, eps=1.0, delta=1e-5)
    assert unit_plan.to_dict()["unit"] == "subject" and unit_plan.batch_size == 3 and unit_plan.steps == 14
    assert TrainingPlan.from_dict(unit_plan.to_dict()) == unit_plan


@pytest.mark.slow
def test_step_audit_pool_has_one_row_per_unit(data):
    windows, idx = data
    r = recipe("dpsgd-user", units_per_step=2, windows_per_unit=3)
    trained = train_model(model_cfg=r.model_cfg, train_cfg=r.train_cfg, windows=windows, train_idx=idx,
                          val_idx=idx[:8], defense_factory=r.build_defense, eps=1.0, delta=1e-5, seed=1,
                          cache=Cache(None))
    pool = gradient_pool(trained, windows, idx, 256, seed=3)
    assert next(iter(pool.values())).shape[0] == 6  # six recordings, each one row
    plain = gradient_pool(train_model(model_cfg=r.model_cfg, train_cfg=r.train_cfg, windows=windows, train_idx=idx,
                                      val_idx=idx[:8], defense_factory=recipe("dpsgd").build_defense, eps=1.0,
                                      delta=1e-5, seed=1, cache=Cache(None)), windows, idx, 20, seed=3)
    assert next(iter(plain.values())).shape[0] == 20  # windows for a window-level defense


# -- gani-dp -------------------------------------------------------------------------------------
def test_gani_dp_is_the_dpsgd_release_truncated_per_tensor():
    cfg = DEFENSES["gani-dp"].config_cls(rank=3, svd="exact")
    d = DEFENSES["gani-dp"](cfg, PLAN)
    g = rows(8, seed=4)
    out = d.release(g, generator=gen(9))
    noised = build_defense("dpsgd", {}, PLAN).release(g, generator=gen(9))  # same sigma, same noise draws
    for name, v in noised.items():
        mat = v.reshape(v.shape[0], -1) if v.dim() > 1 else v.reshape(1, -1)
        u, s, vh = torch.linalg.svd(mat, full_matrices=False)
        k = min(3, *mat.shape)
        slow = (u[:, :k] * s[:k]) @ vh[:k] if min(mat.shape) > 3 else mat
        torch.testing.assert_close(out[name], slow.reshape(v.shape), rtol=1e-4, atol=1e-5)
        if min(mat.shape) > 3:
            assert torch.linalg.matrix_rank(out[name].reshape(mat.shape)) == 3


def test_gani_dp_claims_what_dpsgd_claims():
    a, b = build_defense("gani-dp", {}, PLAN), build_defense("dpsgd", {}, PLAN)
    ga, gb = a.guarantee(), b.guarantee()
    assert ga.kind == gb.kind == "(eps,delta)-DP" and ga.epsilon == gb.epsilon
    assert a.per_step_claim() == b.per_step_claim() and a.subspace_rank() == 10
    shuffled = build_defense("gani-dp", {"sampler": "shuffle"}, PLAN).guarantee()
    assert shuffled.kind == "claimed (unproven)"
