"""The pipeline layer: one config identity for the job cache, the gate and the run folder; the
attack-family registry; the defense seam that attacks and audits use."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

import run_audit
from core import schema
from defenses import DEFENSES, DefenseSpec, TrainingPlan, build_defense
from defenses.base import Defense
from pipeline.config import ATTACK_FAMILIES, gate_digest, job_key, jobs, run_digest
from pipeline.families import FAMILIES
from reports.columns import views
from reports.paper import PAPER_ROWS


def config(*flags: str):
    return run_audit.load_config(run_audit.build_parser().parse_args(["--profile", "smoke", *flags]))


def test_job_key_depends_on_what_determines_the_row_only() -> None:
    base = config("--defense", "dpsgd,gani", "--eps", "1")
    key = job_key(base, "dpsgd", 1.0, 0)
    # other rows, the number of seeds and the profile's name do not change this row's numbers
    assert job_key(config("--defense", "dpsgd", "--eps", "1,2", "--seeds", "3"), "dpsgd", 1.0, 0) == key
    assert job_key(dataclasses.replace(base, profile="renamed"), "dpsgd", 1.0, 0) == key
    assert job_key(config("--defense", "dpsgd", "--set", "defense_settings.gani.rank=3"), "dpsgd", 1.0, 0) == key
    # its own defense's settings, its eps, its seed and any shared section do
    changed = [job_key(base, "dpsgd", 2.0, 0), job_key(base, "dpsgd", 1.0, 1), job_key(base, "gani", 1.0, 0),
               job_key(config("--defense", "dpsgd", "--set", "defense_settings.dpsgd.max_grad_norm=2"),
                       "dpsgd", 1.0, 0),
               job_key(config("--defense", "dpsgd", "--set", "train.epochs=3"), "dpsgd", 1.0, 0)]
    assert len({key, *changed}) == 1 + len(changed)


def test_a_job_key_holds_its_plugin_files_content_and_the_config_carries_specs(tmp_path: Path) -> None:
    plugin = tmp_path / "mine.py"
    plugin.write_text((Path(__file__).parent / "plugins" / "low_rank.py").read_text())
    cfg = config("--plugin", str(plugin), "--defense", "truncate,dpsgd")
    spec = cfg.defense_spec("truncate")
    assert spec.plugin.path == str(plugin.resolve()) and spec.settings == {"rank": 2}
    assert cfg.defense_spec("dpsgd").plugin is None and cfg.defense_spec("dpsgd") == DefenseSpec.builtin("dpsgd")
    key = job_key(cfg, "truncate", None, 0)
    assert job_key(config("--plugin", str(plugin), "--defense", "truncate"), "truncate", None, 0) == key
    plugin.write_text(plugin.read_text() + "# edited\n")  # another file content: another job
    assert job_key(config("--plugin", str(plugin), "--defense", "truncate"), "truncate", None, 0) != key
    # the catalog is read once: a copy of the config with other rows keeps it
    assert dataclasses.replace(cfg.run, eps=(2.0,)).catalog is cfg.run.catalog


def test_gate_and_run_folder_digests_are_built_from_the_job_keys() -> None:
    one = config("--defense", "dpsgd")
    three = config("--defense", "dpsgd", "--seeds", "3")
    other = config("--defense", "dpsgd", "--eps", "2")
    assert gate_digest(one) == gate_digest(three) != gate_digest(other)  # seeds are not part of a baseline
    assert run_digest(one) != run_digest(three)  # but they are part of a run folder's identity
    # the eps list does not matter for a row that takes no eps
    assert gate_digest(config("--defense", "none", "--eps", "2")) == gate_digest(config("--defense", "none"))
    assert jobs(config("--defense", "none,dpsgd", "--eps", "1,2")) == [("none", None), ("dpsgd", 1.0),
                                                                        ("dpsgd", 2.0)]


def test_every_family_is_registered_with_an_entry_point_and_a_config_section() -> None:
    cfg = config()
    assert tuple(FAMILIES) == ATTACK_FAMILIES
    for name, family in FAMILIES.items():
        assert callable(family.run)
        assert dataclasses.is_dataclass(getattr(cfg, family.section)), name


def _plan() -> TrainingPlan:
    return TrainingPlan(dataset_size=1000, batch_size=50, steps=40, eps=1.0, delta=1e-5)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_the_defense_seam_declares_what_attacks_may_ask(name: str) -> None:
    d = build_defense(name, {}, _plan())
    assert isinstance(d, DEFENSES[name]) and isinstance(d, Defense)
    clip, rank = d.clip_norm(), d.subspace_rank()
    assert clip is None or (isinstance(clip, float) and clip > 0)
    assert rank is None or (isinstance(rank, int) and rank >= 1)
    settings = d.config.to_dict()
    # the declarations follow the config: changing the declared field changes the answer
    for field, value in (("max_grad_norm", 3.0), ("clip", 3.0)):
        if field in settings and clip is not None:
            assert build_defense(name, {field: value}, _plan()).clip_norm() == 3.0
    if "rank" in settings:
        assert rank == settings["rank"] and build_defense(name, {"rank": 4}, _plan()).subspace_rank() == 4


def test_clip_norm_bounds_a_per_sample_contribution() -> None:
    # for the per-sample defenses, the declared C is the norm bound of the clipped contributions:
    # with sigma = 0 a single huge example's release is its clipped vector / B_exp, of norm C / B_exp
    for name in ("dpsgd", "adaclip"):
        d = build_defense(name, {"noise_multiplier": 0.0}, _plan())
        grads = {"w": torch.full((1, 4, 3), 100.0)}
        out = d.release(grads, generator=torch.Generator().manual_seed(0))
        assert float(out["w"].norm()) * _plan().batch_size == pytest.approx(d.clip_norm(), rel=1e-4)


def test_family_results_use_schema_components() -> None:
    # the component names a family may emit are those of core/schema.py
    fixed = {schema.MIA_BEST, schema.MIA_SEEDS, schema.MEMORISATION, schema.GIA, schema.GIA_BEST, schema.TRA,
             schema.TRA_DETAIL, schema.TRA_SEEDS,
             schema.AUDIT_STEP, schema.AUDIT_ONERUN}
    assert schema.mia_component("lira", "pooled", "recording") == "mia.lira.pooled.recording"
    assert schema.gia_component("invertgrad", "final") == "gia.invertgrad.final"
    assert schema.gia_component("adaptive", "early", 4) == "gia.adaptive.early.b4"
    assert all(src[0] in fixed | {schema.UTILITY, schema.UTILITY_NAIVE, schema.UTILITY_BANK, schema.CLIPPING,
                                  schema.GUARANTEE, schema.RUN, schema.TUNING}
               for src in views().sources.values())
    # the catalogue checks its own partners (tests/test_columns.py); the paper's columns are named apart
    named = {c for row in PAPER_ROWS.values() for c in row}
    assert named <= set(views().columns), sorted(named - set(views().columns))
    assert set(views().sources) | set(views().keys) | {"seeds"} == set(views().columns)
