"""`flexid bench ingest`: ingest throughput beside the plain library's own iteration over the same file,
as ratios, and frames/s written to LeRobot, all measured in one run."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.params import StreamSpec


def _best_of(repeat: int, func) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        result = func()
        best = min(best, time.perf_counter() - start)
    return best, result


def mcap_rows(path: Path, topic: str, field: str, repeat: int) -> list[dict]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.sources import mcap_file

    def plain_raw():
        with open(path, "rb") as handle:
            return sum(1 for _ in make_reader(handle).iter_messages(topics=[topic]))

    def plain_decoded():
        with open(path, "rb") as handle:
            reader = make_reader(handle, decoder_factories=[DecoderFactory()])
            return sum(1 for _ in reader.iter_decoded_messages(topics=[topic]))

    spec = StreamSpec(feature="observation.state", file=path.name, format="mcap", topic=topic, field=field)
    n_raw, count = _best_of(repeat, plain_raw)
    n_dec, _ = _best_of(repeat, plain_decoded)
    n_ours, _ = _best_of(repeat, lambda: mcap_file.read(spec, path))
    return [
        {"case": f"MCAP {topic}: mcap iter_messages (raw bytes)", "messages": count, "s": n_raw},
        {"case": f"MCAP {topic}: mcap-ros2 iter_decoded_messages", "messages": count, "s": n_dec},
        {"case": f"MCAP {topic}: flexid read (decode + field + checks)", "messages": count, "s": n_ours},
    ]


def ros1_rows(path: Path, topic: str, field: str, repeat: int) -> list[dict]:
    from rosbags.highlevel import AnyReader

    from pipeline.sources import ros

    def plain_raw():
        with AnyReader([path]) as reader:
            return sum(1 for _ in reader.messages())

    def plain_decoded():
        with AnyReader([path]) as reader:
            return sum(1 for c, _, raw in reader.messages() if reader.deserialize(raw, c.msgtype) is not None)

    spec = StreamSpec(feature="observation.state", file=path.name, format="ros", topic=topic, field=field)
    n_raw, count = _best_of(repeat, plain_raw)
    n_dec, _ = _best_of(repeat, plain_decoded)
    n_ours, _ = _best_of(repeat, lambda: ros.read(spec, path))
    return [
        {"case": f"ROS1 {topic}: rosbags AnyReader.messages (raw)", "messages": count, "s": n_raw},
        {"case": f"ROS1 {topic}: rosbags + deserialize", "messages": count, "s": n_dec},
        {"case": f"ROS1 {topic}: flexid read (decode + field + checks)", "messages": count, "s": n_ours},
    ]


def write_rate(params_path: Path, min_frames: int = 5000) -> dict:
    """Frames/s read + resampled by ingest, and frames/s written by lerobot (episodes repeated to min_frames)."""
    from pipeline.ingestion import items, spill
    from pipeline.lerobot_io import writer
    from pipeline.params import load_params
    from pipeline.stages import simulate

    params = load_params(params_path)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        simulate.run(params, root / "raw", root / "s.json", root / "p")
        section = params.ingest.model_copy(update={"episodes_dir": str(root / "raw")})
        start = time.perf_counter()
        prepared = [items.prepare_item(section, item) for item in items.plan(section)]
        read_s = time.perf_counter() - start
        read_frames = sum(len(e.frame_time_s) for e in prepared)
        repeats = max(1, -(-min_frames // read_frames))
        episodes = prepared * repeats
        features, flagged = spill.build_features([spill.summary_of(e) for e in episodes])
        written = writer.write(
            root / "ds",
            section.repo_id,
            section.fps,
            features,
            spill.episodes_for_writer(episodes, flagged),
            section.task,
            section.robot_type,
            {},
        )
    return {"read_frames": read_frames, "read_s": read_s, **written}


def main(mcap: Path, bag: Path, params_path: Path, repeat: int = 3, out_dir: Path | str = BENCH_DIR) -> dict:
    rows = mcap_rows(mcap, "/joint_states", "position", repeat) + ros1_rows(
        bag, "/arm_right_controller/state", "actual.positions", repeat
    )
    print(
        f"flexid bench ingest (best of {repeat}); ratio = flexid time / plain library time on the same file"
    )
    print(f"{'case':<72}{'messages':>9}{'msgs/s':>11}{'ratio':>8}")
    for group in (rows[:3], rows[3:]):
        base = group[0]["s"]
        for r in group:
            print(f"{r['case']:<72}{r['messages']:>9}{r['messages'] / r['s']:>11,.0f}{r['s'] / base:>8.2f}")
    written = write_rate(params_path)
    print(
        f"read + check + resample: {written['read_frames'] / written['read_s']:,.0f} frames/s "
        f"({written['read_frames']} frames); LeRobot create/add_frame/save_episode/finalize: "
        f"{written['frames'] / written['write_s']:,.0f} frames/s ({written['frames']} frames, {written['episodes']} episodes)"
    )
    for group in (rows[:3], rows[3:]):
        for r in group:
            r["messages_per_s"] = r["messages"] / r["s"]
            r["ratio_to_plain_raw"] = r["s"] / group[0]["s"]
    written["read_frames_per_s"] = written["read_frames"] / written["read_s"]
    written["write_frames_per_s"] = written["frames"] / written["write_s"]
    results = {"mcap": str(mcap), "bag": str(bag), "params": str(params_path), "repeat": repeat}
    path = write_bench("ingest", {**results, "rows": rows, "write": written}, out_dir)
    print(f"wrote {path}")
    return {"rows": rows, "write": written}
