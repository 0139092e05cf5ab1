"""Step-audit time: the closed-form game (`Defense.release_samples`) against replaying `release`.

    python bench/step_audit.py                       # dpsgd, the default profile, 10^5 trials
    python bench/step_audit.py --defense gani --trials 1000000
    python bench/step_audit.py --json

The model, the batch size and the per-sample gradient pool (256 windows) are the profile's; the
weights are the initial ones (the cost of a release does not depend on training). In the same run
it times the fast path for `--trials` evaluation draws plus the pilot (a tenth), and the replay path
for `--replays` draws, and reports the replay time extrapolated to the same number of draws and the
ratio. Target (issue "Audits with power"): 10^5 trials for one defense on `default` in at most
2 minutes on 2 cores, the pool's per-sample gradients included.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from attacks.audit.step import StepAuditConfig, audit_step  # noqa: E402
from core.tuning import tune_process  # noqa: E402
from defenses import TrainingPlan, build_defense  # noqa: E402
from pipeline.config import AuditConfig, load_profile  # noqa: E402
from targets.data.sources import load_recordings  # noqa: E402
from targets.data.windows import build_windows  # noqa: E402
from targets.grads import per_sample_gradients  # noqa: E402
from targets.model import build_model  # noqa: E402


def main() -> int:
    tune_process()  # as the CLI does (core/tuning.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default="default")
    p.add_argument("--defense", default="dpsgd")
    p.add_argument("--trials", type=int, default=100_000)
    p.add_argument("--replays", type=int, default=400)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    cfg = AuditConfig.from_dict(load_profile(args.profile))
    start = time.perf_counter()
    windows = build_windows(load_recordings(cfg.data, seed=0), stride=cfg.data.stride)
    idx = np.random.default_rng(0).choice(len(windows), size=cfg.audit.pool, replace=False)
    x, y = windows.batch(np.sort(idx))
    model = build_model(cfg.model, generator=torch.Generator().manual_seed(0))
    model.eval()
    _, pool = per_sample_gradients(model, x, y, None)
    setup_s = time.perf_counter() - start
    plan = TrainingPlan(dataset_size=10_000, batch_size=cfg.train.batch_size, steps=1_000, eps=1.0, delta=1e-5)
    defense = build_defense(args.defense, cfg.defense_config(args.defense).to_dict(), plan)
    pilot = max(args.trials // 10, 4)

    def timed(config: StepAuditConfig) -> tuple[float, float]:
        t0 = time.perf_counter()
        res = audit_step(defense, pool, config=config, generator=torch.Generator().manual_seed(1))
        return time.perf_counter() - t0, res.eps_lb

    fast_s, fast_eps = timed(StepAuditConfig(n_trials=args.trials, pilot_trials=pilot))
    slow_config = StepAuditConfig(n_trials=args.replays, pilot_trials=4, slow_trials=args.replays, fast=False)
    slow_s, _ = timed(slow_config)
    slow_per_draw = slow_s / (args.replays + 4)
    slow_equiv = slow_per_draw * (args.trials + pilot)
    out = {"defense": args.defense, "profile": args.profile, "trials": args.trials, "pilot": pilot,
           "pool_gradients_s": setup_s, "fast_s": fast_s, "fast_eps_lb": fast_eps,
           "replay_s_per_draw": slow_per_draw, "replay_s_same_draws": slow_equiv,
           "speedup": slow_equiv / fast_s, "total_fast_s": setup_s + fast_s}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{args.defense} on {args.profile}: {args.trials} + {pilot} pilot draws")
        print(f"  per-sample gradients of the {cfg.audit.pool}-window pool: {setup_s:.1f} s")
        print(f"  closed form: {fast_s:.2f} s (eps_lb {fast_eps:.3f})")
        print(f"  replay: {slow_per_draw * 1e3:.2f} ms per draw -> {slow_equiv:.0f} s for the same draws")
        print(f"  ratio replay / closed form: {out['speedup']:.0f}x; total with the pool: {out['total_fast_s']:.1f} s "
              "(target <= 120 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
