"""pipeline/tune.py: public-data tuning. The search is the declared grid (or a seeded sample of it,
the same budget for every defense); it reads no recording the target trains on and no test
recording; a trial that diverges is a failed trial; a defense that declares nothing runs untuned;
a bad range is refused before anything runs, naming the key."""
from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

import pipeline.tune as tune_mod
import run_audit
from core.cache import Cache
from defenses import DEFENSES
from defenses.none import NoDefense
from defenses.tunable import Tunable
from pipeline.config import AuditConfig
from pipeline.job import job_splits, tune_job, tuned_config
from pipeline.run import build_config
from pipeline.tune import TuneConfig, draw_trials, public_split, search_space, with_setting
from targets.data.sources import load_recordings
from targets.data.windows import WindowSet, build_windows
from targets.train import TrainConfig

pytestmark = pytest.mark.usefixtures("builtin_registry")  # tests/conftest.py


def smoke_config(**tune: object) -> AuditConfig:
    """The smoke profile, one epoch, tuning on with a budget of 2 trials unless `tune` says otherwise."""
    return build_config("smoke", {"tune": {"mode": "public", "trials": 2, **tune}, "train": {"epochs": 1}}, [])


def smoke_windows(cfg: AuditConfig) -> WindowSet:
    return build_windows(load_recordings(cfg.data, seed=cfg.run.seed), stride=cfg.data.stride)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_every_declared_range_is_in_its_domain_and_searchable(name: str) -> None:
    """Each built-in's declared grid passes its own domain check, and the search over it is the grid
    (or a sample of it) with every key set."""
    cls = DEFENSES[name]
    space = search_space(cls, name, TuneConfig(mode="public"), TrainConfig())
    assert [t.key for t in space] == [t.key for t in cls.tunables] and "train.lr" in [t.key for t in space]
    trials = draw_trials(space, 8, np.random.default_rng(0))
    assert 1 <= len(trials) <= 8 and all(set(t) == {x.key for x in space} for t in trials)


def test_the_search_is_the_grid_or_a_seeded_sample_of_it_in_grid_order() -> None:
    space = (Tunable(key="train.lr", values=(0.1, 0.2, 0.3)), Tunable(key="max_grad_norm", values=(1.0, 2.0)))
    grid = [{"train.lr": a, "max_grad_norm": b} for a, b in itertools.product((0.1, 0.2, 0.3), (1.0, 2.0))]
    assert draw_trials(space, 6, np.random.default_rng(0)) == grid
    assert draw_trials(space, 10, np.random.default_rng(0)) == grid
    sample = draw_trials(space, 4, np.random.default_rng(3))
    assert len(sample) == 4 and all(s in grid for s in sample)
    assert [grid.index(s) for s in sample] == sorted({grid.index(s) for s in sample})  # distinct, in order
    assert sample == draw_trials(space, 4, np.random.default_rng(3))
    draws = {tuple(grid.index(s) for s in draw_trials(space, 4, np.random.default_rng(k))) for k in range(20)}
    assert len(draws) > 3  # the seed matters


