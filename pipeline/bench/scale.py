"""`reports/bench/scale.json`: how flexid's cost grows with its work, one section per measurement.

The sections are measured by separate commands (`flexid bench scale-ingest`, `scale-episodes`,
`scale-workers`), minutes apart, so each section carries its own machine and time; the file's top-level
machine is the last writer's. A section is replaced whole when its command runs again, the others are kept.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

from pipeline.bench.record import BENCH_DIR, machine
from pipeline.fsutil import write_json

SCALE_FILE = "scale.json"
PLOT_FILE = "scale.png"


def update_section(section: str, results: dict[str, Any], out_dir: Path | str = BENCH_DIR) -> Path:
    """Replace one section of scale.json (keeping the others) and redraw the plot; return the file's path."""
    path = Path(out_dir) / SCALE_FILE
    payload: dict[str, Any] = {"bench": "scale", "sections": {}}
    if path.is_file():
        payload = json.loads(path.read_text())
        payload.setdefault("sections", {})
    stamp = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    here = machine()
    payload["sections"][section] = {"measured_utc": stamp, "machine": here, "results": results}
    payload["measured_utc"] = stamp
    payload["machine"] = here
    write_json(path, payload)
    from pipeline.bench import scale_plot

    scale_plot.draw(payload, Path(out_dir) / PLOT_FILE)
    return path
