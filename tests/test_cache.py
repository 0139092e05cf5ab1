"""The content-addressed cache (core/cache.py): an entry is found again only by the same key, the same
code and the same key format, a model survives an edit of code that does not train it, and a bad
entry is a miss."""
from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import core.cache
from core.cache import CACHE_FORMAT, CODE_OF_KIND, COMPUTING, SOURCE_ROOT, Cache, code_digest


def code_tree(tmp_path: Path) -> Path:
    """A copy of this repository's packages, to edit without touching the real ones."""
    root = tmp_path / "src"
    for package in COMPUTING + ("reports",):
        shutil.copytree(SOURCE_ROOT / package, root / package, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def edit(root: Path, rel: str) -> None:
    with open(root / rel, "a") as f:
        f.write("\n# an edit\n")


def test_the_digest_reads_the_files_of_the_named_packages_only(tmp_path: Path) -> None:
    root = code_tree(tmp_path)
    before = {p: code_digest(root, (p,)) for p in COMPUTING}
    assert before == {p: code_digest(SOURCE_ROOT, (p,)) for p in COMPUTING}  # bytes and relative paths only
    assert len(set(before.values())) == len(COMPUTING)
    edit(root, "reports/table.py")
    assert {p: code_digest(root, (p,)) for p in COMPUTING} == before
    edit(root, "attacks/stats.py")
    after = {p: code_digest(root, (p,)) for p in COMPUTING}
    assert after["attacks"] != before["attacks"]
    assert {p: v for p, v in after.items() if p != "attacks"} == {p: v for p, v in before.items() if p != "attacks"}
    (root / "defenses" / "dpsgd.py").rename(root / "defenses" / "dpsgd2.py")  # same bytes, another file
    assert code_digest(root, ("defenses",)) != before["defenses"]


@pytest.mark.parametrize("edited, model_kept", [
    ("attacks/mia/loss.py", True),
    ("pipeline/job.py", True),
    ("reports/table.py", True),
    ("targets/train.py", False),
    ("defenses/gani.py", False),
    ("core/seeds.py", False),
])
def test_an_edit_hides_exactly_the_entries_its_code_computed(tmp_path: Path, edited: str, model_kept: bool) -> None:
    root = code_tree(tmp_path)
    state = {"w": torch.arange(3.0)}
    Cache(tmp_path / "c", code_root=root).save_state("model", "k", state)
    Cache(tmp_path / "c", code_root=root).save_state("job", "k", state)
    Cache(tmp_path / "c", code_root=root).save_arrays("signals", "k", {"a": np.ones(2)})
    edit(root, edited)
    cache = Cache(tmp_path / "c", code_root=root)
    assert (cache.load_state("model", "k") is not None) == model_kept
    job_kept = edited.startswith("reports/")  # a job and its signals depend on every computing package
    assert (cache.load_state("job", "k") is not None) == job_kept
    assert (cache.load_arrays("signals", "k") is not None) == job_kept
    assert cache.load_state("model", "other key") is None


def test_a_saved_entry_loads_as_saved_and_a_corrupt_one_is_a_miss(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    cache.save_state("model", "k", {"w": torch.arange(4.0)})
    cache.save_arrays("signals", "k", {"loss": np.arange(5.0)})
    assert torch.equal(Cache(tmp_path).load_state("model", "k")["w"], torch.arange(4.0))
    assert np.array_equal(Cache(tmp_path).load_arrays("signals", "k")["loss"], np.arange(5.0))
    (path,) = (tmp_path / "model").glob("*.pt")
    path.write_bytes(b"not a checkpoint")
    assert Cache(tmp_path).load_state("model", "k") is None
    assert Cache(None).load_state("model", "k") is None  # no root: caching off
    Cache(None).save_state("model", "k", {"w": torch.zeros(1)})  # writes nothing, raises nothing


def test_every_package_is_either_in_the_digest_or_computes_nothing_cached() -> None:
    # a new package must be placed: left out of COMPUTING, its edits would return stale numbers
    packages = {p.parent.name for p in SOURCE_ROOT.glob("*/__init__.py")}
    assert packages == set(COMPUTING) | {"reports"}
    assert all(set(v) <= set(COMPUTING) for v in CODE_OF_KIND.values())


def test_a_pickled_cache_digests_the_code_where_it_is_unpickled(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    cache.save_state("job", "k", {"w": torch.zeros(1)})  # fills this object's digest memo
    copy = pickle.loads(pickle.dumps(cache))
    assert copy.root == cache.root and copy._code == {}
    assert copy.load_state("job", "k") is not None  # the same code here: the same entry


def test_an_entry_of_another_key_format_is_a_miss(tmp_path: Path, monkeypatch) -> None:
    # the format version leads every file name and is in its digest: an entry an older layout of
    # the keys wrote is never found, with no branch in any key builder to reproduce the old key
    monkeypatch.setattr(core.cache, "CACHE_FORMAT", CACHE_FORMAT - 1)
    Cache(tmp_path).save_state("model", "k", {"w": torch.zeros(1)})
    Cache(tmp_path).save_arrays("signals", "k", {"a": np.ones(2)})
    assert Cache(tmp_path).load_state("model", "k") is not None
    (old,) = (tmp_path / "model").glob("*.pt")
    assert old.name.startswith(f"v{CACHE_FORMAT - 1}-")
    monkeypatch.setattr(core.cache, "CACHE_FORMAT", CACHE_FORMAT)
    assert Cache(tmp_path).load_state("model", "k") is None and Cache(tmp_path).load_arrays("signals", "k") is None
    Cache(tmp_path).save_state("model", "k", {"w": torch.ones(1)})
    names = sorted(p.name.split("-")[0] for p in (tmp_path / "model").glob("*.pt"))
    assert names == sorted([f"v{CACHE_FORMAT - 1}", f"v{CACHE_FORMAT}"])
