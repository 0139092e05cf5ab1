"""reports/html.py: report.html is one self-contained file (no network, no sibling files), shows every
row with its verdict badges and each number's n and interval, embeds every plot of the folder, names
what the folder lacks, and renders in a real browser (headless Chromium: the DOM's summary rows and
decoded figures, and a screenshot that is not blank)."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from test_exposure import fake

from core.results import read_rows, write_rows
from core.schema import ARRAY_MIA_SCORES
from reports.figures import plt, save
from reports.html import figures_html, render_report, write_report
from reports.table import build_table

GOLDEN = Path(__file__).parent / "golden" / "results.jsonl"
BROWSER = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)


def _png(path: Path, colour: str) -> None:
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.fill_between([0, 1], [0, 1], color=colour)
    save(fig, path)


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    """A run folder as a run leaves it: rows, config, provenance, arrays, the row plots."""
    rows = read_rows(GOLDEN)
    write_rows(tmp_path / "results.jsonl", rows)
    (tmp_path / "config.json").write_text(json.dumps({"profile": "smoke", "run": {"defenses": ["none"]}}))
    (tmp_path / "provenance.json").write_text(json.dumps({"command": "python run_audit.py --profile smoke",
                                                          "commit": "abc123", "cores": 2, "device": "cpu"}))
    (tmp_path / "arrays.pt").write_bytes(b"")  # present; its content is handed to the renderer
    for kind in ("roc", "scores", "trajectory", "gia", "tra"):
        for stem in ("none", "dpsgd-eps1", "gani-eps1"):
            _png(tmp_path / f"{kind}-{stem}.png", "tab:red" if kind == "roc" else "tab:blue")
    return tmp_path


def _arrays() -> dict:
    return {("none", None): {ARRAY_MIA_SCORES: fake(leak=4.0)}}


def test_the_report_is_self_contained_and_shows_every_row_and_number(folder: Path) -> None:
    rows = read_rows(folder / "results.jsonl")
    page = render_report(rows, _arrays(), folder)
    assert not re.search(r"""(src|href)=["'](?!data:)""", page)  # nothing loaded from outside the file
    assert "<link" not in page and "@import" not in page and "http" not in page.split("<body>")[0]
    table = build_table(rows)
    summary = page.split('<table id="summary">')[1].split("</table></details></td></tr>")
    assert len(summary) - 1 == len(table)  # one detail row per table row
    verdicts = {str(r.get(k)) for r in table for k in ("verdict_step", "verdict_onerun")} - {"None", "n/a"}
    assert verdicts and all(f">{v}</span>" in page for v in verdicts)  # each verdict as a badge
    gani = next(r for r in table if r["defense"] == "gani")
    assert f"{gani['mia_nonmembers']:.0f}" in page and f"{gani['mia_auc_lo']:.3f}" in page  # n and interval
    assert page.count("data:image/png;base64,") == 15  # 5 kinds x 3 rows, no more
    assert "Missing from this folder" not in page
    assert "s3" in page.split("Per-recording exposure")[1].split("Figures")[0]  # the leaking subject leads
    assert "python run_audit.py --profile smoke" in page and "abc123" in page
    assert render_report(rows, _arrays(), folder) == page  # a pure function of the folder: same bytes


def test_a_damaged_folder_still_gets_a_report_naming_what_is_missing(folder: Path) -> None:
    (folder / "gia-gani-eps1.png").unlink()
    (folder / "provenance.json").unlink()
    (folder / "arrays.pt").unlink()
    path = write_report(read_rows(folder / "results.jsonl"), {}, folder)
    page = path.read_text()
    missing = page.split("Missing from this folder")[1].split("<h2>")[0]
    assert "gia-gani-eps1.png" in missing and "provenance.json" in missing and "arrays.pt" in missing
    assert "gia-none.png" not in missing
    assert "no per-recording scores" in page and page.count("data:image/png;base64,") == 14


def test_a_missing_plot_is_named_unless_no_model_trained(tmp_path: Path) -> None:
    # a row whose one-run audit model alone diverged still has its bank's plots to show; a row whose
    # bank diverged has none to miss
    trained = {"defense": "none", "eps_target": None, "mia_auc": 0.8, "ate": 8.0, "diverged": "audit one-run model"}
    nothing = {"defense": "gani", "eps_target": 1.0, "ate": None, "diverged": "bank model 0"}
    _, missing = figures_html([trained, nothing], tmp_path)
    names = [m.split()[0] for m in missing]
    assert "roc-none.png" in names and "trajectory-none.png" in names
    assert not any("gani" in n for n in names)


def _browser(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", *args],
                          capture_output=True, text=True, timeout=120, check=False)


@pytest.mark.skipif(BROWSER is None, reason="no headless Chromium on this machine (.ci/run installs Debian's "
                                            "chromium where it can): the browser test of report.html is skipped")
def test_the_report_renders_its_table_and_figures_in_headless_chromium(folder: Path) -> None:
    path = write_report(read_rows(folder / "results.jsonl"), _arrays(), folder)
    dom = _browser("--virtual-time-budget=5000", "--dump-dom", path.as_uri()).stdout
    body = re.search(r'<body data-figures-loaded="(\d+)" data-figures="(\d+)"', dom)
    assert body, dom[:500]  # the page's script ran after the load event
    assert body.group(1) == body.group(2) == "15"  # every embedded figure decoded
    assert "15 of 15 figures displayed" in dom
    summary = dom.split('<table id="summary">')[1].split("</table></details>")
    assert len(summary) - 1 == len(build_table(read_rows(folder / "results.jsonl")))
    shot = folder / "shot.png"
    _browser("--window-size=1280,2400", f"--screenshot={shot}", path.as_uri())
    img = plt.imread(shot)[..., :3]  # (H, W, 4) -> (H, W, 3)
    assert img.shape[:2] == (2400, 1280)
    dark = (img.mean(axis=2) < 0.5).mean()
    red = ((img[..., 0] > 0.6) & (img[..., 1] < 0.35) & (img[..., 2] < 0.35)).mean()  # roc plots, badges
    blue = ((img[..., 2] > 0.55) & (img[..., 0] < 0.35)).mean()  # the other plots
    assert dark > 0.002 and red > 0.005 and blue > 0.005, (dark, red, blue)
    # the count is the browser's: a figure that does not decode is not counted
    (folder / "tra-none.png").write_bytes((folder / "tra-none.png").read_bytes()[:40])
    path = write_report(read_rows(folder / "results.jsonl"), _arrays(), folder)
    dom = _browser("--virtual-time-budget=5000", "--dump-dom", path.as_uri()).stdout
    assert "14 of 15 figures displayed" in dom
