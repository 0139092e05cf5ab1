"""End-to-end CLI behaviour: exit codes, refused input leaves nothing behind, a smoke run's files."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from formats import walking_motion, write_ronin_dataset, write_ronin_motion
from helpers import smoke, table
from light import LIGHT_GIA

import run_audit
from attacks.audit.bounds import VERDICTS
from core.results import read_rows
from core.schema import CLIPPING, MIA_SEEDS, RUN, TRA, TRA_SEEDS, TUNING
from defenses import DEFENSES, TrainingPlan
from reports.columns import views

PLAN = TrainingPlan(dataset_size=100, batch_size=10, steps=10, eps=1.0, delta=1e-5)


@pytest.fixture(scope="module")
def none_run(tmp_path_factory) -> Path:
    """One cold smoke run of `none` (the run folder and its cache), trained once for the tests that
    start from it; each test works on its own copy."""
    base = tmp_path_factory.mktemp("none-run")
    assert smoke(base, "--defense", "none", *LIGHT_GIA)[0] == 0
    return base


def copy_of(src: Path, tmp_path: Path) -> Path:
    shutil.copytree(src, tmp_path, dirs_exist_ok=True)
    return tmp_path / "run"


@pytest.mark.parametrize("args, message", [
    (["--defense", "nope"], "unknown defense"),
    (["--defense", "dpsgd", "--eps", "0"], "epsilon must be"),
    (["--defense", "dpsgd", "--eps", "-1"], "epsilon must be"),
    (["--eps", "one"], "comma-separated numbers"),
    (["--data", "ronin:/does/not/exist"], "does not exist"),
    (["--data", "kitti:/tmp"], "expected 'synthetic' or NAME:PATH"),
    (["--set", "train.epochs=0"], "TrainConfig.epochs=0"),
    (["--set", "train.epoch=3"], "unknown key 'epoch'"),
    (["--profile", "nosuch"], "no such profile"),
    (["--set", "defense_settings.dpsgd.max_grad_norm=-1"], "max_grad_norm"),
    # data that cannot be split: refused before the run folder exists (pipeline/run.py::check_splits)
    (["--set", "split.heldout_frac=0.01"], "too few to split"),
    (["--seed", "-1"], "RunConfig.seed=-1"),
    # a bank too small for a configured MIA attack: refused before training, not after (attacks/mia/base.py)
    (["--shadows", "3"], "BankConfig.n_models=3: MIA attack 'shadow' needs a bank of at least 4 models"),
    (["--defense", "dpsgd", "--eps", "1,2,1.0"], "repeats 1.0; give each once"),
    (["--defense", "none,dpsgd,none"], "repeats none; give each once"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path: Path, capsys, args: list[str], message: str) -> None:
    code, out = smoke(tmp_path, *args)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.startswith("error: ") and err.count("\n") == 1
    assert not out.exists()


def test_malformed_ronin_file_exits_2(tmp_path: Path, capsys) -> None:
    root = tmp_path / "ronin"
    write_ronin_dataset(root, n_sequences=3, seconds=3.0)
    write_ronin_motion(root / "a009_1", walking_motion(3.0, seed=9), omit_keys=["synced/game_rv"])
    code, out = smoke(tmp_path, "--data", f"ronin:{root}")
    err = capsys.readouterr().err
    assert code == 2 and "a009_1" in err and "game_rv" in err
    assert not out.exists()


def test_a_finished_run_prints_its_summary_and_where_its_results_are(tmp_path: Path, capsys, monkeypatch) -> None:
    """The training path's reporting, without the training: run_all stands in with the golden rows of
    `none`, so the fast tier runs what happens after the jobs (results, tables, the printed summary)."""
    golden = [r for r in read_rows(Path(__file__).parent / "golden" / "results.jsonl") if r.defense == "none"]
    assert golden

    def finished(cfg, windows, *, cache, on_job=None):
        if on_job is not None:
            on_job(golden)
        return golden, {}

    monkeypatch.setattr(run_audit, "run_all", finished)
    out = tmp_path / "run"
    assert run_audit.main(["--profile", "smoke", "--out", str(out), "--cache", str(tmp_path / "cache"),
                           "--defense", "none"]) == 0
    printed = capsys.readouterr().out
    assert "done none (seed 0)" in printed  # the job callback ran, then the final summary
    assert f"results in {out}" in printed and "full table" in printed
    assert read_rows(out / "results.jsonl") == golden
    assert {"table.csv", "table.md", "table.tex", "report.html"} <= {p.name for p in out.iterdir()}
    assert 'id="summary"' in (out / "report.html").read_text()


@pytest.mark.slow
def test_smoke_run_writes_config_first_and_every_table(tmp_path: Path, capsys, none_run: Path) -> None:
    out = copy_of(none_run, tmp_path)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["profile"] == "smoke" and cfg["run"]["defenses"] == ["none"]
    rows = table(out)
    columns = list(views().columns)
    assert list(rows[0])[: len(columns)] == columns
    assert rows[0]["defense"] == "none" and rows[0]["guarantee"] == "none"
    ate, naive = float(rows[0]["ate"]), float(rows[0]["ate_naive"])
    assert np.isfinite(ate) and ate > 0 and naive > 0
    assert 0.0 <= float(rows[0]["mia_success"]) <= 1.0 and 0.0 <= float(rows[0]["mia_auc"]) <= 1.0
    for col in ("gia_similarity", "gia_success", "tra_success"):
        assert 0.0 <= float(rows[0][col]) <= 1.0, col
    # tra_advantage is a difference of two rates (members' success minus non-members'), so 0.0 or a
    # negative value is legitimate: it lies in [-1, 1], inside its interval, and is exactly the
    # difference of the two success rates the run wrote (every pair has one segment of each)
    adv, lo, hi = (float(rows[0][c]) for c in ("tra_advantage", "tra_advantage_lo", "tra_advantage_hi"))
    assert -1.0 <= lo <= adv <= hi <= 1.0, (lo, adv, hi)
    assert rows[0]["verdict_step"] == "n/a" and rows[0]["eps_claimed"] == ""  # no claim, no verdict
    assert float(rows[0]["eps_lb_step"]) > 0  # the non-private release is audited all the same
    assert {p.name for p in out.glob("*.png")} >= {"roc-none.png", "gia-none.png", "tra-none.png"}
    lines = (out / "results.jsonl").read_text().splitlines()
    assert all(set(json.loads(x)) >= {"defense", "metric", "value", "component"} for x in lines)
    numbers = {(r["component"], r["metric"]): r["value"] for r in map(json.loads, lines)}
    assert numbers[(TRA, "advantage")] == pytest.approx(numbers[(TRA, "success")] - numbers[(TRA, "success_nonmember")])
    assert adv == pytest.approx(numbers[(TRA, "advantage")], abs=1e-6)  # the table shows that number
    # every column's (component, metric) is produced under the schema's spelling (a producer that drifted
    # from core/schema.py would leave its column empty); only `diverged` is absent from a run that trained,
    # the clipping columns from a defense that clips nothing (tests/test_clipping.py has them filled), and
    # the tuning columns from a run with --tune off (tests/test_tune.py has them filled)
    sources = views().sources
    clipping = {col for col, src in sources.items() if src[0] == CLIPPING}
    tuning = {col for col, src in sources.items() if src[0] == TUNING or src == (RUN, "time_tune_s")}
    # ... and a paper's literal readings of its claim from a defense that has none (tests/test_paper_claims.py)
    readings = {col for col, src in sources.items() if "_printed" in src[1] or "_lemma" in src[1]}
    assert clipping and tuning and len(readings) == 10  # 7 of the claim and the step audit, 3 of the one-run audit
    # ... and the readings pooled over several seeds from a run of one (tests/test_seed_pools.py has them filled)
    pooled = {col for col, src in sources.items() if src[0] in (MIA_SEEDS, TRA_SEEDS)}
    assert len(pooled) == 12
    assert {col for col, src in sources.items() if src not in numbers} == \
        {"diverged", "onerun_diverged"} | clipping | tuning | readings | pooled
    phases = {m: v for (c, m), v in numbers.items() if c == "run" and m.startswith("time_")}
    assert set(phases) == {f"time_{p}_s" for p in ("bank", "utility", "mia", "gia", "tra", "audit",
                                                   "target_training")}
    assert all(v > 0 for v in phases.values())
    within = sum(v for m, v in phases.items() if m != "time_target_training_s")
    assert within <= numbers[("run", "wall_s")] <= within + 5.0  # the breakdown covers the row
    assert numbers[("audit.step", "wall_s")] + numbers[("audit.onerun", "wall_s")] <= phases["time_audit_s"]
    assert "\\toprule" in (out / "table.tex").read_text()
    first = table(out, drop=("wall_s",))
    # a re-run with a second seed reuses seed 0's finished job, and the table gets mean and std
    capsys.readouterr()
    assert run_audit.main(["--profile", "smoke", "--out", str(out), "--cache", str(tmp_path / "cache"),
                           "--defense", "none", "--seeds", "2", *LIGHT_GIA]) == 0
    captured = capsys.readouterr()
    printed = captured.out.splitlines()
    done = [x for x in printed if x.startswith("done none")]  # one status line per job, as it finishes
    phases_shown = [x.split("] ", 1)[1] for x in captured.err.splitlines() if "[none seed 1]" in x]
    assert phases_shown[0] == f"bank: {cfg['bank']['n_models']} models" and phases_shown[1].startswith("bank done in")
    assert [p for p in phases_shown if p.endswith(" ...")] == [f"{f} ..." for f in cfg["run"]["attacks"]]
    assert not any("[none seed 0]" in x for x in captured.err.splitlines())  # a finished job runs no phase
    assert done == ["done none (seed 0)", "done none (seed 1)"]
    after = printed[printed.index(done[0]) + 1].split()  # the job's summary line follows its 'done' line
    assert after[:3] == ["none", "--", "--"] and float(after[-1]) == pytest.approx(float(first[0]["ate"]), abs=0.01)
    assert max(len(x) for x in printed if not x.startswith("results in")) <= 120  # every other line fits
    reused = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert {(r["seed"], r["value"]) for r in reused if r["metric"] == "job_from_cache"} == {(0, 1.0), (1, 0.0)}
    n_models = cfg["bank"]["n_models"]
    assert [r["value"] for r in reused if r["metric"] == "models_from_cache" and r["seed"] == 1] == [0.0]
    (row,) = table(out)
    assert row["seeds"] == "2" and float(row["ate_std"]) > 0
    assert row["mia_auc_seeds"] != "" and float(row["mia_seeds_models"]) == 2 * cfg["mia"]["loo_targets"]
    seed0 = [json.loads(x) for x in lines]
    pooled = (MIA_SEEDS, TRA_SEEDS)  # the two seeds' pooled readings, filed under the first seed
    assert [r for r in reused if r["seed"] == 0 and r["metric"] != "job_from_cache" and r["component"] not in pooled] \
        == [r for r in seed0 if r["metric"] != "job_from_cache"]
    # without the finished-job cache, the models still come from the model cache: same numbers
    for f in (tmp_path / "cache" / "job").glob("*.pt"):
        f.unlink()
    assert smoke(tmp_path, "--defense", "none", *LIGHT_GIA)[0] == 0
    again = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert any(r["metric"] == "models_from_cache" and r["value"] == n_models for r in again)
    assert table(out, drop=("wall_s",)) == first


@pytest.mark.slow
def test_report_only_and_the_ci_gate(tmp_path: Path, capsys, none_run: Path) -> None:
    baseline = tmp_path / "baseline.json"
    copy_of(none_run, tmp_path)  # the job comes from the copied cache
    code, out = smoke(tmp_path, "--defense", "none", *LIGHT_GIA, "--write-baseline", str(baseline))
    assert code == 0 and json.loads(baseline.read_text())["profile"] == "smoke"
    tables = {name: (out / name).read_bytes() for name in ("table.csv", "table.tex", "table.md")}
    report = (out / "report.html").read_text()
    for f in [*out.glob("table.*"), *out.glob("*.png"), out / "report.html"]:
        f.unlink()
    assert run_audit.main(["--report-only", str(out), "--quiet"]) == 0  # no training, no data
    assert {name: (out / name).read_bytes() for name in tables} == tables
    pngs = {p.name for p in out.glob("*.png")}
    assert {"roc-none.png", "scores-none.png", "gia-none.png", "tra-none.png", "trajectory-none.png"} <= pngs
    # report.html is rebuilt with every figure embedded (the PNG bytes may differ: matplotlib's metadata)
    rebuilt = (out / "report.html").read_text()
    assert rebuilt.count("data:image/png") == report.count("data:image/png") >= len(pngs)
    assert "Missing from this folder" not in rebuilt
    capsys.readouterr()
    # the gate passes on the baseline's own run, whether re-run from the cache or re-reported
    assert smoke(tmp_path, "--defense", "none", *LIGHT_GIA, "--check", str(baseline))[0] == 0
    assert "check passed" in capsys.readouterr().out
    # ... and fails on a doctored run whose membership attack is stronger
    doctored = tmp_path / "doctored"
    doctored.mkdir()
    (doctored / "config.json").write_bytes((out / "config.json").read_bytes())
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    for r in rows:
        if r["component"] == "mia.best" and r["metric"] == "auc":
            r["value"] = min(1.0, r["value"] + 0.25)
    (doctored / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert run_audit.main(["--report-only", str(doctored), "--quiet", "--check", str(baseline)]) == 1
    err = capsys.readouterr().err
    assert "mia_auc" in err and "attack stronger" in err and "check FAILED" in err
    # a missing baseline, or one for another profile, is bad input
    assert run_audit.main(["--report-only", str(out), "--quiet", "--check", str(tmp_path / "none.json")]) == 2
    other = json.loads(baseline.read_text())
    other["profile"] = "default"
    (tmp_path / "other.json").write_text(json.dumps(other))
    assert run_audit.main(["--report-only", str(out), "--quiet", "--check", str(tmp_path / "other.json")]) == 2
    assert run_audit.main(["--report-only", str(tmp_path / "nowhere"), "--quiet"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("defense", sorted(set(DEFENSES) - {"none"}))
def test_every_defense_runs_on_smoke(tmp_path: Path, defense: str) -> None:
    # MIA (200 bootstrap resamples) and both audits, one epoch; GIA and TRA run for every defense in
    # the smoke gate of .ci/run
    code, out = smoke(tmp_path, "--defense", defense, "--eps", "1.0", "--attacks", "mia,audit",
                    "--set", "train.epochs=1", "--set", "mia.n_boot=200")
    assert code == 0
    (row,) = table(out)
    assert row["defense"] == defense and float(row["eps_target"]) == 1.0
    assert row["guarantee"] in {"(eps,delta)-DP", "claimed (unproven)"}
    unit = DEFENSES[defense](DEFENSES[defense].config_cls(), PLAN).unit_sampling()
    assert row["privacy_unit"] == ("window" if unit is None else unit.unit)
    assert 0.0 <= float(row["mia_auc_lo"]) <= float(row["mia_auc"]) <= float(row["mia_auc_hi"]) <= 1.0
    assert float(row["eps_claimed"]) <= 1.0 + 1e-9 and float(row["delta"]) == 1e-5
    assert np.isfinite(float(row["ate"]))
    assert row["verdict_step"] in VERDICTS and row["verdict_onerun"] in VERDICTS
    # a proven claim is never violated (dpsgd-user's tiny per-step claim leaves a bound of 0: inconclusive)
    proven = {"not refuted", "inconclusive"}
    assert row["verdict_step"] in (proven if row["guarantee"] == "(eps,delta)-DP" else {"violated"})
    assert float(row["eps_lb_step_max"]) > float(row["eps_step_claimed"]) > 0
    assert float(row["eps_lb_step"]) >= 0 and float(row["eps_lb_onerun"]) >= 0


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["bank", "tuning"])
def test_sigterm_stops_a_run_with_its_workers_and_writes_no_results(tmp_path: Path, phase: str) -> None:
    """SIGTERM (what `timeout` and schedulers send) unwinds like Ctrl-C: the run exits 130 within
    seconds, says how to resume, leaves no worker process behind and no results, and keeps the
    models its workers had already cached."""
    import os
    import signal
    import subprocess
    import sys
    import time

    extra = ["--defense", "none"] if phase == "bank" else ["--defense", "dpsgd", "--eps", "1", "--tune", "public"]
    out, cache = tmp_path / "run", tmp_path / "cache"
    proc = subprocess.Popen([sys.executable, str(Path(run_audit.__file__)), "--profile", "smoke", "--quiet", *extra,
                             "--out", str(out), "--cache", str(cache)], start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300
        while not list(cache.rglob("*.pt")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)  # until a worker has cached a model: the pool is up and busy
        assert proc.poll() is None, proc.stdout.read().decode()[-2000:]
        proc.send_signal(signal.SIGTERM)
        text = proc.communicate(timeout=60)[0].decode()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and "re-run the same command to resume" in text, text[-2000:]
    left = subprocess.run(["ps", "-o", "pid=,stat=,args=", "-g", str(proc.pid)], capture_output=True, text=True)
    for _ in range(50):  # a terminated worker (or multiprocessing's resource tracker) may take a moment
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"processes of the run left 10 s after it exited:\n{left.stdout}")
    assert not (out / "results.jsonl").exists() and list(cache.rglob("*.pt"))
