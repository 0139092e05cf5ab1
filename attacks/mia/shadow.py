"""`shadow`: shadow-model training attack (Shokri, Stronati, Song, Shmatikov, S&P 2017).

Shokri et al. train shadow models that imitate the target, label their outputs on their own training
data "in" and on held-out data "out", and fit an attack classifier on (output, label) pairs, which is
then applied to the target's outputs (their section V). Here the shadows are the reference models of
`Signals` and the "output" of a regressor is summarized by per-example features of its error:
log(loss + c), when residuals are given log(|r_d| + sqrt(c)) per output dimension, and when yaw-query
losses are given log(loss_a + c) per query. The attack
classifier is scikit-learn's HistGradientBoostingClassifier or a standardized logistic regression;
score = its predicted member probability on the target's features.

Departures: the paper trains one attack model per class on the full prediction vector; a regressor
has no classes and its raw prediction carries no membership information without the label, so the
features are the error magnitudes (the label is implicit in the residual). Training rows are a
uniform subsample (at most `max_train_rows`) of the usable (shadow model, example) pairs, which the
interface balanced so that every example contributes as many IN rows as OUT rows. The subsample and
the classifier's own randomness come from the `rng` the interface derives from the run's seed, so
scores are reproducible and another seed draws another subsample. Like the paper's, the
classifier is global (one threshold surface for every example); per-example calibration is LiRA's job.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from attacks.mia.base import MiaAttack, MiaConfig, Query, Signals
from core.config import require


@dataclasses.dataclass(frozen=True, kw_only=True)
class ShadowConfig(MiaConfig):
    """classifier: "gbdt" or "logistic". max_train_rows: cap on (model, example) training rows.
    c: offset of log(loss + c), relative to the median loss of the shadows. use_resid: add residual
    features when residuals exist; use_aug: add yaw-query losses when they exist. max_iter: boosting
    iterations / solver iterations. n_threads: OpenMP / BLAS threads while fitting (1 by default:
    oversubscribed shared cores slow boosting down a lot).
    """

    classifier: str = "gbdt"
    max_train_rows: int = 20000
    c: float = 1e-3
    use_resid: bool = True
    use_aug: bool = True
    max_iter: int = 100
    n_threads: int = 1

    def validate(self) -> None:
        require(
            self.classifier in ("gbdt", "logistic"), self, "classifier", self.classifier,
            "must be gbdt or logistic",
        )
        require(self.max_train_rows >= 10, self, "max_train_rows", self.max_train_rows, "must be >= 10")
        require(self.c > 0, self, "c", self.c, "must be > 0")
        require(self.max_iter >= 1, self, "max_iter", self.max_iter, "must be >= 1")
        require(self.n_threads >= 1, self, "n_threads", self.n_threads, "must be >= 1")


class Shadow(MiaAttack):
    name = "shadow"
    config_cls = ShadowConfig
    min_references = 1

    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        usable = refs.usable
        med = float(np.median(refs.loss[usable]))
        c = cfg.c * med if med > 0 else cfg.c
        use_resid = cfg.use_resid and query.resid is not None and refs.resid is not None
        use_aug = cfg.use_aug and query.aug_loss is not None and refs.aug_loss is not None
        pairs = np.flatnonzero(usable.ravel())  # (M, N) -> (M * N,)
        rows = rng.choice(pairs, size=min(cfg.max_train_rows, pairs.size), replace=False)
        m_idx, n_idx = np.unravel_index(rows, usable.shape)

        def picked(x: np.ndarray | None, on: bool) -> np.ndarray | None:
            return x[m_idx, n_idx] if on and x is not None else None

        x_train = _features(refs.loss[m_idx, n_idx], picked(refs.resid, use_resid),
                            picked(refs.aug_loss, use_aug), c)
        y_train = refs.keep[m_idx, n_idx]
        if y_train.all() or not y_train.any():
            raise ValueError("shadow: the sampled shadow rows are all members or all non-members")
        clf = self._classifier(int(rng.integers(2**31 - 1)))
        x_target = _features(query.loss, query.resid if use_resid else None,
                             query.aug_loss if use_aug else None, c)
        with threadpool_limits(limits=cfg.n_threads):
            clf.fit(x_train, y_train)
            proba = clf.predict_proba(x_target)
        return proba[:, list(clf.classes_).index(True)]

    def _classifier(self, random_state: int):
        cfg = self.config
        if cfg.classifier == "gbdt":
            return HistGradientBoostingClassifier(max_iter=cfg.max_iter, random_state=random_state)
        return make_pipeline(StandardScaler(), LogisticRegression(max_iter=max(cfg.max_iter, 100)))


def _features(loss: np.ndarray, resid: np.ndarray | None, aug: np.ndarray | None, c: float) -> np.ndarray:
    """(R,) losses, optional (R, D) residuals and (R, A) query losses -> (R, 1 [+ D] [+ A]) features."""
    cols = [np.log(loss + c)[:, None]]  # (R,) -> (R, 1)
    if resid is not None:
        cols.append(np.log(np.abs(resid) + np.sqrt(c)))  # (R, D)
    if aug is not None:
        cols.append(np.log(aug + c))  # (R, A)
    return np.concatenate(cols, axis=1)  # -> (R, 1 + D + A)
