"""flexid's start-up, before and after a change, side by side: each command a fresh process, wall and CPU time.

A stage's first seconds go to the interpreter, the hash-seed re-exec (`pipeline.cli._pin_hash_seed`) and
imports. Three kinds of row, each the median of interleaved repeats:

- `commands`: what a user types that needs no model or dataset (`flexid --help`, `flexid params --defaults`,
  `flexid ingest --inspect FILE`, `flexid fit --help`), run with this tree's code and with a `--before` git
  revision's (exported to a temporary folder), alternating, so the ratio is measured under one machine load;
- `stage_imports`: importing each stage's module in a fresh interpreter (this tree only): the floor of a
  stage's start-up, what it imports to do its work;
- `libraries`: the libraries behind that floor (numpy, scipy, torch, and lerobot on top of torch), to say
  which part of a stage's start-up flexid cannot cut by deferring its own imports.

CPU time is user + system of the process and its children (`RUSAGE_CHILDREN`). The machine's load average
(`os.getloadavg`) is recorded before and after: on a shared machine every time here is inflated by it, the
before/after ratios much less.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from pipeline.bench.record import write_bench
from pipeline.errors import FlexidError

REPO = Path(__file__).resolve().parents[2]
INSPECTED = REPO.parent / "shared/data/real/kuka_kr300/recorded_FF_A_08ms.mat"
COMMANDS = (
    ("--help",),
    ("params", "--defaults"),
    ("ingest", "--inspect", str(INSPECTED)),  # absolute: the two trees run in their own folders
    ("fit", "--help"),
)
STAGE_MODULES = (
    "simulate",
    "ingest",
    "align",
    "fit",
    "evaluate",
    "fit_delay",
    "teleop_sim",
    "finetune",
    "export",
    "real",
    "report",
    "publish",
)
# the import rows take seconds each and carry no before/after ratio: fewer repeats keep the bench under 2 min
IMPORT_REPEATS = 2
LIBRARIES = (
    ("numpy", "import numpy"),
    ("scipy.signal", "import scipy.signal"),
    ("torch", "import torch"),
    ("torch + lerobot dataset", "import torch, lerobot.datasets.lerobot_dataset"),
)


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed(argv: list[str], code_root: Path) -> tuple[float, float]:
    """(wall s, CPU s) of one fresh process running `argv` in `code_root` (the working directory is first
    on `python -m`'s path, before PYTHONPATH: run elsewhere, the other tree's code would be timed); an
    error when it fails (a start-up that fails measures nothing)."""
    env = {**os.environ, "PYTHONPATH": str(code_root), "HF_HUB_OFFLINE": "1", "MPLBACKEND": "Agg"}
    env.pop("PYTHONHASHSEED", None)  # as a user's shell has it: the re-exec is part of the start-up
    before_cpu, started = _children_cpu_s(), time.perf_counter()
    done = subprocess.run(argv, cwd=code_root, env=env, capture_output=True, text=True)
    wall_s, cpu_s = time.perf_counter() - started, _children_cpu_s() - before_cpu
    if done.returncode != 0:
        raise FlexidError(f"bench startup: {' '.join(argv)} failed:\n{done.stderr[-1500:]}")
    return wall_s, cpu_s


def export_revision(revision: str, into: Path) -> Path:
    """The `pipeline` package and params.yaml of a git revision, exported under `into` (what `--before`
    times; its own params.yaml, since a revision's code refuses keys it predates)."""
    archive = into / "before.tar"
    with open(archive, "wb") as handle:
        done = subprocess.run(
            ["git", "-C", str(REPO), "archive", revision, "pipeline", "params.yaml"],
            stdout=handle,
            stderr=subprocess.PIPE,
        )
    if done.returncode != 0:
        raise FlexidError(f"bench startup: git archive {revision}: {done.stderr.decode()[-500:]}")
    with tarfile.open(archive) as tar:
        tar.extractall(into / "before", filter="data")
    return into / "before"


def median_row(samples: list[tuple[float, float]], digits: int = 3) -> dict:
    """Median wall and CPU seconds of (wall_s, cpu_s) samples, as every start-up-style bench row reports."""
    return {
        "wall_s": round(statistics.median(s[0] for s in samples), digits),
        "cpu_s": round(statistics.median(s[1] for s in samples), digits),
    }


def main(before: str, repeats: int, out_dir: Path) -> dict:
    if repeats < 1:
        raise FlexidError(f"--repeats {repeats}: at least 1")
    if not INSPECTED.exists():
        raise FlexidError(f"{INSPECTED}: the inspected recording is missing (../shared/data/real)")
    load_before = os.getloadavg()
    flexid = [sys.executable, "-m", "pipeline.cli"]
    with tempfile.TemporaryDirectory(prefix="flexid-startup-") as work:
        old = export_revision(before, Path(work))
        commands = []
        for command in COMMANDS:
            timed([*flexid, *command], old)  # untimed warm-up: each tree's bytecode compiled once
            timed([*flexid, *command], REPO)
            samples: dict[str, list] = {"before": [], "after": []}
            for _ in range(repeats):  # alternating: both see the same load
                samples["before"].append(timed([*flexid, *command], old))
                samples["after"].append(timed([*flexid, *command], REPO))
            row = {"command": "flexid " + " ".join(command).replace(str(REPO.parent), "..")}
            row["before"], row["after"] = median_row(samples["before"]), median_row(samples["after"])
            row["wall_ratio"] = round(row["before"]["wall_s"] / row["after"]["wall_s"], 2)
            row["cpu_ratio"] = round(row["before"]["cpu_s"] / row["after"]["cpu_s"], 2)
            commands.append(row)
    stage_imports = [
        {
            "stage": stage,
            **median_row(
                [
                    timed([sys.executable, "-c", f"import pipeline.stages.{stage}"], REPO)
                    for _ in range(IMPORT_REPEATS)
                ]
            ),
        }
        for stage in STAGE_MODULES
    ]
    libraries = [
        {
            "library": name,
            **median_row([timed([sys.executable, "-c", code], REPO) for _ in range(IMPORT_REPEATS)]),
        }
        for name, code in LIBRARIES
    ]
    results = {
        "what": "flexid's start-up: each command a fresh process (the hash-seed re-exec included), median of "
        f"{repeats} interleaved repeats; before = git revision {before}'s pipeline package, after = this tree; "
        "cpu_s = user + system of the process tree",
        "before_revision": before,
        "repeats": repeats,
        "load_average_1_5_15_min": {
            "before": [round(x, 2) for x in load_before],
            "after": [round(x, 2) for x in os.getloadavg()],
        },
        "commands": commands,
        "import_repeats": IMPORT_REPEATS,
        "stage_imports": stage_imports,
        "libraries": libraries,
    }
    path = write_bench("startup", results, out_dir)
    for row in commands:
        print(
            f"{row['before']['wall_s']:6.2f} → {row['after']['wall_s']:6.2f} s wall "
            f"({row['wall_ratio']}x), {row['before']['cpu_s']:6.2f} → {row['after']['cpu_s']:6.2f} s CPU  "
            f"{row['command']}"
        )
    for row in stage_imports:
        print(f"{row['wall_s']:6.2f} s wall {row['cpu_s']:6.2f} s CPU  import pipeline.stages.{row['stage']}")
    for row in libraries:
        print(f"{row['wall_s']:6.2f} s wall {row['cpu_s']:6.2f} s CPU  {row['library']}")
    print(f"→ {path}")
    return results
