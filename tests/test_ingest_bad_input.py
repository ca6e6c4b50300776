"""Corrupt variants of real files are refused with a message naming the file and the problem, a non-zero
exit, and no dataset folder (nor a temporary one) left behind."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from pipeline.errors import IngestError, ParamsError
from pipeline.stages import ingest, simulate
from tests.cli_helpers import run_stage
from tests.ingest_helpers import ingest_params, real

pytestmark = pytest.mark.slow

TIAGO = {
    "feature": "action",
    "file": "arm.bag",
    "format": "ros",
    "topic": "/arm_right_controller/state",
    "field": "desired.positions",
}
MOTIVE = {
    "feature": "observation.tip_position",
    "file": "take.csv",
    "format": "motive_csv",
    "rigid_body": "device02",
    "field": "position",
    "time_origin": "zero",
}


@pytest.fixture(scope="module")
def sim_raw(tmp_path_factory, smoke_params):
    root = tmp_path_factory.mktemp("sim_raw")
    params = smoke_params.model_copy(
        update={
            "simulate": smoke_params.simulate.model_copy(
                update={"excitation": smoke_params.simulate.excitation.model_copy(update={"count": 0})}
            )
        }
    )
    simulate.run(params, root / "raw", root / "m.json", root / "p")
    return root / "raw" / "circle_00"


def _episode(tmp_path: Path, name: str, data: bytes | str) -> Path:
    folder = tmp_path / "episodes" / "run"
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / name
    target.write_bytes(data) if isinstance(data, bytes) else target.write_text(data)
    return target


def _refused(default_raw, tmp_path, streams, pattern, **section):
    params = ingest_params(
        default_raw,
        streams,
        episodes_dir=str(tmp_path / "episodes"),
        reference=streams[0]["feature"],
        **section,
    )
    with pytest.raises(IngestError, match=pattern) as caught:
        ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    assert not (tmp_path / "ds").exists()
    assert not list(tmp_path.glob(".ds.tmp-*"))
    assert not (tmp_path / "ingest.json").exists()
    return str(caught.value)


def _flip(data: bytes, offset: int, length: int = 64) -> bytes:
    out = bytearray(data)
    out[offset : offset + length] = bytes(b ^ 0xFF for b in out[offset : offset + length])
    return bytes(out)


def _mcap_spec(topic="/joint_commands", field="position"):
    return {"feature": "action", "file": "rig.mcap", "format": "mcap", "topic": topic, "field": field}


def test_truncated_mcap(default_raw, tmp_path, sim_raw):
    data = (sim_raw / "rig.mcap").read_bytes()
    _episode(tmp_path, "rig.mcap", data[: int(len(data) * 0.6)])
    message = _refused(
        default_raw,
        tmp_path,
        [_mcap_spec()],
        r"rig\.mcap: not a readable MCAP file \(truncated or corrupt\?\)",
    )
    assert str(tmp_path / "episodes" / "run" / "rig.mcap") in message


def test_flipped_bytes_in_mcap(default_raw, tmp_path, sim_raw):
    data = (sim_raw / "rig.mcap").read_bytes()
    _episode(tmp_path, "rig.mcap", _flip(data, len(data) // 2, 16))
    # the chunk CRC or the zstd frame check catches it, depending on where the flip lands
    _refused(
        default_raw,
        tmp_path,
        [_mcap_spec()],
        r"rig\.mcap: not a readable MCAP file \(truncated or corrupt\?\): (CRC|Zstd)",
    )


def test_missing_topic_in_mcap_lists_what_is_there(default_raw, tmp_path, sim_raw):
    shutil.copy(sim_raw / "rig.mcap", _episode(tmp_path, "rig.mcap", b"x"))
    message = _refused(default_raw, tmp_path, [_mcap_spec("/joint_state")], r"topic '/joint_state' not found")
    assert "/joint_states" in message and "/tip_pose" in message


def test_missing_field_in_mcap(default_raw, tmp_path, sim_raw):
    shutil.copy(sim_raw / "rig.mcap", _episode(tmp_path, "rig.mcap", b"x"))
    _refused(
        default_raw, tmp_path, [_mcap_spec(field="positions")], r"field 'positions' not found.*'position'"
    )


def test_empty_files(default_raw, tmp_path):
    _episode(tmp_path, "rig.mcap", b"")
    _refused(default_raw, tmp_path, [_mcap_spec()], r"rig\.mcap: empty file")
    _episode(tmp_path, "arm.bag", b"")
    _refused(default_raw, tmp_path, [TIAGO], r"arm\.bag: empty file")


def test_truncated_and_flipped_ros1_bag(default_raw, tmp_path):
    data = real("ros1_tiago", "arm_jointstate.bag").read_bytes()
    _episode(tmp_path, "arm.bag", data[: len(data) // 2])
    _refused(default_raw, tmp_path, [TIAGO], r"arm\.bag: not a readable ROS bag \(truncated or corrupt\?\)")
    _episode(tmp_path, "arm.bag", _flip(data, len(data) // 2))
    _refused(default_raw, tmp_path, [TIAGO], r"arm\.bag /arm_right_controller/state: cannot decode")


def test_ros1_bag_without_the_topic(default_raw, tmp_path):
    shutil.copy(real("ros1_tiago", "force_sensor.bag"), _episode(tmp_path, "arm.bag", b"x"))
    _refused(
        default_raw,
        tmp_path,
        [TIAGO],
        r"topic '/arm_right_controller/state' not found; the bag has \['/wrist_right_ft",
    )


def _motive_lines() -> list[str]:
    return real("optitrack_motive", "pathviewr_motive_example_data.csv").read_text().splitlines()


def test_motive_time_reversed(default_raw, tmp_path):
    lines = _motive_lines()
    lines[20], lines[21] = lines[21], lines[20]
    _episode(tmp_path, "take.csv", "\n".join(lines) + "\n")
    _refused(
        default_raw, tmp_path, [MOTIVE], r"take\.csv \[device02\.position\]: time goes backwards at sample 14"
    )


def test_motive_duplicated_row(default_raw, tmp_path):
    lines = _motive_lines()
    lines.insert(30, lines[30])
    _episode(tmp_path, "take.csv", "\n".join(lines) + "\n")
    _refused(default_raw, tmp_path, [MOTIVE], r"take\.csv \[device02\.position\]: duplicated timestamp")


def test_motive_clock_jump(default_raw, tmp_path):
    lines = _motive_lines()
    for i in range(100, len(lines)):  # the time column jumps 5 s while the frame counter runs on
        cells = lines[i].split(",")
        cells[1] = f"{float(cells[1]) + 5.0:.6f}"
        lines[i] = ",".join(cells)
    _episode(tmp_path, "take.csv", "\n".join(lines) + "\n")
    _refused(default_raw, tmp_path, [MOTIVE], r"take\.csv \[device02\.position\]: clock jump at sample")


def test_motive_truncated_mid_row(default_raw, tmp_path):
    text = real("optitrack_motive", "pathviewr_motive_example_data.csv").read_text()
    _episode(tmp_path, "take.csv", text[: int(len(text) * 0.7)])
    _refused(
        default_raw,
        tmp_path,
        [MOTIVE],
        r"take\.csv: the last row does not end with a newline: the file was cut inside it",
    )
    # cut at 70 % and then completed with a newline: the cut row has fewer cells than the header
    _episode(tmp_path, "take.csv", text[: int(len(text) * 0.7)] + "\n")
    _refused(
        default_raw,
        tmp_path,
        [MOTIVE],
        r"take\.csv: row \d+ has \d+ cells, the header 26 \(truncated file\?\)",
    )


def test_motive_unit_contradicts_the_take(default_raw, tmp_path):
    lines = _motive_lines()
    lines[0] = lines[0].replace("Length Units,Meters", "Length Units,Millimeters")
    _episode(tmp_path, "take.csv", "\n".join(lines) + "\n")
    _refused(default_raw, tmp_path, [{**MOTIVE, "unit": "m"}], r"declare unit 'm'.*Length Units Millimeters")


def test_motive_missing_rigid_body(default_raw, tmp_path):
    shutil.copy(
        real("optitrack_motive", "pathviewr_motive_example_data.csv"), _episode(tmp_path, "take.csv", b"x")
    )
    _refused(
        default_raw,
        tmp_path,
        [{**MOTIVE, "rigid_body": "device09"}],
        r"asset 'device09' not in the take.*device05",
    )


CSV = {
    "feature": "observation.state",
    "file": "enc.csv",
    "format": "csv",
    "time": "t",
    "columns": ["q1", "q2"],
    "unit": "rad",
}


@pytest.mark.parametrize(
    ("body", "pattern"),
    [
        ("t,q1,q2\n0,0,0\n0.01,nan,0\n0.02,0,0\n", r"enc\.csv \[q1,q2\]: 1 sample\(s\) with NaN"),
        ("t,q1,q2\n0,0,0\n0.01,1,0\n0.01,2,0\n", r"duplicated timestamp 0\.010000 s"),
        ("t,q1,q2\n0,0,0\n0.02,1,0\n0.01,2,0\n", r"time goes backwards"),
        ("t,q1\n0,0\n0.01,1\n", r"column\(s\) \['q2'\] not found; the header has \['t', 'q1'\]"),
        ("t,q1,q2\n0,0,0\n0.01,1\n", r"row 3 has 2 cells, the header 3"),
        ("t,q1,q2\n0,0,0\n0.01,zero,0\n", r"row 3, column 'q1': 'zero' is not a number"),
        (
            "t,q1,q2\n0,0,0\n0.01,300000,0\n0.02,0,0\n",
            r"values up to 3e\+05 are not plausible in rad; are they degrees",
        ),
    ],
)
def test_bad_csv_logs(default_raw, tmp_path, body, pattern):
    _episode(tmp_path, "enc.csv", body)
    _refused(default_raw, tmp_path, [CSV], pattern)


def test_csv_encoder_counts_become_radians(default_raw, tmp_path):
    from pipeline.lerobot_io import reader

    _episode(tmp_path, "enc.csv", "t,c\n" + "".join(f"{k * 0.01:.2f},{k * 250}\n" for k in range(50)))
    streams = [
        {
            "feature": "observation.state",
            "file": "enc.csv",
            "format": "csv",
            "time": "t",
            "columns": ["c"],
            "unit": "counts",
            "encoder": {"pulses_per_rev": 1000, "gear_ratio": 100, "quadrature": 4},
        }
    ]
    params = ingest_params(
        default_raw, streams, episodes_dir=str(tmp_path / "episodes"), reference="observation.state"
    )
    ingest.run(params, tmp_path / "ds", tmp_path / "m.json")
    state = reader.columns(reader.open_dataset(tmp_path / "ds"), ["observation.state"])[
        "observation.state"
    ].ravel()
    # 250 counts per 10 ms of a 4×1000-count encoder behind 1:100 is 2π/1600 rad per frame
    assert state[10] == pytest.approx(10 * 2 * 3.141592653589793 / 1600, rel=1e-6)


def test_truncated_mat(default_raw, tmp_path):
    data = real("kuka_kr300", "recorded_FF_A_08ms.mat").read_bytes()
    _episode(tmp_path, "log.mat", data[: len(data) // 3])
    spec = {
        "feature": "action",
        "file": "log.mat",
        "format": "mat",
        "field": "rec.ref_pos_deg",
        "time": "rec.time_cont",
        "transpose": True,
        "unit": "deg",
    }
    _refused(
        default_raw, tmp_path, [spec], r"log\.mat: not a readable MATLAB file \(truncated or corrupt\?\)"
    )


def test_corrupt_lerobot_parquet(default_raw, tmp_path):
    copy = tmp_path / "so101"
    shutil.copytree(real("lerobot_v30_so101"), copy)
    parquet = copy / "data" / "chunk-000" / "file-000.parquet"
    parquet.chmod(0o644)
    parquet.write_bytes(parquet.read_bytes()[:2000])
    streams = [{"feature": "action", "file": str(copy), "format": "lerobot", "field": "action"}]
    params = ingest_params(default_raw, streams, fps=30)
    with pytest.raises(IngestError, match=r"so101: parquet data unreadable"):
        ingest.run(params, tmp_path / "ds", tmp_path / "m.json")
    assert not (tmp_path / "ds").exists()


def test_bad_mapping_is_a_params_error_with_its_key_path(default_raw):
    with pytest.raises(ParamsError, match=r"ingest\.streams\.0: Value error, format mcap needs topic"):
        ingest_params(
            default_raw, [{"feature": "action", "file": "rig.mcap", "format": "mcap", "field": "position"}]
        )
    with pytest.raises(ParamsError, match=r"ingest\.streams\.0\.feature: String should match pattern"):
        ingest_params(default_raw, [{**TIAGO, "feature": "state"}])
    with pytest.raises(ParamsError, match=r"a bridge converts volts to strain: declare unit V or mV"):
        ingest_params(default_raw, [{**TIAGO, "bridge": {"gauge_factor": 2.1, "excitation_v": 2.0}}])


def test_cli_exit_code_and_message(tmp_path, default_raw):
    _episode(tmp_path, "arm.bag", b"\x00" * 100)
    raw = {**default_raw, "ingest": {"streams": [TIAGO], "episodes_dir": str(tmp_path / "episodes")}}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(raw))
    proc = run_stage(
        "ingest", str(tmp_path / "params.yaml"), out=str(tmp_path / "ds"), metrics=str(tmp_path / "m.json")
    )
    assert proc.returncode == 2
    assert "arm.bag: not a readable ROS bag" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "ds").exists()