@pytest.mark.parametrize(("space", "says"), [
    ({"dpsgd": {"max_grad_norm": []}}, "tune.space.dpsgd.max_grad_norm: the range is empty"),
    ({"dpsgd": {"max_grad_norm": [4.0, -1.0]}}, "tune.space.dpsgd.max_grad_norm: -1.0 is outside its domain"),
    ({"dpsgd": {"train.lr": [0.0]}}, "tune.space.dpsgd.train.lr: 0.0 is outside its domain"),
    ({"dpsgd": {"rank": [4]}}, "tune.space.dpsgd.rank: 'dpsgd' has no such setting"),
    ({"dpsgd": {"train.epochs": [2]}}, "tune.space.dpsgd.train.epochs"),
    ({"dpsgd": {"train.batch_size": [64, 0]}}, "tune.space.dpsgd.train.batch_size: 0 is outside its domain"),
    ({"dpsgd": {"train.batch_size": [2.5]}}, "tune.space.dpsgd.train.batch_size: 2.5 is outside its domain"),
    ({"nosuch": {"lr": [1]}}, "unknown defense"),
])
def test_a_bad_range_exits_2_naming_the_key(tmp_path: Path, capsys, space: dict, says: str) -> None:
    import json
    code = run_audit.main(["--profile", "smoke", "--defense", "dpsgd", "--eps", "1", "--tune", "public", "--quiet",
                           "--out", str(tmp_path / "run"), "--set", f"tune.space={json.dumps(space)}"])
    assert code == 2 and says in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_public_split_is_the_pool_without_the_targets_members() -> None:
    cfg = smoke_config()
    splits = job_splits(cfg, smoke_windows(cfg), 0)
    train, val = public_split(splits, 0.25, np.random.default_rng(0))
    public = np.setdiff1d(splits.pool, splits.members(0))
    assert len(val) >= 1 and len(train) >= 1
    assert sorted(np.concatenate([train, val]).tolist()) == sorted(public.tolist())
    assert not set(train) & set(val)
    assert not set(public) & (set(splits.members(0)) | set(splits.test) | set(splits.val))


@pytest.mark.usefixtures("one_thread")  # with one worker, the trials run in this process, where the spy is
def test_tuning_reads_no_member_and_no_test_recording(tmp_path: Path) -> None:
    """The target's member recordings and the test recordings are poisoned (NaN IMU); tuning gives the
    same trials and choice as on the clean data, so it read none of them. Every window a trial trains
    or validates on is public."""
    cfg = dataclasses.replace(smoke_config(trials=2), bank=dataclasses.replace(smoke_config().bank, workers=1))
    windows = smoke_windows(cfg)
    splits = job_splits(cfg, windows, 0)
    private = np.union1d(splits.members(0), splits.test)
    flat, target = windows.flat.copy(), windows.target.copy()
    ends = np.append(windows.offset[1:], len(flat))
    for r in private:
        flat[windows.offset[r]:ends[r]] = np.nan
    target[windows.windows_of(private)] = np.nan
    poisoned = dataclasses.replace(windows, flat=flat, target=target)
    seen: list[np.ndarray] = []
    real_train = tune_mod.train_model

    def spy(**kw):
        seen.extend([kw["train_idx"], kw["val_idx"]])
        return real_train(**kw)

    tune_mod.train_model = spy
    try:
        clean = tune_job(cfg, "dpsgd", 1.0, 0, windows, cache=Cache(tmp_path / "a"))
        dirty = tune_job(cfg, "dpsgd", 1.0, 0, poisoned, cache=Cache(tmp_path / "b"))
    finally:
        tune_mod.train_model = real_train
    assert [t.ate for t in clean.trials] == [t.ate for t in dirty.trials]
    assert all(math.isfinite(t.ate) for t in dirty.trials) and clean.setting == dirty.setting != {}
    read = np.unique(np.concatenate(seen))
    assert not set(read) & set(windows.windows_of(private)) and len(read) > 0


@pytest.mark.slow  # over 10 s: the fast tier stays under 5 minutes on 2 cores
def test_the_chosen_setting_is_the_lowest_validation_ate_and_runs_the_job(tmp_path: Path) -> None:
    cfg = smoke_config(trials=4, space={"dpsgd": {"max_grad_norm": [0.01, 100.0], "train.lr": [0.003, 0.03]}})
    tuned = tune_job(cfg, "dpsgd", 1.0, 0, smoke_windows(cfg), cache=Cache(tmp_path))
    assert len(tuned.trials) == 4 and tuned.setting == min(tuned.trials, key=lambda t: t.ate).setting
    job = tuned_config(cfg, "dpsgd", tuned)
    assert job.train.lr == tuned.setting["train.lr"]
    assert job.defense_config("dpsgd").max_grad_norm == tuned.setting["max_grad_norm"]
    assert tuned.label() == f"lr={tuned.setting['train.lr']:g}, C={tuned.setting['max_grad_norm']:g}"
    again = tune_job(cfg, "dpsgd", 1.0, 0, smoke_windows(cfg), cache=Cache(tmp_path))  # cached by content
    assert again == tuned


