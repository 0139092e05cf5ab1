"""Do two run folders hold the same numbers? A check for refactorings that must not move results.

    python bench/compare_runs.py RUN_A RUN_B      # exit 0 when every number is equal, 1 otherwise

Compares the rows of the two `results.jsonl` files by (defense, eps, seed, component, metric, level),
value for value, exactly (floats bit for bit). Wall-clock times (`run/wall_s`, `run/time_*_s`,
`*/wall_s`) and cache bookkeeping (`run/job_from_cache`, `run/models_from_cache`) are left out: they
differ between any two runs. Prints how many numbers were compared and every difference.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.results import Row, read_rows  # noqa: E402

BOOKKEEPING = {("run", "job_from_cache"), ("run", "models_from_cache")}
Key = tuple


def is_timing(row: Row) -> bool:
    return row.metric == "wall_s" or (row.component == "run" and row.metric.startswith("time_"))


def keyed(rows: list[Row]) -> dict[Key, object]:
    out: dict[Key, object] = {}
    for r in rows:
        if is_timing(r) or (r.component, r.metric) in BOOKKEEPING:
            continue
        key = (r.defense, r.eps_target, r.seed, r.component, r.metric, r.level)
        if key in out:
            raise ValueError(f"row {key} appears twice")
        out[key] = r.value
    return out


def compare(a: list[Row], b: list[Row]) -> tuple[int, list[str]]:
    """(numbers compared, one line per difference: a value that differs or a row only one run has)."""
    ka, kb = keyed(a), keyed(b)
    diffs = [f"only in A: {k}" for k in sorted(set(ka) - set(kb), key=str)]
    diffs += [f"only in B: {k}" for k in sorted(set(kb) - set(ka), key=str)]
    common = sorted(set(ka) & set(kb), key=str)
    diffs += [f"differs: {k}: {ka[k]!r} != {kb[k]!r}" for k in common if ka[k] != kb[k]]
    return len(common), diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    args = p.parse_args(argv)
    n, diffs = compare(read_rows(args.a / "results.jsonl"), read_rows(args.b / "results.jsonl"))
    for line in diffs:
        print(line)
    print(f"{n} numbers compared (times and cache bookkeeping aside), {len(diffs)} differences")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
