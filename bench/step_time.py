"""Training-step time of every defense relative to `none`, same model and batch, same run.

    python bench/step_time.py            # a table of ratios
    python bench/step_time.py --json     # {"dpsgd": r, ...}
    python bench/step_time.py --threads 2  # torch threads (default 1: each bank model trains on one)

The model and batch size are the `default` profile's (or --profile). Each round times every
defense's steps back to back in a shuffled order, and the reported ratio is the median over rounds
of (defense time / none time), which cancels slow drifts of a shared machine. Targets (docs/architecture.md
section 5): dpsgd <= 1.5, adaclip <= 2.0, gani and directional <= 1.3.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.tuning import tune_process  # noqa: E402
from defenses import DEFENSES, TrainingPlan, build_defense  # noqa: E402
from pipeline.config import AuditConfig, load_profile  # noqa: E402
from targets.model import build_model, count_parameters  # noqa: E402
from targets.train import train_step  # noqa: E402

TARGETS = {"dpsgd": 1.5, "adaclip": 2.0, "gani": 1.3, "directional": 1.3}


def time_steps(cfg: AuditConfig, name: str, x: torch.Tensor, y: torch.Tensor, steps: int) -> float:
    """Seconds per step of `steps` training steps under defense `name` (after one warm-up step)."""
    gen = torch.Generator().manual_seed(0)
    model = build_model(cfg.model, generator=gen)
    plan = TrainingPlan(dataset_size=20 * len(x), batch_size=len(x), steps=1000, eps=1.0, delta=1e-5)
    defense = build_defense(name, cfg.defense_config(name).to_dict(), plan)
    opt = torch.optim.SGD(model.parameters(), lr=cfg.train.lr, momentum=cfg.train.momentum)
    u = torch.rand(len(x), model.n_drop, generator=gen)
    train_step(model, defense, opt, x, y, u, generator=gen)
    start = time.perf_counter()
    for _ in range(steps):
        train_step(model, defense, opt, x, y, u, generator=gen)
    return (time.perf_counter() - start) / steps


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default="default")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--json", action="store_true")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads; 1 (default) is what every bank model, the target included, trains on")
    p.add_argument("--untuned", action="store_true",
                   help="leave the process as it starts (the CLI tunes it: core/tuning.py)")
    args = p.parse_args()
    tuned = False if args.untuned else all(tune_process().values())
    if torch.get_num_threads() != args.threads:  # setting it also turns MKL's dynamic threading off
        torch.set_num_threads(args.threads)
    cfg = AuditConfig.from_dict(load_profile(args.profile))
    gen = torch.Generator().manual_seed(1)
    b = cfg.train.batch_size
    x, y = torch.randn(b, 6, 200, generator=gen), torch.randn(b, 2, generator=gen)
    names = list(DEFENSES)
    ratios: dict[str, list[float]] = {n: [] for n in names if n != "none"}
    seconds: dict[str, list[float]] = {n: [] for n in names}
    for r in range(args.rounds):
        order = names[r % len(names):] + names[: r % len(names)]
        t = {n: time_steps(cfg, n, x, y, args.steps) for n in order}
        for n in names:
            seconds[n].append(t[n])
        for n in ratios:
            ratios[n].append(t[n] / t["none"])
    med = {n: statistics.median(v) for n, v in ratios.items()}
    if args.json:
        print(json.dumps({n: round(v, 3) for n, v in med.items()}))
        return 0
    n_params = count_parameters(build_model(cfg.model, generator=torch.Generator()))
    print(f"model {cfg.model.variant} ({n_params} parameters), batch {b}, torch threads "
          f"{torch.get_num_threads()}, {args.rounds} rounds x {args.steps} steps, "
          f"process {'tuned' if tuned else 'untuned'}")
    print(f"{'defense':<12} {'ms/step':>8} {'ratio':>6} {'target':>7}")
    for n in names:
        ms = 1e3 * statistics.median(seconds[n])
        ratio = "1.00" if n == "none" else f"{med[n]:.2f}"
        target = f"<= {TARGETS[n]:.1f}" if n in TARGETS else ""
        print(f"{n:<12} {ms:8.1f} {ratio:>6} {target:>7}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