def test_a_batch_size_trial_trains_and_is_accounted_at_its_own_sampling_rate() -> None:
    """`train.batch_size` reaches the trial's training plan, and a DP defense calibrates its noise to
    that plan: a larger expected batch is a larger sampling rate over fewer steps, so at one eps it
    needs a larger noise multiplier, and the accountant gives back the eps the job claims."""
    from defenses.accounting import epsilon
    from targets.train import make_plan
    cfg = build_config("default", {}, [])
    spec = cfg.defense_spec("dpsgd")
    sigmas = {}
    for batch in (64, 256):
        _, train = with_setting(spec, cfg.train, {"train.batch_size": batch, "max_grad_norm": 4.0}, DEFENSES["dpsgd"])
        plan = make_plan(train, n_train=4000, eps=1.0, delta=1e-5)
        defense = spec.build(plan)
        assert train.batch_size == plan.batch_size == batch and plan.steps == cfg.train.epochs * math.ceil(4000 / batch)
        assert epsilon(noise_multiplier=defense.sigma, sample_rate=batch / 4000, steps=plan.steps,
                       delta=1e-5) == pytest.approx(1.0, abs=0.02)
        sigmas[batch] = defense.sigma
    assert sigmas[256] > sigmas[64] * 1.2


def test_a_diverging_trial_is_a_failed_trial_not_a_crash(tmp_path: Path) -> None:
    cfg = smoke_config(trials=2, space={"none": {"train.lr": [1e-3, 1e9]}})
    tuned = tune_job(cfg, "none", None, 0, smoke_windows(cfg), cache=Cache(tmp_path))
    failed = [t for t in tuned.trials if t.failed]
    assert len(failed) == 1 and failed[0].setting == {"train.lr": 1e9} and math.isinf(failed[0].ate)
    assert failed[0].failed.startswith("tuning trial 1 at epoch")
    assert tuned.setting == {"train.lr": 1e-3}


