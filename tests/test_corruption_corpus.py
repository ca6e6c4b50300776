"""A corruption corpus, generated at test time from the real recordings in ../shared/data/real and from the
simulated rig (nothing binary is committed): every class of damage of issue 11, for every format where the
class can occur. Each case is either refused (IngestError naming the file, and the stream where one is at
fault; nothing written, no temporary folder left) or accepted with its stated warning in the metrics and
data identical to a clean input's (pipeline.sources.checks documents which class does what).

`CASES` lists them; `test_corpus_counts` pins how many there are per format (the numbers in the note).
"""

from __future__ import annotations

import json
import re
import shutil
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import IngestError
from pipeline.stages import ingest, simulate
from tests.cli_helpers import run_stage
from tests.ingest_helpers import ingest_params, real

pytestmark = pytest.mark.slow

# --- sources ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_raw(tmp_path_factory, smoke_params) -> Path:
    """One simulated circle episode (rig.mcap + tracker.csv), as the smoke rig writes it."""
    root = tmp_path_factory.mktemp("corpus_sim")
    sim = smoke_params.simulate
    params = smoke_params.model_copy(
        update={
            "simulate": sim.model_copy(update={"excitation": sim.excitation.model_copy(update={"count": 0})})
        }
    )
    simulate.run(params, root / "raw", root / "m.json", root / "p")
    return root / "raw" / "circle_00"


def _kuka() -> tuple[np.ndarray, np.ndarray]:
    """The real KUKA KR300's link-side encoder angles (deg) of axes 1–3 and their time (s), first 4 s."""
    import scipy.io

    mat = scipy.io.loadmat(
        str(real("kuka_kr300", "recorded_FF_A_08ms.mat")), squeeze_me=True, struct_as_record=False
    )
    rec = mat["rec"]
    n = 1000
    return np.asarray(rec.time_cont, dtype=float)[:n], np.asarray(rec.act_pos_se_deg, dtype=float)[:3, :n].T


def _csv_text(t: np.ndarray, q: np.ndarray) -> str:
    rows = [f"{ti:.3f},{a:.6f},{b:.6f},{c:.6f}" for ti, (a, b, c) in zip(t, q, strict=True)]
    return "t,q1,q2,q3\n" + "\n".join(rows) + "\n"


def _mat_bytes(tmp: Path, t: np.ndarray, q: np.ndarray) -> Path:
    import scipy.io

    path = tmp / "log.mat"
    scipy.io.savemat(str(path), {"rec": {"time": t, "q_deg": q}})
    return path


# --- ROS 1: patch the real TIAGo bag in place (ROS 1 bags carry no checksum) ----------------------------------


def _tiago_offsets() -> tuple[bytes, list[int], list[int], list[np.ndarray]]:
    """The bag's bytes, and for each message the file offset of its header stamp and of actual.positions."""
    from rosbags.highlevel import AnyReader

    path = real("ros1_tiago", "arm_jointstate.bag")
    data = path.read_bytes()
    stamps, positions, values = [], [], []
    with AnyReader([path]) as reader:
        for connection, _, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            at = data.find(raw)
            assert at > 0, "the bag's chunks are not compressed: messages are found byte for byte"
            actual = np.asarray(message.actual.positions, dtype="<f8")
            inner = raw.find(actual.tobytes())
            stamps.append(at + 4)  # header: seq (uint32), stamp.sec (uint32), stamp.nsec (uint32)
            positions.append(at + inner)
            values.append(actual)
    return data, stamps, positions, values


def _patched(data: bytes, patches: list[tuple[int, bytes]]) -> bytes:
    out = bytearray(data)
    for offset, new in patches:
        out[offset : offset + len(new)] = new
    return bytes(out)


# --- MCAP: rewrite the simulated log with mcap's writer, changing chosen messages -------------------------------


def _rewrite_mcap(
    source: Path, target: Path, change: Callable[[str, int, int, bytes], tuple[int, bytes] | None]
):
    """Copy every record of an MCAP file; `change(topic, index, log_time_ns, data)` returns a new
    (log_time_ns, data), or None to drop the message."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(source, "rb") as handle, open(target, "wb") as out:
        reader = make_reader(handle)
        summary = reader.get_summary()
        writer = Writer(out)
        writer.start(profile="ros2", library="flexid corruption corpus")
        schema_ids = {
            sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        channel_ids = {
            cid: writer.register_channel(
                c.topic, c.message_encoding, schema_ids[c.schema_id], dict(c.metadata)
            )
            for cid, c in summary.channels.items()
        }
        counters: dict[str, int] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            index = counters.get(channel.topic, 0)
            counters[channel.topic] = index + 1
            changed = change(channel.topic, index, message.log_time, message.data)
            if changed is None:
                continue
            log_time, data = changed
            writer.add_message(
                channel_ids[channel.id], log_time, data, message.publish_time, message.sequence
            )
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        writer.finish()


def _cdr_position(data: bytes, index: int = 0) -> int:
    """Byte offset of position[index] in a CDR-encoded sensor_msgs/JointState (XCDR1: each primitive aligned
    to its size, counted from the body after the 4-byte encapsulation header)."""

    def align(pos: int, size: int) -> int:
        return (pos + size - 1) // size * size

    body = 4
    pos = 8  # header.stamp: int32 sec, uint32 nanosec
    (length,) = struct.unpack_from("<I", data, body + pos)
    pos += 4 + length  # header.frame_id
    pos = align(pos, 4)
    (count,) = struct.unpack_from("<I", data, body + pos)
    pos += 4
    for _ in range(count):  # name[]
        pos = align(pos, 4)
        (length,) = struct.unpack_from("<I", data, body + pos)
        pos += 4 + length
    pos = align(pos, 4) + 4  # position[]'s length
    return body + align(pos, 8) + 8 * index


def _set_double(data: bytes, offset: int, value: float) -> bytes:
    return data[:offset] + struct.pack("<d", value) + data[offset + 8 :]


# --- LeRobot: rewrite the real SO-101 dataset's data parquet ------------------------------------------------------


def _so101_copy(tmp: Path, change: Callable[[dict[str, list]], dict[str, list]]) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp / "so101"
    shutil.copytree(real("lerobot_v30_so101"), root)
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    columns = change({name: table.column(name).to_pylist() for name in table.column_names})
    pq.write_table(pa.Table.from_pydict(columns, schema=table.schema), path)
    return root


# --- the cases -------------------------------------------------------------------------------------------


@dataclass
class Case:
    format: str  # for issue 25's variants (CASES_25): "<class>: <format>"
    name: str
    build: Callable  # (tmp, sim_raw) -> (episode files {name: bytes | Path}, streams, section)
    expect: str  # a regex: the IngestError's message, or (with warn=True) a warning in the metrics
    warn: bool = False
    clean: Callable | None = None  # warn cases: the clean input whose data must come out identical


KUKA_CSV = {
    "feature": "action",
    "file": "log.csv",
    "format": "csv",
    "time": "t",
    "columns": ["q1", "q2", "q3"],
    "unit": "deg",
}
KUKA_MAT = {
    "feature": "action",
    "file": "log.mat",
    "format": "mat",
    "time": "rec.time",
    "field": "rec.q_deg",
    "unit": "deg",
}
TIAGO = {
    "feature": "action",
    "file": "arm.bag",
    "format": "ros",
    "topic": "/arm_right_controller/state",
    "field": "actual.positions",
    "unit": "rad",
}
MOTIVE = {
    "feature": "observation.tip_position",
    "file": "take.csv",
    "format": "motive_csv",
    "rigid_body": "tip",
    "field": "position",
    "names": ["x", "y", "z"],
}
MCAP = {
    "feature": "action",
    "file": "rig.mcap",
    "format": "mcap",
    "topic": "/joint_states",
    "field": "position",
    "unit": "rad",
}
SO101 = {"feature": "action", "format": "lerobot", "field": "action", "unit": "deg"}


def _csv(mutate, spec=None, section=None):
    def build(tmp, sim):
        t, q = _kuka()
        text = mutate(t.copy(), q.copy())
        return (
            {"log.csv": text.encode() if isinstance(text, str) else text},
            [spec or KUKA_CSV],
            section or {},
        )

    return build


def _csv_rows(edit):
    """Edit the CSV's text rows (index 0 is the header)."""

    def mutate(t, q):
        lines = _csv_text(t, q).splitlines(keepends=True)
        return "".join(edit(lines))

    return _csv(mutate)


