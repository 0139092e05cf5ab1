"""The TRA-P game played and scored: one target's game (`run_game`) and the pooled statistics of
several leave-one-out targets (`pool_games`); docs/methods.md section 4.3.

Per pair (a member segment and a non-member segment of the same subject, one gap mask) the game
records both recovery errors under every prior and, with reference models, a calibrated
trajectory-level membership score per segment:
    score(S) = -(log e_target(S) - mean_k log e_k(S)) / sd,   k over OUT models of S's recording
(offline LiRA on the log error; sd is the pooled within-segment sd over all segments of the game, as
LiRA's global variance with few references). Members are positive: a target that recovers its
training data better than models that never saw it scores high.

Pooled statistics (every rate has its n and a 95% interval):
- tra_success / tra_success_nonmember: success rates of member / non-member segments, Clopper-
  Pearson at the effective sample size of the subject clusters (`stats.cluster_binomial_interval`);
- tra_advantage: mean over pairs of success_m - success_o, with a bootstrap interval resampling
  subjects (a pair's two recordings share a subject, and a recording recurs across targets);
- tra_p: the exact McNemar test of the discordant pairs (it treats pairs as independent, which the
  recurrence of recordings across targets weakens; the bootstrap interval does not assume it);
- tra_auc: the AUC of the calibrated score, members against non-members, with a bootstrap over
  subjects and, with several targets, over the targets too (two-level, as the MIA's): the family's
  headline, since it is the membership signal; the success rates are recovery (utility) numbers.
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from attacks.seeds import part, pool_parts
from attacks.stats import auc, cluster_binomial_interval, cluster_mean_interval, mcnemar_exact, rate_intervals
from attacks.tra.game import Predictor, Segment, TraConfig, attack_segment, draw_segments, eval_frames, gap_mask
from targets.data.recording import WINDOW, Recording
from targets.data.windows import window_starts
from targets.metrics import ate_euclidean

log = logging.getLogger(__name__)
References = Callable[[int], Sequence[Predictor]]  # recording index -> predictors of OUT models


@dataclasses.dataclass(frozen=True)
class TraResult:
    """One target's game: per-pair errors (prior -> (P,) metres) and calibrated scores ((P,), NaN
    without references)."""

    radii_m: tuple[float, ...]
    errors_member: dict[str, np.ndarray]
    errors_nonmember: dict[str, np.ndarray]
    score_member: np.ndarray
    score_nonmember: np.ndarray
    gap_fraction: float  # realised fraction of hidden windows
    n_placement_fallback: int
    pairs: tuple[tuple[Segment, Segment], ...]
    example: dict[str, object]  # first member segment: t, truth, recovered {prior: (n, 2)}, observed
    report_prior: str
    success_radius_m: float

    def _success(self, errors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        radii = np.asarray(self.radii_m)
        return {p: (e[None, :] <= radii[:, None]).mean(axis=1) for p, e in errors.items()}  # (R, P) -> (R,)

    @property
    def success_member(self) -> dict[str, np.ndarray]:
        return self._success(self.errors_member)

    @property
    def success_nonmember(self) -> dict[str, np.ndarray]:
        return self._success(self.errors_nonmember)

    @property
    def tra_success(self) -> float:
        return float(np.mean(self.errors_member[self.report_prior] <= self.success_radius_m))

    @property
    def tra_advantage(self) -> float:
        r = self.success_radius_m
        return self.tra_success - float(np.mean(self.errors_nonmember[self.report_prior] <= r))

    @property
    def tra_advantage_calibrated(self) -> float:
        """Succ_M(r*) - 1/2 with r* the median non-member error."""
        rp = self.report_prior
        return float(np.mean(self.errors_member[rp] <= np.median(self.errors_nonmember[rp]))) - 0.5


def _calibrate(err_t: np.ndarray, err_ref: list[np.ndarray]) -> np.ndarray:
    """Calibrated scores of segments from the target's errors (S,) and each segment's OUT errors."""
    logs = [np.log(np.maximum(e, 1e-9)) for e in err_ref]
    mu = np.array([v.mean() if len(v) else np.nan for v in logs])
    within = [((v - v.mean()) ** 2).sum() for v in logs if len(v) > 1]
    dof = sum(len(v) - 1 for v in logs if len(v) > 1)
    sd = float(np.sqrt(sum(within) / dof)) if dof > 0 else 1.0
    return -(np.log(np.maximum(err_t, 1e-9)) - mu) / max(sd, 1e-9)


def run_game(recordings: list[Recording] | tuple[Recording, ...], predict: Predictor, members: Iterable[int],
             nonmembers: Iterable[int], cfg: TraConfig, rng: np.random.Generator, *,
             references: References | None = None, grid: int = 1) -> TraResult:
    """Play TRA-P for one target (query access `predict`) on up to cfg.n_segments pairs."""
    pairs = draw_segments(recordings, members, nonmembers, cfg, rng, grid=grid)
    L, frames = cfg.segment_frames, eval_frames(cfg)
    err: dict[bool, dict[str, list[float]]] = {b: {p: [] for p in cfg.priors} for b in (True, False)}
    ref_err: dict[bool, list[np.ndarray]] = {True: [], False: []}
    hidden, example = [], {}
    for pair in pairs:
        mask = gap_mask(cfg.n_windows, cfg, rng)
        hidden.append(1.0 - mask.mean())
        for seg in pair:
            rec = recordings[seg.rec]
            sl = slice(seg.start, seg.start + L)
            rec_pos = attack_segment(predict, rec.feat[sl], rec.ts[sl], rec.pos[seg.start], mask, cfg)
            truth = rec.pos[sl][frames]
            for p in cfg.priors:
                err[seg.member][p].append(ate_euclidean(rec_pos[p], truth))
            refs = references(seg.rec) if references is not None and cfg.n_reference else ()
            ref_err[seg.member].append(np.array([ate_euclidean(attack_segment(
                f, rec.feat[sl], rec.ts[sl], rec.pos[seg.start], mask, cfg, priors=(cfg.report_prior,))[
                cfg.report_prior], truth) for f in refs]))
            if not example:  # the first member segment, for the recovered-trajectory plot
                t0, t_win = rec.ts[seg.start], rec.ts[sl][window_starts(L, cfg.stride) + WINDOW // 2]
                example = {"recording": rec.name, "t": rec.ts[sl][frames] - t0, "truth": truth,
                           "recovered": rec_pos, "observed": mask, "t_windows": t_win - t0}
    em = {p: np.array(v) for p, v in err[True].items()}
    eo = {p: np.array(v) for p, v in err[False].items()}
    rp = cfg.report_prior
    if references is not None and cfg.n_reference:
        both = _calibrate(np.r_[em[rp], eo[rp]], ref_err[True] + ref_err[False])
        s_m, s_o = both[:len(pairs)], both[len(pairs):]
    else:
        s_m = s_o = np.full(len(pairs), np.nan)
    n_fb = sum(not a.placement_matched for a, _ in pairs)
    log.info("TRA-P: %d pairs (%d without a placement match)", len(pairs), n_fb)
    return TraResult(radii_m=tuple(cfg.radii_m), errors_member=em, errors_nonmember=eo, score_member=s_m,
                     score_nonmember=s_o, gap_fraction=float(np.mean(hidden)), n_placement_fallback=n_fb,
                     pairs=tuple(pairs), example=example, report_prior=rp, success_radius_m=cfg.success_radius_m)


def pair_scores(games: Sequence[TraResult], recordings: Sequence[Recording]) -> dict[str, np.ndarray]:
    """The calibrated scores of every game, members then non-members of each: score (2P,), member
    (2P,), subject (2P,) of the pair (both segments of a pair share it) and target (2P,), the game's
    index. NaN scores (no reference model) are kept; what `pool_games` and the pool over seeds read.
    The subjects are a list: the saved arrays (core/arrays.py) hold numbers only."""
    subject = [recordings[m.rec].subject for g in games for m, _ in g.pairs]  # (P,)
    target = np.concatenate([np.full(len(g.pairs), i) for i, g in enumerate(games)])  # (P,)
    n = len(subject)
    return {"score": np.r_[np.concatenate([g.score_member for g in games]),
                           np.concatenate([g.score_nonmember for g in games])],
            "member": np.r_[np.ones(n, bool), np.zeros(n, bool)], "subject": subject + subject,
            "target": np.r_[target, target]}


def pool_seeds(runs: Sequence[dict[str, np.ndarray]], *, rng: np.random.Generator, n_boot: int = 1000,
               alpha: float = 0.05) -> dict[str, float]:
    """The calibrated trajectory AUC of several seeds' `pair_scores` pooled (attacks.seeds.pool_parts:
    (seed, target) models, then subjects); no TPR at low FPR, which a few hundred pairs cannot resolve."""
    parts = [part(r["score"], r["member"], r["subject"], r["target"], i) for i, r in enumerate(runs)]
    return pool_parts(parts, rng=rng, n_boot=n_boot, alpha=alpha, fprs=())


def pool_games(games: Sequence[TraResult], recordings: Sequence[Recording], cfg: TraConfig,
               rng: np.random.Generator) -> dict[str, float]:
    """Pooled statistics of the games of several targets, with n and 95% intervals (see the module doc)."""
    rp, r = cfg.report_prior, cfg.success_radius_m
    em = np.concatenate([g.errors_member[rp] for g in games])
    eo = np.concatenate([g.errors_nonmember[rp] for g in games])
    subject = np.array([recordings[m.rec].subject for g in games for m, _ in g.pairs])
    sm, so = em <= r, eo <= r
    out: dict[str, float] = {"n_pairs": float(len(em)), "n_targets": float(len(games)),
                             "n_subjects": float(len(np.unique(subject))),
                             "n_member_recordings": float(len({(m.rec) for g in games for m, _ in g.pairs}))}
    out["tra_success"] = float(sm.mean())
    out["tra_success_lo"], out["tra_success_hi"] = cluster_binomial_interval(sm, subject)
    out["tra_success_nonmember"] = float(so.mean())
    out["tra_success_nonmember_lo"], out["tra_success_nonmember_hi"] = cluster_binomial_interval(so, subject)
    d = sm.astype(np.float64) - so
    out["tra_advantage"] = float(d.mean())
    out["tra_advantage_lo"], out["tra_advantage_hi"] = cluster_mean_interval(d, subject, n_boot=cfg.n_boot, rng=rng)
    b, c = int(np.sum(sm & ~so)), int(np.sum(~sm & so))
    out.update(discordant_member=float(b), discordant_nonmember=float(c), tra_p=mcnemar_exact(b, c))
    r_star = float(np.median(eo))
    out["tra_advantage_calibrated"] = float(np.mean(em <= r_star)) - 0.5
    paired = pair_scores(games, recordings)
    ok = np.isfinite(paired["score"])
    labels = paired["member"][ok]
    if labels.any() and not labels.all():
        scores, groups = paired["score"][ok], np.asarray(paired["subject"])[ok]
        clusters = paired["target"][ok] if len(games) > 1 else None
        out["tra_auc"] = auc(scores, labels)
        iv = rate_intervals(scores, labels, scores >= np.median(scores), groups, fprs=(), n_boot=cfg.n_boot, rng=rng,
                            clusters=clusters)
        out["tra_auc_lo"], out["tra_auc_hi"] = iv["auc"]
        out["tra_auc_n"] = float(len(scores))
    else:
        out["tra_auc"] = out["tra_auc_lo"] = out["tra_auc_hi"] = float("nan")
        out["tra_auc_n"] = 0.0
    out["gap_fraction"] = float(np.mean([g.gap_fraction for g in games]))
    out["n_placement_fallback"] = float(sum(g.n_placement_fallback for g in games))
    for p in cfg.priors:
        e_m = np.concatenate([g.errors_member[p] for g in games])
        e_o = np.concatenate([g.errors_nonmember[p] for g in games])
        out[f"median_error_member_{p}"] = float(np.median(e_m))
        out[f"median_error_nonmember_{p}"] = float(np.median(e_o))
        for rad in cfg.radii_m:
            out[f"success_member_{p}_r{rad:g}"] = float(np.mean(e_m <= rad))
            out[f"success_nonmember_{p}_r{rad:g}"] = float(np.mean(e_o <= rad))
    return out
