"""The README's walkthrough ("Your own rig in ten minutes"), run as a new user runs it and timed: each
`flexid` command's wall time and CPU time (user + system of the command's process and its children), from
a folder beside `../shared` like a fresh clone's, into `reports/bench/walkthrough.json`.

The commands and the params file are parsed from the README itself (`walkthrough`), so the timing is of the
text a user reads; `tests/test_walkthrough.py` runs the same commands and checks their outputs. Each command
is a fresh process, so its time includes flexid's start-up (imports, the hash-seed re-exec) as the user's does.
"""

from __future__ import annotations

import os
import re
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline.bench.record import write_bench
from pipeline.errors import FlexidError

SECTION = "## Your own rig in ten minutes"


def walkthrough(readme: Path) -> tuple[str, str, list[list[str]]]:
    """(params file name, its text, the commands) parsed from the README's walkthrough section."""
    text = Path(readme).read_text()
    if SECTION not in text:
        raise FlexidError(f"{readme}: no section {SECTION!r}")
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(\w+)\n(.*?)```", section, flags=re.DOTALL)
    yaml_blocks = [body for lang, body in blocks if lang == "yaml"]
    if len(yaml_blocks) != 1:
        raise FlexidError(f"{readme}: the walkthrough must hold one params file, it holds {len(yaml_blocks)}")
    name = re.search(r"Save the mapping as `([\w.]+)`", section).group(1)
    commands = []
    for lang, body in blocks:
        if lang != "bash":
            continue
        for line in body.splitlines():
            line = line.split("  #", 1)[0].strip()
            if line:
                commands.append(shlex.split(line))
    return name, yaml_blocks[0], commands


def _cpu_of_children() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_walkthrough(repo: Path, shared: Path, work: Path, timeout_s: float = 600) -> list[dict]:
    """Run every command of the README's walkthrough in `work/clone` (with `work/shared` → `shared`), one
    process each, and return per command its text, wall and CPU seconds, exit status and output (stdout then
    stderr: tests/test_walkthrough.py reads it); a command that fails is an error with its stderr."""
    name, params_text, commands = walkthrough(repo / "README.md")
    clone = work / "clone"
    clone.mkdir(parents=True)
    (work / "shared").symlink_to(Path(shared).resolve())
    (clone / name).write_text(params_text)
    env = {**os.environ, "PYTHONPATH": str(repo), "HF_HUB_OFFLINE": "1", "MPLBACKEND": "Agg"}
    rows = []
    for command in commands:
        before_cpu, started = _cpu_of_children(), time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "pipeline.cli", *command[1:]],
            cwd=clone,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        rows.append(
            {
                "command": shlex.join(command),
                "wall_s": round(time.perf_counter() - started, 2),
                "cpu_s": round(_cpu_of_children() - before_cpu, 2),
                "exit_status": done.returncode,
                "output": done.stdout + done.stderr,
            }
        )
        if done.returncode != 0:
            raise FlexidError(f"walkthrough: {shlex.join(command)} failed:\n{done.stderr[-2000:]}")
    return rows


def main(shared: Path, out_dir: Path) -> dict:
    repo = Path(__file__).resolve().parents[2]
    load_before = os.getloadavg()  # the wall times are the machine's as much as flexid's: say how busy it was
    with tempfile.TemporaryDirectory(prefix="flexid-walkthrough-") as work:
        # the bench file keeps the times, not the logs
        rows = [
            {k: v for k, v in row.items() if k != "output"}
            for row in run_walkthrough(repo, shared, Path(work))
        ]
    results = {
        "what": "the README's walkthrough (Your own rig in ten minutes), each command a fresh process from a "
        "folder beside ../shared like a clone's; cpu_s is user + system time of the command's process tree",
        "load_average_1_5_15_min": {
            "before": [round(x, 2) for x in load_before],
            "after": [round(x, 2) for x in os.getloadavg()],
        },
        "commands": rows,
        "total": {
            "wall_s": round(sum(r["wall_s"] for r in rows), 2),
            "cpu_s": round(sum(r["cpu_s"] for r in rows), 2),
        },
    }
    path = write_bench("walkthrough", results, out_dir)
    for row in rows:
        print(f"{row['wall_s']:8.1f} s wall {row['cpu_s']:8.1f} s CPU  {row['command']}")
    print(f"{results['total']['wall_s']:8.1f} s wall {results['total']['cpu_s']:8.1f} s CPU  in all → {path}")
    return results
