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

A cited file is JSON (the metrics and bench files), YAML (`params.yaml`: a task's definition, a default) or a
Python module of the package whose top-level constant holds the number as a literal (`pipeline/report/seeds.py`
for a seed paper's own numbers, `pipeline/sources/resample.py` for a fixed ratio); a key part may itself hold
`/` (dvc's `reports/metrics/fit.json` keys), and spaces. A decimal in the README's prose (outside code, the
generated tables and comments) that carries no citation is refused (`uncited_decimals`), but for the few on
`ALLOWED`, each with its reason: a version, a section number, an example value that is no measurement.
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

# the number right before the comment: an optional sign (ASCII or Unicode minus), digits, decimals, exponent;
# the key runs to the factor or the comment's end (it may hold spaces: a real.json model's name)
NUMBER = r"[-−]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"
CITATION = re.compile(
    rf"(?P<number>{NUMBER})<!-- cite (?P<file>\S+) (?P<key>.+?)(?: ×(?P<factor>[0-9.e+-]+))? -->"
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
    def mantissa(self) -> str:
        return self.shown.split("e", 1)[0]

    @property
    def decimals(self) -> int:
        return len(self.mantissa.split(".", 1)[1]) if "." in self.mantissa else 0

    @property
    def scientific(self) -> bool:
        return "e" in self.shown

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
    """The value at a `/`-separated key path (list items by index; a dict key holding `/` is matched whole,
    the longest first); KeyError naming the first missing part."""
    parts = key.split("/")
    node, depth = document, 0
    while depth < len(parts):
        if isinstance(node, dict):
            joined = next(
                (
                    "/".join(parts[depth:end])
                    for end in range(len(parts), depth, -1)
                    if "/".join(parts[depth:end]) in node
                ),
                None,
            )
            if joined is not None:
                node, depth = node[joined], depth + joined.count("/") + 1
                continue
        part = parts[depth]
        if isinstance(node, list) and part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node):
            node, depth = node[int(part)], depth + 1
            continue
        where = "/".join(parts[:depth]) or "(the top)"
        have = sorted(node)[:12] if isinstance(node, dict) else type(node).__name__
        raise KeyError(f"{part!r} not under {where}; it has {have}")
    return node


def module_constants(body: list[ast.stmt], name: str = "") -> dict:
    """A Python module's top-level constants whose values are literals (`NAME = 0.5`, `SEED_001 = {...}`),
    and a class's literal defaults under the class's name (a dataclass field `jump_at_s: float = 1.5` is
    `TeleopConfig/jump_at_s`), read from its syntax tree (`ast.literal_eval`: nothing is imported or run)."""
    constants: dict = {}
    for statement in body:
        if isinstance(statement, ast.ClassDef):
            constants[statement.name] = module_constants(statement.body)
            continue
        target = (
            statement.targets[0]
            if isinstance(statement, ast.Assign) and len(statement.targets) == 1
            else None
        )
        if isinstance(statement, ast.AnnAssign) and statement.value is not None:
            target = statement.target
        if not isinstance(target, ast.Name):
            continue
        try:
            constants[target.id] = ast.literal_eval(statement.value)
        except ValueError:  # a computed value (np.array(...)): not citable
            continue
    return constants


# PyYAML reads YAML 1.1, where `2.0e4` (no sign in the exponent) is a string; pydantic, and YAML 1.2, read a number
YAML_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _yaml_numbers(node):
    """A YAML document with the floats YAML 1.1 leaves as strings (`8.0e3`) read as the numbers they are."""
    if isinstance(node, dict):
        return {k: _yaml_numbers(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_yaml_numbers(v) for v in node]
    if isinstance(node, str) and YAML_FLOAT.fullmatch(node):
        return float(node)
    return node


def load_document(root: Path, file: str):
    """A cited file's content: JSON, YAML, or a Python module's literal constants."""
    path = root / file
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        return _yaml_numbers(yaml.safe_load(text))
    if path.suffix == ".py":
        return module_constants(ast.parse(text, file).body)
    return json.loads(text)


def formatted(citation: Citation, value) -> str:
    """The file's value as the README writes this number: its decimals (of the mantissa, written as `1.6e-4`
    where it is in scientific notation), its kind of minus sign."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"the value is {value!r}, not a finite number")
    if citation.scientific:
        mantissa, exponent = f"{value * citation.factor:.{citation.decimals}e}".split("e")
        text = f"{mantissa}e{int(exponent)}"
    else:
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
                documents[citation.file] = load_document(root, citation.file)
            expected = formatted(citation, value_at(documents[citation.file], citation.key))
        except (OSError, ValueError, KeyError, SyntaxError) as error:
            problems.append(f"{where}: {error}")
            continue
        if expected.replace("−", "-") != citation.shown.replace("−", "-"):
            problems.append(f"{where}: the file says {expected}")
    return found, problems


# decimals the README writes without a citation, each for its reason: none is a measurement, a setting the code
# reads, or a number from a seed (those are cited: params.yaml, pipeline/report/seeds.py)
ALLOWED = (
    (r"Python 3\.11", "the Python version the environment is built for, not a quantity"),
    (r"format 1\.23", "the version of Motive's CSV export format, not a quantity"),
    (r"Section 5\.3", "a section number of seed 000"),
)
# a decimal (or a power of ten, 1e-4): not part of a longer number, a version (0.4.4) or a name (h5py, v7.3 is written `-v7`)
DECIMAL = re.compile(r"(?<![\w.])(?:\d+\.\d+(?:e[-+]?\d+)?|\d+e[-+]?\d+)(?!\d)(?!\.\d)")
# blocks generated from the code (`flexid params --defaults`, `flexid ingest --keys`) and checked by their tests
GENERATED = re.compile(r"<!-- (?P<name>[\w-]+): generated by .*?-->.*?<!-- /(?P=name) -->", re.DOTALL)


def _blanked(text: str, pattern: re.Pattern | str, flags: int = 0) -> str:
    """`text` with each match of `pattern` replaced by spaces (newlines kept: line numbers stay right)."""
    return re.sub(pattern, lambda m: re.sub(r"[^\n]", " ", m.group(0)), text, flags=flags)


def uncited_decimals(text: str) -> list[tuple[int, str, str]]:
    """(line, number, the line) for each decimal in the README's prose and tables that carries no citation:
    code (fenced or inline), comments and the generated blocks are not prose; `ALLOWED` lists the rest."""
    lines = text.splitlines()
    prose = _blanked(text, r"```.*?```", re.DOTALL)
    prose = _blanked(prose, GENERATED)
    prose = _blanked(prose, CITATION)
    prose = _blanked(prose, r"<!--.*?-->", re.DOTALL)
    prose = _blanked(prose, r"`[^`\n]*`")
    for pattern, _reason in ALLOWED:
        prose = _blanked(prose, pattern)
    found = []
    for match in DECIMAL.finditer(prose):
        line = prose.count("\n", 0, match.start()) + 1
        found.append((line, match.group(0), lines[line - 1].strip()))
    return found


# where a number in a params.yaml comment may come from, besides params.yaml's own values: the seeds' printed
# numbers (report/seeds.py, the seed's Table 1 and trainlm settings) and a metrics subtree the comment names
SEED_SOURCES = (
    ("pipeline/report/seeds.py", "SEED_001"),
    ("pipeline/report/seeds.py", "SEED_000"),
    ("pipeline/params/schema.py", "SEED_TABLE1_OVERRIDES"),
    ("pipeline/params/fit.py", "SEED_LM"),
)
NAMED_METRICS = re.compile(r"(?P<stage>[\w-]+)\.json (?P<key>[\w.]+\w)")


def _numbers(node) -> list[float]:
    if isinstance(node, bool):
        return []
    if isinstance(node, int | float):
        return [float(node)]
    values = node.values() if isinstance(node, dict) else node if isinstance(node, list | tuple) else []
    return [number for value in values for number in _numbers(value)]


def _written_as(shown: str, value: float) -> bool:
    """`value` rounds to `shown` at the precision `shown` is written with (`0.29` holds 0.2899; `1e-15`)."""
    mantissa = shown.split("e", 1)[0]
    decimals = len(mantissa.split(".", 1)[1]) if "." in mantissa else 0
    exponent = int(shown.split("e", 1)[1]) if "e" in shown else 0
    return abs(value - float(shown)) <= 0.5 * 10.0 ** (exponent - decimals) * (1 + 1e-9)


def _numbers_by_line(text: str) -> dict[int, list[float]]:
    """For each line (1-based) holding a params.yaml key, the numbers of that key's value (its whole
    subtree: a section's comment may speak of the keys under it)."""
    import yaml

    def scalars(node) -> list[float]:
        if isinstance(node, yaml.ScalarNode):
            if node.tag.endswith((":int", ":float")) or YAML_FLOAT.fullmatch(node.value):
                return _numbers(_yaml_numbers(yaml.safe_load(node.value)))
            return []
        children = node.value if isinstance(node, yaml.SequenceNode) else [v for _, v in node.value]
        return [n for child in children for n in scalars(child)]

    by_line: dict[int, list[float]] = {}

    def walk(node) -> None:
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                by_line.setdefault(key.start_mark.line + 1, []).extend(scalars(value))
                walk(value)
        elif isinstance(node, yaml.SequenceNode):
            for (
                child
            ) in node.value:  # a list item's first line speaks for the whole item (`- name: x  # ...`)
                by_line.setdefault(child.start_mark.line + 1, []).extend(scalars(child))
                walk(child)

    walk(yaml.compose(text))
    return by_line


def comment_decimal_problems(params_path: Path, root: Path) -> list[str]:
    """One line per decimal in a params.yaml comment (outside backticks) that is none of: a number of the
    key the comment stands beside (a comment on a line of its own: the next key's), a seed's printed number
    where the comment says it quotes a seed (`SEED_SOURCES`' literals), a number under the metrics key the comment names (`export.json
    closed_loop.seed_table4`). A comment that states a measured number names the file and key it comes
    from, so that the check can follow it; else it states no number."""
    text = Path(params_path).read_text()
    lines = text.splitlines()
    by_line = _numbers_by_line(text)
    seeds = [n for source, name in SEED_SOURCES for n in _numbers(load_document(root, source)[name])]
    problems = []
    for number, line in enumerate(lines, start=1):
        if "#" not in line:
            continue
        comment = re.sub(r"`[^`]*`", "", line[line.index("#") :])
        key_line = next((k for k in range(number, len(lines) + 1) if k in by_line), None)
        # a seed's number only where the comment says it quotes a seed (a 0.5 elsewhere is not the seed's 0.48)
        known = [*(seeds if "seed" in comment.lower() else []), *by_line.get(key_line, [])]
        for match in NAMED_METRICS.finditer(comment):
            document = load_document(root, f"reports/metrics/{match.group('stage')}.json")
            known += _numbers(value_at(document, match.group("key").replace(".", "/")))
        for decimal in DECIMAL.findall(comment):
            if not any(_written_as(decimal, value) for value in known):
                problems.append(
                    f"{Path(params_path).name}:{number}: {decimal} is in no cited file: {line.strip()}"
                )
    return problems


def rewrite(readme: Path, root: Path) -> int:
    """Rewrite every cited number from its file (same decimals); returns how many changed. A citation whose
    file or key is missing is left as it is (`check` reports it)."""
    text = readme.read_text()
    documents: dict[str, object] = {}
    changed = 0
    for citation in reversed(citations(text)):
        try:
            if citation.file not in documents:
                documents[citation.file] = load_document(root, citation.file)
            new = formatted(citation, value_at(documents[citation.file], citation.key))
        except (OSError, ValueError, KeyError, SyntaxError):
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
    uncited = uncited_decimals(args.readme.read_text())
    for line, number, context in uncited:
        print(f"{args.readme.name}:{line}: {number} has no citation: {context[:120]}", file=sys.stderr)
    params_yaml = root / "params.yaml"
    comments = comment_decimal_problems(params_yaml, root) if params_yaml.is_file() else []
    for problem in comments:
        print(problem, file=sys.stderr)
    print(
        f"{len(found)} cited numbers, {len(problems)} disagreeing with their files, "
        f"{len(uncited)} uncited decimal(s) in the prose, {len(comments)} in params.yaml's comments"
    )
    return 1 if problems or uncited or comments else 0


if __name__ == "__main__":
    sys.exit(main())
