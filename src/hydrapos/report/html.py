"""A self-contained HTML report: headings, paragraphs, tables and figures embedded as base64
PNG, one file that opens without a network."""

from __future__ import annotations

import base64
import html
from pathlib import Path

STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.8em 0; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td.text, th.text { text-align: left; }
img { max-width: 100%; border: 1px solid #eee; margin: 0.5em 0; }
.note { color: #555; font-size: 0.9em; } .miss { color: #b00; } .met { color: #070; }
pre { background: #f7f7f7; padding: 0.6em; overflow-x: auto; font-size: 0.8em; }
"""


class Report:
    """Build the report part by part, then :meth:`write` it."""

    def __init__(self, title: str):
        self.title = title
        self.parts: list[str] = []

    def heading(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def paragraph(self, text: str, css: str = "") -> None:
        cls = f' class="{css}"' if css else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def preformatted(self, text: str) -> None:
        self.parts.append(f"<pre>{html.escape(text)}</pre>")

    def table(self, rows: list[dict], columns: dict[str, str] | None = None, digits: int = 2,
              mark: callable = None) -> None:
        """``rows`` as a table; ``columns`` key -> header (default every key); numbers rounded,
        None as "-"; ``mark(row)`` -> 'met' / 'miss' / '' colours a row."""
        if not rows:
            return
        columns = columns or {k: k for k in rows[0]}
        head = "".join(f'<th class="text">{html.escape(h)}</th>' if isinstance(rows[0].get(k), str)
                       else f"<th>{html.escape(h)}</th>" for k, h in columns.items())
        body = []
        for r in rows:
            cells = []
            for k in columns:
                v = r.get(k, "")
                if v is None:
                    cells.append("<td>-</td>")
                elif isinstance(v, float):
                    cells.append(f"<td>{v:.{digits}f}</td>")
                elif isinstance(v, str):
                    cells.append(f'<td class="text">{html.escape(v)}</td>')
                else:
                    cells.append(f"<td>{html.escape(str(v))}</td>")
            css = mark(r) if mark else ""
            body.append(f'<tr class="{css}">' + "".join(cells) + "</tr>")
        self.parts.append(f"<table><tr>{head}</tr>{''.join(body)}</table>")

    def figure(self, png: Path, caption: str = "") -> None:
        data = base64.b64encode(Path(png).read_bytes()).decode("ascii")
        self.parts.append(f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
                          f"<figcaption class=\"note\">{html.escape(caption)}</figcaption></figure>")

    def write(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(self.title)}</title>"
               f"<style>{STYLE}</style></head><body><h1>{html.escape(self.title)}</h1>{''.join(self.parts)}"
               "</body></html>")
        path.write_text(doc, encoding="utf-8")
        return path
