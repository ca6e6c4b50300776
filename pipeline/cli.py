"""The `flexid` command: one subcommand per pipeline stage, plus benchmarks.

Every stage reads params.yaml (validated before any work), writes its outputs atomically and exits
non-zero with one clear message when its input or parameters are wrong.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from pipeline import __version__, config
from pipeline.errors import FlexidError

STAGE_HELP = {
    "simulate": "run the simulated flexible arm (Exudyn) and write raw logs (MCAP, Motive CSV, ground truth)",
    "ingest": "raw logs (bags, MCAP, Motive CSV, CSV, .mat, video, LeRobot) → one LeRobot v3 dataset",
    "align": "per-joint delays (wave prior + cross-correlation), tracker clock offset, lead sweep, aligned dataset",
    "fit": "networks by feature name (static, time-delay, NARX) by Levenberg–Marquardt, baselines beside → models/",
    "evaluate": "apply a saved model to any dataset with the same features (one-step, free-run, baselines)",
    "real": "the public real recordings (DaISy, KUKA KR300, TIAGo, SO-101): delays and models → real.json",
    "teleop-sim": "the simulated iiwa 7 R800 under network delay → teleop logs (datasets/teleop, LeRobot v3)",
    "fit-delay": "the delay estimator (GRU over the best baseline) against tuned baselines and the Bayes bound",
    "export": "validated controller artifacts (ONNX + torch.export, metadata, checksums) → models/export/",
    "finetune": "train the residual DQN (branching dueling double-Q) in the simulated teleop loop; compare controllers",
    "report": "model cards, dataset cards and the run report (Markdown and self-contained HTML) from the run's files",
    "publish": "push a dataset folder and its card to the Hugging Face Hub (needs network; --dry-run does not)",
    "bench": "benchmarks that print ratios measured side by side",
}


def _stage_parser(sub, name: str, description: str, metrics_file: str, params_help: str = "parameter file"):
    """A stage's subcommand with the arguments every stage has: its parameter file and its metrics JSON."""
    parser = sub.add_parser(
        name,
        help=STAGE_HELP[name],
        description=description,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--params", type=Path, default=config.PARAMS, help=params_help)
    parser.add_argument(
        "--metrics", type=Path, default=config.METRICS_DIR / metrics_file, help="metrics JSON"
    )
    return parser


def _add_workers(parser: argparse.ArgumentParser, what: str) -> None:
    """--workers and --ray-address: where the stage's independent items (its `what`) run."""
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"how many of its {what} run at once, as Ray tasks (1: serially in this process, without Ray); "
        "default: $FLEXID_WORKERS, else every core of this machine (or of the cluster at --ray-address). "
        "The outputs are the same whatever the number",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        help="a running Ray cluster to send the work to: its head's HOST:6379 (default $RAY_ADDRESS); its "
        "workers must see the same data paths (README: 'Running on a cluster')",
    )


def _workers(args: argparse.Namespace):
    from pipeline import parallel

    return parallel.resolve(args.workers, args.ray_address)


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "simulate",
        (
            "Simulate the seed-001 rig: a 2-link, 3-DOF arm with flexible links (geometrically exact beams), "
            "compliant harmonic drives and P position loops, following the seed's circle and identification "
            "excitations. Writes one folder per episode under --out with rig.mcap (ROS 2 JointState, strain, "
            "PoseStamped), tracker.csv (Motive export) and the ground truth (true delays and parameters) that "
            "only tests and reports read. Parameters: the `simulate` section of params.yaml."
        ),
        "simulate.json",
    )
    p.add_argument("--out", type=Path, default=config.RAW_DIR, help="folder for the raw logs (replaced)")
    p.add_argument("--plots", type=Path, default=config.PLOTS_DIR, help="folder for plots")
    _add_workers(p, "episodes")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import simulate

        simulate.main(args.params, args.out, args.metrics, args.plots, workers=_workers(args))

    p.set_defaults(func=run)


