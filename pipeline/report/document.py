"""A small document model that renders the same content to Markdown and to self-contained HTML.

The run report and the cards are built as a list of `Section`s of paragraphs, tables and figures, and then
rendered twice: Markdown for the repository (images referenced by relative path, so GitHub and the Hub show
them) and HTML for a reviewer's browser. The HTML is self-contained: the style is inline, every image is a
`data:` URI, and no element points outside the file (a report mailed to a reviewer, or opened offline,
shows everything). No Markdown library is installed beside lerobot, and the subset needed here (headings,
paragraphs, pipe tables, code blocks, images) is small, so both renderers are written here rather than
converting one format into the other.
"""

from __future__ import annotations

import base64
import html
import os
import re
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Para:
    text: str


@dataclass(frozen=True)
class Code:
    text: str


@dataclass(frozen=True)
class Table:
    header: list[str]
    rows: list[list[str]]
    caption: str = ""


@dataclass(frozen=True)
class Figure:
    path: Path
    caption: str


@dataclass
class Section:
    title: str
    blocks: list = field(default_factory=list)
    anchor: str = ""

    def add(self, *blocks) -> Section:
        self.blocks.extend(blocks)
        return self


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render_markdown(title: str, sections: list[Section], relative_to: Path) -> str:
    """Markdown with images referenced relative to the folder the document is written into."""
    lines = [f"# {title}", ""]
    for section in sections:
        lines += [f"## {section.title}", ""]
        for block in section.blocks:
            if isinstance(block, Para):
                lines += [block.text, ""]
            elif isinstance(block, Code):
                lines += ["```", block.text.rstrip("\n"), "```", ""]
            elif isinstance(block, Table):
                if block.caption:
                    lines += [f"*{block.caption}*", ""]
                lines.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
                lines.append("|" + "|".join("---" for _ in block.header) + "|")
                lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
                lines.append("")
            elif isinstance(block, Figure):
                if block.path.is_file():
                    rel = Path(os.path.relpath(block.path.resolve(), relative_to.resolve())).as_posix()
                    lines += [f"![{block.caption}]({rel})", "", f"*{block.caption}*", ""]
                else:
                    lines += [f"*{block.caption}: not produced by this run ({block.path} is missing).*", ""]
            else:
                raise TypeError(f"unknown block {type(block).__name__}")
    return "\n".join(lines).rstrip("\n") + "\n"


STYLE = """
body { font-family: system-ui, sans-serif; max-width: 72rem; margin: 2rem auto; padding: 0 1rem;
       color: #1b1b1b; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .3rem; }
h2 { border-bottom: 1px solid #bbb; padding-bottom: .2rem; margin-top: 2.2rem; }
table { border-collapse: collapse; margin: .8rem 0 1.2rem; font-size: .92rem; }
th, td { border: 1px solid #bbb; padding: .25rem .55rem; text-align: left; vertical-align: top; }
th { background: #eee; }
caption { caption-side: top; text-align: left; font-style: italic; padding-bottom: .3rem; }
figure { margin: 1rem 0 1.6rem; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-style: italic; font-size: .9rem; }
pre { background: #f5f5f5; padding: .6rem; overflow-x: auto; font-size: .85rem; }
nav ul { columns: 2; }
.missing { color: #a33; font-style: italic; }
"""


def _inline(text: str) -> str:
    """Escaped text, with Markdown's `code` spans as <code> elements (the one inline markup the report uses)."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(str(text)))


def _data_uri(path: Path) -> str:
    mime = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "svg": "image/svg+xml"}.get(
        path.suffix.lower().lstrip("."), "application/octet-stream"
    )
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def render_html(title: str, sections: list[Section]) -> str:
    """One self-contained HTML page: inline style, images as data URIs, no external references."""
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        "<nav><ul>",
    ]
    anchors = [section.anchor or f"s{i}" for i, section in enumerate(sections)]
    out += [
        f'<li><a href="#{a}">{html.escape(s.title)}</a></li>' for a, s in zip(anchors, sections, strict=True)
    ]
    out.append("</ul></nav>")
    for anchor, section in zip(anchors, sections, strict=True):
        out.append(f'<section id="{anchor}"><h2>{html.escape(section.title)}</h2>')
        for block in section.blocks:
            if isinstance(block, Para):
                out.append(f"<p>{_inline(block.text)}</p>")
            elif isinstance(block, Code):
                out.append(f"<pre>{html.escape(block.text)}</pre>")
            elif isinstance(block, Table):
                out.append("<table>")
                if block.caption:
                    out.append(f"<caption>{html.escape(block.caption)}</caption>")
                out.append(
                    "<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in block.header) + "</tr>"
                )
                for row in block.rows:
                    out.append("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>")
                out.append("</table>")
            elif isinstance(block, Figure):
                if block.path.is_file():
                    out.append(
                        f'<figure><img src="{_data_uri(block.path)}" alt="{html.escape(block.caption)}">'
                        f"<figcaption>{html.escape(block.caption)}</figcaption></figure>"
                    )
                else:
                    out.append(
                        f'<p class="missing">{html.escape(block.caption)}: not produced by this run '
                        f"({html.escape(str(block.path))} is missing).</p>"
                    )
            else:
                raise TypeError(f"unknown block {type(block).__name__}")
        out.append("</section>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
