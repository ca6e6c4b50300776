"""`flexid sweep`: a parameter sweep of one or more stages as Ray Tune trials, for a machine or a cluster;
and `flexid sweep show`, the comparison table of a sweep record or of `dvc exp show --json`.

Locally, `dvc exp run --queue -S ...` with `dvc queue start --jobs N` is the sweep (README, "Sweeps"): DVC's own
runner, each experiment tracked in git. This is the cluster case: the same `-S` overrides (DVC's grammar, the
same grid), each trial a Ray Tune trial with its own parameter file (the repository's params.yaml with the
overrides; its seed is params.yaml's, so the same parameters give the same metrics) and its own folder
(`<out>/<sweep>/trials/<trial>/`: params.yaml, the stage's outputs at their repository paths, e.g.
models/forward and reports/metrics/fit.json), never writing over the repository's outputs. The inputs are the
repository's (by default the aligned dataset fit reads), which the workers must see at the same path.

The record (`reports/sweeps/<sweep>.json`, small: parameters and metrics) has the shape of `dvc exp show
--json`, the repository's own parameters and metrics as the baseline, so `flexid sweep show` compares a Tune
sweep and a DVC queue the same way.

Failures: every trial's parameters are validated before any trial runs (an unknown key or a bad value stops
the sweep naming the key). A trial whose stage refuses its input (a FlexidError) fails with the stage's
message, is recorded as failed with it, and is not retried (bad input stays bad); the sweep then exits
non-zero naming each failed trial. A trial whose worker dies (killed, out of memory, a node lost) is retried
by Tune (`FailureConfig(max_failures)`).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from pipeline.errors import FlexidError, ParamsError
from pipeline.fsutil import write_json

log = logging.getLogger("flexid.sweep")

ERROR_KEY = "flexid_error"  # a trial's refusal, reported to Tune as a result (a raise would be retried)
METRICS_KEY = (
    "flexid_metrics"  # the trial's metrics files, JSON text (one value, not a flattened column per number)
)


@dataclass(frozen=True)
class Trial:
    name: str
    overrides: tuple[str, ...]
    folder: str
    stages: tuple  # dvc_stages.TrialStage


@dataclass(frozen=True)
class Plan:
    name: str
    repo: str
    trials: tuple[Trial, ...]


# runs one stage from the words after `flexid` (the CLI's own `run_stage`, handed in by the CLI: the sweep is
# library code and does not import the command line it serves)
StageRunner = Callable[[Sequence[str]], None]


def run_trial(config: dict, plan: Plan, run_stage: StageRunner) -> None:
    """One Tune trial (a function trainable): its stages' `flexid` commands, in-process, with one torch
    thread, in the repository's folder (so relative inputs resolve as under `dvc repro`)."""
    import torch  # noqa: F401  (so that one_thread() sets its thread count)
    from ray import tune

    from pipeline import logs, parallel
    from pipeline.lerobot_io.writer import offline_environment

    trial = plan.trials[config["index"]]
    logs.setup(False)
    offline_environment()
    os.chdir(plan.repo)
    try:
        with parallel.one_thread():
            for stage in trial.stages:
                log.info("%s: flexid %s", trial.name, " ".join(stage.args))
                run_stage(stage.args)
    except FlexidError as error:
        tune.report({ERROR_KEY: f"{type(error).__name__}: {error}"})
        return
    files = {}
    for stage in trial.stages:
        for path in stage.metrics:
            files[path] = json.loads((Path(trial.folder) / path).read_text(encoding="utf-8"))
    tune.report({METRICS_KEY: json.dumps(files)})


def _git_rev(repo: Path) -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True, timeout=30
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "workspace"


def _connect(address: str | None) -> None:
    """Ray as flexid's stages start it (pipeline.parallel): this machine's cores, or the cluster at
    `address`; an instance already running in this process (a test's) is used as it is."""
    from pipeline import parallel

    if address:
        parallel.connect(address)  # ships this checkout's package to the cluster
    else:
        parallel.start_local()


