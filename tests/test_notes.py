"""Generated notes: every kept folder's NOTES.md, results/README.md and the generated blocks of the
README and docs/ equal what `python run_audit.py --write-notes` produces from the kept folders;
the README stays a front door (size, no commit hashes, machine paths or timings in its prose);
each check fails on a planted edit."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

import run_audit
from core.provenance import collect
from core.results import Row
from pipeline.notes import render_all, stale_generated
from reports.headline import END, block_specs, replace_blocks
from reports.notes import KeptFolder, folder_notes

ROOT = Path(__file__).resolve().parents[1]
README_LIMIT = 15_000
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
MACHINE_PATH = re.compile(r"(?<![\w.])(?:/work/|/tmp/|/home/|/root/|/Users/|/mnt/|/var/|[A-Z]:\\)")
TIMING = re.compile(r"\b\d+(?:\.\d+)?\s?(?:ms|s|sec|seconds?|min|minutes?|h|hours?)\b(?!-)")


def prose(text: str) -> str:
    """The README without its generated blocks (those are the kept folders' numbers)."""
    return re.sub(r"<!-- begin generated:.*?" + re.escape(END), "", text, flags=re.S)


def prose_problems(text: str) -> list[str]:
    body = prose(text)
    found = [f"commit hash {m}" for m in HASH.findall(body)]
    found += [f"machine path {m}" for m in MACHINE_PATH.findall(body)]
    found += [f"timing {m}" for m in TIMING.findall(body)]
    return found


def test_the_readme_is_a_front_door() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.encode()) <= README_LIMIT, f"README.md is {len(text.encode())} bytes, over {README_LIMIT}"
    assert prose_problems(text) == []
    assert block_specs(text), "the README's headline table is a generated block"


@pytest.mark.parametrize("planted", ["Built at commit 7e20771 on main.", "See /work/main/runs/x.",
                                     "It takes 792 s on 2 cores.", "about 13 minutes"])
def test_the_prose_rules_catch_a_planted_line(planted: str) -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert prose_problems(text + "\n" + planted + "\n")


def test_numbers_inside_a_generated_block_are_not_prose() -> None:
    assert prose_problems("a <!-- begin generated: x -->\n took 792 s at 7e20771\n<!-- end generated --> b") == []


def test_every_generated_file_is_current() -> None:
    stale = [str(p.relative_to(ROOT)) for p in stale_generated(ROOT, run_audit.resolve_command)]
    assert stale == [], f"regenerate with `python run_audit.py --write-notes`: {stale}"


def _copy_repo_texts(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "results", tmp_path / "results")
    shutil.copytree(ROOT / "tests" / "plugins", tmp_path / "tests" / "plugins")  # what kept plug-in runs load
    (tmp_path / "docs").mkdir()
    for doc in ("README.md", "docs/findings.md", "docs/columns.md"):
        shutil.copy(ROOT / doc, tmp_path / doc)
    return tmp_path


def test_a_planted_edit_in_a_generated_text_is_found(tmp_path: Path) -> None:
    repo = _copy_repo_texts(tmp_path)
    assert stale_generated(repo, run_audit.resolve_command) == []
    readme = repo / "README.md"
    text = readme.read_text(encoding="utf-8")
    block = text[text.index("<!-- begin generated"):text.index(END)]
    number = re.search(r"\d+\.\d\d", block).group(0)
    readme.write_text(text.replace(block, block.replace(number, "9" + number, 1)), encoding="utf-8")
    notes = next((repo / "results").rglob("NOTES.md"))
    notes.write_text(notes.read_text(encoding="utf-8") + "hand-written line\n", encoding="utf-8")
    assert set(stale_generated(repo, run_audit.resolve_command)) == {readme, notes}


