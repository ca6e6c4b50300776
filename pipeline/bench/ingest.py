"""`flexid bench ingest`: ingest's decode and ingest as a whole, against the libraries beside them, as ratios
of CPU seconds measured side by side in one run (medians of interleaved repeats), outputs checked equal.

- MCAP decode (every message of the rig's four topics): mcap-ros2-support's `iter_decoded_messages` loop,
  rosbags' CDR deserialiser over mcap's raw messages, the columnar decoder alone (cdr_mcap.read_columns and
  the fields' arrays: the limit of a vectorised decode), flexid's read (`mcap_file.read_topics`: the
  columnar decoder plus the fields, names, clocks and Stream), and flexid's general path (`columnar=False`,
  what ingest ran before). flexid's two paths give bit-identical streams, and the limit the same arrays.
- ROS 1 decode (a real TIAGo bag): rosbags' raw iteration, with its deserialiser, and flexid's read
  (columnar, then general), bit-identical.
- ingest as a whole: `pipeline.stages.ingest.run` serially in this process on the same raw logs, today's
  path (general decoder, lerobot fed frame by frame) against flexid's, in messages per CPU second; the two
  datasets' files and metrics compared byte for byte.
"""

from __future__ import annotations

import contextlib
import filecmp
import gc
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.params import StreamSpec

RIG_FIELDS = (
    ("/joint_commands", "position", "header"),
    ("/joint_states", "position", "header"),
    ("/joint_states", "effort", "header"),
    ("/strain_gauges", "data", "log"),
    ("/tip_pose", "pose.position", "header"),
)