def _mat(mutate, spec=None):
    def build(tmp, sim):
        t, q = _kuka()
        t, q = mutate(t, q)
        return {"log.mat": _mat_bytes(tmp, t, q).read_bytes()}, [spec or KUKA_MAT], {}

    return build


def _with(a: np.ndarray, index, value) -> np.ndarray:
    a = a.copy()
    a[index] = value
    return a


def _jump(t: np.ndarray, at: int, by: float) -> np.ndarray:
    t = t.copy()
    t[at:] += by
    return t


def _motive(edit, spec=None, section=None):
    def build(tmp, sim):
        lines = (sim / "tracker.csv").read_text().splitlines(keepends=True)
        return {"take.csv": "".join(edit(lines)).encode()}, [spec or MOTIVE], section or {}

    return build


def _motive_header(key: str, value: str):
    def edit(lines):
        cells = lines[0].rstrip("\r\n").split(",")
        cells[cells.index(key) + 1] = value
        return [",".join(cells) + "\n", *lines[1:]]

    return edit


def _motive_cell(row: int, column: int, value: str | Callable[[str], str]):
    def edit(lines):
        cells = lines[7 + row].rstrip("\r\n").split(",")
        cells[column] = value(cells[column]) if callable(value) else value
        return [*lines[: 7 + row], ",".join(cells) + "\n", *lines[8 + row :]]

    return edit


def _motive_time(shift_from: int, by_s: float, frames_too: bool):
    def edit(lines):
        out = lines[:7]
        rate = 120.0
        for k, line in enumerate(lines[7:]):
            cells = line.rstrip("\r\n").split(",")
            if k >= shift_from:
                cells[1] = f"{float(cells[1]) + by_s:.6f}"
                if frames_too:
                    cells[0] = str(int(cells[0]) + round(by_s * rate))
            out.append(",".join(cells) + "\n")
        return out

    return edit


def _tiago(patch, spec=None):
    def build(tmp, sim):
        data, stamps, positions, values = _tiago_offsets()
        return {"arm.bag": _patched(data, patch(stamps, positions, values))}, [spec or TIAGO], {}

    return build


def _flip_bit(value: float, bit: int) -> bytes:
    (word,) = struct.unpack("<Q", struct.pack("<d", value))
    return struct.pack("<Q", word ^ (1 << bit))


def _mcap(change, spec=None, section=None):
    def build(tmp, sim):
        target = tmp / "rig.mcap.new"
        _rewrite_mcap(sim / "rig.mcap", target, change)
        return {"rig.mcap": target.read_bytes()}, [spec or MCAP], section or {}

    return build


def _on(topic: str, index: int | None, fn):
    """An MCAP change applied to one message (index) or every message (None) of a topic."""

    def change(t, i, log_ns, data):
        if t == topic and (index is None or i == index):
            return fn(i, log_ns, data)
        return log_ns, data

    return change


def _so101(change, spec=None, section=None):
    def build(tmp, sim):
        root = _so101_copy(tmp, change)
        specs = [{**(spec or SO101), "file": str(root)}]
        return {}, specs, {"fps": 30, **(section or {})}

    return build


def _so101_set(column: str, row: int, fn):
    def change(columns):
        values = [list(v) if isinstance(v, list) else v for v in columns[column]]
        values[row] = fn(values[row])
        return {**columns, column: values}

    return change


def _so101_shift_episode_0(start: int, by_s: float):
    def change(columns):
        stamps = [
            t + by_s if e == 0 and f >= start else t
            for t, e, f in zip(
                columns["timestamp"], columns["episode_index"], columns["frame_index"], strict=True
            )
        ]
        return {**columns, "timestamp": stamps}

    return change


def _truncate(name: str, build, fraction: float):
    def wrapped(tmp, sim):
        files, streams, section = build(tmp, sim)
        data = files[name] if isinstance(files[name], bytes) else Path(files[name]).read_bytes()
        return {**files, name: data[: int(len(data) * fraction)]}, streams, section

    return wrapped


_clean_csv = _csv(lambda t, q: _csv_text(t, q))
_clean_mat = _mat(lambda t, q: (t, q))
_clean_motive = _motive(lambda lines: lines)
_clean_tiago = _tiago(lambda s, p, v: [])
_clean_mcap = _mcap(lambda t, i, log_ns, data: (log_ns, data))
_clean_so101 = _so101(lambda columns: columns)
F = r"episodes/run/"  # every refusal names the file (its path), and the stream where one is at fault

