"""The flexid commands, declared once: each stage's name, what it does, its arguments with their defaults,
whether it fans out over workers, and the function it calls.

The CLI (`pipeline.cli`) builds every subparser from these declarations, and `flexid sweep` reads the same
table to know which stage takes `--workers` (dvc.yaml says what a stage reads and writes; this says what its
command accepts). A declaration names the function it calls as `"module:function"`, a string: this module is
data, imported by library code (the sweep) that must not import the stages, and by `flexid --help`, which must
not import torch. The calling convention, for every command: each argument is passed by keyword (`Arg.keyword`);
a stage's `--params` file is loaded and validated first and passed as `params`, its `--metrics` as
`metrics_path`, its `--workers`/`--ray-address` as `workers` (`pipeline.parallel.resolve`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pipeline import config


@dataclass(frozen=True)
class Arg:
    """One argument: argparse's `add_argument(flag, **options)`, and the keyword it fills in the call."""

    flag: str  # "--aligned", or a positional's name ("path")
    help: str
    keyword: str | None = (
        None  # the called function's parameter; None: the flag's own name (--repo-id: repo_id)
    )
    options: dict = field(default_factory=dict)  # argparse's: type, default, nargs, action, required, ...
    short: str | None = None  # a one-letter alias ("-S")
    # "module:function": when this argument is given, the command prints what the function returns (called with
    # the argument's value, or with nothing for a flag) instead of running
    instead: str | None = None
    # for a path: "in" (read), "out" (a folder the command replaces), "out-file" (a file it writes), or None;
    # the CLI checks every output against every input, and takes the outputs' locks, before any work
    role: str | None = None

    @property
    def dest(self) -> str:
        """argparse's attribute for it (what `args.<dest>` reads)."""
        return self.options.get("dest") or self.flag.lstrip("-").replace("-", "_")

    @property
    def target(self) -> str:
        return self.keyword or self.dest


def path(
    flag: str, default: Path | None, help: str, keyword: str | None = None, role: str | None = None
) -> Arg:
    """A path argument with its default (shown by --help); `role`: see Arg.role."""
    return Arg(flag, help, keyword, {"type": Path, "default": default}, role=role)


def value(
    flag: str, kind: type, default, help: str, keyword: str | None = None, nargs: str | None = None
) -> Arg:
    """A number (or a list of them, `nargs="+"`) with its default."""
    options = {"type": kind, "default": default}
    if nargs:
        options["nargs"] = nargs
    return Arg(flag, help, keyword, options)


def flag(name: str, help: str, keyword: str | None = None) -> Arg:
    """An on/off switch, off by default."""
    return Arg(name, help, keyword, {"action": "store_true"})


@dataclass(frozen=True)
class Command:
    """One subcommand: `flexid <name>` (or `flexid <group> <name>`)."""

    name: str
    help: str  # its line in the parent's --help
    description: str  # its own --help: what it does, what it reads and writes
    call: str  # "module:function", called with every argument by keyword
    args: tuple[Arg, ...] = ()
    params: str | None = (
        None  # a stage: --params (this is its help), loaded and validated, passed as `params`
    )
    metrics: str | None = (
        None  # a stage: its metrics file under reports/metrics; --metrics, as `metrics_path`
    )
    workers: str | None = None  # a stage that fans out: what runs at once (its --workers help says "its ...")
    prints: bool = False  # print the lines the function returns
    runs_stages: bool = False  # the function runs stages itself (a sweep's trials): it gets `run_stage`
    raw_description: bool = False  # the description is laid out by hand (kept as written by --help)
    # "module:function" called as function(params, **arguments) -> {key: path} of the output folders (inputs) the
    # arguments alone do not name (fit's models/<name>, ingest's episodes_dir): checked and locked with them
    outputs: str | None = None
    inputs: str | None = None


