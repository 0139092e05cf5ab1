"""The import direction of docs/architecture.md section 1, checked statically on every import statement:

    core <- defenses <- targets <- attacks <- pipeline <- run_audit,   reports <- pipeline

`reports` imports `core` only. Inside `attacks`, a family package (mia, gia, tra, audit) imports no
other family, only the shared top-level modules; inside a family, and in `defenses`, a plug-in (a
registry key's module) imports no peer plug-in: shared pieces live in the family's base modules.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from attacks.audit.run import ONE_RUN
from attacks.gia import GIA_ATTACKS
from attacks.mia import MIA_ATTACKS
from core.backends import BACKENDS
from defenses import DEFENSES
from targets.data.sources import LOADERS

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "core": {"core"},
    "defenses": {"core", "defenses"},
    "targets": {"core", "defenses", "targets"},
    "attacks": {"core", "defenses", "targets", "attacks"},
    "reports": {"core", "reports"},
    "pipeline": {"core", "defenses", "targets", "attacks", "reports", "pipeline"},
}
PROJECT = set(ALLOWED) | {"run_audit"}
FAMILIES = ("mia", "gia", "tra", "audit")
SHARED = {"attacks", "attacks.bank", "attacks.seeds", "attacks.stats"}  # what every family may import at the top level
PLUGINS = {  # package -> the registry whose keys name its plug-in modules
    "defenses": set(DEFENSES),
    "attacks.mia": set(MIA_ATTACKS),
    "attacks.gia": set(GIA_ATTACKS),
    "attacks.audit": set(ONE_RUN),  # the one-run audit's two kinds
    "targets.data": set(LOADERS),  # the file loaders; their shared helpers live in targets/data/recording.py
    "core.backends": set(BACKENDS),
}


def imported_modules(path: Path) -> set[str]:
    """Every absolute module name imported by the file (`from a.b import c` gives a.b and a.b.c)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def test_no_relative_imports() -> None:
    """The checks here read absolute module names only, so a relative import would slip past them."""
    for package in ALLOWED:
        for f in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(f.read_text(), filename=str(f))
            rel = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level > 0]
            assert not rel, f"{f.relative_to(ROOT)}: relative import at line(s) {rel}"


def imported_packages(path: Path) -> set[str]:
    return {m.split(".")[0] for m in imported_modules(path)} & PROJECT


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_lower_layers(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"package {package} has no modules"
    for f in files:
        bad = imported_packages(f) - ALLOWED[package]
        assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)}, against docs/architecture.md section 1"


def test_checker_catches_a_violation(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import numpy\nfrom attacks.x import y\nimport reports.table\n")
    assert imported_packages(f) == {"attacks", "reports"}
    assert imported_modules(f) >= {"attacks.x", "attacks.x.y", "reports.table"}


def test_nothing_imports_run_audit() -> None:
    for package in ALLOWED:
        for f in (ROOT / package).rglob("*.py"):
            assert "run_audit" not in imported_packages(f), f


@pytest.mark.parametrize("family", FAMILIES)
def test_a_family_imports_no_other_family(family: str) -> None:
    others = {f"attacks.{o}" for o in FAMILIES if o != family}
    for f in sorted((ROOT / "attacks" / family).glob("*.py")):
        mods = {m for m in imported_modules(f) if m.startswith("attacks")}
        bad = {m for m in mods if any(m == o or m.startswith(o + ".") for o in others)}
        assert not bad, f"{f.relative_to(ROOT)} imports another family: {sorted(bad)}"
        outside = {".".join(m.split(".")[:2]) for m in mods if m.split(".")[:2] != ["attacks", family]}
        assert outside <= SHARED, f"{f.relative_to(ROOT)} imports {sorted(outside - SHARED)} outside its family"


def test_attacks_top_level_holds_only_the_shared_modules() -> None:
    top = sorted(p.stem for p in (ROOT / "attacks").glob("*.py") if p.stem != "__init__")
    assert top == ["bank", "seeds", "stats"], top
    folders = sorted(p.name for p in (ROOT / "attacks").iterdir() if p.is_dir() and p.name != "__pycache__")
    assert folders == sorted(FAMILIES), folders


@pytest.mark.parametrize("package", sorted(PLUGINS))
def test_a_plugin_imports_no_peer_plugin(package: str) -> None:
    folder = ROOT.joinpath(*package.split("."))
    keys = PLUGINS[package]
    for key in sorted(keys):
        f = folder / f"{key.replace('-', '_')}.py"  # a key's file: "-" written "_"
        assert f.exists(), f"registry key {key!r} of {package} has no module {f.relative_to(ROOT)}"
        peers = {f"{package}.{k.replace('-', '_')}" for k in keys if k != key}
        bad = {m for m in imported_modules(f) if any(m == p or m.startswith(p + ".") for p in peers)}
        assert not bad, f"{f.relative_to(ROOT)} imports peer plug-in(s) {sorted(bad)}"


def drawing_calls(path: Path) -> list[str]:
    """What in a file writes to the terminal itself: a progress-bar import, print(), sys.stdout/stderr."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = sorted(m for m in imported_modules(path) if m.split(".")[0] == "tqdm")
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
            found.append(f"print() at line {node.lineno}")
        elif isinstance(node, ast.Attribute) and node.attr in ("stdout", "stderr") and \
                isinstance(node.value, ast.Name) and node.value.id == "sys":
            found.append(f"sys.{node.attr} at line {node.lineno}")
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_only_the_cli_draws_on_the_terminal(package: str) -> None:
    """Library code returns numbers and logs; progress goes out as log records (core/progress.py)."""
    for f in sorted((ROOT / package).rglob("*.py")):
        calls = drawing_calls(f)
        assert not calls, f"{f.relative_to(ROOT)}: {calls}; only run_audit.py draws"


def test_the_drawing_check_catches_each_kind(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("import sys\nfrom tqdm.auto import tqdm\nprint(1)\nsys.stderr.write('x')\nlog.info('fine')\n")
    assert drawing_calls(f) == ["tqdm.auto", "tqdm.auto.tqdm", "print() at line 3", "sys.stderr at line 4"]
    assert drawing_calls(ROOT / "run_audit.py")  # the CLI does draw, so the check can see it
