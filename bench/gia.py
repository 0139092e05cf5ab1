"""Gradient-inversion throughput: problems solved one by one against stacked (vmapped) problems, in
one process and spread over worker processes, same run, same problems.

    python bench/gia.py                       # 64 problems at B = 1, 30 steps, the default's pico model
    python bench/gia.py --row none --cache runs/cache   # also time the whole GIA family of one default row

The first part times `invertgrad` on `--problems` released updates of an untrained pico model:
`--sequential` of them solved alone (`run`), all of them stacked (`run_batch`), and two halves as
two jobs in two processes (`attacks.gia.run._run_jobs`). It prints milliseconds per problem-step and
the ratios to the sequential loop (below 1.0 = faster). `--row` trains or loads the `default` bank of
one defense (through --cache) and times `attacks.gia.run.run_family` on it: the GIA time of one row.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from attacks.gia.base import observe  # noqa: E402
from attacks.gia.invertgrad import InvertGrad, InvertGradConfig  # noqa: E402
from attacks.gia.run import _pack, _run_jobs  # noqa: E402
from core.tuning import tune_process  # noqa: E402
from defenses import DefenseSpec, build_defense  # noqa: E402
from defenses.base import TrainingPlan  # noqa: E402
from targets.model import ModelConfig, build_model  # noqa: E402


def problems(n: int) -> list:
    model = build_model(ModelConfig(variant="pico"), generator=torch.Generator().manual_seed(0))
    model.train()
    plan = TrainingPlan(dataset_size=6400, batch_size=64, steps=100, eps=None, delta=1e-5)
    defense = build_defense("none", {}, plan)
    g = torch.Generator().manual_seed(1)
    out = []
    for _ in range(n):
        x = torch.randn(1, 6, 200, generator=g)
        x[:, 5] += 9.81
        obs, _ = observe(model, defense, x, 0.5 * torch.randn(1, 2, generator=g), generator=g)
        out.append(obs)
    return out


def time_row(defense: str, cache: str) -> float:
    from attacks.bank import Bank, train_bank
    from attacks.gia.run import run_family
    from core.cache import Cache
    from core.seeds import np_rng
    from pipeline.job import recipe_of
    from pipeline.run import build_config
    from targets.data.sources import load_recordings
    from targets.data.splits import make_splits
    from targets.data.windows import build_windows

    cfg = build_config("default", {"run": {"defenses": [defense]}}, [])
    windows = build_windows(load_recordings(cfg.data, seed=cfg.run.seed), stride=cfg.data.stride)
    splits = make_splits(windows.recordings, n_models=cfg.bank.n_models, cfg=cfg.split,
                         rng=np_rng(cfg.run.seed, "splits"))
    val_idx = windows.windows_of(splits.val)
    val_idx = val_idx[:: max(1, len(val_idx) // cfg.run.max_val_windows)]
    eps = None if defense == "none" else cfg.run.eps[0]
    recipe = recipe_of(cfg, defense, eps, cfg.run.seed)
    store = Cache(cache)
    models = train_bank(recipe, windows, splits, val_idx, cfg=cfg.bank, cache=store)
    bank = Bank(recipe=recipe, windows=windows, splits=splits, val_idx=val_idx, models=models, cache=store)
    t0 = time.perf_counter()
    run_family(bank, cfg.gia)
    return time.perf_counter() - t0


def main() -> int:
    tune_process()  # as the CLI does (core/tuning.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--problems", type=int, default=64)
    p.add_argument("--sequential", type=int, default=8, help="problems solved alone (the per-problem baseline)")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--row", help="also time the GIA family of this defense's default row")
    p.add_argument("--cache", default="runs/cache")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(2)
    obs = problems(args.problems)
    settings = {"steps": args.steps, "restarts": 1}
    attack = InvertGrad(InvertGradConfig(**settings))
    gens = [torch.Generator().manual_seed(k) for k in range(args.problems)]
    t0 = time.perf_counter()
    for o, g in zip(obs[:args.sequential], gens, strict=False):
        attack.run(o, generator=g)
    seq = (time.perf_counter() - t0) / (args.sequential * args.steps)
    t0 = time.perf_counter()
    attack.run_batch(obs, generators=gens)
    stacked = (time.perf_counter() - t0) / (args.problems * args.steps)
    half = args.problems // 2
    jobs = [("invertgrad", settings, _pack(part), list(range(len(part)))) for part in (obs[:half], obs[half:])]
    t0 = time.perf_counter()
    _run_jobs(jobs, 2, DefenseSpec.builtin("none"))
    workers = (time.perf_counter() - t0) / (args.problems * args.steps)
    res = {"problems": args.problems, "steps": args.steps, "sequential_ms": 1e3 * seq, "stacked_ms": 1e3 * stacked,
           "stacked_2_workers_ms": 1e3 * workers, "ratio_stacked": stacked / seq, "ratio_workers": workers / seq}
    if args.row:
        res["row"], res["row_gia_s"] = args.row, time_row(args.row, args.cache)
    if args.json:
        print(json.dumps(res))
    else:
        row = f"; GIA of the default {args.row} row: {res['row_gia_s']:.0f} s" if args.row else ""
        print(f"ms per problem-step: sequential {res['sequential_ms']:.1f}, stacked x{args.problems} "
              f"{res['stacked_ms']:.2f} (ratio {res['ratio_stacked']:.3f}), two workers "
              f"{res['stacked_2_workers_ms']:.2f} (ratio {res['ratio_workers']:.3f}){row}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
