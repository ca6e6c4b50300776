"""Benchmarks: each prints ratios measured side by side in one run, never absolute timings alone.

`BENCH` declares the `flexid bench` subcommands (`pipeline.commands`: the CLI builds them from it); the scale
benches add theirs with their own `add_cli`.
"""

from pathlib import Path

from pipeline import config
from pipeline.commands import Command, Group, path, value

REPEAT = value("--repeat", int, 3, "best of this many runs")

BENCH = Group(
    "bench",
    "benchmarks that print ratios measured side by side",
    "Benchmarks that print measured ratios.",
    "BENCH",
    (
        Command(
            "simulate",
            "real-time factor of the arm; its cost against elements, step, pre-step path, Newton tolerance",
            "Times the default arm model on a circle segment, then the same segment with other numbers of "
            "beam elements per link, other step sizes, the old interpolating pre-step (outputs checked "
            "bit-identical) and looser Newton tolerances (with the tip's difference), interleaved repeats, "
            "and prints each median wall and CPU time as a ratio to the default; writes "
            "reports/bench/simulate.json.",
            "pipeline.bench.simulate:main",
            (
                path("--params", config.PARAMS, "parameter file (its simulate section)", "params_path"),
                value("--duration", float, 2.0, "simulated seconds per run", "duration_s"),
                value("--elements", int, [1, 2, 4, 8], "beam elements per link", nargs="+"),
                value("--steps-ms", float, [1.0, 2.0, 5.0], "step sizes", nargs="+"),
                value("--tolerances", float, [1e-5, 1e-4, 1e-3], "dynamic Newton tolerances", nargs="+"),
                value("--repeat", int, 5, "interleaved runs of each configuration (medians kept)"),
            ),
        ),
        Command(
            "ingest",
            "ingest's decode against mcap-ros2, rosbags and a columnar limit; ingest as a whole against before",
            "Decodes every message of the rig's MCAP topics with mcap-ros2-support's loop, rosbags' CDR "
            "deserialiser, the columnar decoder alone and flexid's reader (columnar, then general), and a ROS 1 "
            "bag with rosbags and flexid's reader; then runs ingest on the params' raw logs as it ran before "
            "(general decoder, frames fed one by one) and as it runs; prints messages per CPU second and the "
            "ratios (medians of interleaved repeats) and checks the outputs equal.",
            "pipeline.bench.ingest:main",
            (
                path("--mcap", config.RAW_DIR / "circle_00" / "rig.mcap", "an MCAP file of the rig's topics"),
                path(
                    "--bag",
                    Path("../shared/data/real/ros1_tiago/arm_jointstate.bag"),
                    "a ROS 1 bag with /arm_right_controller/state",
                ),
                path("--params", config.PARAMS, "params whose ingest section is run whole", "params_path"),
                value("--repeat", int, 5, "interleaved repeats (medians); ingest as a whole: half as many"),
                value(
                    "--long-mb", float, 0.0, "also decode a synthetic rig log of this size (60: the issue's)"
                ),
            ),
        ),
        Command(
            "align",
            "FFT cross-correlation against direct numpy.correlate by length; accuracy against injected delays",
            "Times numpy.correlate (direct, O(n²)) and scipy's FFT correlation on the same signals for growing "
            "lengths and prints the ratio and their largest difference, then the delay estimator's error and "
            "its interval's coverage on signals with known injected delays.",
            "pipeline.bench.align:main",
            (
                value("--lengths", int, [1000, 4000, 16000, 64000], "samples per signal", nargs="+"),
                REPEAT,
                value("--trials", int, 20, "random signals per injected delay"),
            ),
        ),
        Command(
            "fit",
            "Levenberg–Marquardt against Adam: MSE at equal wall-clock time, and time to a given MSE",
            "Trains the same network on the same data (the forward model of the aligned dataset, or a synthetic "
            "function if there is none) with the LM trainer and with Adam for the same wall-clock time, and "
            "prints the training MSE each reached at equal times and the time each needed to reach given MSEs, "
            "as ratios.",
            "pipeline.bench.fit:main",
            (
                path("--dataset", config.ALIGNED_DIR, "aligned dataset (optional)"),
                value("--seconds", float, 20.0, "wall-clock budget of each optimiser"),
                value("--hidden", int, [20], "hidden layer sizes", nargs="+"),
                value("--taps", int, [0, 5, 10, 20, 40], "input taps (frames)", nargs="+"),
            ),
        ),
        Command(
            "lm",
            "one Levenberg–Marquardt epoch: flexid's Jacobian buffer against vmap(jacrev) and the naive form",
            "Times one LM epoch (normal equations over every row, damped solve, the candidate's SSE) on the "
            "default forward model of the aligned dataset, with flexid's closed-form Jacobian written into a "
            "kept chunk buffer, with torch.func's vmap(jacrev), and with the closed form concatenated per "
            "chunk, interleaved; checks JᵀJ, Jᵀe and the step agree (bit for bit with the naive form) and "
            "writes reports/bench/lm.json.",
            "pipeline.bench.lm:main",
            (
                path("--dataset", config.ALIGNED_DIR, "aligned dataset"),
                value("--repeat", int, 15, "interleaved repeats (medians)"),
            ),
        ),
        Command(
            "teleop",
            "a control period of teleop-sim's world and of finetune trials in bare pinocchio aba calls' worth",
            "Times bare pinocchio aba and, interleaved with it, one control period of teleop-sim's world and "
            "of finetune trials (no compensation, the Smith predictor, flexid with the delay estimator), the "
            "operator's IK against its textbook form (answers checked equal) and the delay GRU per tick; "
            "prints each period as aba calls' worth and writes reports/bench/teleop.json with the load.",
            "pipeline.bench.teleop:main",
            (
                value(
                    "--steps", int, 1000, "control periods per case and repeat (1000: a 2 s finetune trial)"
                ),
                value("--repeat", int, 5, "interleaved repeats (medians reported)"),
            ),
        ),
        Command(
            "export",
            "per-call latency of each exported artifact in onnxruntime and torch against its control period",
            "Loads each artifact under --artifacts (checksums verified), and times single-sample calls in "
            "onnxruntime, in the torch.export program and in the eager in-memory module, one thread each; "
            "prints the median and p99 per call beside the control period (2 ms teleoperation, the encoder "
            "period for the arm) and writes reports/bench/export.json.",
            "pipeline.bench.export:main",
            (
                path("--artifacts", config.MODELS_DIR / "export", "artifact folders", "artifacts_dir"),
                path("--models", config.MODELS_DIR, "model folders (for the eager module)", "models_dir"),
                value("--calls", int, 2000, "timed calls per artifact and runtime"),
            ),
        ),
        Command(
            "delay-step",
            "one delay-GRU step: bare numpy, the loop's estimator update, eager torch, ONNX in onnxruntime",
            "Steps the delay GRU over the same burst-session inputs as the bare numpy float64 step, as the "
            "loop's estimator update (features and base included, through pipeline.rl.estimator), as the "
            "eager torch module and as the exported artifact in onnxruntime (session held open), one thread "
            "each, interleaved; prints the median and p99 per call and the ratio to the numpy step, checks "
            "the estimates agree, and writes reports/bench/delay_step.json.",
            "pipeline.bench.delay_step:main",
            (
                path(
                    "--models", config.MODELS_DIR / "delay_rnn", "the delay GRU's model folder", "model_dir"
                ),
                path(
                    "--artifact",
                    config.MODELS_DIR / "export" / "delay_rnn",
                    "its exported artifact",
                    "artifact_dir",
                ),
                value("--steps", int, 2000, "GRU steps timed per runtime"),
            ),
        ),
        Command(
            "finetune",
            "DQN training throughput: env steps/s, gradient updates/s, 1 vs 2 vector environments",
            "Times the finetune environment (one decision = 5 control periods, with the delay GRU), the "
            "learner's gradient updates (batch 64), and gymnasium's vector environments with 1 and 2 "
            "environments (sync and async), side by side; writes reports/bench/finetune.json.",
            "pipeline.bench.finetune:main",
            (
                path("--params", config.PARAMS, "parameter file (its finetune section)", "params_path"),
                path("--delay-model", config.MODELS_DIR / "delay_rnn", "the delay GRU"),
                value("--decisions", int, 400, "decisions per environment timing"),
                value("--updates", int, 500, "gradient updates timed"),
            ),
        ),
        Command(
            "walkthrough",
            "the README's walkthrough run as written, each command's wall and CPU time",
            "Runs the commands of the README's 'Your own rig in ten minutes' (parsed from the README) one "
            "process each, from a folder beside ../shared like a fresh clone's, and writes each command's "
            "wall and CPU time (its process tree's user + system) to reports/bench/walkthrough.json.",
            "pipeline.bench.walkthrough:main",
            (
                path("--shared", Path("../shared"), "the shared folder (its data/real recordings)"),
                path("--out", Path("reports/bench"), "folder for walkthrough.json", "out_dir"),
            ),
        ),
        Command(
            "startup",
            "each command's start-up, this tree against a git revision's, and each stage's import floor",
            "Times flexid commands that need no data (--help, params --defaults, ingest --inspect, fit --help) "
            "in fresh processes, this tree's code and --before's alternating (median of --repeats), then the "
            "import of each stage's module and of the libraries behind it (torch, lerobot), into "
            "reports/bench/startup.json.",
            "pipeline.bench.startup:main",
            (
                value("--before", str, "HEAD", "the git revision to compare with (its pipeline package)"),
                value("--repeats", int, 5, "interleaved repeats per command (the median is kept)"),
                path("--out", Path("reports/bench"), "folder for startup.json", "out_dir"),
            ),
        ),
        Command(
            "evaluate",
            "flexid evaluate of three models: one call each, one call before and after the single read",
            "Times `flexid evaluate` of models/forward, models/inverse and a copy of models/forward on "
            "datasets/flexarm-aligned (evaluate.seen: label), each call a fresh process: three calls of one "
            "model, one call of three with --before's code (the dataset read per model) and with this tree's "
            "(read once), interleaved, into reports/bench/evaluate.json.",
            "pipeline.bench.evaluate_models:main",
            (
                path("--models", Path("models"), "folder holding forward/ and inverse/", "models_dir"),
                path("--dataset", Path("datasets/flexarm-aligned"), "the dataset scored", "dataset_dir"),
                value("--before", str, "HEAD", "the git revision to compare with (its pipeline package)"),
                value("--repeats", int, 2, "interleaved repeats (the median is kept)"),
                path("--out", Path("reports/bench"), "folder for evaluate.json", "out_dir"),
            ),
        ),
    ),
    # reports/bench/scale.json, one section each
    add_cli=("pipeline.bench.scale_ingest", "pipeline.bench.scale_episodes", "pipeline.bench.scale_workers"),
)
