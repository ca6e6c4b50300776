"""Raw logs in the formats a real rig produces, so that `ingest` reads a simulated run exactly as it reads a
recorded one:

- `rig.mcap`: ROS 2 messages (CDR) in a bare MCAP file, written with mcap-ros2-support, schemas taken from
  rosbags' ROS 2 Humble typestore: `/joint_commands` and `/joint_states` (sensor_msgs/msg/JointState,
  positions in rad, efforts in N·m), `/strain_gauges` (std_msgs/msg/Float64MultiArray, bridge volts, one
  value per gauge in the order of the `flexid.rig` metadata record) and `/tip_pose`
  (geometry_msgs/msg/PoseStamped, stamped on the tracker's clock);
- `tracker.csv`: an OptiTrack Motive CSV export (format 1.23) of the tip rigid body, with blank cells where
  the marker was occluded;
- `ground_truth.json` and `ground_truth.npz`: the true delays, clock offset, parameters and signals. Only
  tests and reports read these; ingest never does.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as dt
import io
import json
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: `flexid --help` builds bench's parsers, which name these topics
    from pipeline.sim.sensors import RigStreams, TrackerStream

TOPIC_COMMANDS = "/joint_commands"
TOPIC_JOINT_STATES = "/joint_states"
TOPIC_STRAIN = "/strain_gauges"
TOPIC_TIP_POSE = "/tip_pose"
TRACKER_RIGID_BODY = "tip"


def _stamp(seconds: float) -> dict:
    ns = round(seconds * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _msgdefs() -> dict[str, str]:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    names = ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray", "geometry_msgs/msg/PoseStamped")
    return {name: store.generate_msgdef(name, ros_version=2)[0] for name in names}


@contextlib.contextmanager
def _opened(target: Path | IO, mode: str) -> Iterator[IO]:
    """`target` itself when it is an open file (an in-memory buffer of a Ray task, say), else the file opened."""
    if isinstance(target, str | Path):
        with open(target, mode, **({} if "b" in mode else {"newline": ""})) as handle:
            yield handle
    else:
        yield target


def write_mcap(
    path: Path | IO[bytes], streams: RigStreams, start_time_unix_s: float, metadata: dict[str, str]
) -> int:
    """Write the rig's streams as one MCAP file (a path, or an open binary file), messages in log-time
    order. Returns the message count."""
    from mcap_ros2.writer import Writer

    joint_names = list(streams.command.names)
    records: list[tuple[float, int, str, dict, float]] = []  # (log time, tie-break, topic, message, stamp)

    def header(stamp_s: float, frame_id: str = "") -> dict:
        return {"stamp": _stamp(stamp_s), "frame_id": frame_id}

    for t, q in zip(streams.command.time_s, streams.command.values, strict=True):
        message = {
            "header": header(start_time_unix_s + t),
            "name": joint_names,
            "position": q.tolist(),
            "velocity": [],
            "effort": [],
        }
        records.append((t, 0, TOPIC_COMMANDS, message, t))
    for t, q, tau in zip(
        streams.encoders.time_s, streams.encoders.values, streams.effort.values, strict=True
    ):
        message = {
            "header": header(start_time_unix_s + t),
            "name": joint_names,
            "position": q.tolist(),
            "velocity": [],
            "effort": tau.tolist(),
        }
        records.append((t, 1, TOPIC_JOINT_STATES, message, t))
    n_gauges = len(streams.strain_bridge.names)
    layout = {"dim": [{"label": "gauge", "size": n_gauges, "stride": n_gauges}], "data_offset": 0}
    for t, volts in zip(streams.strain_bridge.time_s, streams.strain_bridge.values, strict=True):
        records.append((t, 2, TOPIC_STRAIN, {"layout": layout, "data": volts.tolist()}, t))
    tracker = streams.tracker
    for k in np.flatnonzero(tracker.valid):
        p, quat = tracker.position_m[k], tracker.quaternion_xyzw[k]
        message = {
            "header": header(start_time_unix_s + tracker.tracker_time_s[k], "mocap"),
            "pose": {
                "position": {"x": p[0], "y": p[1], "z": p[2]},
                "orientation": {"x": quat[0], "y": quat[1], "z": quat[2], "w": quat[3]},
            },
        }
        records.append((tracker.rig_time_s[k], 3, TOPIC_TIP_POSE, message, tracker.rig_time_s[k]))
    records.sort(key=lambda r: (r[0], r[1]))

    defs = _msgdefs()
    with _opened(path, "wb") as handle:
        writer = Writer(handle)
        schemas = {
            TOPIC_COMMANDS: writer.register_msgdef(
                "sensor_msgs/msg/JointState", defs["sensor_msgs/msg/JointState"]
            ),
            TOPIC_STRAIN: writer.register_msgdef(
                "std_msgs/msg/Float64MultiArray", defs["std_msgs/msg/Float64MultiArray"]
            ),
            TOPIC_TIP_POSE: writer.register_msgdef(
                "geometry_msgs/msg/PoseStamped", defs["geometry_msgs/msg/PoseStamped"]
            ),
        }
        schemas[TOPIC_JOINT_STATES] = schemas[TOPIC_COMMANDS]
        writer.add_metadata("flexid.rig", metadata)
        sequence: dict[str, int] = {}
        for log_time, _, topic, message, _ in records:
            ns = round((start_time_unix_s + log_time) * 1e9)
            sequence[topic] = sequence.get(topic, 0) + 1
            writer.write_message(
                topic, schemas[topic], message, log_time=ns, publish_time=ns, sequence=sequence[topic]
            )
        writer.finish()
    return len(records)


def _motive_time(unix_s: float) -> str:
    """Motive's 'Capture Start Time' format, e.g. '2026-01-01 12.00.00.000 PM'."""
    moment = dt.datetime.fromtimestamp(unix_s, tz=dt.UTC)
    return (
        moment.strftime("%Y-%m-%d %I.%M.%S.") + f"{moment.microsecond // 1000:03d} " + moment.strftime("%p")
    )


