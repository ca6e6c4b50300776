"""The numbers the README quotes, each tied to the file and key it comes from, so that a test can check them
and a rerun can rewrite them.

The convention: a quoted number is followed at once by an HTML comment (invisible when the README is
rendered) naming the file, relative to the repository root, and the key path in it, `/`-separated (list
items by index; keys may hold dots, as channel names do), with an optional factor the value is multiplied by
before it is shown:

    the tip's error is 3.44<!-- cite reports/metrics/fit.json models/forward/loeo/mean_mm --> mm
    A3 reads −7.7<!-- cite reports/bench/align.json kuka_kr300/A3/delay_s ×1000 --> ms

The number is shown with as many decimals as it is written with: the check formats the file's value the same
way and compares the text (a minus sign may be written `-` or `−`). After a rerun changes the metrics,
`python -m pipeline.report.readme_numbers --write` rewrites every cited number from its file, at the
decimals each is written with, and the README's table of parameter defaults (`defaults_block`, from
`flexid params --defaults`); without `--write` it lists each citation that disagrees with its file and
exits non-zero (tests/test_readme_numbers.py runs the same checks).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

# the number right before the comment: an optional sign (ASCII or Unicode minus), digits, decimals
CITATION = re.compile(
    r"(?P<number>[-−]?\d+(?:\.\d+)?)<!-- cite (?P<file>\S+) (?P<key>\S+)(?: ×(?P<factor>[0-9.e+-]+))? -->"
)


@dataclass(frozen=True)
class Citation:
    """One quoted number, where it stands in the README, and where it comes from."""

    start: int  # the number's offset in the README text
    end: int
    shown: str
    file: str
    key: str
    factor: float
    line: int

    @property
    def decimals(self) -> int:
        return len(self.shown.split(".", 1)[1]) if "." in self.shown else 0

    @property
    def unicode_minus(self) -> bool:
        return self.shown.startswith("−")


def citations(text: str) -> list[Citation]:
    found = []
    for match in CITATION.finditer(text):
        found.append(
            Citation(
                match.start("number"),
                match.end("number"),
                match.group("number"),
                match.group("file"),
                match.group("key"),
                float(match.group("factor") or 1.0),
                text.count("\n", 0, match.start()) + 1,
            )
        )
    return found


def value_at(document, key: str):
    """The value at a `/`-separated key path (list items by index); KeyError naming the first missing part."""
    node = document
    for depth, part in enumerate(key.split("/")):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node):
            node = node[int(part)]
        else:
            where = "/".join(key.split("/")[:depth]) or "(the top)"
            have = sorted(node)[:12] if isinstance(node, dict) else type(node).__name__
            raise KeyError(f"{part!r} not under {where}; it has {have}")
    return node


def formatted(citation: Citation, value) -> str:
    """The file's value as the README writes this number: its decimals, its kind of minus sign."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"the value is {value!r}, not a finite number")
    text = f"{value * citation.factor:.{citation.decimals}f}"
    if text.startswith("-") and float(text) == 0:
        text = text[1:]  # -0.0 reads as 0.0
    if citation.unicode_minus and text.startswith("-"):
        text = "−" + text[1:]
    return text


def check(readme: Path, root: Path) -> tuple[list[Citation], list[str]]:
    """Every citation of `readme`, and one line per citation whose file, key or value disagrees."""
    text = readme.read_text()
    found = citations(text)
    documents: dict[str, object] = {}
    problems = []
    for citation in found:
        where = f"{readme.name}:{citation.line}: {citation.shown} ({citation.file} {citation.key})"
        try:
            if citation.file not in documents:
                documents[citation.file] = json.loads((root / citation.file).read_text())
            expected = formatted(citation, value_at(documents[citation.file], citation.key))
        except (OSError, ValueError, KeyError) as error:
            problems.append(f"{where}: {error}")
            continue
        if expected.replace("−", "-") != citation.shown.replace("−", "-"):
            problems.append(f"{where}: the file says {expected}")
    return found, problems


def rewrite(readme: Path, root: Path) -> int:
    """Rewrite every cited number from its file (same decimals); returns how many changed. A citation whose
    file or key is missing is left as it is (`check` reports it)."""
    text = readme.read_text()
    documents: dict[str, object] = {}
    changed = 0
    for citation in reversed(citations(text)):
        try:
            if citation.file not in documents:
                documents[citation.file] = json.loads((root / citation.file).read_text())
            new = formatted(citation, value_at(documents[citation.file], citation.key))
        except (OSError, ValueError, KeyError):
            continue
        if new != citation.shown:
            text = text[: citation.start] + new + text[citation.end :]
            changed += 1
    readme.write_text(text)
    return changed


DEFAULTS_BEGIN = "<!-- params-defaults: generated by `flexid params --defaults`; tests/test_readme_numbers.py checks it -->"
DEFAULTS_END = "<!-- /params-defaults -->"


def _cell(text: str) -> str:
    """A table cell's text: a `|` inside a default would end the cell (none does today)."""
    return text.replace("|", "\\|")


def defaults_block() -> str:
    """The README's table of every parameter's default (params.yaml's, `flexid params --defaults`), with its
    markers: one row per key, list items' keys under the list's name (`ingest.streams.unit`)."""
    from pipeline.params.load import default_rows

    rows = [f"| `{key}` | `{_cell(shown)}` |" for key, shown, _ in default_rows()]
    return "\n".join([DEFAULTS_BEGIN, "| key | default |", "|---|---|", *rows, DEFAULTS_END])


def rewrite_defaults(readme: Path) -> bool:
    """Replace the README's defaults block with the generated one; True where it changed."""
    text = readme.read_text()
    start, end = text.index(DEFAULTS_BEGIN), text.index(DEFAULTS_END) + len(DEFAULTS_END)
    new = text[:start] + defaults_block() + text[end:]
    readme.write_text(new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--readme", type=Path, default=Path("README.md"))
    parser.add_argument("--write", action="store_true", help="rewrite the cited numbers from their files")
    args = parser.parse_args(argv)
    root = args.readme.resolve().parent
    if args.write:
        print(f"{rewrite(args.readme, root)} cited number(s) rewritten from their files")
        if DEFAULTS_BEGIN in args.readme.read_text() and rewrite_defaults(args.readme):
            print("the parameter defaults table rewritten (flexid params --defaults)")
    found, problems = check(args.readme, root)
    for problem in problems:
        print(problem, file=sys.stderr)
    print(f"{len(found)} cited numbers, {len(problems)} disagreeing with their files")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