CASES = [
    # CSV: a real KUKA KR300 log (link-side encoders, degrees) written as a DAQ would
    Case(
        "csv",
        "beyond float32",
        _csv(
            lambda t, q: _csv_text(t, _with(q, (48, 0), 1e39)),
            spec={**KUKA_CSV, "feature": "observation.torque", "unit": "N·m"},
        ),
        F
        + r"log\.csv \[q1,q2,q3\] \(observation\.torque\): sample 48 .*channel q1: 1e\+39 is beyond float32",
    ),
    Case(
        "csv",
        "1e300",
        _csv_rows(lambda ls: [*ls[:50], ls[50].replace(ls[50].split(",")[2], "1e300", 1), *ls[51:]]),
        F + r"log\.csv \[q1,q2,q3\].*values up to 1\.745e\+298 are not plausible in rad",
    ),
    Case(
        "csv",
        "NaN cell",
        _csv_rows(lambda ls: [*ls[:9], ls[9].replace(ls[9].split(",")[1], "nan", 1), *ls[10:]]),
        F + r"log\.csv \[q1,q2,q3\]: 1 sample\(s\) with NaN",
    ),
    Case(
        "csv",
        "forward clock jump (one clock)",
        _csv(lambda t, q: _csv_text(_jump(t, 500, 20000.0), q)),
        F + r"log\.csv \[q1,q2,q3\] \(action\): time jumps forward by 20000 s at sample 500",
    ),
    Case(
        "csv",
        "time backwards",
        _csv_rows(lambda ls: [*ls[:30], ls[31], ls[30], *ls[32:]]),
        F + r"log\.csv \[q1,q2,q3\]: time goes backwards at sample 30",
    ),
    Case(
        "csv",
        "time in ms declared as s",
        _csv(lambda t, q: _csv_text(t * 1000, q)),
        F + r"log\.csv.*: 0\.25 samples per second against 100 frames per second.*time_scale: 0\.001",
    ),
    Case(
        "csv",
        "time in s scaled as ms",
        _csv(lambda t, q: _csv_text(t, q), spec={**KUKA_CSV, "time_scale": 0.001}),
        F + r"log\.csv.*2\.5e\+05 samples per second is faster than any logger",
    ),
    Case(
        "csv",
        "degrees declared as radians",
        _csv(lambda t, q: _csv_text(t, q), spec={**KUKA_CSV, "unit": "rad"}),
        r"action \(.*log\.csv\): angles up to 34\.1 rad \(5\.4 turns\): if these are degrees",
        warn=True,
    ),
    Case(
        "csv",
        "radians declared as degrees",
        _csv(lambda t, q: _csv_text(t, np.radians(q) / 10)),
        r"action \(.*log\.csv\): declared in degrees but never beyond ±0\.0\d+°: if these are radians",
        warn=True,
    ),
    Case(
        "csv",
        "unit 1 (not declared)",
        _csv(
            lambda t, q: _csv_text(t, np.radians(q)), spec={k: v for k, v in KUKA_CSV.items() if k != "unit"}
        ),
        r"action \(.*log\.csv\): no unit declared \(unit '1'\)",
        warn=True,
        clean=_csv(lambda t, q: _csv_text(t, np.radians(q)), spec={**KUKA_CSV, "unit": "rad"}),
    ),
    Case(
        "csv",
        "a unit that contradicts the feature",
        _csv(lambda t, q: _csv_text(t, q), spec={**KUKA_CSV, "feature": "observation.tip_position"}),
        F + r"log\.csv \(observation\.tip_position\): observation\.tip_position holds m, but the "
        r"declared unit 'deg' is rad",  # from the declaration, before the file is read
    ),
    Case(
        "csv",
        "a flipped byte: one sample off",
        _csv(lambda t, q: _csv_text(t, _with(q, (400, 1), q[400, 1] + 125.5))),
        F + r"log\.csv \[q1,q2,q3\] \(action\): sample 400 .*channel q2 jumps by \+2\.19",
    ),
    Case(
        "csv",
        "cut inside the last row",
        _csv(lambda t, q: _csv_text(t, q)[:-4]),
        F
        + r"log\.csv: row 1001 \(the last\), column 'q3': '-?\d+\.\d{3}' has 3 decimal\(s\) where every row "
        r"above has 6: the file was cut inside its last row",
    ),
    Case(
        "csv",
        "cut inside a cell, then a newline",
        _csv(lambda t, q: _csv_text(t, q)[: len(_csv_text(t, q)) // 2].rsplit(",", 1)[0] + ",-0.\n"),
        F + r"log\.csv: row \d+ has \d cells, the header 4 \(truncated file\?\)",
    ),
    Case(
        "csv",
        "1_000 in a cell",
        _csv_rows(lambda ls: [*ls[:5], "0.016,1_000,0,0\n", *ls[6:]]),
        F + r"log\.csv: row 6, column 'q1': '1_000' is not a number",
    ),
    Case(
        "csv", "zero rows", _csv(lambda t, q: "t,q1,q2,q3\n"), F + r"log\.csv: no data rows under the header"
    ),
    # .mat: the same KUKA samples saved with scipy (MATLAB v5)
    Case(
        "mat",
        "beyond float32",
        _mat(lambda t, q: (t, _with(q, (100, 0), 1e39))),
        F + r"log\.mat \[rec\.q_deg\].*not plausible in rad",
    ),
    Case(
        "mat",
        "NaN",
        _mat(lambda t, q: (t, _with(q, (100, 2), np.nan))),
        F + r"log\.mat \[rec\.q_deg\]: 1 sample\(s\) with NaN",
    ),
    Case(
        "mat",
        "forward clock jump (one clock)",
        _mat(lambda t, q: (_jump(t, 700, 20000.0), q)),
        F + r"log\.mat \[rec\.q_deg\] \(action\): time jumps forward by 20000 s at sample 700",
    ),
    Case(
        "mat",
        "time backwards",
        _mat(lambda t, q: (_with(t, 10, t[8]), q)),
        F + r"log\.mat \[rec\.q_deg\]: time goes backwards at sample 10",
    ),
    Case(
        "mat",
        "time in ms declared as s",
        _mat(lambda t, q: (t * 1000, q)),
        F + r"log\.mat.*: 0\.25 samples per second against 100 frames per second.*time_scale: 0\.001",
    ),
    Case(
        "mat",
        "degrees declared as radians",
        _mat(lambda t, q: (t, q), spec={**KUKA_MAT, "unit": "rad"}),
        r"action \(.*log\.mat\): angles up to 34\.1 rad \(5\.4 turns\)",
        warn=True,
    ),
    Case(
        "mat",
        "a flipped byte: one sample off",
        _mat(lambda t, q: (t, _with(q, (300, 0), q[300, 0] - 125.5))),
        F + r"log\.mat \[rec\.q_deg\] \(action\): sample 300 .*jumps by -2\.19",
    ),
    Case(
        "mat",
        "truncated",
        _truncate("log.mat", _mat(lambda t, q: (t, q)), 0.6),
        F + r"log\.mat: not a readable MATLAB file \(truncated or corrupt\?\)",
    ),
    Case(
        "mat",
        "zero rows",
        _mat(lambda t, q: (t[:0], q[:0])),
        F + r"log\.mat \[rec\.q_deg\]: no samples \(empty stream\)",
    ),
    # Motive CSV: the simulated rig's tracker export (format 1.23, 120 Hz, metres)
    Case(
        "motive_csv",
        "beyond float32",
        _motive(_motive_cell(40, 6, "1e39")),
        F + r"take\.csv \[tip\.position\].*not plausible in m",
    ),
    Case(
        "motive_csv",
        "NaN cell",
        _motive(_motive_cell(40, 6, "nan")),
        F + r"take\.csv \[tip\.position\]: 1 sample\(s\) with NaN",
    ),
    Case(
        "motive_csv",
        "time jumps, frame counter does not",
        _motive(_motive_time(300, 20000.0, frames_too=False)),
        F + r"take\.csv \[tip\.position\]: clock jump at sample \d+",
    ),
    Case(
        "motive_csv",
        "both clocks jump: frame count bound",
        _motive(_motive_time(300, 20000.0, frames_too=True)),
        r"episode run: 2,\d{3},\d{3} frames \(5\.6 h at 100 fps\) is more than 1,000,000",
    ),
    Case(
        "motive_csv",
        "time backwards",
        _motive(lambda ls: [*ls[:50], ls[51], ls[50], *ls[52:]]),
        F + r"take\.csv \[tip\.position\]: time goes backwards at sample",
    ),
    Case(
        "motive_csv",
        "header says mm, data in m",
        _motive(_motive_header("Length Units", "Millimeters")),
        F
        + r"take\.csv \[tip\.position\] \(observation\.tip_position\): positions never leave 0\.00\d+ m of the origin",
    ),
    Case(
        "motive_csv",
        "data in mm, header says m",
        _motive(
            lambda ls: (
                ls[:7]
                + [
                    ",".join(
                        c if i < 2 or c == "" else f"{float(c) * 1000:.3f}"
                        for i, c in enumerate(line.rstrip("\n").split(","))
                    )
                    + "\n"
                    for line in ls[7:]
                ]
            )
        ),
        F + r"take\.csv \[tip\.position\].*not plausible in m; are they millimetres",
    ),
    Case(
        "motive_csv",
        "a flipped byte: one sample off",
        _motive(_motive_cell(200, 7, lambda c: f"{float(c) + 0.5:.6f}")),
        F
        + r"take\.csv \[tip\.position\] \(observation\.tip_position\): sample \d+ .*jumps by \+0\.49\d+ m and back",
    ),
    Case(
        "motive_csv",
        "cut at 70 % inside a row",
        _truncate("take.csv", _clean_motive, 0.7),
        F + r"take\.csv: the last row does not end with a newline",
    ),
    Case(
        "motive_csv",
        "cut at 90 % at a row boundary",
        _motive(lambda ls: ls[: 7 + int(0.9 * (len(ls) - 7))]),
        r"observation\.tip_position \(.*take\.csv\): \d+ frame rows of the \d+ the header's Total Exported Frames declares \(90\.0 %\)",
        warn=True,
        clean=_motive(
            lambda ls: _motive_header("Total Exported Frames", str(int(0.9 * (len(ls) - 7))))(
                ls[: 7 + int(0.9 * (len(ls) - 7))]
            )
        ),
    ),
    Case(
        "motive_csv",
        "more rows than the header says",
        _motive(_motive_header("Total Exported Frames", "100")),
        F + r"take\.csv: \d+ frame rows but the header's Total Exported Frames is 100",
    ),
    Case(
        "motive_csv",
        "1_000 in a cell",
        _motive(_motive_cell(40, 6, "1_000")),
        F + r"take\.csv: row 48: a Position cell is not a number",
    ),
    Case("motive_csv", "zero rows", _motive(lambda ls: ls[:7]), F + r"take\.csv: the take has no frames"),
    # ROS 1 bag: the real TIAGo arm log, patched in place (no checksum to catch it)
    Case(
        "ros",
        "beyond float32",
        _tiago(lambda s, p, v: [(p[100], struct.pack("<d", 1e39))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\].*not plausible in rad",
    ),
    Case(
        "ros",
        "NaN",
        _tiago(lambda s, p, v: [(p[100] + 8, struct.pack("<d", float("nan")))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\]: 1 sample\(s\) with NaN",
    ),
    Case(
        "ros",
        "header clock jumps, log clock does not",
        _tiago(
            lambda s, p, v: [
                (o, struct.pack("<I", struct.unpack("<I", _clean_stamp(o))[0] + 20000)) for o in s[900:]
            ]
        ),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\]: clock jump at sample 900",
    ),
    Case(
        "ros",
        "time backwards",
        _tiago(
            lambda s, p, v: [(s[500], struct.pack("<I", struct.unpack("<I", _clean_stamp(s[500]))[0] - 1))]
        ),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\]: time goes backwards at sample 500",
    ),
    Case(
        "ros",
        "a flipped byte: one joint moves",
        _tiago(lambda s, p, v: [(p[1200] + 8 * 3, _flip_bit(v[1200][3], 52))]),
        F
        + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 1200 .*arm_right_4_joint jumps by",
    ),
    Case(
        "ros",
        "unit 1 (not declared)",
        _tiago(lambda s, p, v: [], spec={k: w for k, w in TIAGO.items() if k != "unit"}),
        r"action \(.*arm\.bag\): no unit declared",
        warn=True,
        clean=_clean_tiago,
    ),
    Case(
        "ros",
        "truncated",
        _truncate("arm.bag", _clean_tiago, 0.7),
        F + r"arm\.bag: not a readable ROS bag \(truncated or corrupt\?\)",
    ),
    # MCAP: the simulated rig's ROS 2 log, rewritten with mcap's writer (CRCs valid: a recorder's own bug)
    Case(
        "mcap",
        "beyond float32",
        _mcap(_on("/joint_states", 150, lambda i, ns, d: (ns, _set_double(d, _cdr_position(d, 1), 1e39)))),
        F + r"rig\.mcap \[/joint_states\.position\].*not plausible in rad",
    ),
    Case(
        "mcap",
        "NaN",
        _mcap(
            _on(
                "/joint_states", 150, lambda i, ns, d: (ns, _set_double(d, _cdr_position(d, 1), float("nan")))
            )
        ),
        F + r"rig\.mcap \[/joint_states\.position\]: 1 sample\(s\) with NaN",
    ),
    Case(
        "mcap",
        "forward clock jump, log time (one clock)",
        _mcap(
            _on("/joint_states", None, lambda i, ns, d: (ns + (20000 * 10**9 if i >= 400 else 0), d)),
            spec={**MCAP, "time": "log"},
        ),
        F + r"rig\.mcap \[/joint_states\.position\] \(action\): time jumps forward by 20000 s at sample 400",
    ),
    Case(
        "mcap",
        "log time backwards (file order)",
        _mcap(_on("/joint_states", 300, lambda i, ns, d: (ns - 10**9, d))),
        F + r"rig\.mcap /joint_states: the log time goes backwards at message 300",
    ),
    Case(
        "mcap",
        "a flipped byte: one joint moves",
        _mcap(
            _on(
                "/joint_states",
                250,
                lambda i, ns, d: (
                    ns,
                    _set_double(
                        d,
                        _cdr_position(d, 2),
                        struct.unpack("<d", d[_cdr_position(d, 2) : _cdr_position(d, 2) + 8])[0] + 2.19,
                    ),
                ),
            )
        ),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): sample 250 .*channel joint3 jumps by \+2\.1\d+ rad and back",
    ),
    Case(  # the rig's joints turn ±π (rig.joint_limits): refused since issue 25, stated before
        "mcap",
        "degrees declared as radians",
        _mcap(_on("/joint_states", None, lambda i, ns, d: (ns, _scale_positions(d, 180 / np.pi)))),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): channel joint2: 100% of the samples are beyond "
        r"\[-3\.142, 3\.142\] rad \(rig\.joint_limits\.joint2\.position_rad\), up to 87\.58 rad",
    ),
    Case(
        "mcap",
        "encoder counts declared as radians",
        _mcap(_on("/joint_states", None, lambda i, ns, d: (ns, _scale_positions(d, 1e5 / (2 * np.pi))))),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): values up to 3\.17e\+04 are not plausible in rad; are they degrees or encoder counts\?",
    ),
    Case(
        "mcap",
        "zero messages on the topic",
        _mcap(lambda t, i, ns, d: None if t == "/joint_states" else (ns, d)),
        F + r"rig\.mcap /joint_states: the topic has no messages",
    ),
    Case(
        "mcap",
        "truncated",
        _truncate("rig.mcap", _clean_mcap, 0.6),
        F + r"rig\.mcap: not a readable MCAP file \(truncated or corrupt\?\)",
    ),
    # LeRobot v3: the real SO-101 dataset, its data parquet rewritten
    Case(
        "lerobot",
        "NaN",
        _so101(_so101_set("action", 100, lambda row: [float("nan"), *row[1:]])),
        r"lerobot_v30_so101|so101 \[episode 0 action\]: 1 sample\(s\) with NaN",
    ),
    Case(
        "lerobot",
        "forward clock jump (one clock)",
        _so101(_so101_shift_episode_0(50, 20000.0)),
        r"so101 \[episode 0 action\] \(action\): time jumps forward by 20000 s at sample 50",
    ),
    Case(
        "lerobot",
        "time backwards",
        _so101(_so101_set("timestamp", 50, lambda t: t - 0.5)),
        r"so101 \[episode 0 action\]: time goes backwards at sample 50",
    ),
    Case(
        "lerobot",
        "a flipped byte: one joint moves",
        _so101(_so101_set("action", 200, lambda row: [row[0] + 125.5, *row[1:]])),
        r"so101 \[episode 0 action\] \(action\): sample 200 .*shoulder_pan\.pos jumps by \+2\.19",
    ),
    Case(
        "lerobot",
        "unit 1 (not declared)",
        _so101(lambda c: c, spec={k: v for k, v in SO101.items() if k != "unit"}),
        r"action \(.*so101\): no unit declared",
        warn=True,
        clean=None,
    ),
    Case(
        "lerobot",
        "zero rows",
        _so101(lambda c: {k: [] for k in c}),
        r"so101: the dataset holds no episodes \(zero rows\)",
    ),
]