def prepare(
    name: str,
    params_path: Path,
    sets: list[str],
    stages: list[str],
    out_dir: Path,
    repo: Path,
    force: bool = False,
) -> Plan:
    """Every trial's folder and parameter file, validated, before any trial runs."""
    from pipeline.params import load_raw
    from pipeline.sweep import dvc_stages
    from pipeline.sweep import overrides as sweep_overrides

    if not name or "/" in name or name.startswith("."):
        raise ParamsError(f"sweep name {name!r}: a plain folder name, e.g. lead-taps")
    repo = repo.resolve()
    params_path = params_path if params_path.is_absolute() else repo / params_path
    base_raw = load_raw(params_path)
    definitions = dvc_stages.load_stages(repo, base_raw, stages)
    overrides = sweep_overrides.expand(sets)
    root = (out_dir if out_dir.is_absolute() else repo / out_dir).resolve() / name
    if root.exists() and not force:
        raise FlexidError(f"{root}: sweep {name!r} exists (another name, or --force to replace it)")
    staging = root.with_name(f".{name}.tmp-sweep")
    shutil.rmtree(staging, ignore_errors=True)
    trials = []
    try:
        for index, trial_overrides in enumerate(overrides):
            trial_name = f"{name}-{index:03d}"
            folder = root / "trials" / trial_name
            staged = staging / "trials" / trial_name
            planned = dvc_stages.plan(definitions, stages, folder, folder / sweep_overrides.PARAMS_NAME)
            chained = [o for stage in planned for o in stage.overrides]
            sweep_overrides.write_trial_params(
                params_path,
                [*trial_overrides, *chained],
                staged / sweep_overrides.PARAMS_NAME,
                f"trial {trial_name} ({params_path.name} with -S {' '.join(trial_overrides)})",
            )
            trials.append(Trial(trial_name, tuple(trial_overrides), str(folder), tuple(planned)))
        if root.exists():
            shutil.rmtree(root)
        staging.rename(root)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    log.info("sweep %s: %d trial(s) of %s in %s", name, len(trials), "+".join(stages), root)
    return Plan(name, str(repo), tuple(trials))


def _progress(total: int):
    """A tqdm bar over the trials and one log line per trial (Tune's own tables are off: verbose=0)."""
    from ray import tune
    from tqdm import tqdm

    class Progress(tune.Callback):
        # the bar is made when the experiment starts: Tune pickles its callbacks first, and a bar holds a stream
        bar = None

        def setup(self, **info) -> None:
            self.bar = tqdm(total=total, desc="sweep", unit="trial")

        def __getstate__(self) -> dict:
            return {}

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            failed = ERROR_KEY in (trial.last_result or {})
            log.info("%s: %s", trial, "refused its input (recorded)" if failed else "done")
            if self.bar is not None:
                self.bar.update(1)

        def on_trial_error(self, iteration, trials, trial, **info) -> None:
            log.warning("%s: failed after Tune's retries", trial)
            if self.bar is not None:
                self.bar.update(1)

        def on_experiment_end(self, trials, **info) -> None:
            if self.bar is not None:
                self.bar.close()

    return Progress()


def execute(
    plan: Plan,
    run_stage: StageRunner,
    address: str | None = None,
    cpus_per_trial: float = 1.0,
    max_failures: int = 2,
):
    """Run the plan's trials on Ray Tune, each stage by `run_stage`; returns Tune's ResultGrid."""
    from ray import tune

    _connect(address)
    root = Path(plan.trials[0].folder).parent.parent
    names = [t.name for t in plan.trials]
    trainable = tune.with_resources(
        tune.with_parameters(run_trial, plan=plan, run_stage=run_stage), {"cpu": cpus_per_trial}
    )
    tuner = tune.Tuner(
        trainable,
        param_space={"index": tune.grid_search(list(range(len(plan.trials))))},
        tune_config=tune.TuneConfig(
            trial_name_creator=lambda t: names[t.config["index"]],
            trial_dirname_creator=lambda t: names[t.config["index"]],
        ),
        run_config=tune.RunConfig(
            name="tune",
            storage_path=str(root),
            failure_config=tune.FailureConfig(max_failures=max_failures),
            verbose=0,
            callbacks=[_progress(len(plan.trials))],
        ),
    )
    return tuner.fit()


