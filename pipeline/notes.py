"""The kept run folders under results/, read as data, and every text generated from them: each
folder's NOTES.md, the index results/README.md, the generated blocks of README.md and docs/, and
docs/columns.md from the column catalogue (docs/results.md).

`render_all` returns {path: text} and writes nothing; the CLI's `--write-notes` writes it, and
tests/test_notes.py checks that the committed files equal it. Whether a folder is *current* is
decided by re-resolving its recorded command with today's code and profiles (`resolve`, the CLI's
own config builder) and comparing that config with the folder's `config.json`, key by key.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.results import read_rows
from defenses import BUILTIN
from pipeline.config import AuditConfig
from pipeline.run import config_from_saved, settings_differ
from reports.ablation import ablation_block
from reports.audit_block import audit_block
from reports.cost import cost_block
from reports.frontier_block import frontier_block
from reports.glossary import glossary_markdown
from reports.headline import block_specs, replace_blocks, rows_block
from reports.notes import KeptFolder, folder_notes, index_markdown, read_provenance
from reports.table import build_table
from reports.tuning import tuning_doc_block
from reports.zoo import zoo_block

RESULTS = "results"
DOCS_WITH_BLOCKS = ("README.md", "docs/findings.md")
Resolve = Callable[[list[str]], AuditConfig]  # CLI arguments -> the config today's code makes of them


def find_folders(repo: Path) -> list[Path]:
    """Every kept run folder (config.json and results.jsonl) under results/, sorted."""
    root = repo / RESULTS
    return sorted(p.parent for p in root.rglob("results.jsonl") if (p.parent / "config.json").is_file())


def read_folder(repo: Path, folder: Path, resolve: Resolve) -> KeptFolder:
    """One kept folder, with the config keys in which it differs from what its recorded command
    gives today (its config.json read as today's code reads older ones, pipeline/run.py)."""
    rel = folder.relative_to(repo).as_posix()
    try:
        config = json.loads((folder / "config.json").read_text(encoding="utf-8"))
        rows = tuple(read_rows(folder / "results.jsonl"))
        provenance = read_provenance(folder)
    except (OSError, json.JSONDecodeError, TypeError) as exc:
        raise InputError(f"{rel}: not a readable run folder ({exc})") from exc

    def not_comparable(why: str) -> KeptFolder:
        return KeptFolder(path=rel, config=config, provenance=provenance, rows=rows, differs=None,
                          why_not_comparable=why)

    if (provenance or {}).get("merged_from") is not None:
        return not_comparable("a --report-only merge of other folders: compare its sources")
    argv = (provenance or {}).get("argv")
    if not isinstance(argv, list):
        return not_comparable("its command was not recorded")
    try:
        kept = config_from_saved(_plugins_here(config, argv, repo), folder)
    except InputError as exc:
        return not_comparable(f"today's code cannot read its config: {exc}")
    try:
        today = resolve([str(a) for a in argv])
    except InputError as exc:
        return not_comparable(f"today's code refuses its command: {exc}")
    return KeptFolder(path=rel, config=config, provenance=provenance, rows=rows,
                      differs=tuple(settings_differ(kept, today)))


def _plugins_here(config: dict, argv: list, repo: Path) -> dict:
    """config.json records each plug-in file by its absolute path in the checkout the run was made
    in. Where that checkout is gone (a git worktree, another machine), a file is read at the
    repository-relative path the command named, if that path ends the recorded one; the comparison
    itself ignores where plug-in files lay (pipeline/run.py)."""
    named = [str(argv[i + 1]) for i, a in enumerate(argv[:-1]) if a == "--plugin"]
    recorded = (config.get("run") or {}).get("plugins") or []

    def here(path: str) -> str:
        if Path(path).exists():
            return path
        tails = [q for q in named if not Path(q).is_absolute() and path.endswith("/" + q.lstrip("./"))]
        return str(repo / tails[0]) if tails and (repo / tails[0]).is_file() else path

    if not isinstance(recorded, list) or not all(isinstance(p, str) for p in recorded):
        return config  # malformed: config_from_saved names it
    return {**config, "run": {**config["run"], "plugins": [here(p) for p in recorded]}}


def _order(rows: list) -> list:
    """Rows in the order of `--defense all` (plug-ins after the built-ins), then eps, then seed."""
    def key(r: Any) -> tuple:
        rank = BUILTIN.index(r.defense) if r.defense in BUILTIN else len(BUILTIN)
        return rank, r.defense, -1.0 if r.eps_target is None else r.eps_target, r.seed
    return sorted(rows, key=key)


def _refuse_shared_jobs(spec: str, folders: list[KeptFolder]) -> None:
    """As `--report-only` merges: a job held by two folders has no one row."""
    owner: dict[tuple, str] = {}
    for f in folders:
        for job in {(r.defense, r.eps_target, r.seed) for r in f.rows}:
            if job in owner:
                raise InputError(f"generated block {spec!r}: job {job} is in both {owner[job]} and {f.path}")
            owner[job] = f.path


def _frontier(spec: str, parts: list[str], chosen: list[KeptFolder], source: str) -> str:
    """The frontier block: the folders run with public-data tuning, and those run without it beside them."""
    if len(parts) == 3 and not parts[2].startswith("ref="):
        raise InputError(f"generated block {spec!r}: the third part is ref=NAME")
    ref = parts[2][4:] if len(parts) == 3 else None
    tuned = [f for f in chosen if (f.config.get("tune") or {}).get("mode") == "public"]
    off = [f for f in chosen if f not in tuned]
    for group in (tuned, off):
        _refuse_shared_jobs(spec, group)
    main = tuned or off  # what the frontier is drawn from
    if ref is not None and ref not in {r.defense for f in main for r in f.rows}:
        raise InputError(f"generated block {spec!r}: no row of {ref!r} under {source}")
    untuned = build_table(_order([r for f in off for r in f.rows])) if tuned else []
    return frontier_block(build_table(_order([r for f in main for r in f.rows])), source, ref=ref,
                          untuned=untuned, stale=any(not f.current for f in chosen))


def render_block(spec: str, folders: list[KeptFolder]) -> str:
    """A block's body from its spec: `headline FOLDER [eps=E]` (the kept folders under FOLDER, only
    the jobs at eps E and those without eps), `grid FOLDER` (every job under FOLDER), `zoo FOLDER`
    (the planted bugs beside their twins, reports/zoo.py), `audits FOLDER` (every claim, bound,
    ceiling, power and verdict of the audits, reports/audit_block.py), `frontier FOLDER [ref=NAME]`
    (ATE with its interval against the claimed and audited eps, and NAME's ATE against each other
    defense's, reports/frontier_block.py), `cost FOLDER` (each job's phase times, folder by folder,
    reports/cost.py: the same job may be in several folders there), `tuning FOLDER` (every trial of
    every job's public-data search, reports/tuning.py) or `ablation FOLDER` (its folders as steps
    that switch a defense's parts on one by one, each beside the step before, reports/ablation.py:
    the same job is in several folders there too)."""
    parts = spec.split()
    kinds = {"headline": (2, 3), "grid": (2, 3), "zoo": (2,), "audits": (2,), "frontier": (2, 3), "cost": (2,),
             "tuning": (2,), "ablation": (2,)}
    if not parts or parts[0] not in kinds or len(parts) not in kinds[parts[0]]:
        raise InputError(f"generated block {spec!r}: expected 'headline FOLDER [eps=E]', 'grid FOLDER', "
                         "'zoo FOLDER', 'audits FOLDER', 'frontier FOLDER [ref=NAME]', 'cost FOLDER', "
                         "'tuning FOLDER' or 'ablation FOLDER'")
    source = parts[1].rstrip("/")
    chosen = [f for f in folders if f.path == source or f.path.startswith(source + "/")]
    if not chosen:
        raise InputError(f"generated block {spec!r}: no kept run folder under {source}")
    if parts[0] == "cost":  # times of one job made twice (before and after a change) stand side by side
        return cost_block(chosen, source)
    if parts[0] == "ablation":  # one job at other settings, step by step
        return ablation_block([(f, build_table(_order(list(f.rows)))) for f in chosen], source,
                              stale=any(not f.current for f in chosen))
    if parts[0] == "frontier":  # a job tuned and the same job with --tune off stand side by side
        return _frontier(spec, parts, chosen, source)
    _refuse_shared_jobs(spec, chosen)
    rows = [r for f in chosen for r in f.rows]
    if len(parts) == 3:
        if not parts[2].startswith("eps="):
            raise InputError(f"generated block {spec!r}: the third part is eps=E")
        eps = float(parts[2][4:])
        rows = [r for r in rows if r.eps_target is None or r.eps_target == eps]
        used = {(r.defense, r.eps_target) for r in rows}
        chosen = [f for f in chosen if any((r.defense, r.eps_target) in used for r in f.rows)]
    stale = {(r.defense, r.eps_target) for f in chosen if not f.current for r in f.rows}
    if parts[0] == "zoo":
        return zoo_block(build_table(_order(rows)), source, stale=bool(stale))
    if parts[0] == "audits":
        return audit_block(build_table(_order(rows)), source, stale=bool(stale))
    if parts[0] == "tuning":
        return tuning_doc_block(_order(rows), source, stale=bool(stale))
    return rows_block(build_table(_order(rows)), source, n_folders=len(chosen), stale=stale)


def render_all(repo: Path, resolve: Resolve) -> dict[Path, str]:
    """Every generated text of the repository at `repo`: {path: text}."""
    folders = [read_folder(repo, f, resolve) for f in find_folders(repo)]
    out: dict[Path, str] = {repo / f.path / "NOTES.md": folder_notes(f) for f in folders}
    out[repo / "docs" / "columns.md"] = glossary_markdown()  # the column catalogue's glossary
    if folders:
        out[repo / RESULTS / "README.md"] = index_markdown(folders, RESULTS)
    for doc in DOCS_WITH_BLOCKS:
        path = repo / doc
        if path.exists():
            text = path.read_text(encoding="utf-8")
            if block_specs(text):
                try:
                    out[path] = replace_blocks(text, lambda spec: render_block(spec, folders))
                except ValueError as exc:
                    raise InputError(f"{doc}: {exc}") from exc
    return out


def stale_generated(repo: Path, resolve: Resolve) -> list[Path]:
    """The generated files whose committed text differs from what `render_all` gives (or that are missing)."""
    out = []
    for path, text in render_all(repo, resolve).items():
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            out.append(path)
    return out
