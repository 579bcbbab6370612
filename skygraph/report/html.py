"""HTML building blocks of the report: sections, tables, key-figure tiles, embedded figures, the page.

Everything is inline: figures are matplotlib PNGs (Agg) as base64 data URIs,
the style sheet is in the page, there is no script. The page opens the same
from a USB stick, an e-mail attachment or a site office without a network.
"""

from __future__ import annotations

import base64
import html
import io
import math
from dataclasses import dataclass
from typing import Iterable, Sequence

#: One colour per run, in run order, the same in every figure; truth is black.
RUN_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")
TRUTH_COLOUR = "#111111"
FIGURE_DPI = 110


def esc(value) -> str:
    return html.escape(str(value), quote=True)


@dataclass(frozen=True)
class Section:
    """One block of the report, with its place in the table of contents."""

    anchor: str
    """HTML id: letters, digits and dashes."""
    title: str
    body: str
    """HTML of the section's content."""


def run_colour(index: int) -> str:
    return RUN_COLOURS[index % len(RUN_COLOURS)]


def new_figure(width_in: float, height_in: float, rows: int = 1, cols: int = 1, **subplot_kw):
    """A matplotlib Figure (no pyplot: nothing global, nothing shown) and its axes."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=FIGURE_DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, subplot_kw=subplot_kw or None)
    for ax in axes.ravel():
        ax.grid(True, color="#dddddd", linewidth=0.6)
        ax.set_axisbelow(True)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    return fig, axes


def figure_html(fig, alt: str, caption: str = "") -> str:
    """The figure as an <img> with a base64 PNG, and its caption."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=FIGURE_DPI, metadata={"Software": None})
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    width = int(round(fig.get_figwidth() * FIGURE_DPI))
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{esc(alt)}" width="{width}">{cap}</figure>')


def table_html(header: Sequence[str], rows: Iterable[Sequence], numeric_from: int = 1, caption: str = "") -> str:
    """A table; cells are escaped text, except objects with __html__ (Raw)."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = []
        for i, cell in enumerate(row):
            text = cell.__html__() if hasattr(cell, "__html__") else esc(cell)
            cls = ' class="num"' if i >= numeric_from else ""
            cells.append(f"<td{cls}>{text}</td>")
        body.append(f"<tr>{''.join(cells)}</tr>")
    cap = f"<caption>{caption}</caption>" if caption else ""
    return f'<div class="scroll"><table>{cap}<thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>'


@dataclass(frozen=True)
class Raw:
    """Trusted HTML inside a table cell."""

    text: str

    def __html__(self) -> str:
        return self.text


def tiles_html(tiles: Iterable[tuple[str, str, str]]) -> str:
    """Key figures as tiles: (label, value, small print)."""
    items = "".join(
        f'<div class="tile"><div class="label">{esc(label)}</div><div class="value">{esc(value)}</div>'
        f'<div class="small">{esc(small)}</div></div>'
        for label, value, small in tiles
    )
    return f'<div class="tiles">{items}</div>'


def note_html(text: str, kind: str = "note") -> str:
    """A paragraph of small print (kind note) or a highlighted warning (kind warn)."""
    return f'<p class="{esc(kind)}">{esc(text)}</p>'


def swatch(colour: str) -> Raw:
    return Raw(f'<span class="swatch" style="background:{esc(colour)}"></span>')


# ---------------------------------------------------------------------------
# numbers in cells and tiles


def fmt(value, digits: int = 1, unit: str = "") -> str:
    """A number to `digits` decimals with its unit; an en dash when unknown."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}{unit}"


def cm(value_m) -> str:
    """Metres as centimetres, one decimal."""
    return fmt(None if value_m is None else 100 * value_m, 1)


def pct(share) -> str:
    """A share (0..1) as a percentage, one decimal."""
    return fmt(None if share is None else 100 * share, 1)


def run_cell(index: int, run) -> Raw:
    """A run's colour swatch and label (run: skygraph.report.track_data.RunData)."""
    return Raw(swatch(run_colour(index)).text + esc(run.label))


_CSS = """
:root { --ink:#1d2630; --muted:#5b6773; --line:#d9dee3; --bg:#f4f6f8; --card:#ffffff; --accent:#0b6e4f; }
* { box-sizing: border-box; }
body { margin:0; font-family: "DejaVu Sans", "Segoe UI", Helvetica, Arial, sans-serif; color:var(--ink);
       background:var(--bg); font-size:15px; line-height:1.45; }
header { background:#17324d; color:#fff; padding:22px 32px 18px; }
header h1 { margin:0 0 4px; font-size:26px; font-weight:600; letter-spacing:.2px; }
header .sub { color:#c9d6e2; font-size:14px; }
nav { background:#fff; border-bottom:1px solid var(--line); padding:8px 32px; position:sticky; top:0; z-index:2; }
nav a { color:var(--accent); text-decoration:none; margin-right:22px; font-weight:600; font-size:14px; }
main { max-width:1240px; margin:0 auto; padding:18px 24px 40px; }
section { background:var(--card); border:1px solid var(--line); border-radius:8px; padding:18px 24px 20px;
          margin:18px 0; }
h2 { margin:0 0 12px; font-size:21px; color:#17324d; border-bottom:2px solid var(--accent); padding-bottom:6px; }
h3 { margin:22px 0 8px; font-size:17px; color:#17324d; }
.tiles { display:flex; flex-wrap:wrap; gap:12px; margin:6px 0 14px; }
.tile { flex:1 1 170px; max-width:260px; border:1px solid var(--line); border-left:5px solid var(--accent);
        border-radius:6px; padding:9px 12px; background:#fbfcfd; }
.tile .label { font-size:12px; text-transform:uppercase; letter-spacing:.6px; color:var(--muted); }
.tile .value { font-size:24px; font-weight:600; margin:2px 0; white-space:nowrap; }
.tile .small { font-size:12px; color:var(--muted); }
.scroll { overflow-x:auto; }
table { border-collapse:collapse; margin:8px 0 6px; font-size:13.5px; }
caption { text-align:left; color:var(--muted); font-size:13px; padding-bottom:4px; }
th, td { border-bottom:1px solid var(--line); padding:5px 10px; text-align:left; vertical-align:top; }
th { background:#eef2f5; font-weight:600; white-space:nowrap; }
td.num { text-align:right; font-variant-numeric: tabular-nums; white-space:nowrap; }
tbody tr:nth-child(even) td { background:#fafbfc; }
figure { margin:10px 0 16px; text-align:center; }
figure img { max-width:100%; height:auto; }
figcaption { color:var(--muted); font-size:13px; margin-top:4px; text-align:left; max-width:1100px; }
p.note { color:var(--muted); font-size:13.5px; margin:6px 0; }
p.warn { background:#fff4e0; border-left:4px solid #e69500; padding:8px 12px; margin:8px 0; }
.swatch { display:inline-block; width:12px; height:12px; border-radius:2px; margin-right:6px; vertical-align:-1px; }
footer { color:var(--muted); font-size:12.5px; text-align:center; padding:10px 0 30px; }
"""


def page_html(title: str, subtitle: str, sections: Sequence[Section], footer: str) -> str:
    nav = "".join(f'<a href="#{esc(s.anchor)}">{esc(s.title)}</a>' for s in sections)
    body = "".join(f'<section id="{esc(s.anchor)}"><h2>{esc(s.title)}</h2>{s.body}</section>' for s in sections)
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{esc(title)}</h1><div class=\"sub\">{subtitle}</div></header>"
        f"<nav>{nav}</nav><main>{body}</main><footer>{footer}</footer></body></html>\n"
    )
