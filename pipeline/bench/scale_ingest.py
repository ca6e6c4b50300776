"""`flexid bench scale-ingest`: the ingest section of reports/bench/scale.json (see pipeline/bench/scale.py).

Synthetic MCAP logs of about 10 MB, 100 MB and 1 GB (in a temporary folder, never committed) carry the
default rig's topics and messages (`/joint_commands` and `/joint_states` as sensor_msgs/JointState at 100 Hz,
`/strain_gauges` as std_msgs/Float64MultiArray at 500 Hz, `/tip_pose` as geometry_msgs/PoseStamped at 120 Hz,
the schemas of pipeline/sim/rawlog.py) with long smooth signals, written message by message with
mcap-ros2-support's writer in uncompressed 1 MiB chunks (rosbag2's MCAP default: no compression), so that a
1 GB log is about three hours of recording. Each is ingested by `flexid ingest --workers 1` in a fresh process
(`pipeline.child_process.measure_process`: its wall time and its own peak RSS; serially, because Ray's workers
are not the measured process's children and their memory would not be counted), with `ingest.segment_s`
cutting it into episodes. The phases' times come from ingest's own log line `phases: ...`.
"""

from __future__ import annotations

import argparse
import heapq
import re
import tempfile
from pathlib import Path

import numpy as np
import yaml

from pipeline.bench.record import BENCH_DIR
from pipeline.errors import FlexidError
from pipeline.sim import rawlog

START_TIME_UNIX_S = 1767268800.0
JOINT_NAMES = ["joint1", "joint2", "joint3"]
GAUGES = 6
RATES_HZ = {
    rawlog.TOPIC_COMMANDS: 100,
    rawlog.TOPIC_JOINT_STATES: 100,
    rawlog.TOPIC_STRAIN: 500,
    rawlog.TOPIC_TIP_POSE: 120,
}
DEFAULT_SIZES_MB = (10.0, 100.0, 1000.0)
DEFAULT_SEGMENT_S = 60.0
PHASES = re.compile(r"phases: (.*)$", re.MULTILINE)


def _command_rad(t: np.ndarray, phase: float) -> np.ndarray:
    """Smooth joint commands: two slow sines per joint, well inside a manipulator's speeds."""
    amplitude = np.array([0.3, 0.2, 0.3])
    k = np.arange(3)
    return amplitude * (
        np.sin(2 * np.pi * 0.13 * t[:, None] + phase + k)
        + 0.5 * np.sin(2 * np.pi * 0.37 * t[:, None] + 2 * k)
    )


