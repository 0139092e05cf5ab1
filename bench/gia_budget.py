"""GIA budget sweep: success of the gradient-inversion attack against its optimisation budget
(steps x restarts), at B = 1 and at B = 4, so that `gia.attack_settings` can be set where success
stops rising.

    python bench/gia_budget.py                 # 16 windows, steps 100..3000 x restarts 1,2,4, none + directional
    python bench/gia_budget.py --steps 100,300,1000,3000 --restarts 1,2,4 --defenses none,directional
    python bench/gia_budget.py --quick         # 2 windows (4 at B = 4), steps 10,40, restarts 1,2, none

What runs: the target of the `default` profile (its model 0, trained or loaded through --cache; the
GIA family needs nothing else of the bank) at each checkpoint the family attacks (`CHECKPOINTS`),
with the family's released-update construction (`attacks.gia.run._weights` + `attacks.gia.base.observe`),
the library's attack (`invertgrad` by default, `--attack headline` for the family's headline of the
defense's kind of release: `adaptive` for a low-rank release such as `directional`) and its scoring
(`score_setting`: Hungarian matching within a batch for B > 1, RS >= threshold and top-1
identification among distractors = success). `--windows` windows per checkpoint are attacked at
B = 1 and `--multi-windows` at B = 4, drawn as the family draws (distinct recordings first).

How it is computed: the step schedule (lr decay at fractions of `steps`) depends on the total step
count, so every step count is a separate run. Restarts are independent problems, so one run with
max(restarts) restarts serves every r: restart j of a library run with generator g starts from the
j-th draw of g, so each (window, restart) is solved as its own one-restart problem from a generator
advanced by j draws, and the best of the first r by final objective is what `restarts = r` returns
(up to float reduction order; a check against a direct r = 2 run is printed and stored). Seconds:
the measured run time x r / max(restarts) (the stacked cost is linear in problems), summed over
checkpoints: wall time on this machine under whatever else runs on it.

How to read it: one row per (defense, B, steps, restarts), checkpoints pooled as the headline pools
them; success with its n and a 95% Clopper-Pearson interval (plain binomial over windows), mean RS.
Choose the smallest budget past which success stays inside the intervals of the larger budgets.

Departures from Geiping et al. 2020 ("Inverting Gradients"): those of attacks/gia/invertgrad.py
(normalized 1-D candidates, TV-1D, gravity prior, input-layer and feature terms, closed-form labels
at B = 1, joint labels at B > 1); the paper used 24k (CIFAR) / 8 restarts, here at most
max(--steps) x max(--restarts), and success is the RS + identification criterion, not PSNR.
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

from attacks.bank import _train_one  # noqa: E402
from attacks.gia.base import Observation, observe  # noqa: E402
from attacks.gia.choice import release_kind  # noqa: E402
from attacks.gia.evaluate import score_setting, summarize  # noqa: E402
from attacks.gia.registry import GIA_ATTACKS  # noqa: E402
from attacks.gia.run import CHECKPOINTS, _weights, draw_problems  # noqa: E402
from attacks.stats import clopper_pearson  # noqa: E402
from core.cache import Cache  # noqa: E402
from core.seeds import derive, np_rng, torch_gen  # noqa: E402
from core.tuning import tune_process  # noqa: E402
from pipeline.job import job_splits, recipe_of  # noqa: E402
from pipeline.run import build_config  # noqa: E402
from targets.data.sources import load_recordings  # noqa: E402
from targets.data.windows import WindowSet, build_windows  # noqa: E402

Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]  # x_hat (K, R, B, 6, T), y_hat (K, R, B, 2), objective (K, R)


def restart_generator(seed: int, j: int, shape: tuple[int, ...]) -> torch.Generator:
    """The generator a library run seeded `seed` holds when it draws restart j's start (j draws in)."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(j):
        torch.randn(*shape, generator=g)
    return g


def solve(name: str, settings: dict, obs: list[Observation], seeds: list[int], restarts: int) -> tuple[Arrays, float]:
    """Every (problem, restart) as a one-restart problem, stacked in one library call."""
    attack = GIA_ATTACKS[name](GIA_ATTACKS[name].config_cls.from_dict({**settings, "restarts": 1}))
    shape = (obs[0].batch_size, *obs[0].input_shape)
    gens = [restart_generator(s, j, shape) for s in seeds for j in range(restarts)]
    t0 = time.perf_counter()
    recs = attack.run_batch([o for o in obs for _ in range(restarts)], generators=gens)
    sec = time.perf_counter() - t0
    k = len(obs)
    x = np.stack([r.x_hat.numpy() for r in recs]).reshape(k, restarts, *shape)  # (K R, B, 6, T) -> (K, R, B, 6, T)
    y = np.stack([r.y_hat.numpy() for r in recs]).reshape(k, restarts, shape[0], 2)  # (K R, B, 2) -> (K, R, B, 2)
    obj = np.array([r.objective for r in recs]).reshape(k, restarts)  # (K R,) -> (K, R)
    return (x, y, obj), sec


