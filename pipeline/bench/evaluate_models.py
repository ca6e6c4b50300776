"""`flexid evaluate` of three models: one call per model, one call for all three with a git revision's code
(which read the dataset once per model), and one call with this tree's (which reads it once), each a fresh
process as a user runs it; wall and CPU time (user + system of the process tree), median of interleaved
repeats, into `reports/bench/evaluate.json`.

The three models are the fitted `models/forward`, `models/inverse` and a copy of `models/forward` under
another name (a third model with the same features), scored on `datasets/flexarm-aligned` with
`evaluate.seen: label` (they were fitted on it: the scores are labelled `seen`, which changes nothing of the
work timed). Run `dvc repro fit` (or copy them from a checkout that has them) first.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

import yaml

from pipeline.bench.record import write_bench
from pipeline.bench.startup import REPO, export_revision, median_row, timed
from pipeline.errors import FlexidError


def _params_with_seen_label(code_root: Path, into: Path) -> Path:
    """`code_root`'s own params.yaml with `evaluate.seen: label` (a revision's code refuses keys it predates,
    so each side reads the params file of its own tree)."""
    raw = yaml.safe_load((code_root / "params.yaml").read_text())
    raw["evaluate"]["seen"] = "label"
    path = into / f"params-{code_root.name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def main(models_dir: Path, dataset_dir: Path, before: str, repeats: int, out_dir: Path) -> dict:
    if repeats < 1:
        raise FlexidError(f"--repeats {repeats}: at least 1")
    models_dir, dataset_dir = Path(models_dir).resolve(), Path(dataset_dir).resolve()
    for needed in (models_dir / "forward", models_dir / "inverse", dataset_dir):
        if not needed.is_dir():
            raise FlexidError(f"{needed}: not found (run `dvc repro fit` first, or pass --models/--dataset)")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="flexid-bench-evaluate-") as work:
        work = Path(work)
        old = export_revision(before, work)
        shutil.copytree(models_dir / "forward", work / "forward_again")
        models = [str(models_dir / "forward"), str(models_dir / "inverse"), str(work / "forward_again")]
        params = {root: _params_with_seen_label(root, work) for root in (REPO, old)}

        def evaluate(code_root: Path, chosen: list[str], tag: str) -> tuple[float, float]:
            argv = [
                sys.executable,
                "-m",
                "pipeline.cli",
                "evaluate",
                "--params",
                str(params[code_root]),
                "--model",
            ]
            argv += [*chosen, "--dataset", str(dataset_dir), "--metrics", str(work / f"{tag}.json")]
            return timed(argv, code_root)

        samples: dict[str, list[tuple[float, float]]] = {"one_call_per_model": [], "before": [], "after": []}
        for _ in range(repeats):  # interleaved: the three see the same load
            per_model = [evaluate(REPO, [model], f"single_{k}") for k, model in enumerate(models)]
            samples["one_call_per_model"].append((sum(s[0] for s in per_model), sum(s[1] for s in per_model)))
            samples["before"].append(evaluate(old, models, "before"))
            samples["after"].append(evaluate(REPO, models, "after"))
    rows = {name: median_row(runs, digits=2) for name, runs in samples.items()}
    results = {
        "what": "flexid evaluate of 3 models (forward, inverse, a copy of forward) on datasets/flexarm-aligned, "
        "each call a fresh process; one_call_per_model: the sum of three calls (this tree); before: one call "
        f"with git revision {before}'s code (the dataset read per model); after: one call with this tree's "
        f"(read once); median of {repeats} interleaved repeats; cpu_s = user + system of the process tree",
        "before_revision": before,
        "repeats": repeats,
        "load_average_1_5_15_min": {
            "before": [round(x, 2) for x in load_before],
            "after": [round(x, 2) for x in os.getloadavg()],
        },
        "runs": rows,
        "after_over_before": {
            "wall": round(rows["after"]["wall_s"] / rows["before"]["wall_s"], 3),
            "cpu": round(rows["after"]["cpu_s"] / rows["before"]["cpu_s"], 3),
        },
        "after_over_one_call_per_model": {
            "wall": round(rows["after"]["wall_s"] / rows["one_call_per_model"]["wall_s"], 3),
            "cpu": round(rows["after"]["cpu_s"] / rows["one_call_per_model"]["cpu_s"], 3),
        },
    }
    path = write_bench("evaluate", results, out_dir)
    for name, row in rows.items():
        print(f"{row['wall_s']:8.2f} s wall {row['cpu_s']:8.2f} s CPU  {name}")
    print(f"→ {path}")
    return results
