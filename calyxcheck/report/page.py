"""The cohort page (:func:`cohort_html`): one HTML file with inline CSS and the figures embedded
as base64 data URIs -- no scripts, no external resources -- so that it can be mailed or archived
as it is. Tables of numbers are formatted by column (rates as percentages).
"""

from __future__ import annotations

import base64
import html
import logging
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..io import atomic_path

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- the cohort page
_CSS = """
body { font-family: "DejaVu Sans", "Liberation Sans", Arial, sans-serif; color: #1e1e1e;
       background: #ffffff; margin: 24px 32px; max-width: 1400px; line-height: 1.4; }
h1 { font-size: 26px; margin: 0 0 8px 0; color: #1f3a5f; }
h2 { font-size: 19px; margin: 28px 0 6px 0; color: #1f3a5f;
     border-bottom: 2px solid #1f3a5f; padding-bottom: 3px; }
p.intro { font-size: 15px; max-width: 900px; margin: 4px 0 12px 0; }
p.caption, figcaption { font-size: 13px; color: #555555; margin: 4px 0 8px 0; }
table { border-collapse: collapse; font-size: 13px; margin: 6px 0 10px 0; }
th { background: #1f3a5f; color: #ffffff; font-weight: bold; text-align: left;
     padding: 5px 10px; border: 1px solid #1f3a5f; }
td { padding: 4px 10px; border: 1px solid #d0d5dc; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
td.none { color: #999999; text-align: center; }
tr:nth-child(even) td { background: #f1f4f8; }
figure { margin: 18px 0; }
figure img { max-width: 100%; border: 1px solid #d0d5dc; display: block; }
footer { margin-top: 30px; font-size: 11px; color: #888888; }
"""

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
         ".svg": "image/svg+xml", ".gif": "image/gif", ".webp": "image/webp"}


def _is_rate(column: str) -> bool:
    """A proportion shown as a percentage (the same rule as the terminal tables of
    :func:`calyxcheck.cohort.format_rows`): ``miss_rate``, ``share_visited``,
    ``localized_fraction``."""
    c = column.lower()
    return c.endswith(("rate", "share", "fraction")) or c.startswith("share")


def _format_cell(column: str, value) -> tuple[str, str]:
    """(text, css class) of one table cell."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "\u2013", "none"
    if isinstance(value, (bool, np.bool_)):
        return ("yes" if value else "no"), ""
    if isinstance(value, (int, np.integer)):
        return f"{int(value):d}", "num"
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isinf(v):
            return ("\u221e" if v > 0 else "-\u221e"), "num"
        if _is_rate(column):
            return f"{100.0 * v:.3g} %", "num"
        if v != 0 and abs(v) >= 1000:
            return f"{v:,.0f}", "num"
        return f"{v:.3g}", "num"
    if isinstance(value, (list, tuple)):
        return ", ".join(_format_cell(column, v)[0] for v in value), ""
    return str(value), ""


def _table_html(table: Mapping) -> str:
    rows = list(table.get("rows", []))
    columns: list[str] = []
    for r in rows:
        for c in r:
            if c not in columns:
                columns.append(str(c))
    out = []
    if table.get("heading"):
        out.append(f"<h2>{html.escape(str(table['heading']))}</h2>")
    if table.get("caption"):
        out.append(f'<p class="caption">{html.escape(str(table["caption"]))}</p>')
    if not rows:
        out.append('<p class="caption">(no rows)</p>')
        return "\n".join(out)
    out.append("<table>")
    out.append("<thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in columns)
               + "</tr></thead>")
    out.append("<tbody>")
    for r in rows:
        cells = []
        for c in columns:
            text, cls = _format_cell(c, r.get(c))
            attr = f' class="{cls}"' if cls else ""
            cells.append(f"<td{attr}>{html.escape(text)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _figure_html(figure: Mapping) -> str:
    path = Path(figure["path"])
    if not path.is_file():
        raise FileNotFoundError(f"{path}: figure not found")
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        raise ValueError(f"{path}: unsupported figure type {path.suffix!r} "
                         f"(known: {', '.join(_MIME)})")
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    caption = html.escape(str(figure.get("caption", "")))
    return (f'<figure><img src="data:{mime};base64,{data}" alt="{caption}">'
            f"<figcaption>{caption}</figcaption></figure>")


def cohort_html(out_html: str | os.PathLike, *, title: str, intro: str = "",
                tables: Iterable[Mapping] = (), figures: Iterable[Mapping] = ()) -> Path:
    """Write a self-contained HTML page: title, intro, tables, then figures.

    The page has inline CSS, no scripts and no external resources; images are embedded as
    base64 data URIs. All text is HTML-escaped.

    Parameters
    ----------
    out_html : path-like
        Destination, written atomically (UTF-8).
    title : str
    intro : str
        A short paragraph under the title (blank lines start new paragraphs).
    tables : iterable of dict
        Each ``{"heading": str, "caption": str, "rows": list of dict}``; the columns are the
        union of the rows' keys in order of first appearance. Cells: ``None``/NaN -> "–",
        bool -> yes/no, int as is, float to 3 significant digits (thousands grouped from
        1000) or as a percentage when the column name ends with ``rate`` or ``share``
        (0.5 -> "50 %"), lists joined with commas, anything else ``str()``.
    figures : iterable of dict
        Each ``{"caption": str, "path": path-like}``; PNG (or JPEG, SVG, GIF, WebP) files.

    Returns
    -------
    pathlib.Path
        ``out_html``.

    Raises
    ------
    FileNotFoundError
        A figure's file does not exist.
    """
    body = [f"<h1>{html.escape(str(title))}</h1>"]
    for para in [p.strip() for p in str(intro or "").split("\n\n")]:
        if para:
            body.append(f'<p class="intro">{html.escape(para)}</p>')
    for t in tables:
        body.append(_table_html(t))
    for f in figures:
        body.append(_figure_html(f))
    body.append("<footer>generated by calyxcheck.report</footer>")
    page = ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(str(title))}</title>\n<style>{_CSS}</style>\n</head>\n"
            "<body>\n" + "\n".join(body) + "\n</body>\n</html>\n")
    out_html = Path(out_html)
    with atomic_path(out_html) as tmp:
        tmp.write_text(page, encoding="utf-8")
    logger.info("wrote %s (%d kB)", out_html, len(page) // 1024)
    return out_html
