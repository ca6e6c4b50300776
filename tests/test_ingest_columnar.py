"""The columnar decoder of fixed-layout ROS messages (pipeline/sources/cdr.py) against the general one:
bit-identical streams on the simulated rig's rig.mcap and the real recordings, each check that hands a topic
back to the general decoder doing so, and JointState names matched by name in every message (a permuted
order reordered, another set refused, naming the file, the topic and the message)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sim import rawlog
from pipeline.sources import cdr_mcap, mcap_file, ros
from tests.ingest_helpers import TIAGO_ARM, TIAGO_WRIST, real

NAMES = ["joint1", "joint2", "joint3"]
JOINT_STATE = "sensor_msgs/msg/JointState"
MESSAGES = 400
PERMUTED_FROM = 200


def _same(a, b) -> None:
    """Two lists of streams equal bit for bit: times, values, second clocks (dtype, shape, bytes) and names."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for name in ("time_s", "values", "second_clock_s"):
            u, v = getattr(x, name), getattr(y, name)
            if u is None or v is None:
                assert u is None and v is None, name
                continue
            assert (u.dtype, u.shape) == (v.dtype, v.shape), (x.field, name)
            assert u.tobytes() == v.tobytes(), (x.field, name)
        assert x.names == y.names


def _mcap_specs(topics=("/joint_states",), fields=("position", "effort")) -> list[StreamSpec]:
    return [
        StreamSpec(
            feature=f"observation.{t.strip('/')}_{f}", file="rig.mcap", format="mcap", topic=t, field=f
        )
        for t in topics
        for f in fields
    ]


def _columns(path: Path, topics: list[str], window_ns=(None, None)):
    from mcap.reader import make_reader

    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
        return cdr_mcap.read_columns(handle, summary, topics, path, window_ns)


def _joint_state(store, i: int, names: list[str], frame_id: str = ""):
    cls = store.types[JOINT_STATE]
    header = store.types["std_msgs/msg/Header"]
    stamp = store.types["builtin_interfaces/msg/Time"](
        sec=1_700_000_000 + i // 100, nanosec=(i % 100) * 10_000_000
    )
    by_name = {n: k for k, n in enumerate(NAMES)}
    position = np.array([0.1 * by_name[n] + 1e-3 * i if n in by_name else 0.0 for n in names])
    effort = np.array([-(by_name.get(n, 9) + 1) * 0.5 + 1e-4 * i for n in names])
    seq = {"seq": i} if "seq" in header.__dataclass_fields__ else {}  # ROS 1's Header counts messages
    return cls(
        header=header(**seq, stamp=stamp, frame_id=frame_id),
        name=names,
        position=position,
        velocity=np.zeros(0),
        effort=effort,
    )


def _names_at(i: int, order: list[str] | None) -> list[str]:
    return list(order) if order is not None and i >= PERMUTED_FROM else list(NAMES)


def _write_mcap(
    path: Path,
    order: list[str] | None = None,
    *,
    big_endian_at: int | None = None,
    frame_id_at: int | None = None,
    frame_id: str = "base",
    shift_at: int | None = None,
    late_at: int | None = None,
    compression: str = "zstd",
    index: str = "all",
) -> Path:
    """A JointState topic of MESSAGES messages at 100 Hz written with mcap's writer (several chunks);
    `order`: the names from message PERMUTED_FROM on; the other options each break one columnar check:
    a big-endian message, another frame_id, one position moved to `velocity` (the same payload length, other
    sequence lengths), a message logged 50 ms before the one it follows."""
    from mcap.writer import CompressionType, IndexType, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "wb") as handle:
        writer = Writer(
            handle,
            chunk_size=4096,
            compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE,
            index_types={"all": IndexType.ALL, "none": IndexType.NONE, "chunks": IndexType.CHUNK}[index],
        )
        writer.start("ros2", "flexid test")
        schema = writer.register_schema(JOINT_STATE, "ros2msg", rawlog._msgdefs()[JOINT_STATE].encode())
        channel = writer.register_channel("/joint_states", "cdr", schema)
        for i in range(MESSAGES):
            message = _joint_state(store, i, _names_at(i, order), frame_id if i == frame_id_at else "")
            if i == shift_at:
                message.velocity, message.position = message.position[2:], message.position[:2]
            data = bytes(store.serialize_cdr(message, JOINT_STATE, little_endian=i != big_endian_at))
            ns = 1_700_000_000 * 10**9 + (i - 5 * (i == late_at)) * 10_000_000
            writer.add_message(channel, log_time=ns, data=data, publish_time=ns, sequence=i)
        writer.finish()
    return path