def _add_ingest(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "ingest",
        (
            "Read every episode folder under ingest.episodes_dir (or someone else's LeRobot dataset), map each "
            "declared stream (topic/field/column, unit, clock offset) onto one fixed-rate time base (low-pass "
            "before decimation, linear interpolation, never across a gap longer than ingest.max_gap_s: such "
            "frames are flagged in <feature>_valid) and write a LeRobot v3 dataset with provenance in "
            "meta/flexid.json. `--inspect FILE` lists what a file holds (a .mat's time fields, rate and "
            "orientation; a LeRobot dataset from any of its files), to help write the mapping. Every key of "
            "ingest.streams[], by format: README.md, section 'Stream keys' (the same table: --keys). A first "
            "real rig, step by step: README.md, 'Your own rig in ten minutes'."
        ),
        "ingest.json",
        params_help="parameter file (its ingest section)",
    )
    p.add_argument("--out", type=Path, default=config.DATASET_DIR, help="dataset folder (replaced)")
    p.add_argument("--inspect", type=Path, metavar="FILE", help="list topics/columns/fields of FILE and exit")
    p.add_argument(
        "--keys", action="store_true", help="print every stream key, by format (the README's table) and exit"
    )
    _add_workers(p, "episodes")

    def run(args: argparse.Namespace) -> None:
        if args.keys:
            from pipeline.sources.keys import stream_keys_table

            print(stream_keys_table())
            return
        if args.inspect is not None:
            from pipeline.sources import registry

            print("\n".join(registry.inspect(args.inspect)))
            return
        from pipeline.stages import ingest

        ingest.main(args.params, args.out, args.metrics, workers=_workers(args))

    p.set_defaults(func=run)


def _add_align(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "align",
        (
            "Measure each joint's delay between the command and its sensor by FFT cross-correlation (with a "
            "95 % block-bootstrap interval, or 'no reliable estimate' and why), beside the wave-propagation "
            "prior from the links' material and geometry; the tip's delay; the tracker's clock offset against "
            "the encoders; the seed's lead sweep; and write the aligned dataset (each response advanced by its "
            "delay). Parameters: the align section (and rig for the geometry)."
        ),
        "align.json",
    )
    p.add_argument("--dataset", type=Path, default=config.DATASET_DIR, help="the ingested dataset")
    p.add_argument("--out", type=Path, default=config.ALIGNED_DIR, help="aligned dataset folder (replaced)")
    p.add_argument("--plots", type=Path, default=config.PLOTS_DIR, help="folder for plots")
    _add_workers(p, "episodes")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import align

        align.main(args.params, args.dataset, args.out, args.metrics, args.plots, workers=_workers(args))

    p.set_defaults(func=run)


