"""Running a flexid stage in a fresh interpreter, as a user or dvc does: one helper, so that a test states
only the stage, its params file and its paths."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

FLEXID = [sys.executable, "-m", "pipeline.cli"]


def run_stage(
    stage: str,
    params: Path | str,
    *,
    command: list[str] | None = None,
    timeout: float | None = None,
    check: bool = False,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    **paths: Path | str,
) -> subprocess.CompletedProcess:
    """`flexid <stage> --params <params> --<name> <path> ...` (keyword `out=...` becomes `--out`), its
    output captured as text; `command` replaces `python -m pipeline.cli` (the installed console script)."""
    flags = [item for name, path in paths.items() for item in (f"--{name.replace('_', '-')}", str(path))]
    return subprocess.run(
        [*(command or FLEXID), stage, "--params", str(params), *flags],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=check,
        cwd=cwd,
        env=env,
    )
