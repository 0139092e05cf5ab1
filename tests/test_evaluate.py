"""Utility evaluation: per-recording metrics, the naive baseline and the plotted sample trajectory."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from targets.data.synthetic import SyntheticConfig, generate
from targets.data.windows import build_windows
from targets.evaluate import EXAMPLE_EVERY, evaluate_utility
from targets.metrics import ate


class Standing(nn.Module):
    """A 'model' that always predicts zero velocity: its trajectory never leaves the start."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(x.shape[0], 2)


def test_sample_trajectory_and_metrics_of_a_standing_model() -> None:
    recs = generate(SyntheticConfig(n_subjects=1, recordings_per_subject=2, duration_s=20.0),
                    rng=np.random.default_rng(3))
    windows = build_windows(recs, stride=20)
    test = np.array([1, 0])
    out = evaluate_utility(Standing(), windows, test, train_speed=1.0)
    ex = out["example"]
    rec = recs[1]  # the first test recording is plotted
    assert ex["recording"] == rec.name
    np.testing.assert_array_equal(ex["truth"], rec.pos[::EXAMPLE_EVERY])
    assert ex["model"].shape == ex["truth"].shape == ex["naive"].shape
    np.testing.assert_allclose(ex["model"], np.broadcast_to(rec.pos[0], ex["model"].shape))
    # the standing model's ATE is the RMS distance from the start, averaged over the two recordings
    expected = np.mean([ate(np.broadcast_to(r.pos[0], r.pos.shape), r.pos) for r in (recs[1], recs[0])])
    assert out["model"]["ate"] == pytest.approx(expected, rel=1e-9)
    # the naive walker moves, so it is somewhere else than the standing model after 20 s
    assert np.linalg.norm(ex["naive"][-1] - ex["model"][-1]) > 5.0
