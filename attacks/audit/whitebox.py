"""The white-box one-run audit (Steinke, Nasr, Jagielski 2023, "Privacy Auditing with One (1)
Training Run", NeurIPS, Section 6; docs/audits.md section 4).

m Dirac gradient canaries sit in m distinct, little-used coordinates of the model; each is
included in the training set with probability 1/2, independently. An included canary is one more
training example whose gradient is its Dirac: it enters a step exactly when sampling picks it (a
per-sample row for per-sample defenses, its share of the batch mean for mean-gradient ones), and
the defense shapes it as it would any example (`Defense.canary_gradient`: AdaCliP's canary is
m + b * (C e), so that its transformed, clipped gradient is C e). Each canary's score is the sum,
over every step of the run, of the released update's component along its coordinate, recorded
during training (`targets.train.StepProbe`). The scores and inclusions go to
`attacks.audit.one_run.best_one_run_guesses`, and the bound is compared with the run's whole claim.

Choices: the cells are little-used coordinates of the matrix-shaped parameters, at most one per row
and per column of a parameter (`choose_cells`), from a fixed batch at the audit model's initial
weights (decided before training, independently of the inclusions); the canary norm is the
defense's clip norm for per-sample defenses, and for mean-gradient defenses 4 (B + 1) times the
spectral norm of the parameter's mean gradient over the same batch. The score is the signed sum or
its absolute value, whichever the held-out half of the canaries prefers (attacks/audit/run.py) (so that a sampled canary
is the batch gradient's top singular direction; `norm` overrides both). The audit model is a run of
its own (the canaries would change the target the other attacks see); its outcome is cached.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from attacks.bank import Recipe, model_seed
from core.cache import Cache, content_key
from core.seeds import derive, np_rng, torch_gen
from defenses.base import Defense
from targets.data.windows import WindowSet
from targets.grads import per_sample_gradients
from targets.model import ModelConfig, build_model
from targets.train import TrainConfig, make_plan, train_model

Grads = dict[str, torch.Tensor]


class DiracCanaries:
    """A `targets.train.StepProbe`: the included canaries as training examples, all m scored."""

    def __init__(self, included: np.ndarray, cells: list[tuple[str, int]], norms: dict[str, float]) -> None:
        self.included = np.asarray(included, dtype=bool)
        self.ids = np.flatnonzero(self.included)  # example id -> canary index
        self.n_examples = int(self.ids.size)
        self.cells, self.norms = list(cells), dict(norms)
        self.by_param: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # param -> (canary indices, flat coords)
        for name in dict.fromkeys(p for p, _ in self.cells):
            which = np.array([i for i, (p, _) in enumerate(self.cells) if p == name])
            self.by_param[name] = (which, np.array([self.cells[i][1] for i in which]))
        self.scores = np.zeros(self.included.size)

    def key(self) -> str:
        return content_key({"kind": "dirac", "included": self.included.astype(int).tolist(), "cells": self.cells,
                            "norms": self.norms})

    def gradients(self, picked: np.ndarray, like: Grads, defense: Defense) -> Grads:
        rows = []
        for i in picked:
            param, index = self.cells[self.ids[i]]
            rows.append(defense.canary_gradient(param, index, self.norms[param], like))
        return {k: torch.cat([r[k] for r in rows]) for k in like}  # k x (1, *shape) -> (k, *shape)

    def record(self, released: Grads) -> None:
        for param, (which, coords) in self.by_param.items():
            self.scores[which] += released[param].detach().reshape(-1).double().cpu().numpy()[coords]  # shape -> (d_p,)


def choose_cells(model_cfg: ModelConfig, windows: WindowSet, train_idx: np.ndarray, defense: Defense, *, m: int,
                 seed: int, norm: float | None) -> tuple[list[tuple[str, int]], dict[str, float]]:
    """m canary cells (parameter, flat index) and each parameter's canary norm, from per-sample
    gradients of a fixed batch at the audit model's initial weights: decided before training,
    independently of the inclusions.

    Within a matrix-shaped parameter (out, rest) the cells use distinct rows and distinct columns
    (the i-th least-used row with the i-th least-used column), so canaries never share a singular
    direction; over all parameters, the m cells of least energy relative to their parameter's mean.
    """
    model = build_model(model_cfg, generator=torch_gen(seed, "init"))  # the weights train_model starts from
    model.eval()
    idx = np.sort(train_idx)[: min(64, len(train_idx))]
    x, y = windows.batch(idx)
    _, grads = per_sample_gradients(model, x, y, None)
    candidates: list[tuple[float, str, int]] = []
    for name, g in grads.items():
        if g.dim() < 3 or g.shape[1] < 2 or g[0].numel() // g.shape[1] < 2:
            continue  # not matrix-shaped: (B, out, *rest) with out, rest >= 2
        energy = g.double().square().sum(0).reshape(g.shape[1], -1)  # (B, *shape) -> (out, rest)
        rows, cols = energy.sum(1).argsort(), energy.sum(0).argsort()  # least used first
        scale = float(energy.mean()) or 1.0
        n_cols = energy.shape[1]
        for r, c in zip(rows.tolist(), cols.tolist(), strict=False):
            candidates.append((float(energy[r, c]) / scale, name, r * n_cols + c))
    if m > len(candidates):
        raise ValueError(f"{m} canaries need {m} distinct cells; the model offers {len(candidates)}")
    candidates.sort()
    cells = [(name, index) for _, name, index in candidates[:m]]
    norms = {}
    for name in dict.fromkeys(p for p, _ in cells):
        if norm is not None:
            norms[name] = float(norm)
        elif defense.per_sample:
            norms[name] = float(defense.clip_norm() or 1.0)
        else:
            mean = grads[name].mean(0)
            top = float(torch.linalg.matrix_norm(mean.reshape(mean.shape[0], -1).double(), ord=2))  # (out, rest)
            norms[name] = 4.0 * (defense.plan.batch_size + 1) * max(top, 1e-12)
    return cells, norms


@dataclasses.dataclass(frozen=True)
class WhiteBoxOutcome:
    scores: np.ndarray  # (m,) summed released components at the canaries' coordinates
    included: np.ndarray  # (m,) inclusion coins
    val_loss: float  # the audit model's final validation loss
    norm: float  # the largest canary norm used
    claim: float | None  # the audit run's whole-run epsilon (None: no claim)


def white_box_one_run(recipe: Recipe, windows: WindowSet, train_idx: np.ndarray, val_idx: np.ndarray, *,
                      m: int, norm: float | None, train_cfg: TrainConfig, cache: Cache) -> WhiteBoxOutcome:
    """Train one model with m Dirac canaries (each included with probability 1/2) and score them."""
    rng = np_rng(recipe.seed, "audit", "whitebox")
    included = rng.random(m) < 0.5
    key = content_key([recipe.key(), "whitebox", m, norm, content_key(np.sort(train_idx).tolist()),
                       windows.digest, train_cfg.to_dict()])
    hit = cache.load_arrays("whitebox", key)
    if hit is not None:
        claim = float(hit["claim"])
        return WhiteBoxOutcome(hit["scores"], hit["included"].astype(bool), float(hit["val_loss"]),
                               float(hit["norm"]), None if np.isnan(claim) else claim)
    seed = model_seed(derive(recipe.seed, "audit", "whitebox"), 0)
    plan = make_plan(train_cfg, n_train=len(train_idx) + int(included.sum()), eps=recipe.eps, delta=recipe.delta)
    cells, norms = choose_cells(recipe.model_cfg, windows, train_idx, recipe.build_defense(plan), m=m, seed=seed,
                                norm=norm)
    probe = DiracCanaries(included, cells, norms)
    trained = train_model(model_cfg=recipe.model_cfg, train_cfg=train_cfg, windows=windows, train_idx=train_idx,
                          val_idx=val_idx, defense_factory=recipe.build_defense, eps=recipe.eps,
                          delta=recipe.delta, seed=seed, cache=Cache(None), label="audit (white box)",
                          probe=probe, device=recipe.device)
    g = trained.defense.guarantee()
    claim = g.audited_epsilon
    out = WhiteBoxOutcome(probe.scores.copy(), included, float(trained.history[-1]["val_loss"]),
                          max(norms.values()), claim)
    cache.save_arrays("whitebox", key, {
        "scores": out.scores, "included": included, "val_loss": np.array(out.val_loss), "norm": np.array(out.norm),
        "claim": np.array(np.nan if claim is None else claim)})
    return out
