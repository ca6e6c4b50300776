"""Numbers for reports come from the metrics files, and nowhere else.

`Metrics` reads every `reports/metrics/<stage>.json` once; `get("fit.headline.forward.mean")` walks the
path and gives None where a file, a key or a value is missing (or null: a stage that had no reliable
estimate writes null). `show` turns a value into text and a None into NOT_MEASURED, so a card can never
print an invented number: it prints what a stage wrote, or says that nothing was measured.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from pipeline.errors import FlexidError

NOT_MEASURED = "not measured"
NOT_APPLICABLE = "–"  # a value with no meaning in that cell (a tip lag of a random excitation), not a gap
# numbers inside a stage's text (a verdict) as the stage wrote them, e.g. 96.20284750840273: shown rounded
_LONG_NUMBER = re.compile(r"(?<![\w.])(-?\d+\.\d{5,})(?![\w.])")


class Metrics:
    """The metrics files of one run, by stage name (the file name without `.json`)."""

    def __init__(self, metrics_dir: Path):
        self.dir = Path(metrics_dir)
        self.files: dict[str, Any] = {}
        if self.dir.is_dir():
            for path in sorted(self.dir.glob("*.json")):
                try:
                    self.files[path.stem] = json.loads(path.read_text())
                except json.JSONDecodeError as error:
                    raise FlexidError(
                        f"{path}: not valid JSON ({error}); rerun the stage that writes it"
                    ) from None

    def has(self, stage: str) -> bool:
        return stage in self.files

    def get(self, path: str) -> Any:
        """The value at `stage.key.key...` (list items by index), or None where anything is missing."""
        stage, _, rest = path.partition(".")
        node = self.files.get(stage)
        for key in rest.split(".") if rest else []:
            if isinstance(node, dict):
                node = node.get(key)
            elif isinstance(node, list) and key.lstrip("-").isdigit() and -len(node) <= int(key) < len(node):
                node = node[int(key)]
            else:
                return None
            if node is None:
                return None
        return node


def show(value: Any, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    """A measured value as text with its unit (multiplied by `scale`, `digits` significant digits);
    None or NaN as NOT_MEASURED. Lists of two numbers are shown as an interval."""
    if value is None:
        return NOT_MEASURED
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (list, tuple)):
        if len(value) == 2 and all(isinstance(v, (int, float)) and v is not None for v in value):
            return f"[{_num(value[0] * scale, digits)}, {_num(value[1] * scale, digits)}]" + (
                f" {unit}" if unit else ""
            )
        return ", ".join(show(v, unit, scale, digits) for v in value)
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            return NOT_MEASURED
        return _num(value * scale, digits) + (f" {unit}" if unit else "")
    return str(value)


def _num(x: float, digits: int) -> str:
    if isinstance(x, int) or (float(x).is_integer() and abs(x) < 1e6):
        return str(int(x))
    return f"{x:.{digits}g}"


def rounded_text(text: str, digits: int = 4) -> str:
    """A stage's sentence with every long decimal in it rounded to `digits` significant digits: a report
    prints 96.2 %, not 96.20284750840273 %."""
    return _LONG_NUMBER.sub(lambda match: f"{float(match.group(1)):.{digits}g}", text)


def refused(entry: dict | None, key: str, unit: str = "", scale: float = 1.0) -> str:
    """`entry[key]` as text; where it is null, why: the refusal's reason (`no_reliable_estimate`, a diverged
    free run) rather than a bare NOT_MEASURED, which is for what no stage measured."""
    entry = entry or {}
    value = entry.get(key)
    if value is not None:
        return show(value, unit, scale)
    if entry.get("no_reliable_estimate"):
        return f"no reliable estimate: {entry['no_reliable_estimate']}"
    if any(entry.get(k) for k in ("diverged", "free_run_diverged", f"{key}_diverged")):
        return "diverged"
    return NOT_MEASURED
