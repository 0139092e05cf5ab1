"""`rmia`: Relative Membership Inference Attack (Zarifzadeh, Liu, Shokri, ICML 2024), adapted to
regression as in docs/methods.md section 2.5.

Likelihood of an example under model theta (Gaussian kernel, normalizer dropped):
    p_theta(x) = exp(-loss_theta(x) / (2 tau^2))  in (0, 1], 1 at a perfect fit.
Paper eq. (3)-(4):  LR(x, z) = [p_t(x) / Pr(x)] / [p_t(z) / Pr(z)],
                    Score(x) = Pr_{z ~ population}( LR(x, z) >= gamma ).
Pr(x): online, the mean of p over all reference models (IN and OUT); offline, from OUT models only,
    Pr(x) = 1/2 [ (1 + a) mean_OUT p(x) + (1 - a) ]   (from P_IN ~ a P_OUT + (1 - a), paper app. B.2),
with `a` tuned by grid search: each of the first `tune_models` reference models plays target against
the remaining references, and the `a` with the highest mean AUC wins (Privacy Meter's approach).

Population z (`population`): "heldout" uses the windows of held-out recordings that are in no
model's training set (`Signals.pop_loss`), as the paper's population data; "pool" uses the scored
examples themselves, members included: for a fixed z set the score is non-decreasing in x's own
ratio, so z and gamma then change only its scale, not its ranking; "auto" takes "heldout" when
population signals exist. With held-out z, Pr(z) comes from all references (every
one is OUT for z, and as many are used as an example's OUT fit has) and the same offline formula;
held-out z needs the offline mode, since online Pr(x) averages IN and OUT models.

Augmented queries (`queries`): like LiRA, RMIA reads the A yaw-rotated copies of each window. The
loss of x is the mean of its A query losses, and so is each population window's (`pop_aug_loss`),
so x and z are scored alike; p_theta is then the geometric mean of the A likelihoods. "auto" does
this when the signals carry the queries (for held-out z, the population's too) and reads the
unrotated window otherwise; "mean" requires the queries; "first" reads the unrotated window only.

Departures / choices: tau^2 defaults to the median OUT loss of the reference models (their loss on
non-member data); all ratios are computed in log space with loss / (2 tau^2) clipped at 700 so that
p never underflows. Counting uses the strict inequality LR > gamma (gamma = 1
default, as Privacy Meter; gamma > 1 coarsens the score and ties every example when all ratios lie
within a factor gamma, as under strong DP). An offline example with no OUT reference uses the mean of
all references. IN and OUT references are balanced per example by the interface (attacks/mia/base.py); tuning `a`
re-balances the references without the one playing target.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from attacks.mia.base import MiaAttack, MiaConfig, Query, Signals, balance
from attacks.stats import auc
from core.config import require

_CLIP = 700.0
POPULATIONS = ("auto", "heldout", "pool")
QUERIES = ("auto", "mean", "first")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RmiaConfig(MiaConfig):
    """mode: "offline" or "online". gamma: LR threshold (> 0). tau2: kernel temperature tau^2 (None:
    median OUT loss of the references). a: offline coefficient used when tune_a is False or there are
    too few references to tune. a_grid: candidates for tuning. tune_models: references playing target.
    population: "auto", "heldout" or "pool" (the z points). queries: "auto", "mean" or "first" (the
    yaw queries read, module docstring).
    """

    mode: str = "offline"
    gamma: float = 1.0
    tau2: float | None = None
    a: float = 0.3
    tune_a: bool = True
    a_grid: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    tune_models: int = 1
    population: str = "auto"
    queries: str = "auto"

    def validate(self) -> None:
        require(self.mode in ("online", "offline"), self, "mode", self.mode, "must be online or offline")
        require(self.gamma > 0, self, "gamma", self.gamma, "must be > 0")
        require(self.tau2 is None or self.tau2 > 0, self, "tau2", self.tau2, "must be > 0 or None")
        require(0 <= self.a <= 1, self, "a", self.a, "must be in [0, 1]")
        require(
            len(self.a_grid) > 0 and all(0 <= v <= 1 for v in self.a_grid), self, "a_grid", self.a_grid,
            "must be a non-empty list of values in [0, 1]",
        )
        require(self.tune_models >= 1, self, "tune_models", self.tune_models, "must be >= 1")
        require(self.population in POPULATIONS, self, "population", self.population, f"one of {POPULATIONS}")
        require(self.queries in QUERIES, self, "queries", self.queries, f"one of {QUERIES}")
        require(self.population != "heldout" or self.mode == "offline", self, "population", self.population,
                "held-out z needs mode=offline: online Pr(z) would average OUT models only, Pr(x) IN and OUT")


def _log_mean_exp(x: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """log of the mean of exp(x) over axis 0 where mask is true, and the counts (C,)."""
    n = mask.sum(axis=0)  # (K, C) -> (C,)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log(np.where(mask, np.exp(np.where(mask, x, 0.0)), 0.0).sum(axis=0) / n), n


class Rmia(MiaAttack):
    name = "rmia"
    config_cls = RmiaConfig
    min_references = 1
    per_side = False  # one reference of either side gives its likelihood ratio

    def requires(self) -> tuple[str, ...]:
        need = ("pop_loss",) if self.config.population == "heldout" else ()
        if self.config.queries == "mean":
            need += ("aug_loss",) + (("pop_aug_loss",) if self.config.population == "heldout" else ())
        return need

    def queried(self, query: Query, refs: Signals) -> tuple[Query, Signals]:
        """The target's and the references' signals with `loss` (and `pop_loss` for held-out z) the
        mean over the yaw queries, when `queries` reads them (module docstring); else unchanged."""
        cfg = self.config
        if cfg.queries == "first" or query.aug_loss is None or refs.aug_loss is None:
            return query, refs
        heldout = self._heldout(query, refs)
        if heldout and (query.pop_aug_loss is None or refs.pop_aug_loss is None):
            if cfg.queries == "mean":
                raise ValueError("rmia with queries=mean and held-out z needs the 'pop_aug_loss' signals")
            return query, refs  # x and z must be read alike
        pop_q = query.pop_aug_loss.mean(axis=-1) if heldout else query.pop_loss  # (Z, A) -> (Z,)
        pop_r = refs.pop_aug_loss.mean(axis=-1) if heldout else refs.pop_loss  # (K, Z, A) -> (K, Z)
        q = dataclasses.replace(query, loss=query.aug_loss.mean(axis=-1), pop_loss=pop_q)  # (N, A) -> (N,)
        r = dataclasses.replace(refs, loss=refs.aug_loss.mean(axis=-1), pop_loss=pop_r)  # (K, N, A) -> (K, N)
        return q, r

    def tau2(self, refs: Signals) -> float:
        """The kernel temperature tau^2: configured, or the median OUT loss of the references."""
        if self.config.tau2 is not None:
            return float(self.config.tau2)
        _, outs = refs.sides()
        pick = outs if outs.any() else refs.usable
        med = float(np.median(refs.loss[pick]))
        return med if med > 0 else 1.0

    def _heldout(self, query: Query, refs: Signals) -> bool:
        cfg = self.config
        return cfg.population == "heldout" or (cfg.population == "auto" and cfg.mode == "offline"
                                                and query.pop_loss is not None and refs.pop_loss is not None)

    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        query, refs = self.queried(query, refs)
        tau2 = self.tau2(refs)
        a = self.tune_a(refs, rng) if self.config.mode == "offline" else self.config.a
        heldout = self._heldout(query, refs)
        ref_means = self._ref_means(_logp(refs.loss, tau2), refs.sides())
        pop = None
        if heldout:
            assert query.pop_loss is not None and refs.pop_loss is not None
            pop = (_logp(query.pop_loss, tau2), self._pop_means(_logp(refs.pop_loss, tau2), ref_means[2]))
        return self._scores_for(_logp(query.loss, tau2), ref_means, a, pop)

    def tune_a(self, refs: Signals, rng: np.random.Generator) -> float:
        """Offline `a` maximizing the mean AUC when reference models play target among the others;
        `rng` re-balances the references without the one playing target (in turn, one stream)."""
        cfg = self.config
        if not cfg.tune_a or refs.n_models < 2:
            return float(cfg.a)
        tau2 = self.tau2(refs)
        heldout = refs.pop_loss is not None and cfg.population != "pool" and cfg.mode == "offline"
        aucs, folds = np.zeros(len(cfg.a_grid)), 0
        for p in range(min(cfg.tune_models, refs.n_models)):
            cols = refs.usable[p]
            labels = refs.keep[p][cols]
            if labels.all() or not labels.any():
                continue
            others = balance(refs.without(p), rng)  # p's labels must not leak
            if not others.usable.any():  # one other reference is IN or OUT, never both: nothing to score
                continue
            folds += 1
            ref_means = self._ref_means(_logp(others.loss, tau2), others.sides())
            query = Query.of(refs, p)
            pop = None
            if heldout:
                assert others.pop_loss is not None and query.pop_loss is not None
                pop = (_logp(query.pop_loss, tau2), self._pop_means(_logp(others.pop_loss, tau2), ref_means[2]))
            logp_p = _logp(np.where(cols, query.loss, 0.0), tau2)
            for i, a in enumerate(cfg.a_grid):
                s = self._scores_for(logp_p, ref_means, a, pop, z_cols=cols)
                aucs[i] += auc(s[cols], labels)
        return float(cfg.a_grid[int(np.argmax(aucs))]) if folds else float(cfg.a)

    def _ref_means(self, logp_ref: np.ndarray, sides: tuple[np.ndarray, np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray, int]:
        """log mean p over the usable references and over the OUT ones (all where none is OUT), (C,)
        each, and the typical OUT count; an example with no usable reference takes the median over
        the examples."""
        use_in, use_out = sides
        log_all, n_all = _log_mean_exp(logp_ref, use_in | use_out)
        if (n_all == 0).any():
            log_all = np.where(n_all == 0, np.median(log_all[n_all > 0]), log_all)
        log_out, n_out = _log_mean_exp(logp_ref, use_out)
        typical = int(np.median(n_out[n_out > 0])) if (n_out > 0).any() else logp_ref.shape[0]
        return log_all, np.where(n_out > 0, log_out, log_all), typical

    def _pop_means(self, logp_pop: np.ndarray, n_out: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The same means for the population windows, from as many references as an example's OUT
        fit uses (every reference is OUT for z; a mean over more models would be less noisy than x's
        and shift z's ratios by Jensen's gap)."""
        use = np.arange(logp_pop.shape[0])[:, None] < max(n_out, 1)  # (K,) -> (K, 1)
        log_out, _ = _log_mean_exp(logp_pop, np.broadcast_to(use, logp_pop.shape))
        return log_out, log_out, n_out

    def _log_px(self, ref_means: tuple[np.ndarray, np.ndarray, int], a: float) -> np.ndarray:
        log_all, log_out, _ = ref_means
        if self.config.mode == "online":
            return log_all
        # Pr(x) = ((1 + a) P_out + (1 - a)) / 2, in log space
        return np.logaddexp(np.log1p(a) + log_out, np.log(max(1.0 - a, 1e-300))) - np.log(2.0)

    def _scores_for(
        self, logp_t: np.ndarray, ref_means: tuple[np.ndarray, np.ndarray, int], a: float,
        pop: tuple[np.ndarray, tuple[np.ndarray, np.ndarray, int]] | None, z_cols: np.ndarray | None = None,
    ) -> np.ndarray:
        """RMIA scores of all examples from the target's log-likelihoods (C,) and reference means;
        z: the held-out population `pop` = (target log p (Z,), reference means), else the examples
        (those in `z_cols` when given)."""
        log_ratio = logp_t - self._log_px(ref_means, a)  # (C,)
        if pop is None:
            z = log_ratio if z_cols is None else log_ratio[z_cols]
        else:
            z = pop[0] - self._log_px(pop[1], a)  # (Z,)
        z = np.sort(z)
        # fraction of z with ratio_x / ratio_z > gamma, i.e. log_ratio_z < log_ratio_x - log gamma
        below = np.searchsorted(z, log_ratio - np.log(self.config.gamma), side="left")
        return below / z.size


def _logp(loss: np.ndarray, tau2: float) -> np.ndarray:
    return -np.minimum(loss / (2.0 * tau2), _CLIP)
