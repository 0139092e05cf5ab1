"""A training that diverges is a result: the bank reports every diverged model, led by the lowest-
numbered one; the job becomes a row that says where, states the claim, and audits the step on the
initial weights; the table, the notes and the plots mark it; an attack family whose own model diverges
leaves the rest of the row standing."""
from __future__ import annotations

import json
import pickle
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from helpers import smoke, table

import attacks.audit.run as audit_run
from attacks.bank import FamilyResult, bank_diverged
from core import schema
from core.errors import TrainingDiverged
from core.results import Measure, Row
from defenses.registry import BUILTIN, DEFENSES
from pipeline.families import FAMILIES, Family
from reports.eps_plots import _mark_diverged, ate_eps_plot, mia_eps_plot, plt
from reports.headline import headline_cells
from reports.table import build_table, diverged_notes, to_markdown

PLUGIN = Path(__file__).parent / "plugins" / "diverging.py"
LIGHT = ("--shadows", "2", "--set", 'mia.attacks=["loss"]', "--set", "audit.onerun_canaries=0",
         "--set", "audit.step.slow_trials=300")  # a bank of 2 runs the loss attack only


pytestmark = pytest.mark.usefixtures("builtin_registry")  # tests/conftest.py


def test_the_error_keeps_where_it_diverged_across_processes() -> None:
    exc = TrainingDiverged("loss nan", "shadow 4", 5, 115, float("nan"))
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is TrainingDiverged and str(back) == "loss nan"
    assert (back.model, back.epoch, back.step) == ("shadow 4", 5, 115) and np.isnan(back.loss)
    assert back.where == "shadow 4 at epoch 5, step 115 (loss nan)"


def test_the_bank_error_is_led_by_the_lowest_numbered_model() -> None:
    failed = [TrainingDiverged("a", "shadow 2", 3, 7, float("inf")), TrainingDiverged("b", "shadow 5", 1, 2)]
    exc = bank_diverged(failed, 8)
    assert exc.where == "shadow 2 (first of 2 diverged models of 8) at epoch 3, step 7 (loss inf)"
    assert str(exc).startswith("2 of 8 models diverged: a; b")
    assert bank_diverged(failed[1:], 8).where == "shadow 5 at epoch 1, step 2 (loss nan)"


@pytest.mark.slow
def test_a_diverged_bank_is_a_row_with_its_claim_and_step_audit(tmp_path: Path, capsys) -> None:
    code, out = smoke(tmp_path, "--plugin", str(PLUGIN), "--defense", "diverging-dpsgd", "--eps", "1",
                      "--attacks", "mia,audit", *LIGHT)
    err = capsys.readouterr().err
    assert code == 0, err
    (row,) = table(out)
    # both models release NaN at their second step, so the loss is NaN at the third; the target (model 0) leads
    assert row["diverged"] == ("target (first of 2 diverged models of 2) at epoch 1, step 3 (loss nan); "
                               "audit on the initial weights")
    assert "note: diverging-dpsgd eps=1 (seed 0): training diverged: target (first of 2" in err
    assert row["guarantee"] == "(eps,delta)-DP" and 0.9 < float(row["eps_claimed"]) <= 1.0
    assert row["eps_lb_step"] != "" and row["verdict_step"] in ("not refuted", "inconclusive")
    for col in ("ate", "mia_auc", "eps_lb_onerun"):  # nothing trained to measure
        assert row[col] == "", col
    assert "target (first of 2 diverged models of 2) at epoch 1, step 3" in (out / "table.md").read_text()
    assert not list((tmp_path / "cache" / "model").glob("*.pt"))  # a diverged model is never cached
    # the row is the job's result: a re-run takes it from the cache, unchanged
    code, _ = smoke(tmp_path, "--plugin", str(PLUGIN), "--defense", "diverging-dpsgd", "--eps", "1",
                    "--attacks", "mia,audit", *LIGHT)
    assert code == 0 and table(out) == [row]
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert [r["value"] for r in rows if (r["component"], r["metric"]) == schema.JOB_FROM_CACHE] == [1.0]
    # the cost of a diverged row is broken down too: the bank until it diverged, and the audit that ran
    phases = {r["metric"]: r["value"] for r in rows if r["component"] == schema.RUN and r["metric"].startswith("time_")}
    assert set(phases) == {schema.phase_metric("bank"), schema.phase_metric("audit")}, phases
    wall = next(r["value"] for r in rows if (r["component"], r["metric"]) == schema.WALL_S)
    assert 0 < sum(phases.values()) <= wall


@pytest.mark.slow
def test_a_family_whose_own_model_diverges_leaves_the_rest_of_the_row(tmp_path: Path, monkeypatch) -> None:
    def diverges(bank, cfg):
        raise TrainingDiverged("boom", "audit", 2, 9, float("nan"))

    monkeypatch.setitem(FAMILIES, "tra", Family(diverges, "tra"))
    code, out = smoke(tmp_path, "--defense", "none", "--attacks", "tra,audit", *LIGHT)
    assert code == 0
    (row,) = table(out)
    assert row["diverged"] == "tra: audit at epoch 2, step 9 (loss nan)"
    assert row["ate"] != "" and row["eps_lb_step"] != "" and row["tra_success"] == ""


