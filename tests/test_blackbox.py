"""The black-box one-run audit (attacks/audit/blackbox.py): input-space canaries with random labels,
scored by minus their loss under one audit model; its null test (overwhelming noise gives no bound)."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import pico_recipe, synthetic_windows

from attacks.audit.blackbox import black_box_one_run, random_velocities, with_canaries
from attacks.audit.run import AuditRunConfig, one_run_audit
from core.cache import Cache


@pytest.fixture(scope="module")
def data():
    windows = synthetic_windows(2, 2, duration_s=14.0, stride=40)
    idx = np.arange(len(windows))
    return windows, idx[: len(idx) // 2], idx[len(idx) // 2:]  # training windows, held-out canary sources


recipe = pico_recipe  # tests/helpers.py: pico, batch 16, two epochs


def test_a_canary_is_its_source_window_with_the_given_label(data):
    windows, _, held = data
    src, labels = held[:5], random_velocities(5, np.random.default_rng(1))
    aug = with_canaries(windows, src, labels)
    new = len(windows) + np.arange(5)
    x_new, y_new = aug.batch(new)
    x_src, _ = windows.batch(src)
    assert len(aug) == len(windows) + 5 and aug.digest != windows.digest
    np.testing.assert_array_equal(x_new.numpy(), x_src.numpy())
    np.testing.assert_allclose(y_new.numpy(), labels, rtol=1e-6)
    speed = np.hypot(*random_velocities(2000, np.random.default_rng(2)).T)  # (2000, 2) -> 2 x (2000,)
    assert 0.5 <= speed.min() and speed.max() <= 2.0


@pytest.mark.slow
def test_every_canary_is_scored_and_the_outcome_is_cached(data, tmp_path):
    windows, train, held = data
    cache = Cache(tmp_path)
    out = black_box_one_run(recipe("none"), windows, train, train[:8], held, m=40, cache=cache)
    assert out.scores.shape == out.included.shape == (40,) and out.claim is None
    assert 0 < out.included.sum() < 40 and np.all(out.scores <= 0)  # minus a loss
    again = black_box_one_run(recipe("none"), windows, train, train[:8], held, m=40, cache=cache)
    np.testing.assert_array_equal(again.scores, out.scores)
    row = one_run_audit(recipe("none"), windows, train, train[:8], held,
                        AuditRunConfig(onerun="blackbox", onerun_canaries=40), cache=cache)
    assert row["kind"] == "blackbox" and row["m"] == 40 and row["verdict"] == "n/a"  # no claim to test
    assert 0.0 <= row["eps_lb"] <= row["max_certifiable"]


@pytest.mark.slow
def test_overwhelming_noise_gives_no_bound(data):
    """The null test: a release that is all noise carries no membership, so the bound is 0 and a
    proven claim is never refuted."""
    windows, train, held = data
    row = one_run_audit(recipe("dpsgd", noise_multiplier=1e4), windows, train, train[:8], held,
                        AuditRunConfig(onerun="blackbox", onerun_canaries=60), cache=Cache(None))
    assert row["eps_lb"] == 0.0 and row["eps_claimed"] is not None and row["verdict"] == "inconclusive"