def _cell(value: float) -> str:
    return "" if not np.isfinite(value) else f"{value:.6f}"


def write_motive_csv(
    path: Path | IO[str], tracker: TrackerStream, rate_hz: float, take_name: str, start_time_unix_s: float
) -> None:
    """An OptiTrack Motive CSV export (format version 1.23) of one rigid body, metres, quaternions, to a path
    or an open text file (opened with newline="", as the csv module wants).

    Time (Seconds) is the tracker's clock from its time zero, which its own wall clock calls
    `start_time_unix_s` (the Capture Start Time). The tracker runs ahead of the rig, so the rig's episode
    starts at tracker time = offset.
    """
    n = len(tracker.frame)
    metadata = [
        "Format Version",
        "1.23",
        "Take Name",
        take_name,
        "Take Notes",
        "",
        "Capture Frame Rate",
        f"{rate_hz:.6f}",
        "Export Frame Rate",
        f"{rate_hz:.6f}",
        "Capture Start Time",
        _motive_time(start_time_unix_s),
        "Total Frames in Take",
        str(n),
        "Total Exported Frames",
        str(n),
        "Rotation Type",
        "Quaternion",
        "Length Units",
        "Meters",
        "Coordinate Space",
        "Global",
    ]
    quantities = ["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]
    body_id = "1"
    with _opened(path, "w") as handle:
        out = csv.writer(handle, lineterminator="\r\n")
        out.writerow(metadata)
        out.writerow([])
        out.writerow(["", "Type"] + ["Rigid Body"] * 8)
        out.writerow(["", "Name"] + [TRACKER_RIGID_BODY] * 8)
        out.writerow(["", "ID"] + [body_id] * 8)
        out.writerow(["", "", *quantities])
        out.writerow(["Frame", "Time (Seconds)", "X", "Y", "Z", "W", "X", "Y", "Z", ""])
        for k in range(n):
            q, p = tracker.quaternion_xyzw[k], tracker.position_m[k]
            values = [*q, *p, tracker.marker_error_m[k]]
            out.writerow(
                [str(int(tracker.frame[k])), f"{tracker.tracker_time_s[k]:.6f}", *(_cell(v) for v in values)]
            )


def ground_truth_files(summary: dict, signals: dict[str, np.ndarray]) -> dict[str, bytes]:
    """The ground truth's two files, as their bytes: ground_truth.json (the summary) and ground_truth.npz."""
    arrays = io.BytesIO()
    np.savez_compressed(arrays, **signals)
    return {
        "ground_truth.json": (json.dumps(summary, indent=2) + "\n").encode(),
        "ground_truth.npz": arrays.getvalue(),
    }


def write_ground_truth(directory: Path, summary: dict, signals: dict[str, np.ndarray]) -> None:
    for name, content in ground_truth_files(summary, signals).items():
        (directory / name).write_bytes(content)
