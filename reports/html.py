"""report.html: one self-contained page per run folder (docs/usage.md section 2).

The page a reader opens or mails on: the summary (the terminal's columns, reports/summary.py) with
verdict badges, every headline number with its n and interval in a detail row and on hover, the
paper's published rows, the per-recording exposure (reports/exposure.py), every plot of the folder,
the caveats the run recorded, and the command and config that made it. CSS and images are inline
(PNG as data: URIs), so the file opens anywhere with no network and no sibling files. A part the
folder lacks (its arrays, a plot, the provenance) is named in the page, never an error: the report
of a damaged folder says what is missing. A few lines of inline script count the figures the
browser decoded and say so at the top (the browser test reads that count).

Rendering is a pure function of the folder's files and the rows and arrays handed in, so re-running
`--report-only` gives the same bytes.
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from core.io import atomic_write_text
from core.results import Row
from core.schema import ARRAY_MIA_SCORES
from reports.columns import views
from reports.exposure import RULE, exposures
from reports.headline import HEADLINE_HEAD, headline_cells
from reports.notes import job_caveats, read_provenance
from reports.summary import FIELDS, cells
from reports.table import PAPER_COLS, Cell, build_table, file_stem, paper_rows, row_label, trained_nothing
from reports.tuning import HEAD as TUNING_HEAD
from reports.tuning import INTRO, tuning_rows

# the plots in the order a reader wants them; `per_row` kinds are expected for a row whose family ran
KINDS = (("roc", "membership inference: ROC curves", "mia_auc"),
         ("scores", "membership inference: the headline attack's recording scores", "mia_auc"),
         ("trajectory", "utility: a held-out trajectory", "ate"),
         ("gia", "gradient inversion: the best reconstruction", "gia_success"),
         ("tra", "trajectory recovery: a recovered segment", "tra_auc"))
GRID_PLOTS = (("audit_eps", "audited eps against the claim"), ("ate_vs_eps", "ATE against eps"),
              ("mia_auc_vs_eps", "MIA AUC against eps"), ("frontier", "the privacy-utility frontier"))
VERDICT_CELLS = (4, 6)  # the summary's verdict columns
CSS = """
body{font:14px/1.45 system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.8em}
table{border-collapse:collapse;margin:.6em 0;font-size:13px}th,td{border:1px solid #ddd;padding:3px 7px}
th{background:#f3f3f3;text-align:left}td.num{text-align:right;font-variant-numeric:tabular-nums}
.badge{border-radius:3px;padding:1px 6px;font-weight:600;color:#fff;white-space:nowrap}
.violated{background:#c62828}.not-refuted{background:#2e7d32}.inconclusive{background:#b28704}.na{background:#888}
tr.detail td{background:#fafafa}details summary{cursor:pointer;color:#555}
figure{display:inline-block;margin:.6em;vertical-align:top}figure img{max-width:560px;border:1px solid #eee}
figcaption{font-size:12px;color:#555}.missing{color:#b00}pre{background:#f6f6f6;padding:.8em;overflow:auto}
#figures-status{font-size:12px;color:#555}
"""
SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('img'), ok = 0;
  imgs.forEach(function (i) { if (i.complete && i.naturalWidth > 0) { ok += 1; } });
  document.body.dataset.figuresLoaded = ok;
  document.body.dataset.figures = imgs.length;
  var s = document.getElementById('figures-status');
  if (s) { s.textContent = ok + ' of ' + imgs.length + ' figures displayed'; }
});
"""


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _badge(verdict: str) -> str:
    cls = {"violated": "violated", "not refuted": "not-refuted", "inconclusive": "inconclusive"}.get(verdict, "na")
    return f'<span class="badge {cls}">{_e(verdict)}</span>'


def _table(head: list[str] | tuple[str, ...], body: list[list[str]], *, raw: bool = False, ident: str = "") -> str:
    """An HTML table; cells are escaped unless `raw` (then they are already HTML)."""
    cell = (lambda c: c) if raw else _e
    rows = "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in r) + "</tr>" for r in body)
    attr = f' id="{ident}"' if ident else ""
    heads = "".join(f"<th>{_e(h)}</th>" for h in head)
    return f"<table{attr}><thead><tr>{heads}</tr></thead><tbody>{rows}</tbody></table>"


def _details(row: dict[str, Cell]) -> list[tuple[str, str]]:
    """Every headline cell (with its n and interval), then the TPRs at low FPR with their intervals."""
    out = list(zip(HEADLINE_HEAD, headline_cells(row), strict=True))
    v = views()
    for col, name in (("mia_tpr_1pct", "TPR at 1 % FPR"), ("mia_tpr_01pct", "TPR at 0.1 % FPR")):
        value = row.get(col)
        if not isinstance(value, float):
            fpr_min = row.get("mia_fpr_min")
            why = f" (the smallest resolvable FPR is {100 * fpr_min:.2f} %)" if isinstance(fpr_min, float) else ""
            out.append((name, "n/a" + why if row.get("mia_auc") is not None else "--"))
            continue
        lo, hi = (row.get(c) for c in v.intervals.get(col, ("", "")))
        interval = f" [{100 * lo:.1f}, {100 * hi:.1f}]" if isinstance(lo, float) and isinstance(hi, float) else ""
        out.append((name, f"{100 * value:.1f} %{interval}"))
    return out


def summary_html(table: list[dict[str, Cell]]) -> str:
    """The summary table: a line per row with verdict badges, each followed by a detail row."""
    head = "".join(f"<th>{_e(h)}</th>" for h, _, _ in FIELDS)
    body = []
    for row in table:
        detail = _details(row)
        hover = _e("; ".join(f"{k}: {v}" for k, v in detail))
        tds = []
        for i, ((_, _, right), text) in enumerate(zip(FIELDS, cells(row), strict=True)):
            inner = _badge(text) if i in VERDICT_CELLS and text != "--" else _e(text)
            tds.append(f'<td class="{"num" if right else ""}" title="{hover}">{inner}</td>')
        body.append("<tr>" + "".join(tds) + "</tr>")
        items = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in detail)
        body.append(f'<tr class="detail"><td colspan="{len(FIELDS)}"><details><summary>every number of '
                    f'{_e(row_label(str(row["defense"]), row["eps_target"]))}, with its n and interval</summary>'
                    f"<table>{items}</table></details></td></tr>")
    return f'<table id="summary"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def _figure(path: Path, caption: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img alt="{_e(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_e(caption)} ({_e(path.name)})</figcaption></figure>")


def figures_html(table: list[dict[str, Cell]], folder: Path) -> tuple[str, list[str]]:
    """Every plot of the folder, in KINDS order then the grid plots; and the expected plots it lacks."""
    parts, missing = [], []
    for kind, caption, needs in KINDS:
        for row in table:
            label = row_label(str(row["defense"]), row["eps_target"])
            path = folder / f"{kind}-{file_stem(str(row['defense']), row['eps_target'])}.png"
            if path.is_file():
                parts.append(_figure(path, f"{label}: {caption}"))
            elif row.get(needs) is not None and not trained_nothing(row):
                missing.append(f"{path.name} ({caption} of {label})")
    for stem, caption in GRID_PLOTS:
        if (folder / f"{stem}.png").is_file():
            parts.append(_figure(folder / f"{stem}.png", caption))
    return "".join(parts), missing


def exposure_html(arrays: dict[tuple[str, float | None], dict[str, Any]]) -> str:
    out = [f"<p>Rule: {_e(RULE)}. Scores of every attack: <code>mia_scores.csv</code>.</p>"]
    for e in exposures(arrays):
        out.append(f"<h3>{_e(e.label)}</h3><p>{_e(e.attack)}; threshold {e.threshold:.4g}; {e.n_exposed} of "
                   f"{e.n_members} member scores exposed; {e.n_nonmembers} non-member scores. {_e(e.tpr_text())}.</p>")
        out.append(_table(("target", "recording", "subject", "score", "exposed"),
                          [[str(t), str(r), u, f"{v:.4g}", "yes" if x else "no"] for t, r, u, v, x in e.recordings]))
        out.append(_table(("subject", "exposed member scores"), [[u, f"{k} of {n}"] for u, k, n in e.subjects]))
    return "".join(out)


def _provenance(prov: dict[str, Any] | None) -> str:
    if not prov:
        return '<p class="missing">provenance.json is missing: the command and code that made this run are unknown.</p>'
    items = [("command", prov.get("command") or "not recorded"),
             ("code", (prov.get("commit") or "not recorded") + (" (uncommitted changes)" if prov.get("dirty") else "")),
             ("machine", f"{prov.get('cores', '?')} CPU cores, device {prov.get('device') or '?'}, "
                         f"torch {prov.get('torch') or '?'}")]
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td><code>{_e(v)}</code></td></tr>" for k, v in items) + "</table>"


def render_report(rows: list[Row], arrays: dict[tuple[str, float | None], dict[str, Any]], folder: Path) -> str:
    """The page's HTML for the rows and arrays of the run in `folder` (its config, provenance, plots)."""
    folder = Path(folder)
    table = build_table(rows)
    missing = [f"{name} ({why})" for name, why in (("config.json", "the run's settings"),
                                                  ("provenance.json", "the command"),
                                                  ("arrays.pt", "per-recording scores and plot data"))
               if not (folder / name).is_file()]
    figures, lacking = figures_html(table, folder)
    missing += lacking
    has_scores = any(ARRAY_MIA_SCORES in arr for arr in arrays.values())
    config = (folder / "config.json").read_text(encoding="utf-8") if (folder / "config.json").is_file() else ""
    v = views()
    paper = paper_rows(table)
    paper_head = ["published in the paper (its settings, not re-run)"] + [
        c + (" (%)" if c in v.fractions else "") for c in v.summary if c in PAPER_COLS]
    caveats = job_caveats(rows)
    body = [f"<h1>Privacy audit: <code>{_e(folder.name)}</code></h1>",
            '<p id="figures-status">figures not yet counted</p>',
            "<h2>Summary</h2>", summary_html(table),
            "<p>Open a row's details (or hover a cell) for every number's sample size and 95 % interval. "
            "Every column: <code>table.md</code>, <code>table.csv</code>, <code>table.tex</code>.</p>"]
    if paper:
        body += ["<h2>The paper's published rows</h2>", _table(paper_head, paper)]
    body += ["<h2>Per-recording exposure</h2>",
             exposure_html(arrays) if has_scores else
             '<p class="missing">no per-recording scores in this folder: arrays.pt is missing, was written before '
             "scores were kept, or no MIA ran.</p>"]
    tuning = tuning_rows(rows)
    if tuning:
        body += ["<h2>Public-data tuning</h2>", f"<p>{_e(INTRO)}</p>", _table(TUNING_HEAD, tuning, ident="tuning")]
    body += ["<h2>Figures</h2>", figures or '<p class="missing">no figures in this folder.</p>']
    body += ["<h2>Caveats the run recorded</h2>",
             "<ul>" + "".join(f"<li>{_e(c.removeprefix('- '))}</li>" for c in caveats) + "</ul>" if caveats
             else "<p>none</p>"]
    if missing:
        body += ['<h2 class="missing">Missing from this folder</h2>',
                 "<ul>" + "".join(f'<li class="missing">{_e(m)}</li>' for m in missing) + "</ul>"]
    body += ["<h2>How it was made</h2>", _provenance(read_provenance(folder)),
             "<details><summary>config.json</summary><pre>" + _e(_pretty(config)) + "</pre></details>"
             if config else '<p class="missing">config.json is missing.</p>']
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>Privacy audit: {_e(folder.name)}</title><style>{CSS}</style></head>\n<body>"
            + "\n".join(body) + f"\n<script>{SCRIPT}</script></body></html>\n")


def _pretty(text: str) -> str:
    try:
        return json.dumps(json.loads(text), indent=2, sort_keys=True)
    except json.JSONDecodeError:
        return text


def write_report(rows: list[Row], arrays: dict[tuple[str, float | None], dict[str, Any]], folder: Path) -> Path:
    """report.html of the run folder, written atomically."""
    path = Path(folder) / "report.html"
    atomic_write_text(path, render_report(rows, arrays, Path(folder)))
    return path