def _interleaved(
    cases: dict[str, Callable[[], object]], repeat: int, clock: Callable[[], float] = time.thread_time
) -> tuple[dict[str, float], dict]:
    """Median CPU seconds of each case over `repeat` rounds, the cases run in turn within each round (so a
    change of the machine's load falls on all of them); and each case's last result. `clock`: this thread's
    CPU time (the decoders are single-threaded), or the process's where libraries start threads."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    results: dict[str, object] = {}
    for _ in range(repeat):
        for name, case in cases.items():
            gc.collect()  # the garbage of the case before (440k message objects) is not this case's cost
            started = clock()
            results[name] = case()
            times[name].append(clock() - started)
    return {name: float(np.median(t)) for name, t in times.items()}, results


def _same_streams(a: list, b: list) -> bool:
    return all(
        x.names == y.names
        and all(
            (u is None and v is None)
            or (
                u is not None
                and v is not None
                and u.dtype == v.dtype
                and u.shape == v.shape
                and u.tobytes() == v.tobytes()
            )
            for u, v in ((x.time_s, y.time_s), (x.values, y.values), (x.second_clock_s, y.second_clock_s))
        )
        for x, y in zip(a, b, strict=True)
    )


def rig_specs(path: Path) -> list[StreamSpec]:
    return [
        StreamSpec(feature=f"observation.f{i}", file=path.name, format="mcap", topic=t, field=f, time=clock)
        for i, (t, f, clock) in enumerate(RIG_FIELDS)
    ]


def mcap_decode(path: Path, repeat: int) -> dict:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from pipeline.sources import cdr_mcap, mcap_file

    specs = rig_specs(path)
    topics = sorted({s.topic for s in specs})

    def mcap_ros2_loop():
        with open(path, "rb") as handle:
            reader = make_reader(handle, validate_crcs=True, decoder_factories=[DecoderFactory()])
            return sum(1 for _ in reader.iter_decoded_messages(topics=topics, log_time_order=False))

    def rosbags_cdr():
        with open(path, "rb") as handle:
            reader = make_reader(handle, validate_crcs=True)
            store = get_typestore(Stores.EMPTY)
            for schema in reader.get_summary().schemas.values():
                store.register(get_types_from_msg(schema.data.decode(), schema.name))
            count = 0
            for schema, _, message in reader.iter_messages(topics=topics, log_time_order=False):
                store.deserialize_cdr(message.data, schema.name)
                count += 1
            return count

    def columnar_limit():
        with open(path, "rb") as handle:
            summary = make_reader(handle).get_summary()
            decoded, fallback = cdr_mcap.read_columns(handle, summary, topics, path)
        assert not fallback, fallback
        arrays = [decoded[s.topic].values(s.field)[0] for s in specs]
        stamps = [decoded[s.topic].header_time_s() for s in specs if s.time == "header"]
        return sum(len(c.log_time_ns) for c in decoded.values()), arrays, stamps

    cases = {
        "mcap-ros2 iter_decoded_messages": mcap_ros2_loop,
        "rosbags deserialize_cdr over mcap iter_messages": rosbags_cdr,
        "columnar decode alone (the limit)": columnar_limit,
        "flexid read_topics (columnar)": lambda: mcap_file.read_topics(specs, path),
        "flexid read_topics (general, as before)": lambda: mcap_file.read_topics(specs, path, columnar=False),
    }
    cpu_s, out = _interleaved(cases, repeat)
    count, arrays, _ = out["columnar decode alone (the limit)"]
    flexid, general = out["flexid read_topics (columnar)"], out["flexid read_topics (general, as before)"]
    checks = {
        "messages_equal": count
        == out["mcap-ros2 iter_decoded_messages"]
        == out["rosbags deserialize_cdr over mcap iter_messages"],
        "flexid_columnar_equals_general_bit_for_bit": _same_streams(flexid, general),
        "limit_arrays_equal_flexid": all(
            a.tobytes() == s.values.tobytes() for a, s in zip(arrays, flexid, strict=True)
        ),
    }
    limit = cpu_s["columnar decode alone (the limit)"]
    rows = [
        {
            "case": name,
            "messages": count,
            "cpu_s": s,
            "messages_per_cpu_s": count / s,
            "ratio_to_limit": s / limit,
        }
        for name, s in cpu_s.items()
    ]
    loop = cpu_s["mcap-ros2 iter_decoded_messages"]
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "topics": topics,
        "rows": rows,
        "flexid_over_limit": cpu_s["flexid read_topics (columnar)"] / limit,
        "flexid_speedup_over_mcap_ros2_loop": loop / cpu_s["flexid read_topics (columnar)"],
        "flexid_speedup_over_its_general_path": cpu_s["flexid read_topics (general, as before)"]
        / cpu_s["flexid read_topics (columnar)"],
        "checks": checks,
    }


def ros1_rows(path: Path, topic: str, field: str, repeat: int, general: bool = False) -> list[dict]:
    """rosbags' raw iteration, with its deserialiser, and flexid's read (and, with `general`, flexid's
    general path): one row each, median CPU seconds of interleaved repeats in `s`."""
    from rosbags.highlevel import AnyReader

    from pipeline.sources import ros

    def plain_raw():
        with AnyReader([path]) as reader:
            return sum(1 for _ in reader.messages())

    def plain_decoded():
        with AnyReader([path]) as reader:
            return sum(1 for c, _, raw in reader.messages() if reader.deserialize(raw, c.msgtype) is not None)

    spec = StreamSpec(feature="observation.state", file=path.name, format="ros", topic=topic, field=field)
    cases = {
        f"ROS1 {topic}: rosbags AnyReader.messages (raw)": plain_raw,
        f"ROS1 {topic}: rosbags + deserialize": plain_decoded,
        f"ROS1 {topic}: flexid read (columnar)": lambda: ros.read(spec, path),
    }
    if general:
        cases[f"ROS1 {topic}: flexid read (general, as before)"] = lambda: ros.read(
            spec, path, columnar=False
        )
    cpu_s, out = _interleaved(cases, repeat)
    count = out[f"ROS1 {topic}: rosbags AnyReader.messages (raw)"]
    rows = [
        {"case": name, "messages": count, "s": s, "messages_per_cpu_s": count / s}
        for name, s in cpu_s.items()
    ]
    if general:
        same = _same_streams(
            out[f"ROS1 {topic}: flexid read (columnar)"],
            out[f"ROS1 {topic}: flexid read (general, as before)"],
        )
        rows[-1]["equals_columnar_bit_for_bit"] = same
    return rows


@contextlib.contextmanager
def _path(today: bool) -> Iterator[None]:
    """Ingest as it ran before the columnar decoder and the whole-episode write (`today`), or as it runs."""
    from pipeline.lerobot_io import writer
    from pipeline.sources import mcap_file, ros

    saved = mcap_file.COLUMNAR, ros.COLUMNAR, writer.WHOLE_EPISODES
    mcap_file.COLUMNAR = ros.COLUMNAR = writer.WHOLE_EPISODES = not today
    try:
        yield
    finally:
        mcap_file.COLUMNAR, ros.COLUMNAR, writer.WHOLE_EPISODES = saved


def _same_tree(a: Path, b: Path) -> bool:
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return files_a == files_b and all(filecmp.cmp(a / f, b / f, shallow=False) for f in files_a)


def ingest_whole(params_path: Path, repeat: int) -> dict:
    from mcap.reader import make_reader

    from pipeline.params import load_params
    from pipeline.stages import ingest

    params = load_params(params_path)
    folder = Path(params.ingest.episodes_dir)
    messages = 0
    for log in sorted(folder.glob("*/*.mcap")):
        with open(log, "rb") as handle:
            messages += make_reader(handle).get_summary().statistics.message_count
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)

        def run(name: str, today: bool) -> Callable[[], Path]:
            def once() -> Path:
                out = root / name
                shutil.rmtree(out, ignore_errors=True)
                out.mkdir()
                with _path(today):
                    ingest.run(params, out / "dataset", out / "ingest.json")
                return out

            return once

        cases = {
            "today (general decode, add_frame per frame)": run("today", True),
            "flexid": run("now", False),
        }
        # lerobot's, datasets' and pyarrow's imports and first calls, for both; then the process's CPU time
        # (pyarrow writes with threads of its own)
        _interleaved(cases, 1, time.process_time)
        cpu_s, _ = _interleaved(cases, repeat, time.process_time)
        same = _same_tree(root / "today", root / "now")
    today, now = cpu_s["today (general decode, add_frame per frame)"], cpu_s["flexid"]
    return {
        "params": str(params_path),
        "episodes_dir": str(folder),
        "mcap_messages": messages,
        "cpu_s": cpu_s,
        "messages_per_cpu_s": {name: messages / s for name, s in cpu_s.items()},
        "speedup": today / now,
        "checks": {"datasets_and_metrics_byte_identical": same},
    }


def _print_decode(decode: dict) -> None:
    print(f"MCAP {decode['file']} ({decode['bytes'] / 1e6:.1f} MB, topics {', '.join(decode['topics'])})")
    print(f"  {'case':<52}{'messages':>9}{'msgs/CPU-s':>12}{'ratio':>8}")
    for r in decode["rows"]:
        print(
            f"  {r['case']:<52}{r['messages']:>9}{r['messages_per_cpu_s']:>12,.0f}{r['ratio_to_limit']:>8.2f}"
        )
    print(
        f"  flexid / limit {decode['flexid_over_limit']:.2f} (target <= 2); flexid is "
        f"{decode['flexid_speedup_over_mcap_ros2_loop']:.1f}x the mcap-ros2 loop; checks {decode['checks']}"
    )


def long_log_decode(size_mb: float, repeat: int) -> dict:
    """The decode rows on a synthetic rig log of about `size_mb` (pipeline/bench/scale_ingest.py's writer:
    the rig's four topics and rates, uncompressed 1 MiB chunks), written to a temporary folder."""
    from pipeline.bench.scale_ingest import write_long_log

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig.mcap"
        made = write_long_log(path, target_bytes=int(size_mb * 1e6))
        decode = mcap_decode(path, repeat)
    return {**decode, "file": f"synthetic {made['bytes'] / 1e6:.1f} MB log, {made['duration_s']:.0f} s"}


def lerobot_write(params_path: Path, repeat: int) -> dict:
    """The write alone (pipeline.lerobot_io.writer.write on the params' prepared episodes, held in memory):
    lerobot fed frame by frame through add_frame against whole episodes, CPU s per episode, files compared."""
    from pipeline.ingestion import items, spill
    from pipeline.lerobot_io import writer
    from pipeline.params import load_params

    section = load_params(params_path).ingest
    prepared = [items.prepare_item(section, item) for item in items.plan(section)]
    features, flagged = spill.build_features([spill.summary_of(e) for e in prepared])
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)

        def run(name: str, whole: bool) -> Callable[[], dict]:
            def once() -> dict:
                shutil.rmtree(root / name, ignore_errors=True)
                episodes = spill.episodes_for_writer(prepared, flagged)
                return writer.write(
                    root / name, section.repo_id, section.fps, features, episodes, section.task,
                    section.robot_type, {}, whole_episodes=whole,
                )  # fmt: skip

            return once

        cases = {"add_frame per frame (before)": run("frames", False), "whole episodes": run("whole", True)}
        _interleaved(cases, 1, time.process_time)
        cpu_s, out = _interleaved(cases, repeat, time.process_time)
        same = _same_tree(root / "frames", root / "whole")
    episodes = out["whole episodes"]["episodes"]
    return {
        "episodes": episodes,
        "frames": out["whole episodes"]["frames"],
        "cpu_s": cpu_s,
        "cpu_s_per_episode": {name: s / episodes for name, s in cpu_s.items()},
        "speedup": cpu_s["add_frame per frame (before)"] / cpu_s["whole episodes"],
        "checks": {"datasets_byte_identical": same},
    }


