"""The target's memorisation (attacks/mia/memorisation.py): the fast computation against a plain
per-recording loop, a memorising target's ratio above 1, a null target's interval around 1."""
from __future__ import annotations

import numpy as np
import pytest

from attacks.mia.memorisation import memorisation


def bank(n_rec: int = 60, per: int = 5, gap: float = 0.0, seed: int = 0) -> tuple[np.ndarray, ...]:
    """(loss (M, N), keep (M, N), groups (N,)) of 4 models; the target's member windows' losses are
    scaled by 1 - gap (gap 0: no memorisation)."""
    rng = np.random.default_rng(seed)
    keep_rec = rng.uniform(size=(4, n_rec)) < 0.5  # (M, R)
    groups = np.repeat(np.arange(n_rec), per)  # (N,)
    keep = keep_rec[:, groups]  # (M, R) -> (M, N)
    loss = rng.gamma(4.0, 0.25, size=(4, n_rec * per)) * rng.gamma(8.0, 0.125, size=n_rec)[groups]  # (M, N)
    loss[0] = np.where(keep[0], (1 - gap) * loss[0], loss[0])
    return loss, keep, groups


def slow(loss: np.ndarray, keep: np.ndarray, groups: np.ndarray) -> tuple[float, float]:
    member, other = [], []
    for r in np.unique(groups):
        w = groups == r
        (member if keep[0, w][0] else other).append(float(np.mean(loss[0, w])))
    return float(np.mean(member)), float(np.mean(other))


def test_the_means_are_those_of_a_per_recording_loop() -> None:
    loss, keep, groups = bank(gap=0.3)
    got = memorisation(loss, keep, groups, rng=np.random.default_rng(0))
    m_in, m_out = slow(loss, keep, groups)
    assert got["member_loss"] == pytest.approx(m_in, rel=1e-12)
    assert got["nonmember_loss"] == pytest.approx(m_out, rel=1e-12)
    assert got["ratio"] == pytest.approx(m_out / m_in, rel=1e-12)
    assert got["n_member_recordings"] + got["n_nonmember_recordings"] == 60


def test_a_memorising_target_has_a_ratio_above_one_and_a_null_one_an_interval_around_one() -> None:
    got = memorisation(*bank(gap=0.5), rng=np.random.default_rng(0))
    assert got["ratio"] > 1.5 and got["ratio_lo"] > 1.2  # member losses halved: the ratio is about 2
    covered = 0
    for seed in range(20):  # the interval's coverage of the null ratio (about 1), at a stated tolerance
        null = memorisation(*bank(gap=0.0, seed=seed), rng=np.random.default_rng(seed))
        covered += null["ratio_lo"] <= 1.0 <= null["ratio_hi"]
    assert covered >= 16  # nominal 95 %: 19 of 20 expected, 16 allows for the bootstrap's undercoverage


def test_membership_must_be_per_recording_and_a_side_without_recordings_gives_nan() -> None:
    loss, keep, groups = bank()
    keep = keep.copy()
    keep[0, 0] = not keep[0, 1]  # one window of recording 0 flips
    with pytest.raises(ValueError, match="per recording"):
        memorisation(loss, keep, groups, rng=np.random.default_rng(0))
    all_in = np.ones_like(keep)
    got = memorisation(loss, all_in, groups, rng=np.random.default_rng(0))
    assert np.isnan(got["ratio"]) and got["n_nonmember_recordings"] == 0