def _write_bag(path: Path, order: list[str] | None = None) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as writer:
        connection = writer.add_connection("/joint_states", JOINT_STATE, typestore=store)
        for i in range(MESSAGES):
            data = store.serialize_ros1(_joint_state(store, i, _names_at(i, order)), JOINT_STATE)
            writer.write(connection, 1_700_000_000 * 10**9 + i * 10_000_000, bytes(data))
    return path


# --- bit-identical on the simulated rig and the real recordings -------------------------------------------------


def test_simulated_rig_columnar_equals_general(smoke_logs):
    root, params = smoke_logs
    # the smoke mapping's MCAP streams, and the tip pose the rig also logs (the smoke mapping reads the CSV)
    specs = [s for s in params.ingest.streams if s.format == "mcap"] + _mcap_specs(
        (rawlog.TOPIC_TIP_POSE,), ("pose.position", "pose.orientation")
    )
    topics = sorted({s.topic for s in specs})
    logs = sorted((root / "raw").glob("*/rig.mcap"))
    assert logs and len(topics) == 4
    for path in logs[:2]:
        decoded, fallback = _columns(path, topics)
        assert fallback == {} and sorted(decoded) == topics
        _same(mcap_file.read_topics(specs, path), mcap_file.read_topics(specs, path, columnar=False))
        # a window through the chunk index: the same messages as mcap's starting_at / ending_before, its
        # ends exactly on messages' log times (the first one in, the last one out)
        log_ns = decoded[topics[0]].log_time_ns
        window = (int(log_ns[100]), int(log_ns[400]))
        first_topic = [s for s in specs if s.topic == topics[0]][:1]
        inside = mcap_file.read_topics(first_topic, path, window)[0]
        assert len(inside.time_s) == 300
        _same(
            mcap_file.read_topics(specs, path, window),
            mcap_file.read_topics(specs, path, window, columnar=False),
        )


def _tiago_specs(bag: dict, fields: list[str]) -> list[StreamSpec]:
    return [StreamSpec(feature=f"observation.f{i}", **bag, field=f) for i, f in enumerate(fields)]


@pytest.mark.parametrize(
    "bag, fields",
    [
        (TIAGO_ARM, ["actual.positions", "desired.velocities", "error.positions"]),
        (TIAGO_WRIST, ["wrench.force", "wrench.torque"]),
    ],
)
def test_real_ros1_bags_columnar_equals_general(bag, fields, monkeypatch):
    path = real("ros1_tiago", bag["file"])
    specs = _tiago_specs(bag, fields)
    general = ros.read_topics(specs, path, columnar=False)
    # the columnar path must not deserialise a single message
    monkeypatch.setattr(ros, "_deserialize", lambda *a: pytest.fail("columnar path deserialised a message"))
    columnar = ros.read_topics(specs, path)
    _same(columnar, general)
    assert len(general[0].time_s) > 500


def test_real_ros2_string_topic_is_refused_by_both_paths():
    path = real("ros2_fixtures", "talker_mcap")
    spec = StreamSpec(
        feature="observation.state", file="x", format="ros", topic="/topic", field="data", time="log"
    )
    errors = []
    for columnar in (True, False):
        with pytest.raises(IngestError, match="is a str, not numbers") as caught:
            ros.read_topics([spec], path, columnar=columnar)
        errors.append(str(caught.value))
    assert errors[0] == errors[1]


