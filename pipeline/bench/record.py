"""Where a benchmark's numbers go: `reports/bench/<name>.json`, beside the machine that measured them.

A ratio measured on one machine means little without the machine, so every bench file carries the CPU
model, the core count, the Python and library versions, and the UTC time of the run. The README and the
notes cite these files, never a number printed once to a terminal.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.fsutil import write_json

BENCH_DIR = Path("reports/bench")
# the libraries whose speed a flexid benchmark measures against, or runs on
LIBRARIES = ("numpy", "scipy", "torch", "exudyn", "pin", "lerobot", "mcap", "rosbags", "gymnasium")


def cpu_model() -> str:
    """The CPU's marketing name from /proc/cpuinfo (Linux), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """The machine and software a measurement was taken on."""
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "flexid": __version__,
        "versions": versions,
    }


def write_bench(name: str, results: dict[str, Any], out_dir: Path | str = BENCH_DIR) -> Path:
    """Write one benchmark's results to `<out_dir>/<name>.json` (atomically) with the machine; return the path."""
    path = Path(out_dir) / f"{name}.json"
    payload = {
        "bench": name,
        "measured_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "results": results,
    }
    write_json(path, payload)
    return path
