"""`reports/bench/scale.json`: how flexid's cost grows with its work, one section per measurement.

The sections are measured by separate commands (`flexid bench scale-ingest`, `scale-episodes`,
`scale-workers`), minutes apart, so each section carries its own machine and time; the file's top-level
machine is the last writer's. A section is replaced whole when its command runs again, the others are kept.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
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


def measure_process(
    argv: list[str], env: dict[str, str] | None = None, cwd: Path | None = None
) -> dict[str, Any]:
    """Run `argv` in a fresh process: its wall time and its own peak resident memory (`wait4`'s ru_maxrss of
    that child, so neither the bench's own imports nor an earlier run count). A failure raises with stderr."""
    started = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        child = subprocess.Popen(argv, env={**os.environ, **(env or {})}, cwd=cwd, stdout=out, stderr=err)
        _, status, usage = os.wait4(child.pid, 0)  # reaps the child itself: its own rusage, not a running max
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    wall_s = time.perf_counter() - started
    if child.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {child.returncode}:\n{stderr[-4000:]}")
    return {"wall_s": wall_s, "peak_rss_mb": usage.ru_maxrss / 1024.0, "stdout": stdout, "stderr": stderr}


def python_argv(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]