def _add_fit(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "fit",
        (
            "Train the models fit.models names by feature (and channel): inputs and outputs of any name and "
            "unit, input taps (a time-delay network) and output taps (NARX), with a Levenberg–Marquardt trainer "
            "that follows MATLAB's trainlm (and optionally Adam on the free-run error). Scores are on episodes "
            "the model never saw (or blocks separated by its memory), one-step and free-run, with a "
            "leave-one-episode-out interval, beside the trivial predictor, a linear ARX/FIR with the same taps "
            "and the anchors (SysIdentPy, N4SID). Default: the seed's forward (commands → tip) and inverse "
            "(tip → commands) models. Writes models/<name> (safetensors + config)."
        ),
        "fit.json",
    )
    p.add_argument("--aligned", type=Path, default=config.ALIGNED_DIR, help="the aligned dataset")
    p.add_argument(
        "--unaligned", type=Path, default=config.DATASET_DIR, help="the unaligned dataset (comparison)"
    )
    p.add_argument(
        "--models", type=Path, default=config.MODELS_DIR, help="folder for models/forward, models/inverse"
    )
    p.add_argument("--plots", type=Path, default=config.PLOTS_DIR, help="folder for plots")
    _add_workers(p, "leave-one-episode-out folds")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import fit

        fit.main(
            args.params,
            args.aligned,
            args.unaligned,
            args.models,
            args.metrics,
            args.plots,
            workers=_workers(args),
        )

    p.set_defaults(func=run)

    e = sub.add_parser(
        "evaluate",
        help=STAGE_HELP["evaluate"],
        description=(
            "Run a model folder written by `flexid fit` on any dataset with the same features (and units): "
            "one-step and free-run scores per output channel in the shape of fit.json, the trivial and linear "
            "baselines trained with the model beside it, and a warning counting the rows whose inputs are "
            "outside the training range. --model/--dataset override the params' evaluate section."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    e.add_argument("--params", type=Path, default=config.PARAMS, help="parameter file (its evaluate section)")
    e.add_argument("--model", type=Path, default=None, help="model folder (default: evaluate.model)")
    e.add_argument("--dataset", type=Path, default=None, help="dataset folder (default: evaluate.dataset)")
    e.add_argument("--metrics", type=Path, default=config.METRICS_DIR / "evaluate.json", help="metrics JSON")

    def run_evaluate(args: argparse.Namespace) -> None:
        from pipeline.stages import evaluate

        evaluate.main(args.params, args.model, args.dataset, args.metrics)

    e.set_defaults(func=run_evaluate)

    r = _stage_parser(
        sub,
        "real",
        (
            "Run flexid's ingest, align and fit on the public real recordings under real.root: the DaISy robot "
            "arm (ARX(n, n) for n = 2..10, the anchors SysIdentPy and N4SID, flexid's NARX, one-step and "
            "free-run), the KUKA KR300 (command → link and motor → link delays per axis, reference → link "
            "models against 'link = reference' and ARX), TIAGo and SO-101 delays, and the refusals. Writes "
            "reports/metrics/real.json. Parameters: the real section (and fit for the network settings)."
        ),
        "real.json",
    )

    def run_real(args: argparse.Namespace) -> None:
        from pipeline.stages import real

        real.main(args.params, args.metrics)

    r.set_defaults(func=run_real)


def _add_teleop(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "teleop-sim",
        (
            "Run the KUKA LBR iiwa 7 R800 (pinocchio, 1 kHz, friction, torque limits, contact with a wall or a "
            "compliant block, ±10 % randomised) behind a network channel each way (constant 50 ms, variable "
            "20–200 ms, burst 10/300 ms; packet loss and reordering), operated by a scripted operator for the "
            "seed's tasks, and write the logs at 100 Hz as datasets/teleop. Parameters: the teleop section."
        ),
        "teleop.json",
    )
    p.add_argument("--out", type=Path, default=config.TELEOP_DIR, help="dataset folder (replaced)")
    _add_workers(p, "episodes")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import teleop_sim

        teleop_sim.main(args.params, args.out, args.metrics, workers=_workers(args))

    p.set_defaults(func=run)
    d = _stage_parser(
        sub,
        "fit-delay",
        (
            "Simulate the link packet by packet as the operator station sees it (unsynchronised clocks, losses, "
            "reordering) under the synthetic regimes and replayed real round-trip traces; tune last-observed, "
            "RFC 6298 SRTT, packet-age-aware, sliding-median and horizon-RLS baselines on training episodes; train "
            "a GRU that corrects the best of them (several seeds); score all on held-out episodes and held-out "
            "traces (MAE, p95, bootstrap intervals, ratio to the Bayes-optimal bound). Parameters: fit_delay and "
            "the channel in teleop."
        ),
        "delay_rnn.json",
    )
    d.add_argument("--models", type=Path, default=config.MODELS_DIR, help="folder for models/delay_rnn")

    def run_delay(args: argparse.Namespace) -> None:
        from pipeline.stages import fit_delay

        fit_delay.main(args.params, args.models, args.metrics)

    d.set_defaults(func=run_delay)


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "export",
        (
            "Export the fitted models (export.models: forward, inverse, delay_rnn) as files a controller loads "
            "without flexid: an ONNX graph (checked by onnx.checker, run by onnxruntime) and a torch.export "
            "program each, with the scaling inside, fixed named inputs and outputs, the GRU's hidden state as an "
            "explicit input and output, metadata.json (units, delays and lead assumed, dataset sha256, params, "
            "code version, validation) and SHA256SUMS. The gate: exported and in-memory outputs agree on "
            "held-back data within export.tolerance, and the inverse model drives the simulated arm along the "
            "seed's circle (Table 4) within export.closed_loop; a model failing a check is not exported and the "
            "stage fails naming the check and by how much. models/export/flexid_artifact.py loads an artifact "
            "without flexid."
        ),
        "export.json",
    )
    p.add_argument("--models", type=Path, default=config.MODELS_DIR, help="folder holding the model folders")
    p.add_argument(
        "--aligned", type=Path, default=config.ALIGNED_DIR, help="the dataset forward/inverse were fitted on"
    )
    p.add_argument(
        "--out", type=Path, default=config.MODELS_DIR / "export", help="artifact folder (replaced)"
    )

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import export

        export.main(args.params, args.models, args.aligned, args.out, args.metrics)

    p.set_defaults(func=run)


def _add_finetune(sub: argparse._SubParsersAction) -> None:
    p = _stage_parser(
        sub,
        "finetune",
        (
            "Train seed 000's residual policy, a branching dueling double DQN that adds gated torque-correction "
            "increments (±2 N·m gate) to the rnea feedforward on the delay-shifted command: pre-train on the "
            "nominal iiwa, fine-tune on randomised ones (±10 %). Then run five controllers (no compensation, "
            "Smith predictor at the operator, shifted feedforward, flexid, the zero-delay floor) on the same "
            "seeded trials with unseen robots, per regime and task: force and joint RMS error, energy, "
            "stability, 95 % intervals, the share of the no-compensation → floor gap closed, and a paired "
            "test of flexid against the Smith predictor. Parameters: finetune."
        ),
        "finetune.json",
    )
    p.add_argument("--models", type=Path, default=config.MODELS_DIR, help="folder for models/dqn")
    p.add_argument("--plots", type=Path, default=config.PLOTS_DIR, help="folder for the plots")
    p.add_argument(
        "--delay-model",
        type=Path,
        default=config.MODELS_DIR / "delay_rnn",
        help="the fit-delay GRU (models/delay_rnn)",
    )
    _add_workers(p, "evaluation trials")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import finetune

        finetune.main(
            args.params, args.models, args.metrics, args.plots, args.delay_model, workers=_workers(args)
        )

    p.set_defaults(func=run)


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help=STAGE_HELP["report"],
        description=(
            "Write a model card for each model folder and a dataset card for each dataset (Hugging Face card "
            "format, the cards `publish` uploads), and the run report (reports/report.md and a self-contained "
            "reports/report.html: the stage graph, delays, lead sweep, fits, teleoperation, real data, each "
            "beside the seed's number, and what the seeds claim that this run does not support). Every number "
            "is read from the metrics, bench and model files; a missing one reads 'not measured'."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--metrics-dir", type=Path, default=config.METRICS_DIR, help="the metrics files to report")
    p.add_argument("--models", type=Path, default=config.MODELS_DIR, help="folder of model folders")
    p.add_argument(
        "--datasets",
        type=Path,
        nargs="*",
        default=[config.DATASET_DIR, config.ALIGNED_DIR, config.TELEOP_DIR],
        help="LeRobot dataset folders to write cards for",
    )
    p.add_argument("--bench", type=Path, default=Path("reports/bench"), help="folder of benchmark files")
    p.add_argument("--lock", type=Path, default=Path("dvc.lock"), help="dvc.lock of the run")
    p.add_argument(
        "--cards", type=Path, default=Path("reports/cards"), help="folder for the cards (replaced)"
    )
    p.add_argument("--out", type=Path, default=Path("reports/report.md"), help="the Markdown report")
    p.add_argument("--html", type=Path, default=Path("reports/report.html"), help="the HTML report")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import report

        report.run(
            args.metrics_dir,
            args.models,
            args.datasets,
            args.bench,
            args.lock,
            args.cards,
            args.out,
            args.html,
        )

    p.set_defaults(func=run)


def _add_publish(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "publish",
        help=STAGE_HELP["publish"],
        description=(
            "Push a LeRobot dataset folder to the Hugging Face Hub with lerobot's push_to_hub and its dataset card. "
            "Needs network and a token; --dry-run lists the files and prints the card without any network."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("path", type=Path, help="dataset folder, e.g. datasets/flexarm")
    p.add_argument("--repo-id", required=True, help="Hub repository, OWNER/NAME")
    p.add_argument("--dry-run", action="store_true", help="show what would be uploaded; upload nothing")
    p.add_argument("--private", action="store_true", help="create the repository as private")
    p.add_argument("--license", default="apache-2.0", help="licence written in the card")

    def run(args: argparse.Namespace) -> None:
        from pipeline.stages import publish

        print("\n".join(publish.main(args.path, args.repo_id, args.dry_run, args.private, args.license)))

    p.set_defaults(func=run)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help=STAGE_HELP["bench"], description="Benchmarks that print measured ratios."
    )
    bench_sub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    s = bench_sub.add_parser(
        "simulate",
        help="real-time factor of the arm, and wall time against elements per link and step size",
        description=(
            "Times the default arm model on a circle segment, then the same segment with other numbers of "
            "beam elements per link and other step sizes, and prints each wall time as a ratio to the default."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    s.add_argument("--params", type=Path, default=config.PARAMS, help="parameter file (its simulate section)")
    s.add_argument("--duration", type=float, default=4.0, help="simulated seconds per run")
    s.add_argument("--elements", type=int, nargs="+", default=[1, 2, 4, 8], help="beam elements per link")
    s.add_argument("--steps-ms", type=float, nargs="+", default=[0.5, 1.0, 2.0, 5.0], help="step sizes")

    def run(args: argparse.Namespace) -> None:
        from pipeline.bench import simulate as bench_simulate

        bench_simulate.main(args.params, args.duration, args.elements, args.steps_ms)

    s.set_defaults(func=run)

    i = bench_sub.add_parser(
        "ingest",
        help="ingest throughput against plain mcap/rosbags iteration, and frames/s written to LeRobot",
        description=(
            "Reads one MCAP topic and one ROS 1 bag topic with flexid's readers and with the plain libraries "
            "(raw iteration, then decoding) and prints messages/s and the ratio; then runs ingest on the smoke "
            "rig's raw logs and prints frames/s read and written."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    i.add_argument(
        "--mcap", type=Path, default=config.RAW_DIR / "circle_00" / "rig.mcap", help="an MCAP file"
    )
    i.add_argument(
        "--bag",
        type=Path,
        default=Path("../shared/data/real/ros1_tiago/arm_jointstate.bag"),
        help="a ROS 1 bag with /arm_right_controller/state",
    )
    i.add_argument("--params", type=Path, default=Path("params.smoke.yaml"), help="params for the write test")
    i.add_argument("--repeat", type=int, default=3, help="best of this many runs")

    def run_ingest(args: argparse.Namespace) -> None:
        from pipeline.bench import ingest as bench_ingest

        bench_ingest.main(args.mcap, args.bag, args.params, args.repeat)

    i.set_defaults(func=run_ingest)

    a = bench_sub.add_parser(
        "align",
        help="FFT cross-correlation against direct numpy.correlate by length; accuracy against injected delays",
        description=(
            "Times numpy.correlate (direct, O(n²)) and scipy's FFT correlation on the same signals for growing "
            "lengths and prints the ratio and their largest difference, then the delay estimator's error and its "
            "interval's coverage on signals with known injected delays."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    a.add_argument(
        "--lengths", type=int, nargs="+", default=[1000, 4000, 16000, 64000], help="samples per signal"
    )
    a.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    a.add_argument("--trials", type=int, default=20, help="random signals per injected delay")

    def run_align(args: argparse.Namespace) -> None:
        from pipeline.bench import align as bench_align

        bench_align.main(args.lengths, args.repeat, args.trials)

    a.set_defaults(func=run_align)

    f = bench_sub.add_parser(
        "fit",
        help="Levenberg–Marquardt against Adam: MSE at equal wall-clock time, and time to a given MSE",
        description=(
            "Trains the same network on the same data (the forward model of the aligned dataset, or a synthetic "
            "function if there is none) with the LM trainer and with Adam for the same wall-clock time, and prints "
            "the training MSE each reached at equal times and the time each needed to reach given MSEs, as ratios."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    f.add_argument("--dataset", type=Path, default=config.ALIGNED_DIR, help="aligned dataset (optional)")
    f.add_argument("--seconds", type=float, default=20.0, help="wall-clock budget of each optimiser")
    f.add_argument("--hidden", type=int, nargs="+", default=[20], help="hidden layer sizes")
    f.add_argument("--taps", type=int, nargs="+", default=[0, 5, 10, 20, 40], help="input taps (frames)")

    def run_fit(args: argparse.Namespace) -> None:
        from pipeline.bench import fit as bench_fit

        bench_fit.main(args.dataset, args.seconds, args.hidden, args.taps)

    f.set_defaults(func=run_fit)

    t = bench_sub.add_parser(
        "teleop",
        help="environment steps/s beside bare pinocchio aba calls/s, and delay GRU inference time per step",
        description="Times bare pinocchio aba, the teleoperation environment, and the delay GRU, side by side.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    t.add_argument("--steps", type=int, default=2000, help="environment steps (2 ms each)")

    def run_teleop(args: argparse.Namespace) -> None:
        from pipeline.bench import teleop as bench_teleop

        bench_teleop.main(args.steps)

    t.set_defaults(func=run_teleop)

    e = bench_sub.add_parser(
        "export",
        help="per-call latency of each exported artifact in onnxruntime and torch against its control period",
        description=(
            "Loads each artifact under --artifacts (checksums verified), and times single-sample calls in "
            "onnxruntime, in the torch.export program and in the eager in-memory module, one thread each; prints "
            "the median and p99 per call beside the control period (2 ms teleoperation, the encoder period for "
            "the arm) and writes reports/bench/export.json."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    e.add_argument("--artifacts", type=Path, default=config.MODELS_DIR / "export", help="artifact folders")
    e.add_argument(
        "--models", type=Path, default=config.MODELS_DIR, help="model folders (for the eager module)"
    )
    e.add_argument("--calls", type=int, default=2000, help="timed calls per artifact and runtime")

    def run_export(args: argparse.Namespace) -> None:
        from pipeline.bench import export as bench_export

        bench_export.main(args.artifacts, args.models, args.calls)

    e.set_defaults(func=run_export)

    ft = bench_sub.add_parser(
        "finetune",
        help="DQN training throughput: env steps/s, gradient updates/s, 1 vs 2 vector environments",
        description=(
            "Times the finetune environment (one decision = 5 control periods, with the delay GRU), the "
            "learner's gradient updates (batch 64), and gymnasium's vector environments with 1 and 2 "
            "environments (sync and async), side by side; writes reports/bench/finetune.json."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ft.add_argument(
        "--params", type=Path, default=config.PARAMS, help="parameter file (its finetune section)"
    )
    ft.add_argument("--delay-model", type=Path, default=config.MODELS_DIR / "delay_rnn", help="the delay GRU")
    ft.add_argument("--decisions", type=int, default=400, help="decisions per environment timing")
    ft.add_argument("--updates", type=int, default=500, help="gradient updates timed")

    def run_finetune(args: argparse.Namespace) -> None:
        from pipeline.bench import finetune as bench_finetune

        bench_finetune.main(args.params, args.delay_model, args.decisions, args.updates)

    ft.set_defaults(func=run_finetune)

    from pipeline.bench import scale_episodes, scale_ingest, scale_workers

    for module in (scale_ingest, scale_episodes, scale_workers):  # reports/bench/scale.json, one section each
        module.add_cli(bench_sub)


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="parameter sweeps as Ray Tune trials (the cluster case; locally: dvc exp run --queue), and their table",
        description=(
            "`flexid sweep run NAME -S key=v1,v2 ...` runs a stage (default fit, on the repository's aligned "
            "dataset) once per combination of the -S values, each as a Ray Tune trial with its own params.yaml "
            "(the repository's with the overrides, its seed included) and its own folder under --out; the "
            "record, in the shape of `dvc exp show --json`, goes to reports/sweeps/NAME.json. "
            "`flexid sweep show FILE...` prints the comparison table of a record or of `dvc exp show --json` "
            "output (`-`: stdin), DVC's own table. Local sweeps with DVC's queue: README, 'Sweeps'."
        ),
    )
    actions = p.add_subparsers(dest="sweep", required=True, metavar="ACTION")
    r = actions.add_parser(
        "run",
        help="run a sweep on Ray Tune",
        description=(
            "Every -S is DVC's (Hydra's override grammar, as `dvc exp run -S`): `key=value`, `key=v1,v2` (a "
            "grid: the trials are the cartesian product), `key=choice(a,b)`, `key=range(1,4)`; a list item is "
            "`section.list.N.key` (e.g. fit.models.0.input_taps=[0,5,10],[5,10,15]). Every trial's parameters "
            "are validated before any trial runs. A trial's own refusal (bad input) fails it with the stage's "
            "message; a dead worker's trial is retried (--max-failures). Exits non-zero if any trial failed."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    r.add_argument("name", help="the sweep's name: its folder under --out and its record's name")
    r.add_argument(
        "-S",
        "--set-param",
        dest="sets",
        action="append",
        required=True,
        metavar="KEY=VALUES",
        help="a parameter override, DVC's syntax (repeat for more keys)",
    )
    r.add_argument("--stages", nargs="+", default=["fit"], help="dvc.yaml stages each trial runs, in order")
    r.add_argument(
        "--params", type=Path, default=config.PARAMS, help="the parameter file the trials start from"
    )
    r.add_argument("--repo", type=Path, default=Path("."), help="the repository (its dvc.yaml and inputs)")
    r.add_argument(
        "--out",
        type=Path,
        default=Path("sweeps"),
        help="folder for the trials' folders and Tune's logs (not committed; on a cluster, a path every worker sees)",
    )
    r.add_argument("--record", type=Path, default=None, help="the record (default reports/sweeps/NAME.json)")
    r.add_argument(
        "--ray-address", default=None, help="a running Ray cluster (default $RAY_ADDRESS, else local)"
    )
    r.add_argument("--cpus-per-trial", type=float, default=1.0, help="CPUs Tune reserves for each trial")
    r.add_argument("--max-failures", type=int, default=2, help="retries of a trial whose worker died")
    r.add_argument("--force", action="store_true", help="replace an existing sweep of this name")

    def run(args: argparse.Namespace) -> None:
        from pipeline import parallel
        from pipeline.stages import sweep

        sweep.main(
            args.name,
            args.params,
            args.sets,
            args.stages,
            args.out,
            args.record,
            args.repo,
            parallel.cluster_address(args.ray_address),
            args.cpus_per_trial,
            args.max_failures,
            args.force,
        )

    r.set_defaults(func=run)
    s = actions.add_parser(
        "show",
        help="the comparison table of sweep records and/or `dvc exp show --json` output",
        description=(
            "DVC's experiment table (the renderer of `dvc exp show`) for flexid sweep records and `dvc exp show "
            "--json` output alike: the parameters that differ between rows (a list of mappings by index, as -S "
            "names them) and the metrics --metrics selects."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    s.add_argument(
        "files",
        nargs="+",
        help="records (reports/sweeps/NAME.json) or `dvc exp show --json` files; - for stdin",
    )
    from pipeline.sweep_records import DEFAULT_METRICS

    s.add_argument("--metrics", default=DEFAULT_METRICS, help="regular expression: the metrics columns shown")
    s.add_argument("--all-params", action="store_true", help="every parameter, not only those that differ")
    s.add_argument("--format", choices=["table", "md", "csv"], default="table", help="output format")

    def show(args: argparse.Namespace) -> None:
        from pipeline.stages import sweep

        sweep.show(args.files, args.metrics, args.all_params, args.format)

    s.set_defaults(func=show)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flexid",
        description=(
            "flexid: system identification of flexible and teleoperated manipulators. Each subcommand is a "
            "stage of the DVC pipeline (run them all with `dvc repro`); `flexid STAGE --help` explains one."
        ),
    )
    parser.add_argument("--version", action="version", version=f"flexid {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="STAGE")
    _add_simulate(sub)
    _add_ingest(sub)
    _add_align(sub)
    _add_fit(sub)
    _add_teleop(sub)
    _add_export(sub)
    _add_finetune(sub)
    _add_report(sub)
    _add_publish(sub)
    _add_bench(sub)
    _add_sweep(sub)
    return parser


def _pin_hash_seed() -> None:
    """Run with PYTHONHASHSEED=0, re-executing once if needed. lerobot writes meta/stats.json in the order of
    a set of feature names, which follows the interpreter's hash seed: without this, the same params give the
    same values but different bytes, and every DVC hash downstream changes."""
    if os.environ.get("PYTHONHASHSEED") != "0":
        os.environ["PYTHONHASHSEED"] = "0"
        os.execv(sys.executable, [sys.executable, "-m", "pipeline.cli", *sys.argv[1:]])


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # the console script; calls from Python (tests) pass their arguments and are not re-run
        _pin_hash_seed()
    parser = build_parser()
    args = parser.parse_args(argv)
    from pipeline import logs
    from pipeline.fsutil import interrupt_on_sigterm
    from pipeline.lerobot_io.writer import offline_environment

    logs.setup(args.verbose)
    interrupt_on_sigterm()  # SIGTERM unwinds like Ctrl-C: temporary outputs are removed
    if args.command != "publish":
        offline_environment()  # no stage but publish reaches the network, whatever the environment says
    try:
        args.func(args)
    except FlexidError as error:
        logging.getLogger("flexid").debug("details", exc_info=True)
        print(f"flexid {args.command}: error: {error}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt as interrupt:
        what = str(interrupt) or "SIGINT"
        print(
            f"flexid {args.command}: interrupted ({what}); every output is the previous one or the new one "
            "complete, and temporary folders were removed",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
