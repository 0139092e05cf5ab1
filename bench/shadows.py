"""Time of training K models in the bank relative to K times the time of one model, same run.

    python bench/shadows.py                  # smoke-sized data, K = 4, defense none
    python bench/shadows.py --profile default --k 4 --defense dpsgd --json

The baseline is one model trained the ordinary way (one process, torch's default threads, by
`targets.train.train_model` directly: the bank itself trains every model on one thread); the bank
then trains K models with `--workers` processes of one thread each (attacks/bank.py). A ratio
below 1.0 means the bank uses the machine better than training the models one after another.
Caching is off for both, so nothing is loaded instead of trained.

`--floor` also trains one model on one thread, the work each bank worker does: one-thread time /
(workers x baseline) is the ratio a pool of `--workers` processes would reach if they shared the
machine perfectly (no start-up, no memory contention), the floor of this design. It is timed
last, after the process has warmed up, so on tiny profiles (smoke) it reads too low; use default.

`--warm` trains the bank a second time on the same backend, whose pool is then already running:
a run's first bank pays the workers' start-up, and every later bank of the run (the next job's)
gets the warm pool (core/backends/local.py). Both ratios are printed.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from attacks.bank import BankConfig, Recipe, model_seed, train_bank  # noqa: E402
from core.backends import BackendConfig, build_backend  # noqa: E402
from core.cache import Cache  # noqa: E402
from core.seeds import np_rng  # noqa: E402
from core.tuning import tune_process  # noqa: E402
from pipeline.config import AuditConfig, load_profile  # noqa: E402
from targets.data.sources import load_recordings  # noqa: E402
from targets.data.splits import make_splits  # noqa: E402
from targets.data.windows import build_windows  # noqa: E402
from targets.train import train_model  # noqa: E402


def main() -> int:
    tune_process()  # as the CLI does (core/tuning.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default="smoke")
    p.add_argument("--k", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--defense", default="none")
    p.add_argument("--epochs", type=int, default=None, help="override train.epochs")
    p.add_argument("--floor", action="store_true", help="also time one model on one thread (the pool's floor)")
    p.add_argument("--warm", action="store_true", help="train the bank again on the pool the first bank started")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    cfg = AuditConfig.from_dict(load_profile(args.profile))
    if args.epochs:
        cfg = cfg.with_overrides([f"train.epochs={args.epochs}"])
    windows = build_windows(load_recordings(cfg.data, seed=0), stride=cfg.data.stride)
    splits = make_splits(windows.recordings, n_models=args.k, cfg=cfg.split, rng=np_rng(0, "splits"))
    val_idx = windows.windows_of(splits.val)[:: 10]
    recipe = Recipe(model_cfg=cfg.model, train_cfg=cfg.train, defense=cfg.defense_spec(args.defense), eps=1.0,
                    delta=1e-5, seed=0)
    one_split = make_splits(windows.recordings, n_models=2, cfg=cfg.split, rng=np_rng(0, "splits"))

    def one_model_s() -> float:
        """Seconds per model of two trained one after another in this process, on its threads."""
        start = time.perf_counter()
        for i in range(2):
            train_model(model_cfg=recipe.model_cfg, train_cfg=recipe.train_cfg, windows=windows,
                        train_idx=windows.windows_of(one_split.members(i)), val_idx=val_idx,
                        defense_factory=recipe.build_defense, eps=recipe.eps, delta=recipe.delta,
                        seed=model_seed(recipe.seed, i), cache=Cache(None))
        return (time.perf_counter() - start) / 2

    def bank_s() -> float:
        start = time.perf_counter()
        train_bank(recipe, windows, splits, val_idx, cfg=BankConfig(n_models=args.k, workers=args.workers),
                   cache=Cache(None), backend=backend)
        return time.perf_counter() - start

    t_one = one_model_s()
    backend = build_backend(BackendConfig())  # the run's backend: its pool outlives one bank
    t_bank = bank_s()
    ratio = t_bank / (args.k * t_one)
    out = {"ratio": ratio, "t_one_s": t_one, "t_bank_s": t_bank, "k": args.k}
    if args.warm:
        out["t_bank_warm_s"] = bank_s()
        out["ratio_warm"] = out["t_bank_warm_s"] / (args.k * t_one)
    backend.close()
    if args.floor:
        torch.set_num_threads(1)  # last: it also leaves MKL's dynamic threading off (core/backends/base.py)
        out["t_one_1thread_s"] = one_model_s()
        out["floor"] = out["t_one_1thread_s"] / (args.workers * t_one)
    if args.json:
        print(json.dumps(out))
    else:
        floor = (f"; one thread {out['t_one_1thread_s']:.1f} s per model, floor {out['floor']:.2f}"
                 if args.floor else "")
        warm = (f"; again on the warm pool {out['t_bank_warm_s']:.1f} s, ratio {out['ratio_warm']:.2f}"
                if args.warm else "")
        print(f"one model {t_one:.1f} s; {args.k} models with {args.workers} workers {t_bank:.1f} s; "
              f"ratio {ratio:.2f} (target < 1.0){warm}{floor}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