def test_a_defense_that_declares_nothing_runs_untuned(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(NoDefense, "tunables", ())
    cfg = smoke_config()
    tuned = tune_job(cfg, "none", None, 0, smoke_windows(cfg), cache=Cache(tmp_path))
    assert tuned.label() == "untuned" and tuned.trials == () and tuned_config(cfg, "none", tuned) is cfg


@pytest.mark.slow
def test_a_tuned_run_reports_its_choice_and_trains_with_it(tmp_path: Path) -> None:
    """End to end on smoke: the row's `tuned` column names the chosen setting, the tuning rows are in
    results.jsonl, and the row's numbers are those of an untuned run at the chosen setting."""
    import json

    from helpers import smoke, table
    light = ("--defense", "dpsgd", "--eps", "1", "--shadows", "2", "--attacks", "mia", "--set", 'mia.attacks=["loss"]')
    code, out = smoke(tmp_path / "tuned", *light, "--tune", "public", "--set", "tune.trials=2",
                      "--set", 'tune.space={"dpsgd": {"max_grad_norm": [0.5, 64.0], "train.lr": [0.01]}}')
    assert code == 0
    row = table(out)[0]
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    tuned = next(r["value"] for r in rows if r["component"] == "tuning" and r["metric"] == "tuned")
    assert row["tuned"] == tuned and tuned in ("lr=0.01, C=0.5", "lr=0.01, C=64") and float(row["tune_trials"]) == 2
    trials = {r["value"] for r in rows if r["component"] == "tuning.trial" and r["metric"].endswith(".setting")}
    assert trials == {"lr=0.01, C=0.5", "lr=0.01, C=64"}
    assert f"| dpsgd eps=1 | 0 | {tuned} |" in (out / "table.md").read_text()
    c = tuned.rsplit("C=", 1)[1]
    code, plain = smoke(tmp_path / "plain", *light, "--tune", "off",
                        "--set", f"defense_settings.dpsgd.max_grad_norm={c}", "--set", "train.lr=0.01")
    assert code == 0
    same = table(plain)[0]
    for col in ("ate", "ate_sd", "mia_auc", "clip_ratio", "eps_lb_step"):
        assert row[col] == same[col], col


def _tuned(*trials: tuple[float, tuple[float, ...], str]) -> tune_mod.Tuned:
    """A search over train.lr = 1, 2, ... with the given (ATE, per-recording ATEs, failed) trials."""
    space = (Tunable(key="train.lr", values=tuple(float(i + 1) for i in range(len(trials)))),)
    best = min(range(len(trials)), key=lambda i: trials[i][0])
    return tune_mod.Tuned(setting={"train.lr": float(best + 1)}, space=space, n_train=5, n_val=3, wall_s=1.0,
                          trials=tuple(tune_mod.Trial(setting={"train.lr": float(i + 1)}, ate=a, per_recording=p,
                                                      failed=f) for i, (a, p, f) in enumerate(trials)))


def test_the_lead_is_the_runner_ups_paired_gap_with_a_t_interval() -> None:
    import statistics

    from scipy import stats
    best, runner, worst = (1.0, 2.0, 4.5), (2.5, 2.0, 6.0), (9.0, 9.0, 9.0)
    tuned = _tuned((float(np.mean(worst)), worst, ""), (math.inf, (), "trial 1 at epoch 1"),
                   (float(np.mean(best)), best, ""), (float(np.mean(runner)), runner, ""))
    lead = tuned.lead()
    gaps = [r - b for r, b in zip(runner, best, strict=True)]  # the slow way: per recording, by hand
    half = stats.t.ppf(0.975, len(gaps) - 1) * statistics.stdev(gaps) / math.sqrt(len(gaps))
    assert lead is not None and lead.n == 3
    assert lead.mean == pytest.approx(statistics.mean(gaps))
    assert (lead.lo, lead.hi) == pytest.approx((statistics.mean(gaps) - half, statistics.mean(gaps) + half))
    assert lead.lo < 0 < lead.hi  # three recordings cannot tell these two apart
    assert _tuned((1.0, (1.0, 1.0), ""), (math.inf, (), "x")).lead() is None  # one finite trial: no runner-up
    assert _tuned((1.0, (1.0,), ""), (2.0, (2.0,), "")).lead() is None  # one recording: no interval
    again = tune_mod.Tuned.from_dict(tuned.to_dict())
    assert again == tuned and again.lead() == lead


def test_every_trial_is_a_row_and_table_md_lists_them_lowest_first() -> None:
    from core.results import Row
    from pipeline.job import tuning_measures
    from reports.tuning import tuning_block
    tuned = _tuned((3.0, (3.0, 3.0, 3.0), ""), (math.inf, (), "tuning trial 1 at epoch 2"), (1.5, (1.0, 2.0, 1.5), ""))
    rows: list[Row] = [m.row(defense="dpsgd", eps_target=1.0, seed=0) for m in tuning_measures(tuned)]
    trial = {r.metric: r.value for r in rows if r.component == "tuning.trial"}
    assert trial == {"0.setting": "lr=1", "0.val_ate": 3.0, "1.setting": "lr=2", "1.val_ate": math.inf,
                     "1.failed": "tuning trial 1 at epoch 2", "2.setting": "lr=3", "2.val_ate": 1.5}
    back = [Row(**r.to_dict()) for r in rows]  # through results.jsonl, where inf is written as "inf"
    block = tuning_block(back)
    line = next(x for x in block.splitlines() if x.startswith("| dpsgd eps=1 "))
    assert line.endswith("| lr=3: 1.50; lr=1: 3.00; lr=2: diverged |")
    lead = tuned.lead()
    assert lead is not None and f"{lead.mean:.2f} [{lead.lo:.2f}, {lead.hi:.2f}] | 3 |" in line
    assert tuning_block([r for r in back if r.component != "tuning.trial"]) == ""  # no search, no section
    from reports.html import render_report
    page = render_report(back, {}, Path("no-such-folder"))
    section = page.split('<table id="tuning">')[1].split("</table>")[0]
    assert "<td>lr=3: 1.50; lr=1: 3.00; lr=2: diverged</td>" in section and "<td>lr=3</td>" in section


def test_the_tuning_block_of_the_docs_lists_a_folders_trials_and_says_when_it_is_stale() -> None:
    from pipeline.job import tuning_measures
    from pipeline.notes import render_block
    from reports.notes import KeptFolder
    tuned = _tuned((3.0, (3.0, 3.5, 2.5), ""), (2.0, (1.0, 2.5, 2.5), ""))
    rows = tuple(m.row(defense="dpsgd", eps_target=2.0, seed=1) for m in tuning_measures(tuned))

    def folder(differs: tuple[str, ...]) -> KeptFolder:
        return KeptFolder(path="results/tuning/x", config={"profile": "default"}, provenance=None, rows=rows,
                          differs=differs)

    block = render_block("tuning results/tuning", [folder(())])
    assert "| dpsgd eps=2 | 1 | lr=2 | 1.00 [" in block
    assert "| 3 | -- | -- | -- | -- | lr=2: 2.00; lr=1: 3.00 |" in block
    assert "re-run it" not in block and "re-run it" in render_block("tuning results/tuning", [folder(("tune.mode",))])
    empty = KeptFolder(path="results/tuning/y", config={}, provenance=None, rows=(), differs=())
    assert "No job of these folders ran a search." in render_block("tuning results/tuning", [empty])


def test_the_gain_over_the_defaults_is_their_trials_paired_gap_and_ratio() -> None:
    import statistics

    from scipy import stats

    from core.intervals import fieller_paired
    from core.results import Row
    from pipeline.job import tuning_measures
    from reports.tuning import tuning_block
    defaults, chosen = (9.0, 12.0, 10.5, 14.0), (7.0, 8.5, 9.0, 10.0)
    tuned = _tuned((float(np.mean(defaults)), defaults, ""), (float(np.mean(chosen)), chosen, ""),
                   (math.inf, (), "trial 2 at epoch 1"))
    gain = tuned.gain({"train.lr": 0.1 * 10})  # 1.0 to rounding: the trial at lr=1 ran the defaults
    gaps = [d - c for d, c in zip(defaults, chosen, strict=True)]  # the slow way, by hand
    half = stats.t.ppf(0.975, len(gaps) - 1) * statistics.stdev(gaps) / math.sqrt(len(gaps))
    assert gain is not None and gain.n == 4
    assert (gain.mean, gain.lo, gain.hi) == pytest.approx((statistics.mean(gaps), statistics.mean(gaps) - half,
                                                           statistics.mean(gaps) + half))
    assert gain.ratio == pytest.approx(sum(chosen) / sum(defaults))
    assert (gain.ratio, gain.ratio_lo, gain.ratio_hi) == pytest.approx(fieller_paired(np.array(chosen),
                                                                                      np.array(defaults)))
    assert gain.ratio_lo < gain.ratio < gain.ratio_hi < 1  # these four recordings say the search gained
    assert tuned.gain({"train.lr": 5.0}) is None  # no trial ran the defaults
    assert tuned.gain({"train.lr": 3.0}) is None  # the defaults' trial diverged
    assert tuned.gain({"max_grad_norm": 1.0}) is None  # another space
    measures = tuning_measures(tuned, {"train.lr": 1.0})
    rows = [Row(**m.row(defense="dpsgd", eps_target=1.0, seed=0).to_dict()) for m in measures]
    tuning = {r.metric: r.value for r in rows if r.component == "tuning"}
    assert tuning["defaults"] == "lr=1" and tuning["gain"] == pytest.approx(gain.mean)
    assert tuning["ratio_lo"] == pytest.approx(gain.ratio_lo)
    bank = [Row(defense="dpsgd", eps_target=1.0, seed=0, component="utility.bank", metric=m, value=v)
            for m, v in (("ate", 11.0), ("ate_sd", 2.0), ("n_models", 4.0))]
    line = next(x for x in tuning_block(rows + bank).splitlines() if x.startswith("| dpsgd eps=1 "))
    assert f"| lr=1 | {gain.mean:.2f} [{gain.lo:.2f}, {gain.hi:.2f}] | {gain.ratio:.2f} [" in line
    half = stats.t.ppf(0.975, 3) * 2.0 / 2.0  # the bank's t interval over its 4 models, by hand
    assert f"| 11.00 [{11 - half:.2f}, {11 + half:.2f}], 4 | lr=2: " in line
    assert "gain" not in {r.metric for r in (m.row(defense="dpsgd", eps_target=1.0, seed=0)
                                             for m in tuning_measures(tuned))}  # no defaults given: no gain


def test_the_declared_defaults_are_what_tune_off_runs() -> None:
    from pipeline.tune import declared_defaults
    cfg = build_config("default", {}, [])
    cls = cfg.run.catalog.defense_cls("dpsgd")
    space = search_space(cls, "dpsgd", cfg.tune, cfg.train)
    assert declared_defaults(space, cfg.defense_spec("dpsgd"), cfg.train, cls) == {
        "train.lr": cfg.train.lr, "max_grad_norm": cls.config_cls().max_grad_norm}
    moved = build_config("default", {"defense_settings": {"dpsgd": {"max_grad_norm": 16.0}}, "train": {"lr": 0.01}}, [])
    assert declared_defaults(space, moved.defense_spec("dpsgd"), moved.train, cls) == {
        "train.lr": 0.01, "max_grad_norm": 16.0}


@pytest.mark.slow  # four smoke trainings: over 10 s
def test_repeats_average_their_own_training_seeds_and_repeat_zero_is_the_single_run(tmp_path: Path) -> None:
    """tune.repeats = 2 trains every trial twice: repeat 0 with the single-repeat seed (the same model,
    from the same cache), repeat 1 with another; the trial's scores are the two runs' means."""
    space = {"none": {"train.lr": [1e-3, 3e-3]}}
    cfg1 = smoke_config(trials=2, space=space)
    cfg2 = smoke_config(trials=2, space=space, repeats=2)
    windows = smoke_windows(cfg1)
    one = tune_job(cfg1, "none", None, 0, windows, cache=Cache(tmp_path))
    two = tune_job(cfg2, "none", None, 0, windows, cache=Cache(tmp_path))
    for single, double in zip(one.trials, two.trials, strict=True):
        assert single.setting == double.setting and len(double.repeat_ates) == 2
        assert double.repeat_ates[0] == single.ate != double.repeat_ates[1]  # repeat 1 is another training
        assert double.ate == pytest.approx(sum(double.repeat_ates) / 2)
        assert len(double.per_recording) == len(single.per_recording) == two.n_val
    assert tune_mod.Tuned.from_dict(two.to_dict()) == two
    from pipeline.config import job_key
    assert job_key(cfg1, "none", None, 0) != job_key(cfg2, "none", None, 0)  # the search's cache tells them apart


def test_a_trial_fails_when_any_of_its_repeats_diverges() -> None:
    ok, bad = (2.0, "", (1.0, 3.0)), (math.inf, "tuning trial 0 repeat 1 at epoch 1", ())
    trial = tune_mod._combine({"train.lr": 1.0}, [ok, bad])
    assert trial.failed == bad[1] and math.isinf(trial.ate) and trial.per_recording == ()
    mean = tune_mod._combine({"train.lr": 1.0}, [ok, (4.0, "", (3.0, 5.0))])
    assert (mean.ate, mean.per_recording, mean.repeat_ates) == (3.0, (2.0, 4.0), (2.0, 4.0))
    with pytest.raises(Exception, match="repeats"):
        TuneConfig(repeats=0)
