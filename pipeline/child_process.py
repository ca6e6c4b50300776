"""A command in a fresh child process, measured: its wall time and its own peak resident memory.

Base code (the benches and `pipeline.nn.lm_memory` measure with it): a fresh process per measurement, so that
neither the caller's imports nor an earlier run count in the peak.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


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
