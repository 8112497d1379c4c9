"""Small HTML pieces shared by the reports (the demo's and the run's): tables, pictures.

A picture is inlined as a base64 data URI so that a report is one file that opens offline.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

STYLE = ("body{font-family:sans-serif;margin:2em;max-width:75em}th{text-align:left;"
         "padding-right:1em}td{padding-right:1em}table{border-collapse:collapse;margin:.5em 0}"
         "tr:nth-child(even){background:#f3f3f3}.note{color:#8a4b00}"
         "img,video{max-width:100%}")  # fmt: skip


def esc(value) -> str:
    """``value`` as HTML text."""
    return html.escape(str(value))


def table(d: dict) -> str:
    """A two-column table of ``d``'s keys and values."""
    return (
        "<table>"
        + "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in d.items())
        + "</table>"
    )


def grid(header: list[str], rows: list[list]) -> str:
    """A table with a header row."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def img(name: str) -> str:
    """A picture next to the page, by relative path (the demo's report)."""
    return f'<p><img src="{html.escape(name)}" style="max-width:100%"></p>'


def data_uri(data: bytes, mime: str) -> str:
    """``data`` as a data URI."""
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def inline_png(data: bytes | Path, alt: str) -> str:
    """A PNG (bytes or a file) inlined into the page."""
    if isinstance(data, Path):
        data = data.read_bytes()
    return f'<p><img alt="{esc(alt)}" src="{data_uri(data, "image/png")}"></p>'


def note(text: str) -> str:
    """A remark on what is missing."""
    return f'<p class="note">{esc(text)}</p>'