def test_write_notes_regenerates_what_is_stale(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    repo = _copy_repo_texts(tmp_path)
    index = repo / "results" / "README.md"
    index.write_text("stale\n", encoding="utf-8")
    monkeypatch.setattr(run_audit, "REPO", repo)
    assert run_audit.main(["--write-notes", "--quiet"]) == 0
    assert stale_generated(repo, run_audit.resolve_command) == []


def _row(metric: str, value, component: str = "run", defense: str = "dpsgd", eps: float | None = 1.0) -> Row:
    return Row(defense=defense, eps_target=eps, seed=0, component=component, metric=metric, value=value)


def test_a_folders_notes_say_what_the_run_recorded() -> None:
    rows = (_row("eps_lb", 4.4095, "audit.onerun"), _row("max_certifiable", 4.4118, "audit.onerun"),
            _row("eps_claimed", 8.0, "audit.onerun"),
            _row("eps_lb", 0.0, "audit.step"), _row("max_certifiable", 11.82, "audit.step"),
            _row("fpr_min", 0.02, "mia.best"), _row("diverged", "shadow 3 at epoch 2, step 5 (loss nan)"),
            _row("job_from_cache", 1.0), _row("models_from_cache", 2.0), _row("n_models", 8.0),
            _row("wall_s", 12.5))
    prov = collect(["--defense", "dpsgd", "--eps", "1"], device="cpu")
    text = folder_notes(KeptFolder(path="results/x", config={"profile": "smoke", "run": {"defenses": ["dpsgd"],
                                                                                         "eps": [1.0]}},
                                   provenance=prov, rows=rows, differs=()))
    assert "python run_audit.py --defense dpsgd --eps 1" in text
    assert f"{prov['cores']} CPU cores" in text
    assert "one-run audit bound at its ceiling 4.41" in text  # 4.4095 prints as its ceiling 4.41
    assert "step audit bound 0: inconclusive" in text
    assert "TPR at 1 % and 0.1 % FPR is n/a" in text
    assert "one-run audit ceiling 4.41 is not above the claim 8: this audit could not have refuted it" in text
    assert "training diverged: shadow 3 at epoch 2" in text
    assert "2 of 8 bank models came from the cache" in text
    assert "wall time: 12 s over 1 job(s)" in text


def test_a_block_without_its_end_is_refused() -> None:
    with pytest.raises(ValueError, match="has no"):
        replace_blocks("<!-- begin generated: grid results -->\nno end", lambda spec: "")
    assert replace_blocks("a\n<!-- begin generated: s -->\nold\n" + END + "\nb", lambda s: f"new {s}\n") == (
        "a\n<!-- begin generated: s -->\nnew s\n" + END + "\nb")


def test_provenance_records_the_command_and_the_machine(tmp_path: Path) -> None:
    prov = collect(["--profile", "smoke", "--defense", "none"], device="cpu")
    assert prov["command"] == "python run_audit.py --profile smoke --defense none"
    assert prov["argv"] == ["--profile", "smoke", "--defense", "none"] and prov["recorded"] is True
    assert prov["cores"] >= 1 and prov["device"] == "cpu" and prov["torch"]
    json.dumps(prov)  # a plain JSON record


def test_every_kept_folder_has_provenance_and_is_rendered() -> None:
    texts = render_all(ROOT, run_audit.resolve_command)
    folders = sorted(p.parent for p in (ROOT / "results").rglob("results.jsonl"))
    assert folders
    for folder in folders:
        assert (folder / "provenance.json").is_file(), f"{folder.relative_to(ROOT)} has no provenance.json"
        assert folder / "NOTES.md" in texts


def test_the_index_lists_a_folder_of_older_settings_as_such(tmp_path: Path) -> None:
    repo = _copy_repo_texts(tmp_path)
    folder = repo / "results" / "default-eps1" / "gani"
    argv = json.loads((folder / "provenance.json").read_text())["argv"]
    (folder / "config.json").write_text(json.dumps(run_audit.resolve_command(argv).to_dict()))  # today's settings
    before = render_all(repo, run_audit.resolve_command)[repo / "results" / "README.md"].splitlines()
    line = next(x for x in before if "`default-eps1/gani`" in x)
    assert "| current |" in line  # a kept row of today's settings
    stale = {x.split("`default-eps1/")[1].split("`")[0] for x in before
             if "`default-eps1/" in x and "| current |" not in x}  # already older: they stay marked
    cfg = json.loads((folder / "config.json").read_text())
    cfg["train"]["epochs"] += 1
    (folder / "config.json").write_text(json.dumps(cfg))
    (repo / "results" / "default-eps1" / "none" / "provenance.json").unlink()
    texts = render_all(repo, run_audit.resolve_command)
    index = texts[repo / "results" / "README.md"]
    line = next(x for x in index.splitlines() if "`default-eps1/gani`" in x)
    assert "older settings: 1 differ (`train.epochs`)" in line
    line = next(x for x in index.splitlines() if "`default-eps1/none`" in x)
    assert "not comparable (its command was not recorded)" in line
    readme = texts[repo / "README.md"]
    # the first cell: the defense, its tuned setting where it has one, then the mark
    first = [x.split("|")[1].strip() for x in readme.splitlines() if x.startswith("| `")]
    marked = {c.split("`")[1] for c in first if c.endswith(" †")}
    assert marked == {"none", "gani"} | stale


def test_a_merge_records_its_sources_and_may_not_overwrite_one(tmp_path: Path) -> None:
    a, b = ROOT / "results" / "default-grid" / "none", ROOT / "results" / "default-grid" / "dpsgd-eps1"
    out = tmp_path / "merged"
    assert run_audit.main(["--report-only", str(a), "--report-only", str(b), "--out", str(out), "--quiet"]) == 0
    prov = json.loads((out / "provenance.json").read_text())
    assert [p["argv"] for p in prov["merged_from"]] == [["--defense", "none"], ["--defense", "dpsgd", "--eps", "1"]]
    copy = tmp_path / "copy"
    shutil.copytree(a, copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    assert run_audit.main(["--report-only", str(copy), "--out", str(copy), "--quiet"]) == 2
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before


def test_a_command_todays_cli_refuses_makes_a_folder_not_comparable(tmp_path: Path) -> None:
    repo = _copy_repo_texts(tmp_path)
    prov_path = repo / "results" / "default-grid" / "none" / "provenance.json"
    prov = json.loads(prov_path.read_text())
    prov["argv"] = ["--defense", "none", "--no-such-flag"]
    prov_path.write_text(json.dumps(prov))
    index = render_all(repo, run_audit.resolve_command)[repo / "results" / "README.md"]
    line = next(x for x in index.splitlines() if "`default-grid/none`" in x)
    assert "not comparable (today's code refuses its command: flags this version does not know: --no-such-flag)" in line


def test_a_folder_made_in_another_checkout_reads_its_plugins_at_the_paths_its_command_named(tmp_path: Path) -> None:
    """config.json holds each plug-in's absolute path where the run was made. A checkout that is
    gone no longer makes the folder not comparable: a file is read at the repository-relative path
    the command named, but only when that path ends the recorded one."""
    repo = _copy_repo_texts(tmp_path)
    cfg_path = repo / "results" / "zoo" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    named = [p.split("/tests/", 1)[1] for p in cfg["run"]["plugins"]]
    cfg["run"]["plugins"] = [f"/gone/checkout/tests/{p}" for p in named]
    cfg_path.write_text(json.dumps(cfg))

    def zoo_line() -> str:
        index = render_all(repo, run_audit.resolve_command)[repo / "results" / "README.md"]
        return next(x for x in index.splitlines() if x.startswith("| `zoo` |"))

    assert "not comparable" not in zoo_line() and ("| current |" in zoo_line() or "older settings" in zoo_line())
    cfg["run"]["plugins"][0] = "/gone/checkout/elsewhere/data_noise.py"  # no named path ends it
    cfg_path.write_text(json.dumps(cfg))
    assert "not comparable (today's code cannot read its config" in zoo_line()