@dataclass(frozen=True)
class Group:
    """A subcommand with subcommands of its own: `flexid bench ...`, `flexid sweep ...`."""

    name: str
    help: str
    description: str
    metavar: str  # what the sub-subcommand is called in the usage line
    commands: tuple[Command, ...]
    add_cli: tuple[str, ...] = ()  # modules whose add_cli(subparsers) adds subcommands of their own


def _call(stage: str, function: str = "run") -> str:
    return f"pipeline.stages.{stage}:{function}"


def _stage(
    name: str,
    help: str,
    description: str,
    args: tuple[Arg, ...] = (),
    *,
    metrics: str,
    workers: str | None = None,
    params: str = "parameter file",
    outputs: bool = False,
    inputs: bool = False,
) -> Command:
    """A pipeline stage's command: `pipeline.stages.<name>.run(params, ..., metrics_path[, workers])`;
    `outputs`/`inputs`: the stage module's own `outputs`/`inputs` functions name more of them."""
    module = name.replace("-", "_")
    return Command(
        name,
        help,
        description,
        _call(module),
        args,
        params,
        metrics,
        workers,
        outputs=_call(module, "outputs") if outputs else None,
        inputs=_call(module, "inputs") if inputs else None,
    )


PLOTS = path("--plots", config.PLOTS_DIR, "folder for plots", "plots_dir", "out-files")