# --- each check hands the topic back to the general decoder ----------------------------------------------------


@pytest.mark.parametrize(
    "options, reason",
    [
        ({"big_endian_at": 0}, "not little-endian CDR"),
        ({"big_endian_at": 150}, "message 150 is not little-endian CDR"),
        ({"frame_id_at": 120}, "length changes at message 120"),
        # a string one byte longer inside the CDR padding: the same payload length, a longer prefix
        ({"frame_id_at": 120, "frame_id": "a"}, "length changes at message 120"),
        ({"index": "none"}, "no chunk index"),
        ({"index": "chunks"}, "has no message index"),  # chunks indexed, their messages not
        (
            {"order": ["joint2", "joint3", "joint1"]},
            f"name differ from the first message's at message {PERMUTED_FROM}",
        ),
        ({"compression": "none"}, None),
    ],
)
def test_each_failed_check_falls_back_to_the_same_streams(tmp_path, options, reason):
    path = _write_mcap(tmp_path / "rig.mcap", **options)
    decoded, fallback = _columns(path, ["/joint_states"])
    specs = _mcap_specs()
    if reason is None:
        assert fallback == {} and list(decoded) == ["/joint_states"]
    elif "/joint_states" in fallback:
        assert reason in fallback["/joint_states"]
    else:  # a check made on the field: the names, or a field's own layout
        with pytest.raises(Exception, match=reason):
            decoded["/joint_states"].values("position")
    _same(mcap_file.read_topics(specs, path), mcap_file.read_topics(specs, path, columnar=False))


def test_other_sequence_lengths_in_the_same_payload_length_are_refused_as_before(tmp_path):
    # message 130 moves a position into `velocity`: its payload has the first message's length, but the
    # positions are not where the first message's are; both paths refuse it (two positions for three names)
    path = _write_mcap(tmp_path / "rig.mcap", shift_at=130)
    _, fallback = _columns(path, ["/joint_states"])
    assert "length changes at message 130" in fallback["/joint_states"]
    for columnar in (True, False):
        with pytest.raises(IngestError, match=r"rig.mcap /joint_states: message 130 .*not the same set"):
            mcap_file.read_topics(_mcap_specs(), path, columnar=columnar)


def _reverse_message_indexes(path: Path) -> None:
    """Each MessageIndex record's entries in reverse order (still a valid index of the same messages)."""
    from mcap.reader import make_reader

    data = bytearray(path.read_bytes())
    with open(path, "rb") as handle:
        chunks = make_reader(handle).get_summary().chunk_indexes
    for chunk in chunks:
        for at in chunk.message_index_offsets.values():
            length = int.from_bytes(data[at + 11 : at + 15], "little")
            entries = np.frombuffer(bytes(data[at + 15 : at + 15 + length]), "<u8").reshape(-1, 2)
            data[at + 15 : at + 15 + length] = entries[::-1].tobytes()
    path.write_bytes(bytes(data))


def test_messages_are_taken_in_the_files_order_not_the_indexs(tmp_path):
    # a message index need not list a chunk's messages in the file's order (it may be by log time); a
    # message logged before the one written before it must still come where the file has it, so that the
    # log clock going backwards is seen
    path = _write_mcap(tmp_path / "rig.mcap", late_at=77)
    _reverse_message_indexes(path)
    decoded, fallback = _columns(path, ["/joint_states"])
    assert fallback == {}
    assert np.flatnonzero(np.diff(decoded["/joint_states"].log_time_ns) < 0).tolist() == [76]
    for columnar in (True, False):
        with pytest.raises(IngestError, match="log time goes backwards at message 77"):
            mcap_file.read_topics(_mcap_specs(), path, columnar=columnar)
    plain = _write_mcap(tmp_path / "plain.mcap")
    _reverse_message_indexes(plain)
    _same(
        mcap_file.read_topics(_mcap_specs(), plain),
        mcap_file.read_topics(_mcap_specs(), plain, columnar=False),
    )


