"""What the `paper` profile would cost: the `alpha` model's training-step time per defense on this
machine, the profile's plan (windows, steps, models per row), and the training cost of one row and
of a whole table, measured on the CPU and estimated for a GPU.

    python bench/paper_cost.py                       # every built-in defense, batch 16 measured
    python bench/paper_cost.py --defenses none,gani --batch 8 --json

The step time is measured at `--batch` examples and scaled linearly to the profile's batch size
(every defense's step is linear in the batch: per-sample gradients, clipping, the batch's SVD
inputs). The GPU estimate divides the step's floating-point operations (counted by
`torch.utils.flop_counter` for the `none` step, times each defense's measured CPU ratio to `none`)
by an assumed sustained fp32 throughput (`--gpu-tflops`, default 20: about a third of an H100's fp32
peak). It is an estimate with a stated assumption, not a measurement; the attacks' and audits'
time is not included (a kept folder's `run/time_*_s` rows show their share of a row).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.step_time import time_steps  # noqa: E402
from core.seeds import np_rng  # noqa: E402
from core.tuning import tune_process  # noqa: E402
from defenses import BUILTIN  # noqa: E402
from pipeline.config import AuditConfig, load_profile  # noqa: E402
from targets.data.splits import make_splits  # noqa: E402
from targets.data.windows import window_starts  # noqa: E402
from targets.grads import per_example_loss  # noqa: E402
from targets.model import build_model, count_parameters  # noqa: E402
from targets.train import make_plan  # noqa: E402


def plan_of(cfg: AuditConfig) -> dict[str, float]:
    """Windows and steps of the profile's target, from its recordings' lengths (no data generated)."""
    syn = cfg.data.synthetic
    n_rec = syn.n_subjects * syn.recordings_per_subject
    per_rec = len(window_starts(int(syn.duration_s * 200), cfg.data.stride))  # 200 Hz
    subjects = [type("R", (), {"subject": f"s{i // syn.recordings_per_subject}"})() for i in range(n_rec)]
    splits = make_splits(subjects, n_models=cfg.bank.n_models, cfg=cfg.split, rng=np_rng(cfg.run.seed, "splits"))
    n_train = len(splits.members(0)) * per_rec
    steps = make_plan(cfg.train, n_train=n_train, eps=None, delta=cfg.run.delta).steps
    return {"recordings": n_rec, "windows_per_recording": per_rec, "train_windows": n_train, "steps": steps}


def step_flops(cfg: AuditConfig, batch: int) -> float:
    """Floating-point operations of one forward and backward pass at `batch` examples."""
    model = build_model(cfg.model, generator=torch.Generator().manual_seed(0))
    x, y = torch.randn(batch, 6, 200), torch.randn(batch, 2)
    with FlopCounterMode(display=False) as counter:
        per_example_loss(model(x), y).mean().backward()
    return float(counter.get_total_flops())


def main() -> int:
    tune_process()  # as the CLI does (core/tuning.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--profile", default="paper")
    p.add_argument("--defenses", default=",".join(BUILTIN))
    p.add_argument("--batch", type=int, default=16, help="examples per measured step (scaled to the profile's)")
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--gpu-tflops", type=float, default=20.0, help="assumed sustained fp32 TFLOP/s of one GPU")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    cfg = AuditConfig.from_dict(load_profile(args.profile))
    names = [n.strip() for n in args.defenses.split(",") if n.strip()]
    gen = torch.Generator().manual_seed(1)
    x, y = torch.randn(args.batch, 6, 200, generator=gen), torch.randn(args.batch, 2, generator=gen)
    scale = cfg.train.batch_size / args.batch
    cpu = {n: time_steps(cfg, n, x, y, args.steps) * scale for n in names}  # seconds per profile step
    plan = plan_of(cfg)
    models_per_row = cfg.bank.n_models + 1  # the bank and the one-run audit's model
    flops = step_flops(cfg, cfg.train.batch_size)
    base = cpu.get("none", min(cpu.values()))
    rows = {}
    for n in names:
        train_s = cpu[n] * plan["steps"] * models_per_row
        gpu_s = flops * (cpu[n] / base) / (args.gpu_tflops * 1e12) * plan["steps"] * models_per_row
        rows[n] = {"cpu_s_per_step": cpu[n], "ratio_to_none": cpu[n] / base, "cpu_hours_per_row": train_s / 3600,
                   "gpu_hours_per_row_est": gpu_s / 3600}
    total_cpu = float(np.sum([r["cpu_hours_per_row"] for r in rows.values()]))
    total_gpu = float(np.sum([r["gpu_hours_per_row_est"] for r in rows.values()]))
    out = {"model": cfg.model.variant, "n_params": count_parameters(build_model(cfg.model, generator=gen)),
           "batch": cfg.train.batch_size, "measured_batch": args.batch, "threads": torch.get_num_threads(),
           "plan": plan, "models_per_row": models_per_row, "flops_per_step": flops, "gpu_tflops": args.gpu_tflops,
           "rows": rows, "table_cpu_hours": total_cpu, "table_gpu_hours_est": total_gpu}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{cfg.model.variant}: {out['n_params']} parameters, batch {cfg.train.batch_size} (measured at "
          f"{args.batch}, {out['threads']} threads); {plan['train_windows']} training windows, {plan['steps']} steps, "
          f"{models_per_row} models per row; {flops / 1e9:.1f} GFLOP per none step")
    print(f"{'defense':<12} {'s/step CPU':>10} {'ratio':>6} {'CPU h/row':>10} {'GPU h/row (est.)':>17}")
    for n, r in rows.items():
        print(f"{n:<12} {r['cpu_s_per_step']:10.2f} {r['ratio_to_none']:6.2f} {r['cpu_hours_per_row']:10.0f} "
              f"{r['gpu_hours_per_row_est']:17.1f}")
    print(f"training of {len(rows)} rows: {total_cpu:.0f} CPU hours here; about {total_gpu:.0f} GPU hours at "
          f"{args.gpu_tflops:g} TFLOP/s sustained (divide by a cluster's GPUs: rows and bank models are independent)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
