"""Every documentation citation in the code, the README and docs/ resolves inside this repository.

A citation is `docs/NAME.md`, optionally followed by `section N`, `section N.M`, `sections N and M`
or `sections N-M`; the file must exist and each cited section must be a numbered heading of it
(`## N.` or `### N.M`). Documents that are not in the repository must not be cited at all.
"""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CITATION = re.compile(r"docs/([a-z_-]+\.md)(?:[`'\")]*\s*,?\s*sections?\s+([0-9.]+(?:\s*(?:-|and|,)\s*[0-9.]+)*))?")
FOREIGN = re.compile(r"DESIGN\.md|reference/[a-z-]+\.md|\breference (?:section )?[0-9]")


def sources() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "run_audit.py"]
    for folder in ("core", "defenses", "targets", "attacks", "pipeline", "reports", "bench", "tests", "docs"):
        files += sorted((ROOT / folder).rglob("*.py")) + sorted((ROOT / folder).rglob("*.md"))
    return files


def headings(doc: Path) -> set[str]:
    """Section numbers of the numbered headings: '## 2. Title' -> '2', '### 2.4 Title' -> '2.4'."""
    out = set()
    for line in doc.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#{2,4}\s+([0-9]+(?:\.[0-9]+)*)\.?\s", line)
        if m:
            out.add(m.group(1))
    return out


def cited_sections(spec: str) -> list[str]:
    """'3' -> ['3']; '3 and 4' -> ['3', '4']; '1-5' -> ['1', ..., '5']; '2.1, 2.4' -> ['2.1', '2.4']."""
    out: list[str] = []
    for part in re.split(r"\s*(?:and|,)\s*", spec.strip()):
        if "-" in part:
            a, b = (x.strip() for x in part.split("-"))
            a, b = a.rstrip("."), b.rstrip(".")
            out += [str(i) for i in range(int(a), int(b) + 1)] if a.isdigit() and b.isdigit() else [a, b]
        elif part:
            out.append(part.rstrip("."))
    return out


def citations(text: str) -> list[tuple[str, list[str]]]:
    return [(m.group(1), cited_sections(m.group(2)) if m.group(2) else [])
            for m in CITATION.finditer(re.sub(r"\s+", " ", text))]


def test_parser_on_examples() -> None:
    text = "see docs/audits.md sections 3 and 4, docs/methods.md section 2.6 and (docs/data.md)"
    assert citations(text) == [("audits.md", ["3", "4"]), ("methods.md", ["2.6"]), ("data.md", [])]
    assert cited_sections("1-5") == ["1", "2", "3", "4", "5"]
    assert cited_sections("3.1-3.5.") == ["3.1", "3.5"]
    assert citations("`docs/methods.md` section\n  3.2") == [("methods.md", ["3.2"])]


def test_a_missing_section_is_found(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("# T\n## 1. A\n### 1.2 B\n")
    assert headings(doc) == {"1", "1.2"}


def test_every_docs_citation_resolves() -> None:
    """Every file's citations, each unresolved one named in the one failure message."""
    bad = []
    for path in sources():
        for name, sections in citations(path.read_text(encoding="utf-8")):
            doc = ROOT / "docs" / name
            if not doc.is_file():
                bad.append(f"{path.relative_to(ROOT)} cites docs/{name}, which does not exist")
            elif missing := sorted(set(sections) - headings(doc)):
                bad.append(f"{path.relative_to(ROOT)} cites docs/{name} section(s) {missing}, not headings there")
    assert not bad, "\n".join(bad)


def test_no_citation_of_documents_outside_the_repository() -> None:
    """No file cites a document outside the repository; every offending file is named."""
    bad = []
    for path in sources():
        if path.name == "test_docs.py":
            continue  # this file names the patterns it forbids
        if found := FOREIGN.findall(path.read_text(encoding="utf-8")):
            bad.append(f"{path.relative_to(ROOT)} cites {found}: not in this repository")
    assert not bad, "\n".join(bad)