def record(plan: Plan, grid, params_path: Path) -> tuple[list[dict], list[str]]:
    """The sweep in the shape of `dvc exp show --json`, and the failed trials' messages."""
    from pipeline.params import load_raw
    from pipeline.sweep import records as sweep_records

    repo = Path(plan.repo)
    params_path = params_path if params_path.is_absolute() else repo / params_path
    metrics_files = list(dict.fromkeys(p for s in plan.trials[0].stages for p in s.metrics))
    baseline_metrics = {
        p: json.loads((repo / p).read_text(encoding="utf-8")) for p in metrics_files if (repo / p).is_file()
    }
    baseline = sweep_records.experiment(
        _git_rev(repo), plan.name, {"params.yaml": load_raw(params_path)}, baseline_metrics, datetime.now()
    )
    by_index = {result.config["index"]: result for result in grid}
    trials, failures = [], []
    for index, trial in enumerate(plan.trials):
        result = by_index.get(index)
        params_file = Path(trial.folder) / "params.yaml"
        metrics: dict = {}
        error = None
        if result is None:
            error = ("TuneError", "Tune returned no result for this trial")
        elif result.error is not None:
            error = (type(result.error).__name__, str(result.error).strip().splitlines()[-1])
        elif ERROR_KEY in (result.metrics or {}):
            message = result.metrics[ERROR_KEY]
            error = (message.split(":", 1)[0], message.split(": ", 1)[-1])
        else:
            metrics = json.loads(result.metrics[METRICS_KEY])
        if error:
            failures.append(f"{trial.name} ({' '.join(trial.overrides)}): {error[1]}")
        state = sweep_records.experiment(
            sweep_records.params_rev(params_file),
            trial.name,
            {"params.yaml": load_raw(params_file)},
            metrics,
            datetime.now(),
            error,
        )
        trial_id = getattr(result, "metrics", {}).get("trial_id") if result is not None else None
        trials.append((state, trial.folder, trial_id, 1 if error else 0))
    return sweep_records.sweep_record(baseline, trials), failures


def main(
    name: str,
    params_path: Path,
    sets: list[str],
    stages: list[str],
    out_dir: Path,
    record_path: Path | None,
    repo: Path = Path("."),
    address: str | None = None,
    cpus_per_trial: float = 1.0,
    max_failures: int = 2,
    force: bool = False,
    *,
    run_stage: StageRunner,
) -> list[dict]:
    """`flexid sweep run`: prepare every trial, run them on Ray Tune (at `address`, else $RAY_ADDRESS, else
    a local instance), write the record; FlexidError naming each failed trial."""
    from pipeline import parallel

    if max_failures < 0:
        raise FlexidError(f"--max-failures {max_failures}: must be 0 or more")
    if not cpus_per_trial > 0:
        raise FlexidError(f"--cpus-per-trial {cpus_per_trial}: must be above 0")
    plan = prepare(name, params_path, sets, stages, out_dir, repo, force)
    grid = execute(plan, run_stage, parallel.cluster_address(address), cpus_per_trial, max_failures)
    entries, failures = record(plan, grid, params_path)
    path = record_path or Path(plan.repo) / "reports" / "sweeps" / f"{name}.json"
    write_json(path, entries, significant_digits=None)  # the files' own values (a param is not rounded)
    log.info("sweep %s: %d trial(s), %d failed; record %s", name, len(plan.trials), len(failures), path)
    if failures:
        raise FlexidError(
            f"sweep {name}: {len(failures)} trial(s) failed (record: {path}):\n  " + "\n  ".join(failures)
        )
    return entries


def show(paths: list[str], metrics: str, all_params: bool, fmt: str) -> None:
    """`flexid sweep show`: print the comparison table of records and `dvc exp show --json` files."""
    import sys

    from pipeline.sweep import records as sweep_records

    states = []
    for path in paths:
        states += sweep_records.load(path, sys.stdin.read() if path == "-" else None)
    sweep_records.render(states, metrics, all_params, fmt)
    if fmt == "table":  # the choice on validation under the table (csv/md stay DVC's table alone)
        for line in sweep_records.chosen_on_validation(states):
            print(line)
