"""Public-data tuning: every defense's declared hyperparameters searched the same way, on recordings
the target never trains on (docs/defenses.md section 6).

A defense declares what may be tuned (`Defense.tunables`: config fields, `train.lr` and
`train.batch_size`) with a grid of values each; `tune.space` may replace a grid per run. Every
defense gets the same search: the whole grid when it has at most `tune.trials` points, else
`tune.trials` points drawn from it without replacement by a generator of the run seed and the job.
Each trial trains one model under the defense at the job's eps, with the candidate values, on
*public* recordings only and scores it by its ATE on other public recordings; the lowest ATE wins
(the first in grid order on a tie), and a trial whose training diverges is a failed trial.

What is public: the pool recordings that the target (model 0 of the job's splits) does not train on,
split per run seed into tuning-train (most) and tuning-validation (`tune.val_frac`, at least one
recording). The attacker holds the pool too (docs/methods.md); the target's members and the held-out
test recordings (the ATE column's ground truth) are never read, so tuning spends no privacy of the
target's training data and makes no choice on the scored recordings. Shadow models' members may be
among the public recordings: a shadow's data are the attacker's own.

Trials share one training seed (common random numbers: the same initial weights, batches and noise
draws), so two candidates differ by their values, not by their luck. With `tune.repeats` R > 1 each
trial trains R times, repeat r with the r-th training seed (again shared by every trial), and is
scored by the mean over its repeats; a trial fails when any repeat diverges. A trial's model is cached by
content like any other (targets/train.py), and the job's tuning result is cached with the job.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import tempfile
import time
from typing import Any

import numpy as np

from core.backends import LOCAL, Backend
from core.cache import Cache
from core.config import Config, require
from core.errors import ConfigError, InputError, TrainingDiverged
from core.intervals import fieller_paired, t_interval
from core.seeds import derive, np_rng
from defenses import DefenseSpec
from defenses.base import Defense
from defenses.tunable import Tunable
from targets.data.sources import mean_speed
from targets.data.splits import Splits
from targets.data.windows import WindowSet
from targets.evaluate import evaluate_utility
from targets.model import ModelConfig
from targets.train import TrainConfig, train_model

log = logging.getLogger(__name__)
TUNE_MODES = ("public", "off")
Setting = dict[str, Any]  # tunable key -> value of one trial


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuneConfig(Config):
    """mode: "public" (tune each job's defense on public recordings first) or "off" (declared defaults).
    trials: the trial budget every defense gets; val_frac: share of the public recordings that score
    the trials; repeats: how many trainings (training seeds) score each trial; space: {defense:
    {tunable key: [values]}}, replacing the declared grid of those keys."""

    mode: str = "off"
    trials: int = 8
    val_frac: float = 0.25
    repeats: int = 1  # trainings per trial, each with its own seed (shared by every trial); scores averaged
    space: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        require(self.mode in TUNE_MODES, self, "mode", self.mode, f"one of {TUNE_MODES}")
        require(self.trials >= 1, self, "trials", self.trials, "must be >= 1")
        require(0 < self.val_frac < 1, self, "val_frac", self.val_frac, "must be in (0, 1)")
        require(type(self.repeats) is int and self.repeats >= 1, self, "repeats", self.repeats,
                "must be an integer >= 1")
        for name, keys in self.space.items():
            require(isinstance(keys, dict), self, "space", {name: keys}, "map a defense to {key: [values]}")
            for key, values in keys.items():
                require(isinstance(values, list), self, f"space.{name}.{key}", values, "give a list of values")


def search_space(defense_cls: type[Defense], name: str, cfg: TuneConfig, train: TrainConfig) -> tuple[Tunable, ...]:
    """The declared tunables of a defense with `cfg.space[name]` replacing their grids, every value
    checked against the domain of the config it sets; ConfigError naming the key otherwise. A key the
    defense does not declare may be tuned too, if it is a field of its config (or a train.* key of
    TRAIN_TUNABLE)."""
    declared = {t.key: t for t in defense_cls.tunables}
    fields = {f.name for f in dataclasses.fields(defense_cls.config_cls)}
    out = dict(declared)
    for key, values in cfg.space.get(name, {}).items():
        where = f"tune.space.{name}.{key}"
        if key not in declared and key not in fields and not key.startswith("train."):
            raise ConfigError(f"{where}: {name!r} has no such setting; its config has {sorted(fields)}")
        if not values:
            raise ConfigError(f"{where}: the range is empty; give at least one value")
        label = declared[key].label if key in declared else ""
        try:
            out[key] = Tunable(key=key, values=tuple(values), label=label)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
    for key, tunable in out.items():
        for value in tunable.values:
            try:
                if key.startswith("train."):
                    dataclasses.replace(train, **{key[len("train."):]: value})
                else:
                    defense_cls.config_cls.from_dict({key: value})
            except (ConfigError, TypeError) as exc:
                raise ConfigError(f"tune.space.{name}.{key}: {value!r} is outside its domain ({exc})") from exc
    return tuple(out.values())


def draw_trials(space: tuple[Tunable, ...], trials: int, rng: np.random.Generator) -> list[Setting]:
    """The settings the search tries: the whole grid (in grid order) when it has at most `trials`
    points, else `trials` of them drawn without replacement, kept in grid order."""
    grid = [dict(zip([t.key for t in space], combo, strict=True))
            for combo in itertools.product(*[t.values for t in space])]
    if len(grid) <= trials:
        return grid
    return [grid[i] for i in np.sort(rng.choice(len(grid), size=trials, replace=False))]


def public_split(splits: Splits, val_frac: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(tuning-train, tuning-validation) recording indices: the pool recordings the target does not
    train on, split at random; InputError when there are fewer than two."""
    public = np.setdiff1d(splits.pool, splits.members(0))
    if len(public) < 2:
        raise InputError(f"tuning needs at least 2 public recordings (pool recordings the target does not "
                         f"train on), this split has {len(public)}; use --tune off or more recordings")
    order = rng.permutation(public)
    n_val = min(len(public) - 1, max(1, int(round(val_frac * len(public)))))
    return np.sort(order[n_val:]), np.sort(order[:n_val])


@dataclasses.dataclass(frozen=True, kw_only=True)
class Trial:
    setting: Setting
    ate: float  # tuning-validation ATE in m; inf when the training diverged
    failed: str = ""  # where it diverged
    per_recording: tuple[float, ...] = ()  # the ATE of each tuning-validation recording, in their order
    repeat_ates: tuple[float, ...] = ()  # with tune.repeats > 1: each training's validation ATE (their mean is `ate`)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Lead:
    """How far the chosen trial's validation ATE is below the runner-up's (m), paired over the n
    tuning-validation recordings, with a t 95% interval: an interval that holds 0 says the search
    could not tell its two best settings apart on the recordings it scores."""

    mean: float
    lo: float
    hi: float
    n: int


@dataclasses.dataclass(frozen=True, kw_only=True)
class Gain:
    """What the chosen setting gained over the declared defaults on the search's own recordings, when
    the defaults were one of its trials: the defaults' validation ATE minus the chosen one's (m, paired
    per tuning-validation recording, t 95 % interval) and the ratio of the chosen mean ATE to the
    defaults' (Fieller's paired 95 % interval; nan ends when unbounded)."""

    mean: float
    lo: float
    hi: float
    ratio: float
    ratio_lo: float
    ratio_hi: float
    n: int


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tuned:
    """The search's outcome: the chosen setting ({} when the defense declares nothing: untuned)."""

    setting: Setting
    space: tuple[Tunable, ...]
    trials: tuple[Trial, ...]
    n_train: int  # tuning-train recordings
    n_val: int  # tuning-validation recordings
    wall_s: float

    @property
    def tuned(self) -> bool:
        return bool(self.space)

    def label(self) -> str:
        """The table's text: "C=4, lr=0.01", "untuned", or "failed" when every trial diverged."""
        if not self.tuned:
            return "untuned"
        if not self.setting:
            return "failed: every trial diverged"
        return self.setting_label(self.setting)

    def setting_label(self, setting: Setting) -> str:
        """One setting in the space's short names: "lr=0.01, C=4"."""
        short = {t.key: t.short for t in self.space}
        return ", ".join(f"{short[k]}={v:g}" if isinstance(v, float) else f"{short[k]}={v}"
                         for k, v in setting.items())

    def lead(self) -> Lead | None:
        """The chosen trial against the runner-up (the next-lowest finite validation ATE), paired per
        recording; None with fewer than two finite trials or two validation recordings."""
        ranked = sorted((t for t in self.trials if math.isfinite(t.ate)), key=lambda t: t.ate)
        if len(ranked) < 2 or len(ranked[0].per_recording) < 2 or \
                len(ranked[0].per_recording) != len(ranked[1].per_recording):
            return None
        mean, lo, hi = _paired_gap(ranked[1], ranked[0])
        return Lead(mean=mean, lo=lo, hi=hi, n=len(ranked[0].per_recording))

    def gain(self, defaults: Setting) -> Gain | None:
        """The chosen trial against the trial at `defaults` (`declared_defaults`), paired per recording;
        None when no trial ran the defaults, it diverged, nothing was chosen, or there is one recording."""
        chosen = next((t for t in self.trials if t.setting == self.setting), None) if self.setting else None
        base = next((t for t in self.trials if same_setting(t.setting, defaults)), None)
        if chosen is None or base is None or not math.isfinite(base.ate) or len(base.per_recording) < 2 or \
                len(base.per_recording) != len(chosen.per_recording):
            return None
        mean, lo, hi = _paired_gap(base, chosen)
        ratio, r_lo, r_hi = fieller_paired(np.asarray(chosen.per_recording), np.asarray(base.per_recording))
        return Gain(mean=mean, lo=lo, hi=hi, ratio=ratio, ratio_lo=r_lo, ratio_hi=r_hi, n=len(chosen.per_recording))

    def to_dict(self) -> dict[str, Any]:
        return {"setting": self.setting, "space": [t.to_dict() for t in self.space],
                "trials": [dataclasses.asdict(t) for t in self.trials], "n_train": self.n_train,
                "n_val": self.n_val, "wall_s": self.wall_s}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Tuned:
        return cls(setting=d["setting"], space=tuple(Tunable.from_dict(t) for t in d["space"]),
                   trials=tuple(Trial(**{**t, "per_recording": tuple(t.get("per_recording", ())),
                                          "repeat_ates": tuple(t.get("repeat_ates", ()))})
                                for t in d["trials"]), n_train=d["n_train"], n_val=d["n_val"],
                   wall_s=d["wall_s"])


def _paired_gap(worse: Trial, better: Trial) -> tuple[float, float, float]:
    """(mean, lo, hi) of `worse`'s minus `better`'s ATE per tuning-validation recording, t 95 %."""
    d = np.asarray(worse.per_recording) - np.asarray(better.per_recording)  # (n_val,)
    lo, hi = t_interval(float(d.mean()), float(d.std(ddof=1)), len(d))
    return float(d.mean()), lo, hi


def same_setting(a: Setting, b: Setting) -> bool:
    """Two settings of one space are equal (floats to rounding: a grid's 1e-3 is the default 0.001)."""
    return a.keys() == b.keys() and all(
        math.isclose(a[k], b[k], rel_tol=1e-9) if isinstance(a[k], float) or isinstance(b[k], float) else a[k] == b[k]
        for k in a)


def declared_defaults(space: tuple[Tunable, ...], spec: DefenseSpec, train: TrainConfig,
                      defense_cls: type[Defense]) -> Setting:
    """The value of each key of `space` that the job runs at with `--tune off` (the run's defense
    settings over the config's defaults; `train.*` from the training config)."""
    config = defense_cls.config_cls.from_dict(spec.settings)
    return {t.key: getattr(train, t.key[len("train."):]) if t.key.startswith("train.") else getattr(config, t.key)
            for t in space}


def with_setting(spec: DefenseSpec, train: TrainConfig, setting: Setting,
                 defense_cls: type[Defense]) -> tuple[DefenseSpec, TrainConfig]:
    """The defense spec and training config of one setting (its train.* keys go to the training config)."""
    train_keys = {k[len("train."):]: v for k, v in setting.items() if k.startswith("train.")}
    settings = {**spec.settings, **{k: v for k, v in setting.items() if not k.startswith("train.")}}
    config = defense_cls.config_cls.from_dict(settings)
    spec = dataclasses.replace(spec, settings_json=json.dumps(config.to_dict(), sort_keys=True))
    return spec, dataclasses.replace(train, **train_keys)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuningProblem:
    """Everything a trial's worker needs (picklable)."""

    model_cfg: ModelConfig
    train_cfg: TrainConfig
    spec: DefenseSpec
    eps: float | None
    delta: float
    seed: int
    device: str
    tune_train: np.ndarray  # recording indices
    tune_val: np.ndarray  # recording indices
    settings: tuple[Setting, ...]
    repeats: int = 1


def _trial_task(context: tuple, j: int) -> tuple[float, str, tuple[float, ...]]:
    """A backend task: train trial j // repeats (its repeat j % repeats) on tuning-train and score it on
    tuning-validation. Repeat 0 keeps the single-repeat seed and label, so its models stay cached."""
    problem, windows, root = context
    i, r = divmod(j, problem.repeats)
    spec, train = with_setting(problem.spec, problem.train_cfg, problem.settings[i], problem.spec.defense_cls())
    train_idx = windows.windows_of(problem.tune_train)
    seed = derive(problem.seed, "tune") if r == 0 else derive(problem.seed, "tune", r)
    try:
        trained = train_model(model_cfg=problem.model_cfg, train_cfg=train, windows=windows, train_idx=train_idx,
                              val_idx=windows.windows_of(problem.tune_val), defense_factory=spec.build,
                              eps=problem.eps, delta=problem.delta, seed=seed, cache=Cache(root),
                              label=f"tuning trial {i}" + (f" repeat {r}" if r else ""), device=problem.device)
    except TrainingDiverged as exc:
        return math.inf, exc.where, ()
    assert trained is not None
    utility = evaluate_utility(trained.model, windows, problem.tune_val,
                               train_speed=mean_speed(windows.target[train_idx]))
    ate = utility["model"]["ate"]
    if not math.isfinite(ate):
        return math.inf, "non-finite validation ATE", ()
    return float(ate), "", tuple(float(r["ate"]) for r in utility["per_recording"]["model"])


def _combine(setting: Setting, repeats: list[tuple[float, str, tuple[float, ...]]]) -> Trial:
    """One trial from its repeats' (ATE, where it diverged, per-recording ATEs): failed when any repeat
    diverged, else the mean ATE and the per-recording mean over the repeats."""
    failed = next((f for _, f, _ in repeats if f), "")
    if failed:
        return Trial(setting=setting, ate=math.inf, failed=failed)
    if len(repeats) == 1:
        return Trial(setting=setting, ate=repeats[0][0], per_recording=repeats[0][2])
    per = np.asarray([p for _, _, p in repeats]).mean(axis=0)  # (repeats, n_val) -> (n_val,)
    ates = tuple(a for a, _, _ in repeats)
    return Trial(setting=setting, ate=float(np.mean(ates)), per_recording=tuple(float(x) for x in per),
                 repeat_ates=ates)


def tune(problem: TuningProblem, windows: WindowSet, *, space: tuple[Tunable, ...], cache: Cache,
         backend: Backend = LOCAL, workers: int = 1) -> Tuned:
    """Run the problem's trials (backend tasks, one thread each) and pick the lowest validation ATE."""
    start = time.perf_counter()
    if not space:
        return Tuned(setting={}, space=(), trials=(), n_train=len(problem.tune_train), n_val=len(problem.tune_val),
                     wall_s=0.0)
    with tempfile.TemporaryDirectory(prefix="tune-") as tmp:
        root = str(cache.root) if cache.root is not None else tmp
        scores = backend.map(_trial_task, (problem, windows, root),
                             list(range(len(problem.settings) * problem.repeats)),
                             workers=workers, desc=f"tuning [{problem.spec.name}]")
    trials = tuple(_combine(s, scores[i * problem.repeats:(i + 1) * problem.repeats])
                   for i, s in enumerate(problem.settings))
    finite = [t for t in trials if math.isfinite(t.ate)]
    best = min(finite, key=lambda t: t.ate).setting if finite else {}  # min keeps the first of equals
    log.info("tuning %s eps=%s: %s", problem.spec.name, problem.eps,
             "; ".join(f"{t.setting} -> {t.ate:.3f}" for t in trials))
    return Tuned(setting=best, space=space, trials=trials, n_train=len(problem.tune_train),
                 n_val=len(problem.tune_val), wall_s=time.perf_counter() - start)


def tuning_seed(seed: int, name: str, eps: float | None) -> np.random.Generator:
    """The generator of one job's search and public split."""
    return np_rng(seed, "tune", name, eps)
