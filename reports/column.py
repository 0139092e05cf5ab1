"""One table column as a record (`Column`), what its fields may hold (`KINDS`, `GATES`), the column
lists derived from a catalogue of them (`Views`), and the checks no single record can make
(`check_catalogue`). The catalogue itself, and `views()` of it, are reports/columns.py.
"""
from __future__ import annotations

import dataclasses
import re

from core.config import require

# what a column holds; "fraction" cells are shown in percent in table.md / table.tex
KINDS = {
    "key": "a row key, not a measurement: which (defense, eps) the row is",
    "text": "a string: a name, the kind of a claim, a note",
    "verdict": "an audit's verdict: violated, not refuted, inconclusive or n/a",
    "number": "a number: a measurement, a claim or a ceiling",
    "fraction": "a rate in [0, 1] (an advantage in [-1, 1]); in percent in table.md and table.tex",
    "count": "a sample size or a count; shown without a spread",
}
GATES = {"rising": "fails when it rises above the baseline + tolerance (a stronger attack)",
         "falling": "fails when it falls below the baseline - tolerance (a smaller sample)"}
NAME = re.compile(r"[a-z][a-z0-9_]*")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Column:
    """One table column. `summary_at` / `status_at` place it in table.md / table.tex and in the CLI's
    status line (sorted by them; None: not shown there; numbered in tens so a new column fits
    between two). Partners (`interval`, `ceiling`, `sample_size`, `resolved_by`) name other columns
    shown with this one. The gate: `gate` "rising" or "falling" with an absolute `tolerance` (the
    baseline's floor with one seed), and `gate_reason`, what a failing move means when it is not
    "attack stronger"."""

    name: str
    source: tuple[str, str] | None  # the (component, metric) it pivots; None: a key, or counted by the table
    kind: str  # a key of KINDS
    description: str  # one line, for docs/columns.md
    summary_at: int | None = None
    status_at: int | None = None
    spread: bool = True  # several seeds: "mean ± sd" in the summary and the status line
    interval: tuple[str, str] | None = None  # its 95 % interval's (lo, hi) columns
    ceiling: str | None = None  # the largest value the audit could certify
    sample_size: tuple[str, str] | None = None  # (column, what it counts)
    resolved_by: str | None = None  # empty while this column is set: "n/a", the sample cannot resolve it
    gate: str | None = None
    tolerance: float | None = None
    gate_reason: str | None = None

    def __post_init__(self) -> None:
        require(isinstance(self.name, str) and bool(NAME.fullmatch(self.name)) and not self.name.endswith("_std"),
                self, "name", self.name, "lower-case letters, digits and _, not ending in _std (the spread's suffix)")
        at = f"column {self.name}"
        require(self.source is None or (isinstance(self.source, tuple) and len(self.source) == 2
                                        and all(isinstance(s, str) and s for s in self.source)),
                self, "source", self.source, f"{at}: a (component, metric) pair of core.schema names, or None")
        require(self.kind in KINDS, self, "kind", self.kind, f"{at}: one of {sorted(KINDS)}")
        require(self.kind != "key" or self.source is None, self, "source", self.source, f"{at}: a key has no source")
        require(isinstance(self.description, str) and bool(self.description.strip()) and "\n" not in self.description,
                self, "description", self.description, f"{at}: one non-empty line")
        for field in ("summary_at", "status_at"):
            v = getattr(self, field)
            require(v is None or (type(v) is int and v > 0), self, field, v, f"{at}: a place > 0, or None")
        require(isinstance(self.spread, bool), self, "spread", self.spread, f"{at}: True or False")
        require(not (self.kind == "count" and self.spread), self, "spread", self.spread, f"{at}: a count has no spread")
        require(self.interval is None or (isinstance(self.interval, tuple) and len(self.interval) == 2
                                          and len({*self.interval, self.name}) == 3),
                self, "interval", self.interval, f"{at}: a (lo, hi) pair of two other columns, or None")
        for field in ("ceiling", "resolved_by"):
            v = getattr(self, field)
            require(v is None or (isinstance(v, str) and v != self.name), self, field, v, f"{at}: another column")
        require(self.sample_size is None or (isinstance(self.sample_size, tuple) and len(self.sample_size) == 2
                                             and self.sample_size[0] != self.name and bool(self.sample_size[1])),
                self, "sample_size", self.sample_size, f"{at}: a (column, what it counts) pair, or None")
        require(self.gate is None or self.gate in GATES, self, "gate", self.gate, f"{at}: one of {sorted(GATES)}")
        require(self.gate is None or self.kind in ("number", "fraction", "count"), self, "gate", self.gate,
                f"{at}: only a number can be gated, not a {self.kind}")
        ok_tol = (self.tolerance is None) if self.gate is None else (
            isinstance(self.tolerance, int | float) and not isinstance(self.tolerance, bool) and self.tolerance >= 0)
        require(ok_tol, self, "tolerance", self.tolerance, f"{at}: a number >= 0 exactly when gated")
        require(self.gate_reason is None or (self.gate is not None and isinstance(self.gate_reason, str)),
                self, "gate_reason", self.gate_reason, f"{at}: a string, for a gated column only")
        require(self.gate != "falling" or bool(self.gate_reason), self, "gate_reason", self.gate_reason,
                f"{at}: a falling gate needs a reason (a smaller sample is not 'attack stronger')")

    def partners(self) -> list[str]:
        """The other columns this one names."""
        return [*(self.interval or ()), *([self.ceiling] if self.ceiling else []),
                *([self.sample_size[0]] if self.sample_size else []), *([self.resolved_by] if self.resolved_by else [])]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Views:
    """The column lists the reports read, all derived from one catalogue (treat them as read-only)."""

    keys: tuple[str, ...]  # the row keys
    columns: tuple[str, ...]  # table.csv's columns, in order
    sources: dict[str, tuple[str, str]]  # column -> (component, metric)
    fractions: frozenset[str]  # shown in percent in table.md / table.tex
    summary: tuple[str, ...]  # table.md / table.tex, in order
    status: tuple[str, ...]  # the CLI's status line, in order
    no_spread: frozenset[str]  # settings, ceilings and counts: no "± sd" shown
    intervals: dict[str, tuple[str, str]]
    ceilings: dict[str, str]
    sample_sizes: dict[str, tuple[str, str]]
    resolved_by: dict[str, str]
    gated: dict[str, str]  # column -> "rising" or "falling"
    default_tolerance: dict[str, float]  # column -> the gate's tolerance with one seed
    gate_reason: dict[str, str]  # column -> what a failing move means, when not "attack stronger"
    verdicts: tuple[str, ...]  # in summary order (the gate reports the step audit's first)

    @staticmethod
    def of(cs: tuple[Column, ...]) -> Views:
        """Every view of catalogue `cs`, after `check_catalogue`."""
        check_catalogue(cs)

        def placed(field: str) -> tuple[str, ...]:
            """The columns with a place in `field`, in place order."""
            return tuple(c.name for c in sorted((c for c in cs if getattr(c, field)), key=lambda c: getattr(c, field)))

        return Views(
            keys=tuple(c.name for c in cs if c.kind == "key"), columns=tuple(c.name for c in cs),
            sources={c.name: c.source for c in cs if c.source},
            fractions=frozenset(c.name for c in cs if c.kind == "fraction"),
            summary=placed("summary_at"), status=placed("status_at"),
            no_spread=frozenset(c.name for c in cs if not c.spread),
            intervals={c.name: c.interval for c in cs if c.interval},
            ceilings={c.name: c.ceiling for c in cs if c.ceiling},
            sample_sizes={c.name: c.sample_size for c in cs if c.sample_size},
            resolved_by={c.name: c.resolved_by for c in cs if c.resolved_by},
            gated={c.name: c.gate for c in cs if c.gate},
            default_tolerance={c.name: float(c.tolerance) for c in cs if c.gate and c.tolerance is not None},
            gate_reason={c.name: c.gate_reason for c in cs if c.gate_reason},
            verdicts=tuple(c.name for c in sorted((c for c in cs if c.kind == "verdict"),
                                                  key=lambda c: c.summary_at or 1 << 30)))


def check_catalogue(catalogue: tuple[Column, ...]) -> None:
    """What no single record can check: unique names, places and sources; partners that exist."""
    names = [c.name for c in catalogue]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"column catalogue: {twice} named twice")
    for field in ("summary_at", "status_at"):
        places = [getattr(c, field) for c in catalogue if getattr(c, field) is not None]
        if len(set(places)) != len(places):
            raise ValueError(f"column catalogue: two columns share a {field}: {sorted(places)}")
    sources = [c.source for c in catalogue if c.source]
    if len(set(sources)) != len(sources):
        raise ValueError(f"column catalogue: a (component, metric) pivots into two columns: {sources}")
    for c in catalogue:
        unknown = [p for p in c.partners() if p not in names]
        if unknown:
            raise ValueError(f"column {c.name}: names {unknown}, which are not columns")