def _clean_stamp(offset: int) -> bytes:
    data = real("ros1_tiago", "arm_jointstate.bag").read_bytes()
    return data[offset : offset + 4]


def _scale_positions(data: bytes, factor: float) -> bytes:
    start = _cdr_position(data, 0)
    values = np.frombuffer(data[start : start + 8 * 3], dtype="<f8") * factor
    return data[:start] + values.tobytes() + data[start + 24 :]


# --- issue 25: new variants of the same classes, from the same recordings ----------------------------------------
# Each is one class of the issue's table; `format` is "<class>: <format>". The bounds come from the rig
# (rig.joint_limits: ±π and π rad/s for joint1..3, the links' reach) and the units (pipeline.sources.plausibility).


def _effort_offset(data: bytes, index: int = 0) -> int:
    """Byte offset of effort[index] in the simulated rig's CDR JointState: after its three positions come
    velocity[] (empty: its length 0) and effort[]'s length, then the values, 8-aligned."""
    position = _cdr_position(data, 0)
    velocities, efforts = struct.unpack_from("<II", data, position + 24)
    assert (velocities, efforts) == (0, 3), "the simulated rig writes no velocities and three efforts"
    return position + 32 + 8 * index


def _mcap_messages(sim: Path, topic: str) -> int:
    from mcap.reader import make_reader

    with open(sim / "rig.mcap", "rb") as handle:
        summary = make_reader(handle).get_summary()
    channel = next(c.id for c in summary.channels.values() if c.topic == topic)
    return summary.statistics.channel_message_counts[channel]


def _mcap_last(topic: str, fn):
    """An MCAP change applied to the topic's last message (its count from the file's statistics)."""

    def build(tmp, sim):
        last = _mcap_messages(sim, topic) - 1
        return _mcap(_on(topic, last, fn))(tmp, sim)

    return build


def _add_position(index: int, by: float):
    def fn(i, ns, d):
        at = _cdr_position(d, index)
        return ns, _set_double(d, at, struct.unpack_from("<d", d, at)[0] + by)

    return fn


