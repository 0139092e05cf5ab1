"""The model bank: parallel training matches sequential training, everything is cached, signals line up."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from attacks.bank import BankConfig, Recipe, compute_signals, train_bank
from core.cache import Cache
from core.config import ConfigError
from core.seeds import np_rng
from defenses import DefenseSpec
from targets.data.splits import SplitConfig, make_splits
from targets.data.synthetic import SyntheticConfig, generate
from targets.data.windows import build_windows
from targets.grads import per_example_loss
from targets.model import ModelConfig
from targets.train import TrainConfig


@pytest.fixture(scope="module")
def setup():
    recs = generate(SyntheticConfig(n_subjects=3, recordings_per_subject=3, duration_s=12.0),
                    rng=np.random.default_rng(0))
    windows = build_windows(recs, stride=100)
    splits = make_splits(windows.recordings, n_models=3, cfg=SplitConfig(heldout_frac=0.34, val_frac=0.5),
                         rng=np_rng(0, "splits"))
    recipe = Recipe(model_cfg=ModelConfig(variant="pico"), train_cfg=TrainConfig(epochs=1, batch_size=16),
                    defense=DefenseSpec.builtin("dpsgd"), eps=1.0, delta=1e-5, seed=3)
    return windows, splits, recipe, windows.windows_of(splits.val)


def states(models):
    return [{k: v.clone() for k, v in m.model.state_dict().items()} for m in models]


@pytest.mark.slow
def test_parallel_bank_equals_sequential_and_is_cached(setup, tmp_path: Path) -> None:
    windows, splits, recipe, val = setup
    seq = train_bank(recipe, windows, splits, val, cfg=BankConfig(n_models=3, workers=1),
                     cache=Cache(tmp_path / "a"))
    par = train_bank(recipe, windows, splits, val, cfg=BankConfig(n_models=3, workers=2),
                     cache=Cache(tmp_path / "b"))
    for a, b in zip(states(seq), states(par), strict=True):
        # one worker trains on one thread too (spawned if need be): the same reductions, the same models
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)
    # distinct members and seeds give distinct models
    assert not torch.equal(states(seq)[0]["head.weight"], states(seq)[1]["head.weight"])
    again = train_bank(recipe, windows, splits, val, cfg=BankConfig(n_models=3, workers=1),
                       cache=Cache(tmp_path / "b"))
    assert all(m.from_cache for m in again) and not any(m.from_cache for m in seq)


@pytest.mark.slow
def test_a_resumed_bank_retrains_the_missing_model_exactly(setup, tmp_path: Path) -> None:
    """One model missing trains on one thread too, though this process may run on more."""
    windows, splits, recipe, val = setup
    cfg = BankConfig(n_models=3, workers=2)
    cold = states(train_bank(recipe, windows, splits, val, cfg=cfg, cache=Cache(tmp_path)))
    files = sorted((tmp_path / "model").glob("*.pt"))
    assert len(files) == 3
    files[1].unlink()
    threads = torch.get_num_threads()
    resumed = train_bank(recipe, windows, splits, val, cfg=cfg, cache=Cache(tmp_path))
    assert torch.get_num_threads() == threads  # the parent's count is left alone
    assert sum(not m.from_cache for m in resumed) == 1
    for a, b in zip(cold, states(resumed), strict=True):
        assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow  # over 10 s: the fast tier stays under 5 minutes on 2 cores
def test_signals_are_each_models_loss_on_each_pool_window(setup, tmp_path: Path) -> None:
    windows, splits, recipe, val = setup
    cache = Cache(tmp_path)
    models = train_bank(recipe, windows, splits, val, cfg=BankConfig(n_models=3, workers=1), cache=cache)
    sig = compute_signals(models, windows, splits, cache=cache, key="k")
    assert set(np.unique(sig.groups)) == set(splits.pool.tolist())
    assert sig.loss.shape == sig.keep.shape == (3, len(sig.idx)) and sig.resid.shape == (3, len(sig.idx), 2)
    for m in range(3):  # a one-window-at-a-time loop, straight from the definition
        j = 5
        x, y = windows.batch(sig.idx[j:j + 1])
        models[m].model.eval()
        with torch.no_grad():
            want = float(per_example_loss(models[m].model(x), y)[0])
        assert sig.loss[m, j] == pytest.approx(want, rel=1e-5)
        assert sig.keep[m, j] == splits.keep[m, windows.rec[sig.idx[j]]]
    cached = compute_signals(models[::-1], windows, splits, cache=cache, key="k")  # same key: a cache hit
    np.testing.assert_array_equal(cached.loss, sig.loss)
    assert sig.aug_loss is None and sig.pop_loss is None


@pytest.mark.slow
def test_yaw_queries_and_population_signals(setup, tmp_path: Path) -> None:
    windows, splits, recipe, val = setup
    cache = Cache(tmp_path)
    models = train_bank(recipe, windows, splits, val, cfg=BankConfig(n_models=3, workers=1), cache=cache)
    sig = compute_signals(models, windows, splits, cache=cache, key="k", n_queries=4, population=True)
    assert sig.aug_loss.shape == (*sig.loss.shape, 4)
    np.testing.assert_allclose(sig.aug_loss[..., 0], sig.loss, rtol=1e-6)  # query 0: unrotated
    j, m = 3, 1
    x, y = windows.batch(sig.idx[j:j + 1])
    c, s_ = np.cos(np.pi / 2), np.sin(np.pi / 2)  # query 1 of 4: a quarter turn of the horizontal plane
    rot = torch.tensor([[c, -s_], [s_, c]], dtype=torch.float32)
    xr = x.clone()
    for lo in (0, 3):  # gyro xy, accel xy
        xr[0, lo:lo + 2] = rot @ x[0, lo:lo + 2]
    models[m].model.eval()
    with torch.no_grad():
        want = float(per_example_loss(models[m].model(xr), (rot @ y[0])[None])[0])
    assert sig.aug_loss[m, j, 1] == pytest.approx(want, rel=1e-4)
    assert not np.allclose(sig.aug_loss[..., 1], sig.loss)  # the model is not rotation invariant
    test_windows = windows.windows_of(splits.test)
    assert sig.pop_loss.shape == (3, len(test_windows))
    with torch.no_grad():
        x0, y0 = windows.batch(test_windows[:1])
        assert sig.pop_loss[2, 0] == pytest.approx(float(per_example_loss(models[2].model(x0), y0)[0]), rel=1e-5)


def test_bank_config_names_bad_values() -> None:
    with pytest.raises(ConfigError, match="n_models=1"):
        BankConfig(n_models=1)
    with pytest.raises(ConfigError, match="workers=0"):
        BankConfig(workers=0)


@pytest.mark.parametrize("field,bad", [("eps", 0.0), ("eps", float("nan")), ("delta", 1.0), ("seed", -1),
                                       ("seed", 1.5)])
def test_a_recipe_names_a_bad_value(field, bad) -> None:
    good = dict(model_cfg=ModelConfig(), train_cfg=TrainConfig(), defense=DefenseSpec.builtin("dpsgd"),
                eps=1.0, delta=1e-5, seed=0)
    assert Recipe(**good).seed == 0 and Recipe(**{**good, "eps": None, "seed": np.int64(3)}).seed == 3
    with pytest.raises(ConfigError, match=f"Recipe.{field}="):
        Recipe(**{**good, field: bad})
