"""Time of the weighted recording bootstrap (`attacks.stats.rate_intervals`) relative to the plain
one (concatenate the drawn recordings' units, recompute AUC, success and TPRs), same run, same
resamples.

    python bench/bootstrap.py                     # default-sized: 6 targets x 108 recordings x 210 windows
    python bench/bootstrap.py --units 650 --json  # recording level

Both compute the same intervals (tests/test_stats.py checks equality); the plain one sorts every
resample, the weighted one reuses one sort. A ratio below 1.0 means the weighted one is faster.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from attacks.stats import auc, balanced_accuracy_of, rate_intervals, tpr_at_fpr  # noqa: E402


def plain(s: np.ndarray, y: np.ndarray, pred: np.ndarray, g: np.ndarray, n_boot: int,
          rng: np.random.Generator) -> np.ndarray:
    ids = np.unique(g)
    members = [np.flatnonzero(g == i) for i in ids]
    out = []
    for _ in range(n_boot):
        idx = np.concatenate([members[j] for j in rng.integers(0, ids.size, size=ids.size)])
        out.append([auc(s[idx], y[idx]), balanced_accuracy_of(pred[idx], y[idx]),
                    tpr_at_fpr(s[idx], y[idx], 0.01)["tpr"], tpr_at_fpr(s[idx], y[idx], 0.001)["tpr"]])
    return np.quantile(np.array(out), [0.025, 0.975], axis=0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--units", type=int, default=6 * 108 * 210, help="pooled scores")
    p.add_argument("--recordings", type=int, default=108)
    p.add_argument("--n-boot", type=int, default=200)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    g = rng.integers(0, args.recordings, size=args.units)
    y = (g % 2 == 0) ^ (rng.random(args.units) < 0.5) if args.units > args.recordings else g % 2 == 0
    s = rng.normal(size=args.units) + 0.3 * y
    pred = s > 0.15
    t0 = time.perf_counter()
    slow = plain(s, y, pred, g, args.n_boot, np.random.default_rng(1))
    t_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast = rate_intervals(s, y, pred, g, fprs=(0.01, 0.001), n_boot=args.n_boot, rng=np.random.default_rng(1))
    t_fast = time.perf_counter() - t0
    same = np.allclose([fast[k][0] for k in ("auc", "success", "tpr_at_0.01", "tpr_at_0.001")], slow[0])
    res = {"units": args.units, "recordings": args.recordings, "n_boot": args.n_boot, "plain_s": t_plain,
           "weighted_s": t_fast, "ratio": t_fast / t_plain, "same_intervals": bool(same)}
    print(json.dumps(res) if args.json else
          f"{args.units} units, {args.n_boot} resamples: plain {t_plain:.2f} s, weighted {t_fast:.2f} s, "
          f"ratio {t_fast / t_plain:.3f}, same intervals: {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