def grid_rows(diverged: tuple[str, float]) -> list[Row]:
    """Two defenses at eps 1, 2, 4 with an ATE and an AUC, except where `diverged` has only its note."""
    def row(d: str, e: float, source: tuple[str, str], value: float | str) -> Row:
        return Row(defense=d, eps_target=e, seed=0, component=source[0], metric=source[1], value=value)

    rows = []
    for d in ("dpsgd", "gani"):
        for e in (1.0, 2.0, 4.0):
            if (d, e) == diverged:
                rows.append(row(d, e, schema.DIVERGED, "shadow 4 at epoch 5, step 115 (loss nan)"))
                continue
            rows += [row(d, e, schema.ATE, 10.0 / e), row(d, e, schema.ATE_SD, 0.5), row(d, e, schema.MIA_AUC, 0.55),
                     row(d, e, schema.MIA_AUC_LO, 0.5), row(d, e, schema.MIA_AUC_HI, 0.6),
                     row(d, e, schema.PRIVACY_UNIT, "window")]
    return rows


def test_plots_and_tables_mark_the_diverged_point(tmp_path: Path) -> None:
    rows = grid_rows(("gani", 1.0))
    for source in (schema.ATE, schema.MIA_AUC):
        fig, ax = plt.subplots()
        assert _mark_diverged(ax, rows, source) == [1.0]
        (line,) = ax.lines
        assert line.get_marker() == "x" and list(line.get_xdata()) == [1.0]
        plt.close(fig)
        fig, ax = plt.subplots()
        assert _mark_diverged(ax, grid_rows(("none", 0.0)), source) == [] and not ax.lines  # nothing lost
        plt.close(fig)
    ate_eps_plot(rows, tmp_path / "ate.png")
    mia_eps_plot(rows, tmp_path / "mia.png")
    assert (tmp_path / "ate.png").stat().st_size > 0 and (tmp_path / "mia.png").stat().st_size > 0
    table = build_table(rows)
    (gani1,) = [r for r in table if r["defense"] == "gani" and r["eps_target"] == 1.0]
    assert gani1["ate"] is None and gani1["diverged"].startswith("shadow 4")
    assert "shadow 4 at epoch 5, step 115 (loss nan)" in to_markdown(table)
    assert diverged_notes(rows) == ["gani eps=1 (seed 0): training diverged: shadow 4 at epoch 5, step 115 (loss nan)"]


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_a_finite_loss_with_a_non_finite_gradient_stops_before_the_defense(name: str, monkeypatch) -> None:
    # what diverged a `default` GANI bank: the loss was finite, a gradient was not, and the
    # defense's SVD failed on it in a worker instead of the training reporting where it diverged
    import targets.train as train
    from defenses import build_defense
    from defenses.base import TrainingPlan
    from targets.model import ModelConfig, build_model

    model = build_model(ModelConfig(variant="pico"), generator=torch.Generator().manual_seed(0))
    defense = build_defense(name, {}, TrainingPlan(dataset_size=640, batch_size=8, steps=10,
                                                   eps=1.0 if DEFENSES[name].takes_eps else None, delta=1e-5))
    x, y = torch.randn(8, 6, 200, generator=torch.Generator().manual_seed(1)), torch.zeros(8, 2)
    real_ps, real_batch = train.per_sample_gradients, train.batch_gradient

    def poisoned(real):
        def grads(*args, **kwargs):
            loss, g = real(*args, **kwargs)
            first = next(iter(g))
            return loss, {**g, first: torch.full_like(g[first], float("inf"))}
        return grads

    monkeypatch.setattr(train, "per_sample_gradients", poisoned(real_ps))
    monkeypatch.setattr(train, "batch_gradient", poisoned(real_batch))
    monkeypatch.setattr(defense, "release", lambda *a, **k: pytest.fail("the defense saw a non-finite gradient"))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    groups = np.arange(8) // 2 if defense.unit_sampling() is not None else None
    loss = train.train_step(model, defense, opt, x, y, torch.rand(8, model.n_drop), generator=torch.Generator(),
                            groups=groups)
    assert torch.isnan(loss)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # no step taken


def test_a_diverged_one_run_model_leaves_the_step_audit_standing(monkeypatch) -> None:
    step = Measure(schema.AUDIT_STEP, "eps_lb", 1.5)
    monkeypatch.setattr(audit_run, "step_family", lambda *args: FamilyResult([step]))

    def diverges(*args, **kwargs):
        raise TrainingDiverged("boom", "audit", 6, 156, float("nan"))

    monkeypatch.setitem(audit_run.ONE_RUN, "whitebox", diverges)
    bank = SimpleNamespace(target=None, recipe=None, train_idx=None, val_idx=None, cache=None,
                           windows=SimpleNamespace(windows_of=lambda recordings: None),
                           splits=SimpleNamespace(test=None))
    found = {(m.component, m.metric): m.value
             for m in audit_run.run_family(bank, audit_run.AuditRunConfig(onerun_canaries=10)).measures}
    assert found[(schema.AUDIT_STEP, "eps_lb")] == 1.5
    assert found[(schema.AUDIT_ONERUN, "diverged")] == "audit at epoch 6, step 156 (loss nan)"
    assert (schema.AUDIT_ONERUN, "eps_lb") not in found


def test_the_headline_shows_the_attacks_of_a_row_whose_attack_model_alone_diverged() -> None:
    row = {"defense": "none", "eps_target": None, "diverged": "audit: audit at epoch 6, step 156 (loss nan)",
           "ate": 8.0, "ate_sd": 1.5, "mia_auc": 0.8, "mia_attack": "lira_rec"}
    cells = headline_cells(row)
    assert not any(c.startswith("diverged") for c in cells) and "lira_rec 0.800" in cells[8]
    bank_lost = {"defense": "gani", "eps_target": 1.0, "diverged": "shadow 1 at epoch 5, step 45 (loss nan)"}
    assert headline_cells(bank_lost)[8] == "diverged: shadow 1 at epoch 5, step 45 (loss nan)"