def _messages(topic: str, t: np.ndarray, phase: float, nan_at_s: float | None) -> list[dict]:
    stamp = [
        {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}
        for ns in np.round((START_TIME_UNIX_S + t) * 1e9).astype(np.int64)
    ]
    if topic in (rawlog.TOPIC_COMMANDS, rawlog.TOPIC_JOINT_STATES):
        lag_s = 0.0 if topic == rawlog.TOPIC_COMMANDS else 0.03
        q = _command_rad(t - lag_s, phase)
        effort = (
            2.0 * np.sin(2 * np.pi * 0.21 * t[:, None] + np.arange(3)) if lag_s else np.zeros((len(t), 0))
        )
        return [
            {
                "header": {"stamp": s, "frame_id": ""},
                "name": JOINT_NAMES,
                "position": q[i].tolist(),
                "velocity": [],
                "effort": effort[i].tolist(),
            }
            for i, s in enumerate(stamp)
        ]
    if topic == rawlog.TOPIC_STRAIN:
        volts = 1e-4 * np.sin(2 * np.pi * 0.29 * t[:, None] + phase + np.arange(GAUGES))
        if nan_at_s is not None:
            volts[np.abs(t - nan_at_s) < 0.5 / RATES_HZ[topic], 0] = np.nan
        layout = {"dim": [{"label": "gauge", "size": GAUGES, "stride": GAUGES}], "data_offset": 0}
        return [{"layout": layout, "data": v.tolist()} for v in volts]
    angle = 2 * np.pi * t / 5.0 + phase
    return [
        {
            "header": {"stamp": s, "frame_id": "mocap"},
            "pose": {
                "position": {"x": 0.45, "y": 0.15 * np.cos(a), "z": 0.8 + 0.15 * np.sin(a)},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        }
        for a, s in zip(angle, stamp, strict=True)
    ]


def write_long_log(
    path: Path,
    duration_s: float | None = None,
    target_bytes: int | None = None,
    phase: float = 0.0,
    topics: tuple[str, ...] = tuple(RATES_HZ),
    nan_at_s: float | None = None,
) -> dict:
    """Write a synthetic rig log of `duration_s` (or until the file reaches `target_bytes`), second by second,
    so that the writer holds one second of messages, not the log. `nan_at_s` puts a NaN into one strain
    gauge's sample at that time (bad input for tests); `topics` leaves some out. Returns its size,
    message count and duration."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    if duration_s is None and target_bytes is None:
        raise ValueError("give duration_s or target_bytes")
    defs = rawlog._msgdefs()
    types = {
        rawlog.TOPIC_COMMANDS: "sensor_msgs/msg/JointState",
        rawlog.TOPIC_JOINT_STATES: "sensor_msgs/msg/JointState",
        rawlog.TOPIC_STRAIN: "std_msgs/msg/Float64MultiArray",
        rawlog.TOPIC_TIP_POSE: "geometry_msgs/msg/PoseStamped",
    }
    order = {topic: i for i, topic in enumerate(RATES_HZ)}
    count = 0
    second = 0
    with open(path, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.NONE)
        schemas: dict[str, object] = {}
        for topic in topics:
            if types[topic] not in schemas:
                schemas[types[topic]] = writer.register_msgdef(types[topic], defs[types[topic]])
        sequence = dict.fromkeys(topics, 0)
        while True:
            if duration_s is not None and second >= duration_s:
                break
            if target_bytes is not None and handle.tell() >= target_bytes:
                break
            span = 1.0 if duration_s is None else min(1.0, duration_s - second)
            per_topic = []
            for topic in topics:
                rate = RATES_HZ[topic]
                k = np.arange(int(np.ceil(second * rate)), int(np.ceil((second + span) * rate)))
                t = k / rate
                ns = np.round((START_TIME_UNIX_S + t) * 1e9).astype(np.int64)
                per_topic.append(
                    [
                        (int(n), order[topic], topic, m)
                        for n, m in zip(ns, _messages(topic, t, phase, nan_at_s), strict=True)
                    ]
                )
            for ns, _, topic, message in heapq.merge(*per_topic, key=lambda r: (r[0], r[1])):
                sequence[topic] += 1
                writer.write_message(
                    topic,
                    schemas[types[topic]],
                    message,
                    log_time=ns,
                    publish_time=ns,
                    sequence=sequence[topic],
                )
                count += 1
            second += span
        writer.finish()
    return {"bytes": path.stat().st_size, "messages": count, "duration_s": float(second)}


def streams() -> list[dict]:
    """The default rig's MCAP mapping (params.yaml), with the tip from /tip_pose (no tracker CSV here)."""
    strain = {
        "feature": "observation.strain",
        "file": "rig.mcap",
        "format": "mcap",
        "topic": rawlog.TOPIC_STRAIN,
        "field": "data",
        "time": "log",
        "unit": "V",
        "bridge": {"gauge_factor": 2.1, "excitation_v": 2.0},
    }
    return [
        {
            "feature": "action",
            "file": "rig.mcap",
            "format": "mcap",
            "topic": rawlog.TOPIC_COMMANDS,
            "field": "position",
            "unit": "rad",
        },
        {
            "feature": "observation.state",
            "file": "rig.mcap",
            "format": "mcap",
            "topic": rawlog.TOPIC_JOINT_STATES,
            "field": "position",
            "unit": "rad",
        },
        {
            "feature": "observation.torque",
            "file": "rig.mcap",
            "format": "mcap",
            "topic": rawlog.TOPIC_JOINT_STATES,
            "field": "effort",
            "unit": "N·m",
        },
        strain,
        {
            "feature": "observation.tip_position",
            "file": "rig.mcap",
            "format": "mcap",
            "topic": rawlog.TOPIC_TIP_POSE,
            "field": "pose.position",
            "unit": "m",
        },
    ]


def params_file(path: Path, episodes_dir: Path, segment_s: float | None) -> Path:
    raw = {
        "seed": 0,
        "ingest": {"episodes_dir": str(episodes_dir), "segment_s": segment_s, "streams": streams()},
    }
    path.write_text(yaml.safe_dump(raw, sort_keys=False, allow_unicode=True))
    return path


def parse_phases(stderr: str) -> dict[str, float]:
    """The phases' wall times from ingest's log line `phases: read_decode=1.234s ...`."""
    found = PHASES.findall(stderr)
    if not found:
        raise FlexidError("ingest's log has no 'phases:' line: cannot split its time into parts")
    return {k: float(v.rstrip("s")) for k, v in (part.split("=") for part in found[-1].split())}


def measure(sizes_mb: list[float], segment_s: float, work: Path) -> list[dict]:
    import json

    from pipeline.child_process import measure_process, python_argv

    rows = []
    for size_mb in sizes_mb:
        logs = work / f"logs_{size_mb:g}mb"
        (logs / "long").mkdir(parents=True)
        print(f"scale-ingest: writing a {size_mb:g} MB synthetic MCAP log ...", flush=True)
        made = write_long_log(logs / "long" / "rig.mcap", target_bytes=int(size_mb * 1e6))
        params = params_file(work / f"params_{size_mb:g}.yaml", logs, segment_s)
        out, metrics = work / f"ds_{size_mb:g}", work / f"ingest_{size_mb:g}.json"
        argv = python_argv("pipeline.cli", "ingest", "--params", str(params), "--out", str(out))
        argv += ["--metrics", str(metrics), "--workers", "1"]
        print(f"scale-ingest: ingesting it ({made['duration_s']:.0f} s of log) ...", flush=True)
        measured = measure_process(argv)
        facts = json.loads(metrics.read_text())
        parts = parse_phases(measured["stderr"])
        # the rest of the process: the interpreter, flexid's and its libraries' imports, the exit
        parts["other"] = measured["wall_s"] - parts["read_loop"] - parts["hash"] - parts["write"]
        rows.append(
            {
                "log_mb": made["bytes"] / 1e6,
                "log_duration_s": made["duration_s"],
                "messages": made["messages"],
                "episodes": facts["episodes"],
                "frames": facts["frames"],
                "ingest_s": measured["wall_s"],
                "peak_rss_mb": measured["peak_rss_mb"],
                "parts_s": parts,
            }
        )
        print(
            f"  {rows[-1]['log_mb']:.1f} MB, {made['messages']:,d} messages → {facts['episodes']} episodes, "
            f"{facts['frames']:,d} frames in {measured['wall_s']:.1f} s, peak RSS {measured['peak_rss_mb']:.0f} MB",
            flush=True,
        )
        for leftover in (logs / "long" / "rig.mcap",):
            leftover.unlink()  # the next, larger log needs the disk
    return rows


def summarise(rows: list[dict], segment_s: float, command: str) -> dict:
    time_per_mb = [r["ingest_s"] / r["log_mb"] for r in rows]
    rss = [r["peak_rss_mb"] for r in rows]
    largest = {k: v for k, v in rows[-1]["parts_s"].items() if k != "read_loop"}  # read_loop holds the others
    return {
        "sizes": rows,
        "time_per_mb_s": time_per_mb,
        # the fixed cost (interpreter, lerobot and torch imports) shows in the small log's time per MB
        "marginal_s_per_mb": (rows[-1]["ingest_s"] - rows[0]["ingest_s"])
        / (rows[-1]["log_mb"] - rows[0]["log_mb"])
        if len(rows) > 1
        else None,
        "rss_spread_mb": max(rss) - min(rss),
        "dominant_part": max(largest, key=largest.get),
        "parts_note": "parts_s: wall seconds of ingest's phases from its log line 'phases:'; read_loop is the "
        "first pass whole (plan + read_decode + resample + spill + the loop's own cost), other the process's "
        "start, imports and exit",
        "segment_s": segment_s,
        "workers": 1,
        "log_format": "MCAP, uncompressed 1 MiB chunks, the default rig's four topics",
        "command": command,
    }


def main(
    sizes_mb: list[float], segment_s: float, out_dir: Path | str = BENCH_DIR, work_dir: Path | None = None
) -> dict:
    from pipeline.bench.scale import update_section

    command = (
        "flexid bench scale-ingest"
        + (
            ""
            if list(sizes_mb) == list(DEFAULT_SIZES_MB)
            else " --sizes-mb " + " ".join(f"{s:g}" for s in sizes_mb)
        )
        + ("" if segment_s == DEFAULT_SEGMENT_S else f" --segment-s {segment_s:g}")
    )
    with tempfile.TemporaryDirectory(prefix="flexid-scale-ingest-", dir=work_dir) as tmp:
        rows = measure(sorted(sizes_mb), segment_s, Path(tmp))
    results = summarise(rows, segment_s, command)
    path = update_section("ingest", results, out_dir)
    print(
        f"time per MB {', '.join(f'{t:.3f}' for t in results['time_per_mb_s'])} s; peak RSS spread "
        f"{results['rss_spread_mb']:.0f} MB; dominant part: {results['dominant_part']}; wrote {path}"
    )
    return results


def add_cli(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser(
        "scale-ingest",
        help="ingest time and peak memory against MCAP log size (reports/bench/scale.json, section ingest)",
        description=(
            "Write synthetic MCAP logs of the default rig's topics (about 10 MB, 100 MB and 1 GB by default) in a "
            "temporary folder, ingest each in a fresh process (--workers 1, ingest.segment_s cutting it into "
            "episodes) and record its wall time, its peak RSS and its phases (read+decode, resample, write). Time "
            "should grow linearly with the log and memory stay flat. The 1 GB case takes several minutes and "
            "needs about 2 GB of free disk in the temporary folder."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--sizes-mb", type=float, nargs="+", default=list(DEFAULT_SIZES_MB), help="log sizes (MB)")
    p.add_argument("--segment-s", type=float, default=DEFAULT_SEGMENT_S, help="ingest.segment_s for the runs")
    p.add_argument("--out", type=Path, default=Path(BENCH_DIR), help="folder of scale.json and scale.png")
    p.add_argument(
        "--work-dir", type=Path, default=None, help="where the temporary logs go (default: $TMPDIR)"
    )

    def run(args: argparse.Namespace) -> None:
        if any(s <= 0 for s in args.sizes_mb):
            raise FlexidError(f"--sizes-mb {args.sizes_mb}: sizes must be positive")
        main(args.sizes_mb, args.segment_s, args.out, args.work_dir)

    p.set_defaults(func=run)