STAGES: tuple[Command, ...] = (
    _stage(
        "simulate",
        "run the simulated flexible arm (Exudyn) and write raw logs (MCAP, Motive CSV, ground truth)",
        "Simulate the seed-001 rig: a 2-link, 3-DOF arm with flexible links (geometrically exact beams), "
        "compliant harmonic drives and P position loops, following the seed's circle and identification "
        "excitations. Writes one folder per episode under --out with rig.mcap (ROS 2 JointState, strain, "
        "PoseStamped), tracker.csv (Motive export) and the ground truth (true delays and parameters) that "
        "only tests and reports read. Parameters: the `simulate` section of params.yaml.",
        (path("--out", config.RAW_DIR, "folder for the raw logs (replaced)", "out_dir", "out"), PLOTS),
        metrics="simulate.json",
        workers="episodes",
    ),
    _stage(
        "ingest",
        "raw logs (bags, MCAP, Motive CSV, CSV, .mat, video, LeRobot) → one LeRobot v3 dataset",
        "Read every episode folder under ingest.episodes_dir (or someone else's LeRobot dataset), map each "
        "declared stream (topic/field/column, unit, clock offset) onto one fixed-rate time base (low-pass "
        "before decimation, linear interpolation, never across a gap longer than ingest.max_gap_s: such "
        "frames are flagged in <feature>_valid) and write a LeRobot v3 dataset with provenance in "
        "meta/flexid.json. `--inspect FILE` lists what a file holds (a .mat's time fields, rate and "
        "orientation; a LeRobot dataset from any of its files), to help write the mapping. Every key of "
        "ingest.streams[], by format: README.md, section 'Stream keys' (the same table: --keys). A first "
        "real rig, step by step: README.md, 'Your own rig in ten minutes'.",
        (
            path("--out", config.DATASET_DIR, "dataset folder (replaced)", "out_dir", "out"),
            Arg(
                "--inspect",
                "list topics/columns/fields of FILE and exit",
                options={"type": Path, "metavar": "FILE"},
                instead="pipeline.sources.registry:inspect",
            ),
            Arg(
                "--keys",
                "print every stream key, by format (the README's table) and exit",
                options={"action": "store_true"},
                instead="pipeline.sources.keys:stream_keys_table",
            ),
        ),
        params="parameter file (its ingest section)",
        metrics="ingest.json",
        inputs=True,
        workers="episodes",
    ),
    _stage(
        "align",
        "per-joint delays (wave prior + cross-correlation), tracker clock offset, lead sweep, aligned dataset",
        "Measure each joint's delay between the command and its sensor by FFT cross-correlation (with a "
        "95 % block-bootstrap interval, or 'no reliable estimate' and why), beside the wave-propagation "
        "prior from the links' material and geometry; the tip's delay; the tracker's clock offset against "
        "the encoders; the seed's lead sweep; and write the aligned dataset (each response advanced by its "
        "delay). Parameters: the align section (and rig for the geometry).",
        (
            path("--dataset", config.DATASET_DIR, "the ingested dataset", "dataset_dir", "in"),
            path("--out", config.ALIGNED_DIR, "aligned dataset folder (replaced)", "out_dir", "out"),
            PLOTS,
        ),
        metrics="align.json",
        workers="episodes",
    ),
    _stage(
        "fit",
        "networks by feature name (static, time-delay, NARX) by Levenberg–Marquardt, baselines beside → models/",
        "Train the models fit.models names by feature (and channel): inputs and outputs of any name and "
        "unit, input taps (a time-delay network) and output taps (NARX), with a Levenberg–Marquardt trainer "
        "that follows MATLAB's trainlm (also on the simulation error with training: free_run), and a structure "
        "search (linear, network, linear + network) chosen on validation. Scores are on episodes "
        "the model never saw (or blocks separated by its memory), one-step and free-run, with a "
        "leave-one-episode-out interval, beside the trivial predictor, a linear ARX/FIR with the same taps "
        "and the anchors (SysIdentPy, N4SID). Default: the seed's forward (commands → tip) and inverse "
        "(tip → commands) models. Writes models/<name> (safetensors + config).",
        (
            Arg(
                "--aligned",
                "the dataset to fit: align's output, or, where nothing was aligned (a process with no "
                "joint pairs), the ingested dataset itself; --dataset is the same option",
                "aligned_dir",
                {"type": Path, "default": config.ALIGNED_DIR, "dest": "aligned_dir"},
                short="--dataset",
                role="in",
            ),
            path(
                "--unaligned", config.DATASET_DIR, "the unaligned dataset (comparison)", "unaligned_dir", "in"
            ),
            path("--models", config.MODELS_DIR, "folder for models/forward, models/inverse", "models_dir"),
            PLOTS,
        ),
        metrics="fit.json",
        outputs=True,
        workers="leave-one-episode-out folds",
    ),
    Command(
        "evaluate",
        "apply a saved model to any dataset with the same features (one-step, free-run, baselines)",
        "Run a model folder written by `flexid fit` on any dataset with the same features (and units): "
        "one-step and free-run scores per output channel in the shape of fit.json, the trivial and linear "
        "baselines trained with the model beside it, and a warning counting the rows whose inputs are "
        "outside the training range. --model (one folder or several)/--dataset override the params' evaluate "
        "section. A dataset the model was trained on is refused unless evaluate.seen is label (then scored "
        "under `seen`, not `test`).",
        _call("evaluate", "main"),
        (
            path("--params", config.PARAMS, "parameter file (its evaluate section)", "params_path"),
            Arg(
                "--model",
                "model folder(s), scored on the same dataset in one call (default: evaluate.model)",
                "model_dirs",
                {"type": Path, "default": None, "nargs": "+"},
                role="in",
            ),
            path("--dataset", None, "dataset folder (default: evaluate.dataset)", "dataset_dir", "in"),
        ),
        metrics="evaluate.json",
    ),
    _stage(
        "real",
        "the public real recordings (DaISy, KUKA KR300, TIAGo, SO-101): delays and models → real.json",
        "Run flexid's ingest, align and fit on the public real recordings under real.root: the DaISy robot "
        "arm (ARX(n, n) for n = 2..10, the anchors SysIdentPy and N4SID, flexid's NARX, one-step and "
        "free-run), the KUKA KR300 (command → link and motor → link delays per axis, reference → link "
        "models against 'link = reference' and ARX), TIAGo and SO-101 delays, and the refusals. Writes "
        "reports/metrics/real.json. Parameters: the real section (and fit for the network settings).",
        metrics="real.json",
    ),
    _stage(
        "teleop-sim",
        "the simulated iiwa 7 R800 under network delay → teleop logs (datasets/teleop, LeRobot v3)",
        "Run the KUKA LBR iiwa 7 R800 (pinocchio, 1 kHz, friction, torque limits, contact with a wall or a "
        "compliant block, ±10 % randomised) behind a network channel each way (constant 50 ms, variable "
        "20–200 ms, burst 10/300 ms; packet loss and reordering), operated by a scripted operator for the "
        "seed's tasks, and write the logs at 100 Hz as datasets/teleop. Parameters: the teleop section.",
        (path("--out", config.TELEOP_DIR, "dataset folder (replaced)", "out_dir", "out"),),
        metrics="teleop.json",
        workers="episodes",
    ),
    _stage(
        "fit-delay",
        "the delay estimator and its upper bound (95th percentile) against tuned baselines, the OU bound and the burst reference predictor",
        "Simulate the link packet by packet as the operator station sees it (unsynchronised clocks, losses, "
        "reordering) over continuous sessions of the synthetic regimes and of replayed real round-trip traces; "
        "tune last-observed, RFC 6298 SRTT, packet-age-aware, sliding-median and horizon-RLS baselines, fit the "
        "OU line and train a zero-initialised GRU correction over the best station-only estimator (several "
        "seeds); choose the estimator and its adaptive-conformal 95 % upper bound on validation (the real "
        "traces leave-one-network-out over the training traces); score on held-out sessions and unseen test "
        "traces (MAE, p95, paired block-bootstrap intervals, coverage; ratio to the OU bound, or to the "
        "reference predictor for bursts, which is not a bound). Parameters: fit_delay and the channel in "
        "teleop.",
        (path("--models", config.MODELS_DIR, "folder for models/delay_rnn", "models_dir"),),
        metrics="delay_rnn.json",
        outputs=True,
    ),
    _stage(
        "export",
        "validated controller artifacts (ONNX + torch.export, metadata, checksums) → models/export/",
        "Export the fitted models (export.models: forward, inverse, delay_rnn) as files a controller loads "
        "without flexid: an ONNX graph (checked by onnx.checker, run by onnxruntime) and a torch.export "
        "program each, with the scaling inside, fixed named inputs and outputs, the GRU's hidden state as an "
        "explicit input and output, metadata.json (units, delays and lead assumed, dataset sha256, params, "
        "code version, validation) and SHA256SUMS. The gate: exported and in-memory outputs agree on "
        "held-back data within export.tolerance, and the inverse model drives the simulated arm along the "
        "seed's circle (Table 4) within export.closed_loop; a model failing a check is not exported and the "
        "stage fails naming the check and by how much. models/export/flexid_artifact.py loads an artifact "
        "without flexid.",
        (
            path("--models", config.MODELS_DIR, "folder holding the model folders", "models_dir"),
            path(
                "--aligned",
                config.ALIGNED_DIR,
                "the dataset forward/inverse were fitted on",
                "aligned_dir",
                "in",
            ),
            path("--out", config.MODELS_DIR / "export", "artifact folder (replaced)", "out_dir", "out"),
        ),
        metrics="export.json",
        inputs=True,
    ),
    _stage(
        "finetune",
        "tune classical teleoperation compensators, train a residual DQN over the best, compare them all",
        "Seed 000's teleoperation benchmark under a human-bandwidth operator whose gain follows from the "
        "zero-delay loop's phase margin. Tune the robot-side force loop on training seeds, pick the best "
        "classical controller on validation seeds (Smith predictors on the delay estimate, the true round "
        "trip or the echoed command; shifted feedforward; force loop), train a branching dueling double "
        "DQN residual over it (gated ±2 N·m increments, starting as no correction; the best validation "
        "checkpoint kept, in force per regime only where it lowers E_f), then run every controller and "
        "the zero-delay floor on seeded trials with unseen robots: E_f (rendered against true force), "
        "E_q, energy, stability after a 10 → 300 ms jump, the task's force error, and paired sign-flip / "
        "Wilcoxon tests with bootstrap intervals, Holm-corrected. Parameters: finetune.",
        (
            path("--models", config.MODELS_DIR, "folder for models/dqn", "models_dir"),
            path("--plots", config.PLOTS_DIR, "folder for the plots", "plots_dir", "out-files"),
            path(
                "--delay-model",
                config.MODELS_DIR / "delay_rnn",
                "the fit-delay GRU (models/delay_rnn)",
                role="in",
            ),
        ),
        metrics="finetune.json",
        outputs=True,
        workers="evaluation trials",
    ),
    Command(
        "report",
        "model cards, dataset cards and the run report (Markdown and self-contained HTML) from the run's files",
        "Write a model card for each model folder and a dataset card for each dataset (Hugging Face card "
        "format, the cards `publish` uploads), and the run report (reports/report.md and a self-contained "
        "reports/report.html: the stage graph, delays, lead sweep, fits, teleoperation, real data, each "
        "beside the seed's number, and what the seeds claim that this run does not support). Every number "
        "is read from the metrics, bench and model files; a missing one reads 'not measured'.",
        _call("report"),
        (
            path("--metrics-dir", config.METRICS_DIR, "the metrics files to report"),
            path("--models", config.MODELS_DIR, "folder of model folders", "models_dir"),
            Arg(
                "--datasets",
                "LeRobot dataset folders to write cards for",
                options={
                    "type": Path,
                    "nargs": "*",
                    "default": [config.DATASET_DIR, config.ALIGNED_DIR, config.TELEOP_DIR],
                },
            ),
            path("--bench", Path("reports/bench"), "folder of benchmark files", "bench_dir"),
            path("--lock", Path("dvc.lock"), "dvc.lock of the run", "lock_path"),
            path("--cards", Path("reports/cards"), "folder for the cards (replaced)", "cards_dir", "out"),
            path("--out", Path("reports/report.md"), "the Markdown report", "report_md", "out-file"),
            path("--html", Path("reports/report.html"), "the HTML report", "report_html", "out-file"),
        ),
    ),
    Command(
        "params",
        "the parameter defaults (params.yaml's), or where a parameter file differs from them",
        "Validate a parameter file and list the keys where it differs from the defaults, or (--defaults) "
        "print every key's default. The defaults are params.yaml's: a key left out of a file takes the "
        "value params.yaml writes for it (tests/test_defaults.py checks every one).",
        "pipeline.params.load:describe",
        (
            path("--params", config.PARAMS, "parameter file to check", "params_path"),
            flag("--defaults", "print the defaults table instead"),
        ),
        prints=True,
    ),
    Command(
        "publish",
        "push a dataset folder and its card to the Hugging Face Hub (needs network; --dry-run does not)",
        "Push a LeRobot dataset folder to the Hugging Face Hub with lerobot's push_to_hub and its dataset card. "
        "Needs network and a token; --dry-run lists the files and prints the card without any network.",
        _call("publish", "main"),
        (
            Arg("path", "dataset folder, e.g. datasets/flexarm", options={"type": Path}),
            Arg("--repo-id", "Hub repository, OWNER/NAME", options={"required": True}),
            flag("--dry-run", "show what would be uploaded; upload nothing"),
            flag("--private", "create the repository as private"),
            Arg("--license", "licence written in the card", "license_id", {"default": "apache-2.0"}),
        ),
        prints=True,
    ),
)


def stage(name: str) -> Command:
    """The declaration of `flexid <name>`; KeyError naming the stages for another name."""
    for command in STAGES:
        if command.name == name:
            return command
    raise KeyError(f"{name!r} is not a flexid stage; stages: {[c.name for c in STAGES]}")