def test_a_bool_field_falls_back_to_the_general_decoder(tmp_path):
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "flag.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start("ros2", "flexid test")
        schema = writer.register_schema("std_msgs/msg/Bool", "ros2msg", b"bool data\n")
        channel = writer.register_channel("/flag", "cdr", schema)
        for i in range(50):
            data = bytes(
                store.serialize_cdr(store.types["std_msgs/msg/Bool"](data=i % 3 == 0), "std_msgs/msg/Bool")
            )
            writer.add_message(channel, log_time=10**9 + i * 10**7, data=data, publish_time=0, sequence=i)
        writer.finish()
    _, fallback = _columns(path, ["/flag"])
    assert "base type bool" in fallback["/flag"]
    spec = StreamSpec(
        feature="observation.flag", file="f.mcap", format="mcap", topic="/flag", field="data", time="log"
    )
    streams = mcap_file.read_topics([spec], path)
    _same(streams, mcap_file.read_topics([spec], path, columnar=False))
    assert streams[0].values[:4, 0].tolist() == [1.0, 0.0, 0.0, 1.0]


def test_a_failed_chunk_crc_is_refused_by_mcap(tmp_path):
    path = _write_mcap(tmp_path / "rig.mcap", compression="none")
    data = bytearray(path.read_bytes())
    # flip one byte of the 250th message's position (uncompressed chunks: the payload is in the file as is)
    probe = np.float64(0.1 * 1 + 1e-3 * 250).tobytes()
    at = bytes(data).index(probe)
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    _, fallback = _columns(path, ["/joint_states"])
    assert "fails its CRC" in fallback["/joint_states"]
    for columnar in (True, False):
        with pytest.raises(IngestError, match="not a readable MCAP file"):
            mcap_file.read_topics(_mcap_specs(), path, columnar=columnar)


# --- names matched by name in every message --------------------------------------------------------------------


@pytest.mark.parametrize("columnar", [True, False])
def test_mcap_permuted_names_are_reordered_by_name(tmp_path, columnar):
    plain = _write_mcap(tmp_path / "plain.mcap")
    permuted = _write_mcap(tmp_path / "permuted.mcap", order=["joint3", "joint1", "joint2"])
    specs = _mcap_specs()
    reordered = mcap_file.read_topics(specs, permuted, columnar=columnar)
    _same(reordered, mcap_file.read_topics(specs, plain, columnar=columnar))
    assert reordered[0].names == NAMES


@pytest.mark.parametrize("columnar", [True, False])
def test_mcap_other_names_are_refused_naming_the_message(tmp_path, columnar):
    path = _write_mcap(tmp_path / "other.mcap", order=["joint1", "joint2", "wrist"])
    match = (
        rf"{path} /joint_states: message {PERMUTED_FROM} .*\['joint1', 'joint2', 'wrist'\].*not the same set"
    )
    with pytest.raises(IngestError, match=match):
        mcap_file.read_topics(_mcap_specs(), path, columnar=columnar)


@pytest.mark.parametrize("columnar", [True, False])
def test_ros1_bag_permuted_names_are_reordered_or_refused(tmp_path, columnar):
    specs = [
        StreamSpec(feature="observation.state", file="j.bag", format="ros", topic="/joint_states", field=f)
        for f in ("position", "effort")
    ]
    plain = ros.read_topics(specs, _write_bag(tmp_path / "plain.bag"), columnar=columnar)
    permuted = ros.read_topics(
        specs, _write_bag(tmp_path / "permuted.bag", ["joint2", "joint3", "joint1"]), columnar=columnar
    )
    _same(permuted, plain)
    other = _write_bag(tmp_path / "other.bag", ["joint1", "joint3", "elbow"])
    with pytest.raises(IngestError, match=rf"{other} /joint_states: message {PERMUTED_FROM} "):
        ros.read_topics(specs, other, columnar=columnar)