def main(
    mcap: Path,
    bag: Path,
    params_path: Path,
    repeat: int = 5,
    long_mb: float = 0.0,
    out_dir: Path | str = BENCH_DIR,
) -> dict:
    decode = mcap_decode(mcap, repeat)
    print(f"flexid bench ingest: median CPU s of {repeat} interleaved repeats; ratio = case / columnar limit")
    _print_decode(decode)
    long = long_log_decode(long_mb, max(1, repeat // 2)) if long_mb > 0 else None
    if long is not None:
        _print_decode(long)
    ros1 = ros1_rows(bag, "/arm_right_controller/state", "actual.positions", repeat, general=True)
    print(f"ROS 1 {bag}")
    for r in ros1:
        print(f"  {r['case']:<72}{r['messages']:>7}{r['messages_per_cpu_s']:>12,.0f}")
    whole = ingest_whole(params_path, max(1, repeat // 2))
    print(
        f"ingest as a whole ({whole['params']}: {whole['mcap_messages']} MCAP messages), CPU s in this process:"
    )
    for name, s in whole["cpu_s"].items():
        print(f"  {name:<52}{s:>8.2f} s{whole['messages_per_cpu_s'][name]:>12,.0f} msgs/CPU-s")
    print(f"  speedup {whole['speedup']:.2f}x (target >= 1.8x); checks {whole['checks']}")
    write = lerobot_write(params_path, max(1, repeat // 2))
    print(f"lerobot write alone ({write['episodes']} episodes, {write['frames']} frames), CPU s per episode:")
    for name, s in write["cpu_s_per_episode"].items():
        print(f"  {name:<52}{s:>8.3f} s")
    print(f"  speedup {write['speedup']:.2f}x; checks {write['checks']}")
    results = {"repeat": repeat, "mcap_decode": decode, "ros1_decode": ros1, "ingest": whole, "write": write}
    if long is not None:
        results["mcap_decode_long_log"] = long
    path = write_bench("ingest", results, out_dir)
    print(f"wrote {path}")
    return results