def best_of(arrays: Arrays, r: int) -> tuple[np.ndarray, np.ndarray]:
    """What `restarts = r` returns: per problem the first-r restart of lowest final objective (the first on ties)."""
    x, y, obj = arrays
    i = np.argmin(np.where(np.isfinite(obj[:, :r]), obj[:, :r], np.inf), axis=1)  # (K, r) -> (K,)
    k = np.arange(len(i))
    return x[k, i], y[k, i]  # (K, B, 6, T), (K, B, 2)


def check_restarts(name: str, settings: dict, obs: list[Observation], seeds: list[int]) -> dict[str, float]:
    """A direct library run at restarts = 2 against best-of-first-2 of the decomposed run."""
    attack = GIA_ATTACKS[name](GIA_ATTACKS[name].config_cls.from_dict({**settings, "restarts": 2}))
    direct = attack.run_batch(obs, generators=[torch.Generator().manual_seed(s) for s in seeds])
    x, _ = best_of(solve(name, settings, obs, seeds, 2)[0], 2)
    diff = max(float(np.abs(r.x_hat.numpy() - xi).max()) for r, xi in zip(direct, x, strict=True))
    return {"steps": float(settings["steps"]), "problems": float(len(obs)), "max_abs_diff_x": diff}


def load_target(cfg, name: str, cache: str, windows: WindowSet):
    """The default profile's target (model 0) of `name`, its recipe and training windows."""
    eps = cfg.run.eps[0] if cfg.run.catalog.defense_cls(name).takes_eps else None
    splits = job_splits(cfg, windows, cfg.run.seed)
    val_idx = windows.windows_of(splits.val)
    val_idx = val_idx[:: max(1, len(val_idx) // cfg.run.max_val_windows)]
    recipe = recipe_of(cfg, name, eps, cfg.run.seed)
    target = _train_one(recipe, windows, splits, val_idx, 0, Cache(cache))  # trains it when not cached
    return target, recipe, windows.windows_of(splits.members(0))


def rate(found: dict[str, np.ndarray]) -> dict[str, float]:
    n, k = len(found["success"]), int(found["success"].sum())
    lo, hi = clopper_pearson(k, n)
    return {"success": k / n, "k": float(k), "n": float(n), "lo": lo, "hi": hi, "rs": float(found["rs"].mean())}


def sweep_defense(cfg, name: str, args: argparse.Namespace, windows: WindowSet) -> tuple[list[dict], dict]:
    gia, seed = cfg.gia, cfg.run.seed
    target, recipe, train_idx = load_target(cfg, name, args.cache, windows)
    attack = gia.headline_for(release_kind(target.defense)) if args.attack == "headline" else args.attack
    settings = dict(gia.attack_settings.get(attack, {}))
    sizes = {b: n for b, n in ((1, args.windows), (args.multi_batch, args.multi_windows)) if n}  # B -> windows
    rng = np_rng(seed, "gia_budget", "windows")  # not the defense's: every defense sees the same windows
    draws, _, ref = draw_problems(windows, train_idx, sizes, args.checkpoints, gia.n_distractors, rng)
    obs, truth = {}, {}
    for ckpt in args.checkpoints:
        model, defense = _weights(target, recipe, ckpt)
        for b in sizes:
            idx = draws[(ckpt, b)]
            obs[(ckpt, b)] = [observe(model, defense, *windows.batch(batch), generator=torch_gen(
                seed, "gia_budget", ckpt, b, k))[0] for k, batch in enumerate(idx)]
            x, y = windows.batch(idx.ravel())  # (n_b, B) -> (n_b*B,)
            # (n_b*B, 6, T) -> (n_b, B, 6, T); (n_b*B, 2) -> (n_b, B, 2)
            truth[(ckpt, b)] = (x.numpy().reshape(*idx.shape, *x.shape[1:]), y.numpy().reshape(*idx.shape, 2))
    seeds = {key: [derive(seed, "gia_budget", attack, *key, k) for k in range(len(o))] for key, o in obs.items()}
    first = (args.checkpoints[-1], min(sizes))
    check = check_restarts(attack, {**settings, "steps": min(args.steps)}, obs[first][:2], seeds[first][:2])
    r_max, rows = max(args.restarts), []
    for steps in args.steps:
        for b in sizes:
            found = {r: [] for r in args.restarts}
            secs, per_ckpt = 0.0, {}
            for ckpt in args.checkpoints:
                arrays, sec = solve(attack, {**settings, "steps": steps}, obs[(ckpt, b)], seeds[(ckpt, b)], r_max)
                secs += sec
                x, y = truth[(ckpt, b)]
                for r in args.restarts:
                    x_hat, y_hat = best_of(arrays, r)
                    f = score_setting(x_hat, y_hat, x, y, draws[(ckpt, b)], windows, ref,
                                      threshold=gia.threshold, null_shifts=gia.null_shifts)
                    found[r].append(f)
                    per_ckpt[(ckpt, r)] = rate(f)
            for r in args.restarts:
                pooled = {k: np.concatenate([f[k] for f in found[r]]) for k in found[r][0]}
                boot = np_rng(seed, "gia_budget", "boot", name, b, steps, r)
                rows.append({"defense": name, "attack": attack, "B": b, "steps": steps, "restarts": r,
                             **rate(pooled), "seconds": secs * r / r_max, "seconds_measured_all_restarts": secs,
                             "per_checkpoint": {c: per_ckpt[(c, r)] for c in args.checkpoints},
                             "summary": summarize(pooled, n_boot=gia.n_boot, rng=boot)})
                print(_line(rows[-1]), flush=True)
    return rows, {"defense": name, "attack": attack, "eps": recipe.eps, "target_from_cache": target.from_cache,
                  "settings": settings, "restart_check": check}


def _plain(v):
    """JSON-safe: numpy scalars as floats, NaN as null (strict JSON has no NaN)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    return v.item() if isinstance(v, np.generic) else v


def _line(r: dict) -> str:
    return (f"{r['defense']:<12} {r['B']:>2} {r['steps']:>5} {r['restarts']:>3}  {r['success']:.3f} "
            f"{int(r['n']):>4}  [{r['lo']:.3f}, {r['hi']:.3f}]  {r['rs']:.3f}  {r['seconds']:8.1f}")


def main() -> int:
    tune_process()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ints = lambda s: [int(v) for v in s.split(",")]  # noqa: E731
    p.add_argument("--steps", type=ints, default=[100, 300, 1000, 3000])
    p.add_argument("--restarts", type=ints, default=[1, 2, 4])
    p.add_argument("--defenses", type=lambda s: s.split(","), default=["none", "directional"])
    p.add_argument("--windows", type=int, default=16, help="windows per checkpoint at B = 1")
    p.add_argument("--multi-windows", type=int, default=16, help="windows per checkpoint at B = --multi-batch (0: off)")
    p.add_argument("--multi-batch", type=int, default=4)
    p.add_argument("--checkpoints", type=lambda s: s.split(","), default=list(CHECKPOINTS))
    p.add_argument("--attack", default="invertgrad", help="a GIA attack, or 'headline' (the family's per release kind)")
    p.add_argument("--cache", default="/work/cache36")
    p.add_argument("--out", default="bench/results/gia_budget.json")
    p.add_argument("--quick", action="store_true", help="2 windows (4 at B = 4), steps 10,40, restarts 1,2, none")
    args = p.parse_args()
    if args.quick:
        args.windows, args.multi_windows, args.steps, args.restarts, args.defenses = 2, 4, [10, 40], [1, 2], ["none"]
    if args.multi_windows % args.multi_batch or any(c not in CHECKPOINTS for c in args.checkpoints):
        p.error(f"--multi-windows must be a multiple of --multi-batch; checkpoints in {CHECKPOINTS}")
    torch.set_num_threads(2)
    cfg = build_config("default", {"run": {"defenses": args.defenses}}, [])
    windows = build_windows(load_recordings(cfg.data, seed=cfg.run.seed), stride=cfg.data.stride)
    print(f"{'defense':<12} {'B':>2} {'steps':>5} {'r':>3}  success    n  95% CP            RS     seconds")
    t0, rows, runs = time.perf_counter(), [], []
    for name in args.defenses:
        got, run = sweep_defense(cfg, name, args, windows)
        rows += got
        runs.append(run)
        print(f"# {name}: attack {run['attack']}, restart check {run['restart_check']}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"args": vars(args), "runs": runs, "rows": rows, "wall_s": time.perf_counter() - t0,
           "threshold": cfg.gia.threshold}
    out.write_text(json.dumps(_plain(doc), indent=1) + "\n")
    print(f"wrote {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