def _flip_position(index: int, bit: int):
    def fn(i, ns, d):
        at = _cdr_position(d, index)
        return ns, d[:at] + _flip_bit(struct.unpack_from("<d", d, at)[0], bit) + d[at + 8 :]

    return fn


def _scale_position(data: bytes, index: int, factor: float) -> bytes:
    at = _cdr_position(data, index)
    return _set_double(data, at, struct.unpack_from("<d", data, at)[0] * factor)


def _set_effort(index: int, value: float):
    return lambda i, ns, d: (ns, _set_double(d, _effort_offset(d, index), value))


def _shift_header(by_ns: int):
    """A JointState's header stamp (int32 sec, uint32 nanosec after the encapsulation header) moved."""

    def fn(i, ns, d):
        sec, nsec = struct.unpack_from("<iI", d, 4)
        total = sec * 10**9 + nsec + by_ns
        return ns, d[:4] + struct.pack("<iI", total // 10**9, total % 10**9) + d[12:]

    return fn


def _mcap_from(topic: str, start: int, fn):
    return _mcap(lambda t, i, ns, d: fn(i, ns, d) if t == topic and i >= start else (ns, d))


def _tiago_value(message: int, joint: int, fn):
    """Joint `joint` of message `message` (negative: from the end) of the TIAGo bag, rewritten by fn."""
    return _tiago(lambda s, p, v: [(p[message] + 8 * joint, fn(v[message][joint]))])


def _motive_row(which: int, column: int, by: float):
    """A Motive frame row (0 the first, -1 the last) with `by` added to one cell."""

    def edit(lines):
        index = 7 + which if which >= 0 else len(lines) + which
        cells = lines[index].rstrip("\r\n").split(",")
        cells[column] = f"{float(cells[column]) + by:.6f}"
        return [*lines[:index], ",".join(cells) + "\n", *lines[index + 1 :]]

    return edit


def _motive_scaled(factor: float):
    def edit(lines):
        out = lines[:7]
        for line in lines[7:]:
            cells = line.rstrip("\r\n").split(",")
            out.append(
                ",".join(c if i < 6 or c == "" else f"{float(c) * factor:.6f}" for i, c in enumerate(cells))
                + "\n"
            )
        return out

    return edit


def _so101_radians(change=None):
    """The SO-101 dataset with its actions in radians (declared rad), then `change` applied."""

    def wrapped(columns):
        columns = {**columns, "action": [[float(np.radians(x)) for x in row] for row in columns["action"]]}
        return change(columns) if change is not None else columns

    return wrapped


def _two_csv_streams():
    """The KUKA log at 1 kHz as `action` (time in s) and as `observation.state` (time in ms, declared s)."""

    def build(tmp, sim):
        t, q = _kuka()
        t = np.arange(len(t)) / 1000.0
        state = {**KUKA_CSV, "feature": "observation.state", "file": "state.csv"}
        files = {"log.csv": _csv_text(t, q).encode(), "state.csv": _csv_text(t * 1000, q).encode()}
        return files, [KUKA_CSV, state], {"fps": 20}

    return build


FORCE_CSV = {**KUKA_CSV, "feature": "observation.force", "unit": "N"}
FORCE_MAT = {**KUKA_MAT, "feature": "observation.force", "unit": "N"}
TORQUE_MCAP = {**MCAP, "feature": "observation.torque", "field": "effort", "unit": "N·m"}
ONE_RAD_DEG = float(np.degrees(1.0))  # +1 rad in a log written in degrees
IMPLAUSIBLE = r"is implausible: "
STEP = IMPLAUSIBLE + r"a step of "
HELD = (
    IMPLAUSIBLE
    + r".* off the value .* its neighbours hold bit for bit, 1[56]\.\d+ times the channel's smallest step"
)

CASES_25 = [
    # implausible values: beyond a range, or a single sample beyond a speed at any position
    Case(
        "implausible: mcap",
        "torque 3e38 N·m",
        _mcap(_on("/joint_states", 150, _set_effort(0, 3e38)), spec=TORQUE_MCAP),
        F
        + r"rig\.mcap \[/joint_states\.effort\] \(observation\.torque\): sample 150 .*channel joint1: 3e\+38 N·m "
        + IMPLAUSIBLE
        + r"beyond \[-1e\+05, 1e\+05\] N·m",
    ),
    Case(
        "implausible: mcap",
        "torque 1e6 N·m",
        _mcap(_on("/joint_states", 150, _set_effort(1, 1e6)), spec=TORQUE_MCAP),
        F
        + r"rig\.mcap \[/joint_states\.effort\] \(observation\.torque\): sample 150 .*channel joint2: 1e\+06 N·m "
        + IMPLAUSIBLE,
    ),
    Case(
        "implausible: csv",
        "force 3e38 N",
        _csv(lambda t, q: _csv_text(t, _with(q, (48, 0), 3e38)), spec=FORCE_CSV),
        F + r"log\.csv \[q1,q2,q3\] \(observation\.force\): sample 48 .*channel q1: 3e\+38 N " + IMPLAUSIBLE,
    ),
    Case(
        "implausible: csv",
        "force 1e6 N",
        _csv(lambda t, q: _csv_text(t, _with(q, (48, 0), 1e6)), spec=FORCE_CSV),
        F + r"log\.csv \[q1,q2,q3\] \(observation\.force\): sample 48 .*: 1e\+06 N " + IMPLAUSIBLE,
    ),
    Case(
        "implausible: mat",
        "force 3e38 N",
        _mat(lambda t, q: (t, _with(q, (100, 1), 3e38)), spec=FORCE_MAT),
        F + r"log\.mat \[rec\.q_deg\] \(observation\.force\): sample 100 .*: 3e\+38 N " + IMPLAUSIBLE,
    ),
    Case(
        "implausible: mat",
        "force 1e6 N",
        _mat(lambda t, q: (t, _with(q, (100, 1), 1e6)), spec=FORCE_MAT),
        F + r"log\.mat \[rec\.q_deg\] \(observation\.force\): sample 100 .*: 1e\+06 N " + IMPLAUSIBLE,
    ),
    Case(
        "implausible: csv",
        "+1 rad in the first sample",
        _csv(lambda t, q: _csv_text(t, _with(q, (0, 0), q[0, 0] + ONE_RAD_DEG))),
        F + r"log\.csv \[q1,q2,q3\] \(action\): sample 0 .*channel q1: .* " + STEP + r"-1 rad in 0\.004 s",
    ),
    Case(
        "implausible: csv",
        "+1 rad in the last sample",
        _csv(lambda t, q: _csv_text(t, _with(q, (-1, 2), q[-1, 2] + ONE_RAD_DEG))),
        F + r"log\.csv \[q1,q2,q3\] \(action\): sample 999 .*channel q3: .* " + STEP + r"\+(1|0\.99\d*) rad",
    ),
    Case(
        "implausible: mat",
        "+1 rad in the first sample",
        _mat(lambda t, q: (t, _with(q, (0, 1), q[0, 1] + ONE_RAD_DEG))),
        F + r"log\.mat \[rec\.q_deg\] \(action\): sample 0 .*" + STEP,
    ),
    Case(
        "implausible: mat",
        "+1 rad in the last sample",
        _mat(lambda t, q: (t, _with(q, (-1, 1), q[-1, 1] + ONE_RAD_DEG))),
        F + r"log\.mat \[rec\.q_deg\] \(action\): sample 999 .*" + STEP,
    ),
    Case(
        "implausible: mcap",
        "+1 rad in the first message",
        _mcap(_on("/joint_states", 0, _add_position(0, 1.0))),
        F + r"rig\.mcap \[/joint_states\.position\] \(action\): sample 0 .*channel joint1: .*" + STEP,
    ),
    Case(
        "implausible: mcap",
        "+1 rad in the last message",
        _mcap_last("/joint_states", _add_position(2, 1.0)),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): sample \d+ .*channel joint3: .*"
        + STEP
        + r"\+1",
    ),
    Case(
        "implausible: mcap",
        "+0.04 rad at message 100",
        _mcap(_on("/joint_states", 100, _add_position(1, 0.04))),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): sample 100 .*channel joint2: .*"
        + STEP
        + r"\+0\.0\d+ "
        r"rad in 0\.01 s, beyond 3\.142 rad/s \(rig\.joint_limits\.joint2\.speed_rad_s\)",
    ),
    Case(
        "implausible: ros",
        "+1 rad in the first message",
        _tiago_value(0, 2, lambda x: struct.pack("<d", x + 1.0)),
        F
        + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 0 .*arm_right_3_joint"
        + ".*"
        + STEP,
    ),
    Case(
        "implausible: ros",
        "+1 rad in the last message",
        _tiago_value(-1, 4, lambda x: struct.pack("<d", x + 1.0)),
        F
        + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 2205 .*arm_right_5_joint"
        + ".*"
        + STEP,
    ),
    Case(
        "implausible: motive_csv",
        "tip +0.3 m in the first row",
        _motive(_motive_row(0, 6, 0.3)),
        F
        + r"take\.csv \[tip\.position\] \(observation\.tip_position\): sample 0 .*channel x: .*"
        + STEP
        + r"-0\.3",
    ),
    Case(
        "implausible: motive_csv",
        "tip +0.3 m in the last row",
        _motive(_motive_row(-1, 8, 0.3)),
        F
        + r"take\.csv \[tip\.position\] \(observation\.tip_position\): sample \d+ .*channel z: .*"
        + STEP
        + r"\+0\.3",
    ),
    Case(
        "implausible: lerobot",
        "action +30 (degrees) where radians are declared",
        _so101(
            _so101_radians(_so101_set("action", 200, lambda row: [row[0] + 30.0, *row[1:]])),
            spec={**SO101, "unit": "rad"},
        ),
        r"so101 \[episode 0 action\] \(action\): sample 200 .*channel shoulder_pan\.pos jumps by \+30",
    ),
    # units by evidence: the declared unit against the data's range, the rig's limits and reach
    Case(
        "units: csv",
        "degrees declared as radians on the rig's joints (±π)",
        _csv(
            lambda t, q: _csv_text(t, q),
            spec={**KUKA_CSV, "unit": "rad", "names": ["joint1", "joint2", "joint3"]},
        ),
        F
        + r"log\.csv \[q1,q2,q3\] \(action\): channel joint\d: \d+% of the samples are beyond \[-3\.142, 3\.142\] rad "
        r"\(rig\.joint_limits\.joint\d\.position_rad\), up to \d+\.\d+ rad: is the declared unit 'rad' right",
    ),
    Case(
        "units: mcap",
        "one joint's ±18° in degrees declared as radians (the rig's ±π)",
        _mcap(_on("/joint_states", None, lambda i, ns, d: (ns, _scale_position(d, 0, 180 / np.pi)))),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): channel joint1: \d+% of the samples are beyond "
        r"\[-3\.142, 3\.142\] rad \(rig\.joint_limits\.joint1\.position_rad\), up to 18\.4\d* rad",
    ),
    Case(
        "units: motive_csv",
        "centimetres in a take that says metres (travel beyond the arm's reach)",
        _motive(_motive_scaled(10.0)),
        F
        + r"take\.csv \[tip\.position\] \(observation\.tip_position\): channel [xyz] travels \d\.\d+ m, more than "
        r"the arm's workspace \(1\.76 m",
    ),
    Case(
        "units: csv",
        "metres declared as mm on a prismatic command",
        _csv(lambda t, q: _csv_text(t, np.radians(q) * 0.5), spec={**KUKA_CSV, "unit": "mm"}),
        r"action \(.*log\.csv\): a prismatic position that never travels 1 mm",
        warn=True,
    ),
    Case(
        "units: lerobot",
        "degrees declared as radians",
        _so101(lambda c: c, spec={**SO101, "unit": "rad"}),
        r"so101 \[episode 0 action\] \(action\): channel \w+\.pos moves at \d+\.\d+ rad/s \(90th percentile of "
        r"its steps\), beyond 50 rad/s \(any manipulator's joint\): is the declared unit 'rad' right",
    ),
    Case(
        "units: lerobot",
        "a unitless +30 (unit not declared: not checked, and said so)",
        _so101(
            _so101_set("action", 200, lambda row: [row[0] + 30.0, *row[1:]]),
            spec={k: v for k, v in SO101.items() if k != "unit"},
        ),
        r"action \(.*so101\): no unit declared \(unit '1'\): stored as read, not converted .* and not checked",
        warn=True,
    ),
    # bit flips (ROS 1 bags carry no checksum; an MCAP writer's own bug keeps its CRCs valid)
    Case(
        "bit flips: ros",
        "mantissa bit 51 of one joint",
        _tiago(lambda s, p, v: [(p[1500] + 8 * 1, _flip_bit(v[1500][1], 51))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 1500 ",
    ),
    Case(
        "bit flips: ros",
        "sign bit 63 in the last message",
        _tiago(lambda s, p, v: [(p[-1] + 8 * 3, _flip_bit(v[-1][3], 63))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 2205 .*" + STEP,
    ),
    # mantissa bit 40: 2^-12 of the value (2.4e-4 rad on these joints, 16 of the encoder's 1.53e-5 rad
    # counts), far inside every physical bound; found where the arm holds still (its first, middle and last
    # samples here). While it moves the same flip is below the recording's own lone departures
    # (test_bit_40_while_the_arm_moves_is_below_the_recordings_own_departures)
    Case(
        "bit flips: ros",
        "mantissa bit 40 of the first sample (arm holding still)",
        _tiago(lambda s, p, v: [(p[0] + 8 * 1, _flip_bit(v[0][1], 40))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 0 .*" + HELD,
    ),
    Case(
        "bit flips: ros",
        "mantissa bit 40 at message 800 (arm holding still)",
        _tiago(lambda s, p, v: [(p[800] + 8 * 1, _flip_bit(v[800][1], 40))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 800 .*" + HELD,
    ),
    Case(
        "bit flips: ros",
        "mantissa bit 40 of the last sample (arm holding still)",
        _tiago(lambda s, p, v: [(p[-1] + 8 * 3, _flip_bit(v[-1][3], 40))]),
        F + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 2205 .*" + HELD,
    ),
    Case(
        "bit flips: ros",
        "exponent bit 62 in the last message",
        _tiago(lambda s, p, v: [(p[-1] + 8 * 3, _flip_bit(v[-1][3], 62))]),
        F
        + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\].*(sample 2205|NaN or infinite|not plausible)",
    ),
    Case(
        "bit flips: ros",
        "nanosecond stamp bit 29",
        _tiago(
            lambda s, p, v: [
                (s[800] + 4, struct.pack("<I", struct.unpack("<I", _clean_stamp(s[800] + 4))[0] ^ (1 << 29)))
            ]
        ),
        F
        + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\]: (time goes backwards|clock jump) at sample 80\d",
    ),
    Case(
        "bit flips: ros",
        "nanosecond stamp bit 24 (16.8 ms at 50 Hz)",
        _tiago(
            lambda s, p, v: [
                (s[800] + 4, struct.pack("<I", struct.unpack("<I", _clean_stamp(s[800] + 4))[0] ^ (1 << 24)))
            ]
        ),
        F
        + r"arm\.bag \[/arm_right_controller/state\.actual\.positions\] \(action\): sample 800 .*channel \(time\): "
        r"stamp \d+\.\d+ s is implausible: its stamp lies [-+]0\.01\d+ s off the midpoint of its neighbours",
    ),
    Case(
        "bit flips: mcap",
        "mantissa bit 51 in the last message",
        _mcap_last("/joint_states", _flip_position(1, 51)),
        F + r"rig\.mcap \[/joint_states\.position\] \(action\): sample \d+ .*channel joint2: .*" + STEP,
    ),
    Case(
        "bit flips: mcap",
        "exponent bit 61 at message 300",
        _mcap(_on("/joint_states", 300, _flip_position(0, 61))),
        F + r"rig\.mcap \[/joint_states\.position\] \(action\): .*(sample 300|not plausible in rad)",
    ),
    # time: the time unit or scale wrong, a clock that steps
    Case(
        "time: csv",
        "time_scale 0.01 for a time column already in seconds",
        _csv(lambda t, q: _csv_text(t, q), spec={**KUKA_CSV, "time_scale": 0.01}),
        F
        + r"log\.csv \[q1,q2,q3\] \(action\): channel q\d accelerates at .* rad/s² \(90th percentile\), beyond any "
        r"manipulator's joint .*or is time_scale 0\.01 wrong \(a time column already in seconds\?\)",
    ),
    Case(
        "time: mat",
        "time_scale 0.01 for a time field already in seconds",
        _mat(lambda t, q: (t, q), spec={**KUKA_MAT, "time_scale": 0.01}),
        F
        + r"log\.mat \[rec\.q_deg\] \(action\): channel q\d|rec\.q_deg\[\d\] accelerates at .*time_scale 0\.01",
    ),
    Case(
        "time: csv",
        "milliseconds declared as seconds at 1 kHz, fps 20",
        _csv(lambda t, q: _csv_text(np.arange(len(t)) * 1.0, q), section={"fps": 20}),
        F
        + r"log\.csv \[q1,q2,q3\] \(action\): sampled every 1 s, longer than ingest\.max_gap_s \(0\.05 s\): every "
        r"step would be a gap\. Is the time in milliseconds read as seconds \(then time_scale: 0\.001, 1000 samples",
    ),
    Case(  # issue 25's misleading warning: reported as "94,981 frame(s) invalid (gaps)" before
        "time: csv",
        "milliseconds declared as seconds at 1 kHz, fps 20, beside a stream in seconds",
        _two_csv_streams(),
        F
        + r"state\.csv \[q1,q2,q3\] \(observation\.state\): spans 999 s while the reference action spans 0\.999 s "
        r"\(1e\+03×\): is one time column in milliseconds read as seconds \(time_scale: 0\.001\)",
    ),
    Case(
        "time: mcap",
        "header stamps shifted by 0.04 s from message 400 (log time steady)",
        _mcap_from("/joint_states", 400, _shift_header(40_000_000)),
        F
        + r"rig\.mcap \[/joint_states\.position\] \(action\): at sample 400 the time stamps shift by \+0\.04 s "
        r"against the source's second clock",
    ),
    Case(
        "time: motive_csv",
        "times shifted by 0.04 s from row 300 (frame counter steady)",
        _motive(_motive_time(300, 0.04, frames_too=False)),
        F
        + r"take\.csv \[tip\.position\] \(observation\.tip_position\): at sample \d+ the time stamps shift by "
        r"\+0\.04 s",
    ),
    # truncation
    Case(
        "truncation: csv",
        "cut inside its last cell, with a newline added",
        _csv(lambda t, q: _csv_text(t, q)[:-5] + "\n"),
        F
        + r"log\.csv: row 1001 \(the last\), column 'q3': '-?\d+\.\d{2}' has 2 decimal\(s\) where every row above "
        r"has 6: the file was cut inside its last row",
    ),
    Case(
        "truncation: csv",
        "cut after the decimal point of its last cell",
        _csv(lambda t, q: _csv_text(t, q).rstrip("\n").rsplit(".", 1)[0] + ".\n"),
        F + r"log\.csv: row 1001 \(the last\), column 'q3': '-?\d+\.' has 0 decimal\(s\)",
    ),
]

# files that are valid and must be accepted, with the data of their plain form
_csv_no_final_newline = _csv(lambda t, q: _csv_text(t, q).rstrip("\n"))
_motive_blank_line = _motive(lambda ls: [*ls[:400], "\n", *ls[400:]])
_csv_blank_line = _csv(lambda t, q: _csv_text(t, q).replace("\n", "\n\n", 300).replace("\n\n", "\n", 299))
VALID = [
    ("csv without a final newline", _csv_no_final_newline, _clean_csv),
    ("csv with one blank line mid-file", _csv_blank_line, _clean_csv),
    ("motive_csv with one blank line mid-file", _motive_blank_line, _clean_motive),
]


def _materialise(tmp: Path, files: dict) -> Path:
    folder = tmp / "episodes" / "run"
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder


def _ingest(tmp: Path, sim: Path, build) -> tuple[dict | None, Exception | None]:
    files, streams, section = build(tmp, sim)
    _materialise(tmp, files)
    params = ingest_params(
        _BASE, streams, episodes_dir=str(tmp / "episodes"), reference=streams[0]["feature"], **section
    )
    try:
        return ingest.run(params, tmp / "ds", tmp / "ingest.json"), None
    except IngestError as error:
        return None, error


_BASE: dict = {}


@pytest.fixture(scope="module", autouse=True)
def _base(default_raw):
    _BASE.update(
        {"seed": default_raw["seed"], "rig": default_raw["rig"], "simulate": default_raw["simulate"]}
    )


def _left_behind(tmp: Path) -> list[str]:
    return sorted(p.name for p in tmp.iterdir() if p.name.startswith(".") or p.name in ("ds", "ingest.json"))


def _check_case(case: Case, tmp_path: Path, sim_raw: Path) -> None:
    metrics, error = _ingest(tmp_path, sim_raw, case.build)
    if not case.warn:
        assert error is not None, f"accepted: {metrics and metrics['warnings']}"
        message = str(error)
        assert re.search(case.expect, message), message
        assert "\n" not in message and "Traceback" not in message
        assert _left_behind(tmp_path) == [], "a refused ingest writes nothing"
        return
    assert error is None, str(error)
    assert any(re.search(case.expect, w) for w in metrics["warnings"]), metrics["warnings"]
    stated = json.loads((tmp_path / "ingest.json").read_text())["warnings"]
    assert stated == metrics["warnings"]
    if case.clean is not None:  # the warning changes nothing in the data
        _assert_same_data(tmp_path, sim_raw, case.clean, not_stated=case.expect)


def _assert_same_data(tmp_path: Path, sim_raw: Path, clean, not_stated: str | None = None) -> None:
    clean_tmp = tmp_path / "clean"
    clean_tmp.mkdir()
    clean_metrics, clean_error = _ingest(clean_tmp, sim_raw, clean)
    assert clean_error is None, str(clean_error)
    if not_stated is not None:
        assert not any(re.search(not_stated, w) for w in clean_metrics["warnings"])
    for part in ("data/chunk-000/file-000.parquet",):
        assert (tmp_path / "ds" / part).read_bytes() == (clean_tmp / "ds" / part).read_bytes()


@pytest.mark.parametrize("case", CASES, ids=[f"{c.format}: {c.name}" for c in CASES])
def test_corrupted_input(case, tmp_path, sim_raw):
    _check_case(case, tmp_path, sim_raw)


@pytest.mark.parametrize("case", CASES_25, ids=[f"{c.format}: {c.name}" for c in CASES_25])
def test_issue25_variant(case, tmp_path, sim_raw):
    """Issue 25's variants of the classes: each refused naming file, stream, sample and value, or stated."""
    _check_case(case, tmp_path, sim_raw)


def test_issue25_counts_per_class():
    counts: dict[str, dict[str, int]] = {}
    for case in CASES_25:
        entry = counts.setdefault(case.format.split(":")[0], {"refused": 0, "warned": 0})
        entry["warned" if case.warn else "refused"] += 1
    assert counts == {
        "implausible": {"refused": 18, "warned": 0},
        "units": {"refused": 4, "warned": 2},
        "bit flips": {"refused": 10, "warned": 0},
        "time": {"refused": 6, "warned": 0},
        "truncation": {"refused": 2, "warned": 0},
    }


def test_held_threshold_is_twice_the_clean_recordings_largest_held_departure():
    """The threshold's evidence: TIAGo's measured positions (the clean recording with the largest lone
    departure from a held value among those flexid reads) leave a held value by at most 6 encoder counts;
    HELD_QUANTA is twice that, and bit 40 moves these joints by 16 counts or more where they hold."""
    from pipeline.sources import plausibility

    _, _, _, values = _tiago_offsets()
    v = np.stack(values)
    held = (v[:-4] == v[1:-3]) & (v[1:-3] == v[3:-1]) & (v[3:-1] == v[4:])
    departure = np.where(held, np.abs(v[2:-2] - v[1:-3]), 0.0)
    count = plausibility._quantum(v, np.zeros_like(v), np.zeros_like(v, dtype=bool))
    assert np.isclose(departure.max(axis=0)[:6] / count[:6], 6).any()
    assert np.all(departure.max(axis=0)[:6] / count[:6] <= plausibility.HELD_QUANTA / 2 + 1e-9)
    assert plausibility.held_spike_findings(_tiago_stream(v)) == []


def _tiago_stream(v: np.ndarray):
    from pipeline.sources.stream import Stream

    return Stream("action", "arm.bag", "actual.positions", np.arange(len(v)) * 0.02, v, [], "rad")


def test_nsec_bit_23_is_below_the_tiago_clocks_own_lone_departures():
    """Which `nsec` bits of a stamp can be found at all: a flipped bit b moves one stamp by 2^b ns. The clean
    TIAGo arm bag (50 Hz) has a stamp 10.2 ms off the midpoint of its neighbours while they are two periods
    apart (a message stamped early), so bit 23 (8.4 ms) is inside the clock's own departures and bit 24
    (16.8 ms, beyond the 15 ms = 3/4 period the check allows) is the lowest found (the corpus's bit 24 case)."""
    data, stamps, _, _ = _tiago_offsets()
    sec_nsec = np.array([struct.unpack_from("<II", data, at) for at in stamps], dtype=np.int64)
    t = (sec_nsec[:, 0] - sec_nsec[0, 0]) + sec_nsec[:, 1] * 1e-9
    period = np.median(np.diff(t))
    off = t[1:-1] - (t[:-2] + t[2:]) / 2
    regular = np.abs((t[2:] - t[:-2]) - 2 * period) < 0.1 * period
    lone = np.abs(off[regular]).max()
    assert 2**23 * 1e-9 < lone < 0.75 * period < 2**24 * 1e-9
    assert abs(lone - 0.0102) < 0.0005


def test_bit_40_while_the_arm_moves_is_below_the_recordings_own_departures():
    """What stays undetectable, with its numbers: mantissa bit 40 of TIAGo's measured positions where the
    arm moves. The clean recording's own samples depart from the cubic through their neighbours
    (x_i − (−x_{i−2} + 4x_{i−1} + 4x_{i+1} − x_{i+2})/6) by more than that flip moves one sample, on every
    joint (their maxima 3.9e-4 to 1.5e-3 rad; the flip moves sample 1500 by 3.1e-5 to 2.4e-4 rad): no
    threshold that passes the clean recording finds it. The seventh joint (below 5e-4 rad) holds so small a
    value that bit 40 moves it by less than one of its encoder's 1.85e-6 rad counts."""
    _, _, _, values = _tiago_offsets()
    v = np.stack(values)
    inner = v[2:-2] - (-v[:-4] + 4 * v[1:-3] + 4 * v[3:-1] - v[4:]) / 6
    held = (v[:-4] == v[1:-3]) & (v[1:-3] == v[3:-1]) & (v[3:-1] == v[4:])
    clean_departure = np.where(held, 0.0, np.abs(inner)).max(axis=0)
    flip = np.abs([struct.unpack("<d", _flip_bit(x, 40))[0] - x for x in v[1500]])
    assert np.all(flip < clean_departure), (flip, clean_departure)
    assert flip[:6].max() <= 4.9e-4  # 2^-13..2^-12 of each joint's value there
    assert flip[6] < 1.85e-6  # the seventh joint: under one encoder count
    assert clean_departure[:6].max() > 9e-4


@pytest.mark.parametrize("name,build,plain", VALID, ids=[v[0] for v in VALID])
def test_valid_file_is_accepted_with_its_plain_forms_data(name, build, plain, tmp_path, sim_raw):
    _, error = _ingest(tmp_path, sim_raw, build)
    assert error is None, str(error)
    _assert_same_data(tmp_path, sim_raw, plain)


def test_mask_keeps_the_stream_and_lists_the_sample(tmp_path, sim_raw):
    """ingest.implausible: mask: the +0.04 rad sample is removed, stated, listed in meta/flexid.json and the
    frames around it are invalid; every other frame is the clean input's."""
    import pyarrow.parquet as pq

    spiked = _mcap(_on("/joint_states", 100, _add_position(1, 0.04)), section={"implausible": "mask"})
    metrics, error = _ingest(tmp_path, sim_raw, spiked)
    assert error is None, str(error)
    assert any(
        re.search(r"sample 100 .*channel joint2: .* masked as implausible", w) for w in metrics["warnings"]
    )
    provenance = json.loads((tmp_path / "ds" / "meta" / "flexid.json").read_text())
    (mask,) = provenance["episodes"][0]["streams"]["action"]["implausible_samples"]
    assert (mask["sample"], mask["channel"]) == (100, "joint2")
    assert "rig.joint_limits.joint2.speed_rad_s" in mask["reason"]
    clean_tmp = tmp_path / "clean"
    clean_tmp.mkdir()
    _, clean_error = _ingest(clean_tmp, sim_raw, _clean_mcap)
    assert clean_error is None
    part = "data/chunk-000/file-000.parquet"
    masked = pq.read_table(tmp_path / "ds" / part).to_pandas()
    clean = pq.read_table(clean_tmp / "ds" / part).to_pandas()
    valid = masked["action_valid"].to_numpy().astype(bool).ravel()
    assert 1 <= (~valid).sum() <= 2 and not valid[100]  # the frames between its kept neighbours
    kept = np.stack(masked["action"].to_numpy())[valid]
    assert np.array_equal(kept, np.stack(clean["action"].to_numpy())[valid])


def test_corpus_counts():
    counts: dict[str, dict[str, int]] = {}
    for case in CASES:
        entry = counts.setdefault(case.format, {"refused": 0, "warned": 0})
        entry["warned" if case.warn else "refused"] += 1
    assert counts == {
        "csv": {"refused": 13, "warned": 3},
        "mat": {"refused": 8, "warned": 1},
        "motive_csv": {"refused": 12, "warned": 1},
        "ros": {"refused": 6, "warned": 1},
        "mcap": {"refused": 9, "warned": 0},
        "lerobot": {"refused": 5, "warned": 1},
    }


def test_cli_refusal_is_one_line_without_traceback(tmp_path, sim_raw, default_raw):
    files, streams, _ = CASES[0].build(tmp_path, sim_raw)
    _materialise(tmp_path, files)
    import yaml

    raw = {
        "seed": default_raw["seed"],
        "rig": default_raw["rig"],
        "simulate": default_raw["simulate"],
        "ingest": {
            "streams": streams,
            "episodes_dir": str(tmp_path / "episodes"),
            "reference": streams[0]["feature"],
        },
    }
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(raw, allow_unicode=True))
    proc = run_stage(
        "ingest", str(params), out=str(tmp_path / "ds"), metrics=str(tmp_path / "ingest.json"), timeout=120
    )
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith("flexid ingest: error:")]
    assert len(lines) == 1 and "beyond float32" in lines[0] and "log.csv" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ingest.json").exists()


def test_speed_bound_refuses_millimetres_declared_as_metres():
    """A marker near its frame's origin, in mm but declared m: small values (under the magnitude bound), a
    speed no manipulator reaches. The same motion in metres passes."""
    from pipeline.sources import checks
    from pipeline.sources.stream import Stream

    t = np.arange(0, 5, 1 / 120)
    position_m = 0.05 * np.stack([np.cos(2 * np.pi * t / 2), np.sin(2 * np.pi * t / 2), 0 * t], axis=1)
    for scale, refused in ((1.0, False), (1000.0, True)):
        stream = Stream(
            "observation.tip_position",
            "take.csv",
            "tip.position",
            t,
            position_m * scale,
            ["x", "y", "z"],
            "m",
        )
        if refused:
            with pytest.raises(
                IngestError,
                match=r"take\.csv \[tip\.position\].*moves at 157\.1 m/s \(99th percentile\), beyond any manipulator \(20 m/s\); are the values millimetres",
            ):
                checks.check_values(stream, "m")
        else:
            assert checks.check_values(stream, "m") == []
