"""Membership inference against the size of the attacker's bank: recording-level AUC at K = 8, 16, 32.

    python bench/mia_bank_size.py --cache CACHE                      # `default`, defense none
    python bench/mia_bank_size.py --cache CACHE --k 8,16,32 --out bench/results/mia_bank_size.json

One bank of max(K) models is trained (or read from `--cache`) under the `default` profile with
`bank.n_models = max(K)`, so every recording trains exactly half of its models. For each K the
first K models are the bank: the same first `mia.loo_targets` targets (model 0 first) are scored
every time, and only the number of reference models changes. The first K rows of a balanced keep
matrix are not exactly balanced; the references' balancing (attacks/mia/base.py) evens out each
example's IN and OUT references, as it does in every run. Every configured attack is evaluated at
each K with the run's own code (`attacks.mia.run.run_mia`, headline fixed to `--headline`, so the
curve is one attack's); each point is printed with its n and two-level 95 % interval and written
to `--out` as JSON. Where the curve flattens is the bank size beyond which more models no longer
buy the attacker power (the knee the `default` profile's `bank.n_models` is set from).

Training max(K) models costs about max(K) x the time of one: 32 `default` models take about 20
minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from attacks.bank import Bank, BankSignals, compute_signals, train_bank  # noqa: E402
from attacks.mia.run import run_mia  # noqa: E402
from core.cache import Cache  # noqa: E402
from core.seeds import np_rng  # noqa: E402
from core.tuning import tune_process  # noqa: E402
from pipeline.job import recipe_of  # noqa: E402
from pipeline.run import build_config  # noqa: E402
from targets.data.sources import load_recordings  # noqa: E402
from targets.data.splits import make_splits  # noqa: E402
from targets.data.windows import build_windows  # noqa: E402


def first_k(signals: BankSignals, k: int) -> BankSignals:
    """The signals of the bank's first k models (rows), same examples."""
    def rows(x: np.ndarray | None) -> np.ndarray | None:
        return None if x is None else x[:k]

    return dataclasses.replace(signals, loss=signals.loss[:k], resid=signals.resid[:k], keep=signals.keep[:k],
                               aug_loss=rows(signals.aug_loss), pop_loss=rows(signals.pop_loss),
                               pop_aug_loss=rows(signals.pop_aug_loss))


def curve(defense: str, ks: list[int], headline: str, cache: str, profile: str = "default") -> list[dict]:
    """Per K, every attack's pooled recording-level numbers on the first K models of one bank."""
    cfg = build_config(profile, {"run": {"defenses": [defense]}, "bank": {"n_models": max(ks)},
                                 "mia": {"headline": headline}}, [])
    seed = cfg.run.seed
    windows = build_windows(load_recordings(cfg.data, seed=seed), stride=cfg.data.stride)
    splits = make_splits(windows.recordings, n_models=cfg.bank.n_models, cfg=cfg.split, rng=np_rng(seed, "splits"))
    val_idx = windows.windows_of(splits.val)
    val_idx = val_idx[:: max(1, len(val_idx) // cfg.run.max_val_windows)]
    eps = None if defense == "none" else cfg.run.eps[0]
    store = Cache(cache)
    recipe = recipe_of(cfg, defense, eps, seed)
    t0 = time.perf_counter()
    models = train_bank(recipe, windows, splits, val_idx, cfg=cfg.bank, cache=store)
    bank = Bank(recipe=recipe, windows=windows, splits=splits, val_idx=val_idx, models=models, cache=store)
    signals = compute_signals(bank.models, windows, splits, cache=store, key=bank.key, n_queries=cfg.mia.queries,
                              population=cfg.mia.population)
    train_s = time.perf_counter() - t0
    out = []
    for k in ks:
        t1 = time.perf_counter()
        result = run_mia(first_k(signals, k), cfg.mia, seed=seed)
        for (attack, scope, level), nums in result.numbers.items():
            if scope == "pooled" and level == "recording":
                out.append({"defense": defense, "k": k, "attack": attack, "headline": attack == result.best,
                            **{key: nums[key] for key in ("auc", "auc_lo", "auc_hi", "auc_target_min",
                                                          "auc_target_max", "tpr_1pct", "tpr_1pct_lo",
                                                          "tpr_1pct_hi", "n_nonmembers", "n_targets")},
                            "mia_s": time.perf_counter() - t1, "bank_s": train_s,
                            "models_from_cache": int(sum(m.from_cache for m in models))})
    return out


def main() -> int:
    tune_process()  # as the CLI does (core/tuning.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--defense", default="none")
    p.add_argument("--k", default="8,16,32", help="bank sizes, comma-separated")
    p.add_argument("--headline", default="rmia", help="the attack whose curve is the headline")
    p.add_argument("--profile", default="default")
    p.add_argument("--cache", required=True, help="cache folder: the trained bank is reused from there")
    p.add_argument("--out", default="bench/results/mia_bank_size.json")
    args = p.parse_args()
    ks = sorted({int(k) for k in args.k.split(",")})
    points = curve(args.defense, ks, args.headline, args.cache, args.profile)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"command": " ".join(sys.argv), "points": points}, indent=1))
    tmp.replace(out)
    print(f"{'K':>3} {'attack':<9} {'AUC [95 %]':<22} {'per target':<13} {'TPR@1% [95 %]':<22} n")
    for r in points:
        mark = "*" if r["headline"] else " "
        print(f"{r['k']:>3} {r['attack']:<8}{mark} {r['auc']:.3f} [{r['auc_lo']:.3f}, {r['auc_hi']:.3f}]"
              f"  {r['auc_target_min']:.2f}-{r['auc_target_max']:.2f}"
              f"  {100 * r['tpr_1pct']:5.1f} [{100 * r['tpr_1pct_lo']:.1f}, {100 * r['tpr_1pct_hi']:.1f}]"
              f"  {r['n_nonmembers']:.0f} non-member scores, {r['n_targets']:.0f} targets")
    print(f"bank: {points[0]['bank_s']:.0f} s ({points[0]['models_from_cache']} models from the cache); "
          f"written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
