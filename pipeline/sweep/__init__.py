"""Parameter sweeps: `flexid sweep run` (stages of dvc.yaml as Ray Tune trials) and `flexid sweep show` (the
comparison table of sweep records and `dvc exp show --json`).

- `run`: plan the trials, run them on Tune, write the record (the module's docstring has the whole story);
- `overrides`: `-S` as DVC reads it (Hydra's grammar), each trial's parameter file written and validated;
- `dvc_stages`: dvc.yaml's stages as a trial runs them (outputs moved into the trial's folder);
- `records`: the record in the shape of `dvc exp show --json`, and DVC's table of it.

The sweep is library code: it never imports the command line. It learns which stage takes `--workers` from
`pipeline.commands` and runs a trial's stages through the `run_stage` function the CLI hands it. `SWEEP`
declares its subcommands, from which the CLI builds them.
"""

from pathlib import Path

from pipeline import config
from pipeline.commands import Arg, Command, Group, flag, path, value

# each fitted model's validation score (the folds' chosen models on their validation episodes: what a sweep
# chooses on) and headline: the leave-one-episode-out mean of the free-run error (Euclidean RMS in mm for
# a position, else the mean RMSE over channels) and the test split's mean fit %; other stages' files: --metrics
DEFAULT_METRICS = (
    r"models\.[^.]+\.(loeo\.validation\.mean|loeo\.summary\.free_run\.network\.mean"
    r"|test\.network\.free_run\.mean_fit_percent)$"
)

SWEEP = Group(
    "sweep",
    "parameter sweeps as Ray Tune trials (the cluster case; locally: dvc exp run --queue), and their table",
    "`flexid sweep run NAME -S key=v1,v2 ...` runs a stage (default fit, on the repository's aligned "
    "dataset) once per combination of the -S values, each as a Ray Tune trial with its own params.yaml "
    "(the repository's with the overrides, its seed included) and its own folder under --out; the "
    "record, in the shape of `dvc exp show --json`, goes to reports/sweeps/NAME.json. "
    "`flexid sweep show FILE...` prints the comparison table of a record or of `dvc exp show --json` "
    "output (`-`: stdin), DVC's own table. Local sweeps with DVC's queue: README, 'Sweeps'.",
    "ACTION",
    (
        Command(
            "run",
            "run a sweep on Ray Tune",
            "Every -S is DVC's (Hydra's override grammar, as `dvc exp run -S`): `key=value`, `key=v1,v2` (a "
            "grid: the trials are the cartesian product), `key=choice(a,b)`, `key=range(1,4)`; a list item is "
            "`section.list.N.key` (e.g. fit.models.0.input_taps=[0,5,10],[5,10,15]). Every trial's parameters "
            "are validated before any trial runs. A trial's own refusal (bad input) fails it with the stage's "
            "message; a dead worker's trial is retried (--max-failures). Exits non-zero if any trial failed.",
            "pipeline.sweep.run:main",
            (
                Arg("name", "the sweep's name: its folder under --out and its record's name"),
                Arg(
                    "--set-param",
                    "a parameter override, DVC's syntax (repeat for more keys)",
                    options={"dest": "sets", "action": "append", "required": True, "metavar": "KEY=VALUES"},
                    short="-S",
                ),
                Arg(
                    "--stages",
                    "dvc.yaml stages each trial runs, in order",
                    options={"nargs": "+", "default": ["fit"]},
                ),
                path("--params", config.PARAMS, "the parameter file the trials start from", "params_path"),
                path("--repo", Path("."), "the repository (its dvc.yaml and inputs)"),
                path(
                    "--out",
                    Path("sweeps"),
                    "folder for the trials' folders and Tune's logs (not committed; on a cluster, a path every "
                    "worker sees)",
                    "out_dir",
                ),
                path("--record", None, "the record (default reports/sweeps/NAME.json)", "record_path"),
                Arg(
                    "--ray-address",
                    "a running Ray cluster (default $RAY_ADDRESS, else local)",
                    "address",
                    {"default": None},
                ),
                value("--cpus-per-trial", float, 1.0, "CPUs Tune reserves for each trial"),
                value("--max-failures", int, 2, "retries of a trial whose worker died"),
                flag("--force", "replace an existing sweep of this name"),
            ),
            runs_stages=True,
        ),
        Command(
            "show",
            "the comparison table of sweep records and/or `dvc exp show --json` output",
            "DVC's experiment table (the renderer of `dvc exp show`) for flexid sweep records and `dvc exp "
            "show --json` output alike: the parameters that differ between rows (a list of mappings by index, "
            "as -S names them) and the metrics --metrics selects.",
            "pipeline.sweep.run:show",
            (
                Arg(
                    "files",
                    "records (reports/sweeps/NAME.json) or `dvc exp show --json` files; - for stdin",
                    "paths",
                    {"nargs": "+"},
                ),
                Arg(
                    "--metrics",
                    "regular expression: the metrics columns shown",
                    options={"default": DEFAULT_METRICS},
                ),
                flag("--all-params", "every parameter, not only those that differ"),
                Arg(
                    "--format",
                    "output format",
                    "fmt",
                    {"choices": ["table", "md", "csv"], "default": "table"},
                ),
            ),
        ),
    ),
)
