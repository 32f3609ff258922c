"""One document, two renderings: a report is a list of blocks (headings, paragraphs, tables,
bullet lists, figures) written out as Markdown (figures linked) and as a self-contained HTML
page (figures embedded), so the two never drift apart.

    >>> doc = [("h1", "Report"), ("p", "Two **models**."), ("table", (["a", "b"], [["1", "2"]]))]
    >>> print(markdown(doc))
    # Report
    <BLANKLINE>
    Two **models**.
    <BLANKLINE>
    | a | b |
    |---|---|
    | 1 | 2 |
    <BLANKLINE>
"""

from __future__ import annotations

import base64
import html as _html
import re
from pathlib import Path

from siloflow import __version__

STYLE = ("body{font-family:sans-serif;max-width:1150px;margin:2em auto;line-height:1.4}"
         "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:4px 8px;text-align:left}"
         "th{background:#eee}img{max-width:100%}")


def markdown(blocks) -> str:
    out = []
    for kind, body in blocks:
        if kind in ("h1", "h2"):
            out += ["#" * int(kind[1]) + " " + body, ""]
        elif kind == "p":
            out += [body, ""]
        elif kind == "list":
            out += [f"- {item}" for item in body] + ([""] if body else [])
        elif kind == "table":
            header, rows = body
            out += ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
            out += ["| " + " | ".join(r) + " |" for r in rows] + [""]
        elif kind == "figure":
            key, path = body
            out += [f"![{key}]({Path(path).name})", ""]
    return "\n".join(out)


def _inline(text: str) -> str:
    """Escaped text with Markdown's **bold** and `code` as HTML."""
    text = _html.escape(text)
    text = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", text)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", text)


def html(blocks, title: str) -> str:
    parts = []
    for kind, body in blocks:
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{_inline(body)}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{_inline(body)}</p>")
        elif kind == "list" and body:
            parts.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in body) + "</ul>")
        elif kind == "table":
            header, rows = body
            head = "".join(f"<th>{_html.escape(h)}</th>" for h in header)
            rows_html = "".join("<tr>" + "".join(f"<td>{_html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
            parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows_html}</tbody></table>")
        elif kind == "figure":
            key, path = body
            b64 = base64.b64encode(Path(path).read_bytes()).decode("ascii")
            parts.append(f'<img alt="{_html.escape(key)}" src="data:image/png;base64,{b64}">')
    return (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{_html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>" + "\n".join(parts)
            + f"<p><small>siloflow {__version__}</small></p></body></html>\n")
