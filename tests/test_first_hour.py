"""A new user's first hour on outside recordings (issue 27): each friction met, with the fix or the clear
message. The DaISy `.dat` read as it is, a LeRobot `file:` relative to its folder with the source's joint
names, a voltage or force command, refusals before the long read, `--inspect` of a `.mat`'s scalars, the
Motive relabelled-marker refusal, the log noise gone, and `flexid evaluate` on several models and on the
training dataset."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import FlexidError, IngestError, ParamsError
from pipeline.lerobot_io import reader
from pipeline.params import FitParams, ModelSpecParams, SignalParams, load_params
from pipeline.stages import evaluate, fit, ingest
from tests.conftest import REPO
from tests.fit_helpers import nonlinear_dataset
from tests.ingest_helpers import REAL, ingest_params
from tests.lerobot_v21 import FPS, JOINTS, write_v21

DAISY = REAL / "daisy_robot_arm" / "robot_arm.dat"


def _inspect(path) -> str:
    """`flexid ingest --inspect PATH` as a user runs it (README: "Pointing it at a real rig")."""
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "ingest", "--inspect", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


# -- item 2: whitespace-separated numeric files without a header -------------------------------------------


def test_daisy_dat_is_inspected_as_a_whitespace_table_without_header():
    out = _inspect(DAISY)
    # DaISy pads each cell with spaces and ends each row with a tab and CR: whitespace, not tab-separated
    assert "1024 rows × 2 columns, whitespace-separated, no header row" in out
    assert "delimiter: whitespace; header: false; column_names: [column_1, column_2]" in out
    assert "column 0: column_1: -0.408712 … 0.407933" in out
    assert "no time column" in out and "rate_hz" in out


def _readme_yaml(containing: str) -> dict:
    """The README's params block that mentions `containing`, as a user copies it."""
    import yaml

    blocks = re.findall(r"```yaml\n(.*?)```", (REPO / "README.md").read_text(), flags=re.DOTALL)
    chosen = [b for b in blocks if containing in b]
    assert len(chosen) == 1, f"{len(chosen)} README params blocks mention {containing}"
    return yaml.safe_load(chosen[0])


def test_daisy_dat_is_ingested_as_it_is(default_raw, tmp_path, monkeypatch):
    section = _readme_yaml("robot_arm.dat")["ingest"]
    monkeypatch.chdir(REPO)  # the README's paths are relative to the repository, as for a user in a clone
    params = ingest_params(default_raw, **section)
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    assert metrics["frames"] == 1024 and metrics["warnings"] == []
    assert metrics["per_episode"]["daisy_robot_arm"]["streams"]["action"]["unit"] == "N·m"
    cols = reader.columns(reader.open_dataset(tmp_path / "ds"), ["action", "observation.acceleration"])
    table = np.loadtxt(DAISY)  # numpy's own reading of the file: the oracle
    # same rate, every sample a frame: the values as the file has them, to float32's rounding (~3e-8 here)
    np.testing.assert_allclose(cols["action"].reshape(-1), table[:, 0], atol=1e-6)
    np.testing.assert_allclose(cols["observation.acceleration"].reshape(-1), table[:, 1], atol=1e-6)


def test_text_tables_with_other_delimiters_and_their_refusals(default_raw, tmp_path):
    folder = tmp_path / "episodes" / "run"
    folder.mkdir(parents=True)
    t = np.arange(200) / 100
    rows = [f"{a:.5f};{np.sin(a):.6f};{np.cos(a):.6f}" for a in t]
    (folder / "log.txt").write_text("t;u_V;y_m\n" + "\n".join(rows) + "\n")
    base = {"file": "log.txt", "format": "csv", "time": "t"}
    streams = [
        {"feature": "action", **base, "delimiter": ";", "columns": ["u_V"], "unit": "V"},
        {"feature": "observation.level", **base, "delimiter": ";", "columns": ["y_m"], "unit": "m"},
    ]
    episodes = {"episodes_dir": str(tmp_path / "episodes")}
    metrics = ingest.run(
        ingest_params(default_raw, streams, **episodes), tmp_path / "ds", tmp_path / "i.json"
    )
    assert metrics["frames"] == 200
    # the default (comma) on a semicolon file: the header is one cell, and the message says which key
    comma = [{k: v for k, v in s.items() if k != "delimiter"} for s in streams]
    with pytest.raises(IngestError, match=r"log\.txt: the header row is one cell .*not ','-separated\? Set"):
        ingest.run(ingest_params(default_raw, comma, **episodes), tmp_path / "ds2", tmp_path / "i2.json")
    # header: false needs the columns' names, one per column of the file
    with pytest.raises(
        ParamsError, match=r"ingest\.streams\.0: .*needs column_names \(the file has no header row"
    ):
        ingest_params(default_raw, [{**streams[0], "header": False}], **episodes)
    short = [{**streams[0], "header": False, "column_names": ["t", "u_V"]}]  # the file has 3 columns
    with pytest.raises(IngestError, match=r"column_names gives 2 names but row 1 has 3 cells"):
        ingest.run(ingest_params(default_raw, short, **episodes), tmp_path / "ds3", tmp_path / "i3.json")
    # header: false on a file that has one: its first row is not numbers, and the message says so
    named = [{**s, "header": False, "column_names": ["t", "u_V", "y_m"]} for s in streams]
    with pytest.raises(IngestError, match=r"row 1, column 't': 't' is not a number \(a header row\?"):
        ingest.run(ingest_params(default_raw, named, **episodes), tmp_path / "ds4", tmp_path / "i4.json")


# -- item 3: a LeRobot source's file relative to its folder, with the source's joint names --------------


def test_lerobot_file_is_relative_to_the_episode_folder(default_raw, tmp_path):
    root = write_v21(tmp_path / "recordings" / "so101_v21", [40, 30], names={"motors": JOINTS})
    streams = [
        {"feature": "action", "file": "so101_v21", "format": "lerobot", "field": "action"},
        {
            "feature": "observation.state",
            "file": "so101_v21",
            "format": "lerobot",
            "field": "observation.state",
        },
    ]
    # the working directory is not the recordings' folder: a path relative to it would not be found
    params = ingest_params(default_raw, streams, fps=FPS, episodes_dir=str(tmp_path / "recordings"))
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    assert list(metrics["per_episode"]) == ["episode_000", "episode_001"]
    dataset = reader.open_dataset(tmp_path / "ds")
    # {"motors": [...]}, as many v2.1 datasets write it: the source's names kept, not action[0], action[1]
    assert dataset.features["action"]["names"] == JOINTS
    assert dataset.features["observation.state"]["names"] == JOINTS
    # the folder itself as the one episode folder: file "."
    here = [{**s, "file": "."} for s in streams]
    params = ingest_params(
        default_raw, here, fps=FPS, episodes_dir=str(tmp_path / "recordings"), episodes=[root.name]
    )
    assert ingest.run(params, tmp_path / "ds2", tmp_path / "i2.json")["frames"] == 70
    # review27: the folder and a file in it are one dataset (the key table: "the dataset folder (or any file
    # in it)"); two datasets are refused
    spelt = [streams[0], {**streams[1], "file": "so101_v21/meta/info.json"}]
    params = ingest_params(default_raw, spelt, fps=FPS, episodes_dir=str(tmp_path / "recordings"))
    assert ingest.run(params, tmp_path / "ds4", tmp_path / "i4.json")["frames"] == 70
    write_v21(tmp_path / "recordings" / "other", [10], names={"motors": JOINTS})
    two = [streams[0], {**streams[1], "file": "other"}]
    params = ingest_params(default_raw, two, fps=FPS, episodes_dir=str(tmp_path / "recordings"))
    with pytest.raises(IngestError, match=r"a lerobot source is one dataset, the streams name 'other' \("):
        ingest.run(params, tmp_path / "ds5", tmp_path / "i5.json")
    missing = [{**s, "file": "nowhere"} for s in streams]
    params = ingest_params(default_raw, missing, fps=FPS, episodes_dir=str(tmp_path / "recordings"))
    with pytest.raises(IngestError, match=r"recordings/nowhere: not found .*relative to the episode folder"):
        ingest.run(params, tmp_path / "ds3", tmp_path / "i3.json")


# -- item 4: a command in volts or newtons; refusals before the long read; a .mat's scalars --------------


def _pump_log(folder, name: str = "log.csv") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(0, 20, 0.01)
    voltage = 6 + 2 * np.sign(np.sin(2 * np.pi * t / 5))
    force = 40 * np.sin(2 * np.pi * t / 3)
    level_mm = 100 + np.cumsum(voltage - 6) * 0.05
    lines = [
        f"{a:.2f},{v:.4f},{f:.4f},{h:.4f}" for a, v, f, h in zip(t, voltage, force, level_mm, strict=True)
    ]
    (folder / name).write_text("t,pump_V,force_N,level_mm\n" + "\n".join(lines) + "\n")


@pytest.mark.parametrize(("column", "unit"), [("pump_V", "V"), ("force_N", "N"), ("pump_V", "%")])
def test_a_voltage_or_force_command_is_declared_as_such(default_raw, tmp_path, column, unit):
    _pump_log(tmp_path / "episodes" / "tank")
    log = {"file": "log.csv", "format": "csv", "time": "t"}
    streams = [
        {"feature": "action", **log, "columns": [column], "unit": unit, "names": ["drive"]},
        {"feature": "observation.level", **log, "columns": ["level_mm"], "unit": "mm"},
    ]
    params = ingest_params(default_raw, streams, episodes_dir=str(tmp_path / "episodes"))
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    entry = metrics["per_episode"]["tank"]["streams"]["action"]
    stored_unit = "1" if unit == "%" else unit  # percent: stored as a fraction, dimensionless
    assert entry["unit"] == stored_unit and entry["warnings"] == [] and metrics["warnings"] == []
    if unit == "%":  # review27: a duty cycle's percent, stored as a fraction (the pump's 4-8 read as %)
        stored = reader.columns(reader.open_dataset(tmp_path / "ds"), ["action"])["action"]
        assert np.min(stored) == pytest.approx(0.04, abs=1e-6) and np.max(stored) == pytest.approx(
            0.08, abs=1e-6
        )


def test_output_equals_input_is_no_baseline_for_streams_declared_without_a_unit(default_raw, tmp_path):
    """review27: a pump → level model whose streams declare no unit: ingest records both as '1' (and warns),
    which says nothing about their being the same quantity, so the trivial baseline is the training mean,
    not "output = input" (that scored 3.6 against the mean's 0.05 on a pump/level log)."""
    from pipeline.nn import spec as specs

    _pump_log(tmp_path / "episodes" / "tank")
    log = {"file": "log.csv", "format": "csv", "time": "t"}
    streams = [
        {"feature": "action", **log, "columns": ["pump_V"]},
        {"feature": "observation.level", **log, "columns": ["level_mm"]},
    ]
    ingest.run(
        ingest_params(default_raw, streams, episodes_dir=str(tmp_path / "episodes")),
        tmp_path / "ds",
        tmp_path / "ingest.json",
    )
    features_ = reader.open_dataset(tmp_path / "ds").features
    provenance = reader.provenance(tmp_path / "ds")
    assert specs.feature_units(provenance) == {"action": "1", "observation.level": "1"}
    model = ModelSpecParams.model_validate(
        {
            "name": "pump_to_level",
            "inputs": [{"feature": "action"}],
            "outputs": [{"feature": "observation.level"}],
            "input_taps": [1],
        }
    )
    assert not specs.resolve(model, features_, provenance, "tank").identity_baseline()
    both_mm = {"units": {"action": "mm", "observation.level": "mm"}}
    assert specs.resolve(model, features_, both_mm, "tank").identity_baseline()


def test_a_wrong_unit_and_a_missing_file_are_refused_before_any_file_is_read(
    default_raw, tmp_path, monkeypatch
):
    from pipeline.sources import registry

    def no_read(*args, **kwargs):
        raise AssertionError("a file was read before the declarations were checked")

    monkeypatch.setattr(registry, "read_streams", no_read)
    _pump_log(tmp_path / "episodes" / "run_1")
    log = {"file": "log.csv", "format": "csv", "time": "t"}
    streams = [
        {"feature": "action", **log, "columns": ["pump_V"], "unit": "V"},
        {"feature": "observation.state", **log, "columns": ["level_mm"], "unit": "V"},
    ]
    episodes = {"episodes_dir": str(tmp_path / "episodes")}
    with pytest.raises(
        IngestError,
        match=r"run_1/log\.csv \(observation\.state\): observation\.state holds rad or m, but the declared unit 'V' is V",
    ):
        ingest.run(ingest_params(default_raw, streams, **episodes), tmp_path / "ds", tmp_path / "i.json")
    streams[1]["unit"] = "furlong"
    with pytest.raises(IngestError, match=r"unknown unit 'furlong'"):
        ingest.run(ingest_params(default_raw, streams, **episodes), tmp_path / "ds", tmp_path / "i.json")
    # the second folder lacks its log: said before the first folder's log is read
    (tmp_path / "episodes" / "run_2").mkdir()
    streams[1]["unit"] = "mm"
    streams[1]["feature"] = "observation.level"
    with pytest.raises(IngestError, match=r"run_2/log\.csv: file not found \(action"):
        ingest.run(ingest_params(default_raw, streams, **episodes), tmp_path / "ds", tmp_path / "i.json")
    # ... and a column missing from it, from its header line alone
    _pump_log(tmp_path / "episodes" / "run_2")
    text = (tmp_path / "episodes" / "run_2" / "log.csv").read_text()
    (tmp_path / "episodes" / "run_2" / "log.csv").write_text(text.replace("level_mm", "height_mm", 1))
    with pytest.raises(
        IngestError, match=r"run_2/log\.csv: column\(s\) \['level_mm'\] not found; the header has"
    ):
        ingest.run(ingest_params(default_raw, streams, **episodes), tmp_path / "ds", tmp_path / "i.json")


def _no_read(monkeypatch) -> None:
    """Any read of samples fails the test: a refusal must come from a file's header, directory or index."""
    import scipy.io

    from pipeline.sources import registry

    def no_read(*args, **kwargs):
        raise AssertionError("samples were read before the names were checked")

    monkeypatch.setattr(registry, "read_streams", no_read)
    monkeypatch.setattr(scipy.io, "loadmat", no_read)


def _link_logs(folder: Path) -> None:
    """Episode folders `bag` (a real ROS 1 bag) and `mcap` (a real ROS 2 MCAP file) under `folder`, linked."""
    for name, source in (
        ("bag", "ros1_tiago/arm_jointstate.bag"),
        ("mcap", "ros2_fixtures/talker_mcap/talker.mcap"),
    ):
        (folder / name).mkdir(parents=True)
        (folder / name / Path(source).name).symlink_to(REAL / source)


def test_a_wrong_mat_field_or_bag_topic_is_refused_before_any_file_is_read(
    default_raw, tmp_path, monkeypatch
):
    """issue 27 item 4: a `.mat` variable or a ROS/MCAP topic that is not in the last folder's file is
    refused from the file's directory or index (no samples read), naming the file, the key and what is there."""
    import time

    import scipy.io

    _no_read(monkeypatch)
    t = np.arange(0, 5, 0.01)
    for name, field in (("run_1", "u_V"), ("run_2", "u_volts")):
        (tmp_path / "mats" / name).mkdir(parents=True)
        scipy.io.savemat(tmp_path / "mats" / name / "axis.mat", {"t": t, field: np.sin(t), "y": np.cos(t)})
    mat = {"file": "axis.mat", "format": "mat", "time": "t"}
    streams = [
        {"feature": "action", **mat, "field": "u_V", "unit": "V"},
        {"feature": "observation.level", **mat, "field": "y", "unit": "mm"},
    ]
    started = time.perf_counter()
    with pytest.raises(
        IngestError,
        match=r"run_2/axis\.mat: field 'u_V': variable 'u_V' not found; the file has t \(double\), "
        r"u_volts \(double\), y \(double\)",
    ):
        ingest.run(
            ingest_params(default_raw, streams, episodes_dir=str(tmp_path / "mats")),
            tmp_path / "ds",
            tmp_path / "i.json",
        )
    # a struct's variable is checked by its name before the dot; the time variable too
    streams[1] = {"feature": "observation.level", **mat, "time": "rec.t", "field": "y", "unit": "mm"}
    streams[0]["field"] = "y"
    with pytest.raises(IngestError, match=r"run_1/axis\.mat: time 'rec\.t': variable 'rec' not found"):
        ingest.run(
            ingest_params(default_raw, streams, episodes_dir=str(tmp_path / "mats")),
            tmp_path / "ds",
            tmp_path / "i.json",
        )
    # a ROS 1 bag's topic, from its connections; an MCAP file's, from its summary
    _link_logs(tmp_path / "logs")
    bag = {"file": "arm_jointstate.bag", "format": "ros", "topic": "/arm_right_controller/stat"}
    streams = [{"feature": "observation.state", **bag, "field": "actual.positions", "unit": "rad"}]
    with pytest.raises(
        IngestError,
        match=r"bag/arm_jointstate\.bag: topic '/arm_right_controller/stat' not found; the bag has "
        r"\['/arm_right_controller/state \(control_msgs/msg/JointTrajectoryControllerState\)'\]",
    ):
        ingest.run(
            ingest_params(
                default_raw,
                streams,
                episodes_dir=str(tmp_path / "logs"),
                episodes=["bag"],
                reference="observation.state",
            ),
            tmp_path / "ds",
            tmp_path / "i.json",
        )
    mcap = {"file": "talker.mcap", "format": "mcap", "topic": "/chatter", "field": "data", "time": "log"}
    with pytest.raises(
        IngestError,
        match=r"mcap/talker\.mcap: topic '/chatter' not found; the file has \['/parameter_events', '/rosout', '/topic'\]",
    ):
        ingest.run(
            ingest_params(
                default_raw,
                [{"feature": "observation.level", **mcap}],
                episodes_dir=str(tmp_path / "logs"),
                episodes=["mcap"],
                reference="observation.level",
            ),
            tmp_path / "ds",
            tmp_path / "i.json",
        )
    assert time.perf_counter() - started < 5  # four refusals, none reading a log (a second each at most)


def test_a_wrong_message_field_is_refused_before_any_log_is_read(default_raw, tmp_path, monkeypatch):
    """review27: a misspelt message field (`actual.position` for `actual.positions`) is refused from the
    topic's first message, found through the index: the reader gathers every message of a topic before it
    decodes one, so without this the refusal waited for the whole bag."""
    _no_read(monkeypatch)
    _link_logs(tmp_path / "logs")
    bag = {"file": "arm_jointstate.bag", "format": "ros", "topic": "/arm_right_controller/state"}
    mcap = {"file": "talker.mcap", "format": "mcap", "topic": "/rosout", "time": "log"}
    for episode, stream, refusal in (
        (
            "bag",
            {**bag, "field": "actual.position", "unit": "rad"},
            r"bag/arm_jointstate\.bag /arm_right_controller/state: field 'actual\.position' not found: "
            r"trajectory_msgs__msg__JointTrajectoryPoint has \['positions', ",
        ),
        (
            "mcap",
            {**mcap, "field": "levl"},
            r"mcap/talker\.mcap /rosout: field 'levl' not found: Log has \['stamp', 'level', ",
        ),
    ):
        with pytest.raises(IngestError, match=refusal):
            ingest.run(
                ingest_params(
                    default_raw,
                    [{"feature": "observation.state", **stream}],
                    episodes_dir=str(tmp_path / "logs"),
                    episodes=[episode],
                    reference="observation.state",
                ),
                tmp_path / "ds",
                tmp_path / "i.json",
            )


@pytest.mark.parametrize("compressed", [True, False])
def test_a_wrong_struct_field_is_refused_before_any_file_is_read(
    default_raw, tmp_path, monkeypatch, compressed
):
    """review27: a struct's field (`rec.ref_pos_dg` for `rec.ref_pos_deg`, the commonest typo in a logger's
    `.mat`) is refused from the struct's header in the last folder's file, before the first folder's file
    is read whole; the KUKA log's struct field names are read the same way, without its data."""
    import scipy.io

    from pipeline.sources.tabular import _variables

    _no_read(monkeypatch)
    t = np.arange(0, 5, 0.01)
    for name, field in (("run_1", "u_V"), ("run_2", "u_volts")):
        (tmp_path / "mats" / name).mkdir(parents=True)
        rec = {"t": t, field: np.sin(t), "y": np.cos(t)}
        scipy.io.savemat(
            tmp_path / "mats" / name / "axis.mat", {"rec": rec, "gain": 2.5}, do_compression=compressed
        )
    mat = {"file": "axis.mat", "format": "mat", "time": "rec.t"}
    streams = [
        {"feature": "action", **mat, "field": "rec.u_V", "unit": "V"},
        {"feature": "observation.level", **mat, "field": "rec.y", "unit": "mm"},
    ]
    with pytest.raises(
        IngestError,
        match=r"run_2/axis\.mat: field 'rec\.u_V': field 'rec\.u_V' not found; rec has \['t', 'u_volts', 'y'\]",
    ):
        ingest.run(
            ingest_params(default_raw, streams, episodes_dir=str(tmp_path / "mats")),
            tmp_path / "ds",
            tmp_path / "i.json",
        )
    kuka = _variables(REAL / "kuka_kr300" / "recorded_FF_A_08ms.mat")
    assert kuka["rec"][1][:3] == ["time_cont", "time_disc", "act_pos_se_deg"]
    assert "ref_pos_deg" in kuka["rec"][1] and kuka["traj_name"] == ("char", None)


def test_inspect_of_a_mat_shows_its_scalar_fields(tmp_path):
    import scipy.io

    t = np.arange(0, 2, 0.01)
    info = {"pulses_per_rev": 1024, "name": "axis1", "gains": np.array([1.5, 2.5, 3.5])}
    scipy.io.savemat(tmp_path / "axis.mat", {"t": t, "u_V": np.sin(t), "gear_ratio": 50.0, "info": info})
    out = _inspect(tmp_path / "axis.mat")
    assert "time field t: 200 samples, 100 Hz" in out
    assert "gear_ratio" in out and "= 50" in out.split("gear_ratio", 1)[1].splitlines()[0]
    assert "= 1024" in out.split("info.pulses_per_rev", 1)[1].splitlines()[0]
    assert "= [1.5, 2.5, 3.5]" in out.split("info.gains", 1)[1].splitlines()[0]
    assert "= 'axis1'" in out.split("info.name", 1)[1].splitlines()[0]
    assert "time field info.gains" not in out  # three values are no time axis


# -- item 6: Motive markers that were relabelled ----------------------------------------------------------


def _marker_take(path, frames: int = 200) -> None:
    """A marker-only take at 100 Hz: marker `tip` is seen in the first half, `tip_2` (the same marker after
    Motive lost and relabelled it) in the second."""
    meta = (
        "Format Version,1.23,Take Name,relabelled,Capture Frame Rate,100.000000,Export Frame Rate,100.000000,"
        f"Capture Start Time,2024-03-01 10.00.00.000 AM,Total Exported Frames,{frames},Rotation Type,Quaternion,"
        "Length Units,Meters,Coordinate Space,Global"
    )
    header = [
        meta,
        "",
        ",Type,Marker,Marker,Marker,Marker,Marker,Marker",
        ",Name,tip,tip,tip,tip_2,tip_2,tip_2",
        ",ID,1,1,1,2,2,2",
        ",,Position,Position,Position,Position,Position,Position",
        "Frame,Time (Seconds),X,Y,Z,X,Y,Z",
    ]
    rows = []
    for k in range(frames):
        x = f"{0.4 + 0.05 * np.sin(k / 20):.6f},0.1,0.8"
        cells = f"{x},,," if k < frames // 2 else f",,,{x}"
        rows.append(f"{k},{k / 100:.6f},{cells}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(header + rows) + "\n")


def test_relabelled_markers_are_refused_with_the_reason(default_raw, tmp_path):
    _marker_take(tmp_path / "episodes" / "take" / "take.csv")
    marker = {"file": "take.csv", "format": "motive_csv", "field": "position"}
    streams = [
        {"feature": "observation.tip_position", **marker, "rigid_body": "tip"},
        {"feature": "observation.marker", **marker, "rigid_body": "tip_2"},
    ]
    params = ingest_params(
        default_raw, streams, episodes_dir=str(tmp_path / "episodes"), reference="observation.tip_position"
    )
    with pytest.raises(IngestError) as refused:
        ingest.run(params, tmp_path / "ds", tmp_path / "i.json")
    message = str(refused.value)
    assert "do not overlap in time" in message and "Motive relabelled them" in message
    assert "tip (observation.tip_position) seen 0.000–0.990 s" in message
    assert "tip_2 (observation.marker) seen 1.000–1.990 s" in message
    assert "Map one marker, or define a rigid body" in message
    assert "check their clock offsets" not in message


# -- item 8: the log says what happened, nothing else ----------------------------------------------------


def test_a_jittery_fast_stream_leaves_no_false_invalid_frame():
    """A 1 kHz log with 20 µs jitter at 100 fps: the grid's last frame lies between the anti-alias filter's
    last uniform step and the last sample; it was flagged invalid ("no gap: frames outside the stream's
    samples") in 4 of 5 such logs."""
    from pipeline.sources import resample
    from pipeline.sources.stream import Stream

    rng = np.random.default_rng(0)
    for _ in range(5):
        t = np.sort(np.arange(5001) / 1000 + rng.normal(0, 2e-5, 5001))
        stream = Stream("observation.x", "log", "x", t, np.sin(2 * np.pi * t)[:, None], ["x"], "1")
        grid = resample.frame_grid([stream], 100, float(t[0]))
        out = resample.resample(stream, grid, 100, 0.05)
        assert out.valid.all(), f"{(~out.valid).sum()} invalid frame(s) of {len(grid)}"
        # the last frame is the filtered signal there (1 Hz, far under the 40 Hz cut-off), not a held value
        assert abs(out.values[-1, 0] - np.sin(2 * np.pi * grid[-1])) < 0.01


@pytest.fixture
def root_logging():
    """The root logger as it was: logs.setup replaces its handlers."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_the_video_codec_line_is_left_out_of_a_stage_log(root_logging):
    import io

    from pipeline import logs

    logs.setup(False)
    stream = io.StringIO()
    handler = logging.getLogger().handlers[0]
    handler.setStream(stream)
    logging.getLogger().info("Using video codec: libsvtav1")  # lerobot's line, on the root logger
    logging.getLogger("flexid.ingest").info("wrote 10 frames")
    assert "Using video codec" not in stream.getvalue() and "wrote 10 frames" in stream.getvalue()
    logs.setup(True)  # --verbose shows it
    handler = logging.getLogger().handlers[0]
    handler.setStream(stream)
    logging.getLogger().info("Using video codec: libsvtav1")
    assert "Using video codec" in stream.getvalue()


def test_a_refused_joint_draws_no_legend_warning(tmp_path):
    from pipeline.align import xcorr
    from pipeline.report import plots

    refused = xcorr.DelayEstimate(None, None, None, "the reference or the response does not move")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plots.correlation_curves(tmp_path / "x.png", {"A4": refused}, None, {})
    assert (tmp_path / "x.png").is_file()


# -- item 7: several models in one call; the training dataset is not a test -------------------------------


@pytest.fixture(scope="module")
def two_models(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    dataset = nonlinear_dataset(root / "train", episodes=4, frames=300, seed=0)
    signals = {
        "inputs": [SignalParams(feature="observation.force")],
        "outputs": [SignalParams(feature="observation.position")],
    }
    models = [
        ModelSpecParams(name="narx", input_taps=[1, 2], output_taps=[1, 2], **signals),
        ModelSpecParams(name="fir", input_taps=[1, 2, 3, 4], **signals),
    ]
    params = load_params("params.smoke.yaml").model_copy(
        update={
            "fit": FitParams(
                models=models,
                network={"hidden": [4]},
                lm={"epochs": 10},
                split="episode",
                fractions=[0.5, 0.25, 0.25],
                loeo=False,
                compare_unaligned=False,
                anchors={"sysidentpy": False, "n4sid": False},
            )
        }
    )
    fit.run(params, dataset, dataset, root / "models", root / "fit.json", root / "plots")
    return root, dataset


def test_evaluate_scores_several_models_and_refuses_their_training_dataset(two_models, tmp_path):
    root, trained_on = two_models
    folders = [root / "models" / "narx", root / "models" / "fir"]
    unseen = nonlinear_dataset(tmp_path / "unseen", episodes=2, frames=300, seed=7)
    both = evaluate.run(None, folders, unseen, tmp_path / "e.json")
    assert list(both["models"]) == [str(f) for f in folders]
    for entry in both["models"].values():
        assert "test" in entry and "seen" not in entry and entry["dataset"]["episodes"] == [0, 1]
    assert json.loads((tmp_path / "e.json").read_text())["models"].keys() == both["models"].keys()
    # the dataset the models were fitted on, all episodes: refused by default, naming the episodes
    config = json.loads((folders[0] / "config.json").read_text())
    fitted = sorted(config["split"]["episodes"]["train"] + config["split"]["episodes"]["val"])
    with pytest.raises(
        FlexidError, match=re.escape(f"episodes {fitted} are rows it trained or validated on")
    ):
        evaluate.run(None, folders[:1], trained_on, tmp_path / "e2.json")
    assert not (tmp_path / "e2.json").exists()
    # its test episodes alone are a test; everything, with seen: label, is labelled `seen`
    test_episodes = config["split"]["episodes"]["test"]
    held = evaluate.run(None, folders[0], trained_on, tmp_path / "e3.json", episodes=test_episodes)
    assert "test" in held and "overlap" not in held
    labelled = evaluate.run(None, folders[0], trained_on, tmp_path / "e4.json", seen="label")
    assert "test" not in labelled and "seen" in labelled and labelled["overlap"]["episodes"] == fitted
    assert set(labelled["range"]) == {"seen"}


def test_evaluate_reads_the_dataset_once_for_several_models(two_models, tmp_path, monkeypatch):
    """issue 27 item 7: `flexid evaluate --model A B C` reads the dataset once, with every model's features,
    and each model's scores are the ones it gets alone."""
    from pipeline.lerobot_io import dataset as datasets

    root, _ = two_models
    folders = [root / "models" / "narx", root / "models" / "fir", root / "models" / "narx_again"]
    if not folders[2].exists():
        import shutil

        shutil.copytree(folders[0], folders[2])
    unseen = nonlinear_dataset(tmp_path / "unseen", episodes=2, frames=300, seed=7)
    alone = [
        evaluate.run(None, folder, unseen, tmp_path / f"alone_{k}.json") for k, folder in enumerate(folders)
    ]
    reads = []

    def counted(root, wanted):
        reads.append(list(wanted))
        return datasets.load_dataset(root, wanted)

    from pipeline.nn import export

    hashed = []

    def hashing(root):  # the overlap check's sha256 reads every file of the dataset: once, not per model
        hashed.append(root)
        return dataset_hash(root)

    dataset_hash = export.dataset_hash
    monkeypatch.setattr(evaluate, "load_dataset", counted)
    monkeypatch.setattr(export, "dataset_hash", hashing)
    together = evaluate.run(None, folders, unseen, tmp_path / "together.json")
    assert reads == [["observation.force", "observation.position"]]
    assert hashed == [unseen]
    for folder, single in zip(folders, alone, strict=True):
        entry = together["models"][str(folder)]
        assert entry["test"] == single["test"] and entry["dataset"] == single["dataset"]


# -- item 9: a process sampled every 4 s --------------------------------------------------------------------


def test_a_process_sampled_every_four_seconds_is_declared_as_such(default_raw, tmp_path):
    folder = tmp_path / "episodes" / "well"
    folder.mkdir(parents=True)
    t = np.arange(0, 4 * 300, 4.0)
    pump_v = 6 + 2 * np.sign(np.sin(2 * np.pi * t / 400))
    level_mm = 100 + np.cumsum(pump_v - 6) * 0.5
    lines = [f"{a:g},{u:.3f},{h:.3f}" for a, u, h in zip(t, pump_v, level_mm, strict=True)]
    (folder / "log.csv").write_text("t_s,pump_V,level_mm\n" + "\n".join(lines) + "\n")
    log = {"file": "log.csv", "format": "csv", "time": "t_s"}
    streams = [
        {"feature": "action", **log, "columns": ["pump_V"], "unit": "V"},
        {"feature": "observation.level", **log, "columns": ["level_mm"], "unit": "mm"},
    ]
    section = {"fps": 0.25, "episodes_dir": str(tmp_path / "episodes")}
    # the default max_gap_s (0.05 s) would make every 4 s step a gap: refused, naming the key
    with pytest.raises(IngestError, match=r"sampled every 4 s, longer than ingest\.max_gap_s \(0\.05 s\)"):
        ingest.run(ingest_params(default_raw, streams, **section), tmp_path / "ds", tmp_path / "i.json")
    params = ingest_params(default_raw, streams, **section, max_gap_s=10)
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "ingest.json")
    assert metrics["fps"] == 0.25 and metrics["frames"] == 300
    assert metrics["per_episode"]["well"]["duration_s"] == 1200.0  # 300 frames of 4 s, not of 1 s
    assert metrics["per_episode"]["well"]["streams"]["action"]["gaps"] == []
    dataset = reader.open_dataset(tmp_path / "ds")
    assert dataset.fps == 0.25
    cols = reader.columns(dataset, ["timestamp", "observation.level"])
    np.testing.assert_allclose(cols["timestamp"].reshape(-1), t, atol=1e-3)  # every frame at its own time
    np.testing.assert_allclose(cols["observation.level"].reshape(-1), level_mm / 1000, atol=1e-6)


def test_the_command_line_takes_several_models_and_fit_takes_any_dataset():
    from pathlib import Path

    from pipeline.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["evaluate", "--model", "models/forward", "models/inverse", "--dataset", "d"])
    assert args.model == [Path("models/forward"), Path("models/inverse")]  # called as model_dirs
    # a dataset nothing aligned: --dataset is fit's --aligned (the default stays align's output)
    assert parser.parse_args(["fit", "--dataset", "my_rig/dataset"]).aligned_dir == Path("my_rig/dataset")
    assert parser.parse_args(["fit", "--aligned", "a"]).aligned_dir == Path("a")
    assert parser.parse_args(["fit"]).aligned_dir == Path("datasets/flexarm-aligned")


def test_a_recorded_run_is_known_by_its_source_files_not_its_name():
    from pipeline.evaluation.overlap import recorded_episodes

    ingested = {
        "sources": {"raw/run_a/log.csv": "aa" * 32, "raw/run_b/log.csv": "bb" * 32},
        "episodes": [
            {"name": "run_a", "sources": ["raw/run_a/log.csv"]},
            {"name": "run_b", "sources": ["raw/run_b/log.csv"]},
        ],
    }
    aligned = {"repo_id": "x/aligned", "source_provenance": ingested}  # align nests its source's
    assert (
        recorded_episodes(aligned)
        == recorded_episodes(ingested)
        == [("run_a", ("aa" * 32,)), ("run_b", ("bb" * 32,))]
    )
    # a dataset written without source files (episode_000, ...) matches no other: no false overlap
    assert recorded_episodes({"episodes": [{"index": 0}, {"index": 1}]}) == [None, None]


def test_fit_on_a_dataset_nothing_aligned_names_the_unaligned_comparison(tmp_path):
    """issue 27 item 9: `flexid fit --dataset D` with the default `compare_unaligned: true` read the default
    `--unaligned datasets/flexarm` (another rig) and failed on it without naming the key; a dataset of other
    recordings (another episode count) would have been compared without a word."""
    mine = nonlinear_dataset(tmp_path / "mine", episodes=3, frames=200, seed=0)
    other = nonlinear_dataset(tmp_path / "other", episodes=4, frames=200, seed=5)
    signals = {
        "inputs": [SignalParams(feature="observation.force")],
        "outputs": [SignalParams(feature="observation.position")],
    }
    params = load_params("params.smoke.yaml").model_copy(
        update={"fit": FitParams(models=[ModelSpecParams(name="fir", input_taps=[1, 2], **signals)])}
    )
    out = tmp_path / "out"
    for unaligned, why in ((tmp_path / "nowhere", "not a flexid dataset"), (other, "4 episode")):
        with pytest.raises(FlexidError, match=rf"{why}.*fit\.compare_unaligned: false"):
            fit.run(params, mine, unaligned, out / "models", out / "fit.json", out / "plots")
        assert not (out / "fit.json").exists() and not (out / "models").exists()


# -- item 5: training: free_run on a single recording (contiguous blocks) -----------------------------------


def _free_run_fit(root, horizon_frames: int) -> dict:
    """A NARX with `training: free_run` fitted on one recording (split auto → contiguous blocks)."""
    dataset = nonlinear_dataset(root / "one", episodes=1, frames=600, seed=3)
    narx = ModelSpecParams(
        name="narx",
        input_taps=[1, 2],
        output_taps=[1, 2],
        training="free_run",
        inputs=[SignalParams(feature="observation.force")],
        outputs=[SignalParams(feature="observation.position")],
    )
    params = load_params("params.smoke.yaml").model_copy(
        update={
            "fit": FitParams(
                models=[narx],
                network={"hidden": [4]},
                lm={"epochs": 8},
                free_run={"horizon_frames": horizon_frames, "epochs": 4},
                search={"initialisations": 1},
                fractions=[0.6, 0.2, 0.2],
                loeo=False,
                compare_unaligned=False,
                compare_random_split=False,
                anchors={"sysidentpy": False, "n4sid": False},
            )
        }
    )
    return fit.run(params, dataset, dataset, root / "models", root / "fit.json", root / "plots")


def _simulation_error_records(metrics: dict) -> list[dict]:
    rows = metrics["models"]["narx"]["network"]["selection"]["table"]
    return [row["simulation_error"] for row in rows if "simulation_error" in row]


def test_free_run_on_a_single_recording_is_refined_or_says_why_in_the_log(tmp_path, caplog):
    """issue 27 item 5: one recording is cut into contiguous blocks; its NARX is refined on windows of the
    training block (and stopped on the validation block's), and a horizon no block holds is a logged skip."""
    with caplog.at_level(logging.WARNING, logger="flexid.fit"):
        refined = _free_run_fit(tmp_path / "short", horizon_frames=40)
    assert refined["models"]["narx"]["split"]["scheme"] == "blocks"
    records = _simulation_error_records(refined)
    assert records and all(r["windows"]["train"] >= 5 and r["windows"]["val"] >= 1 for r in records)
    assert all(r["epochs"] >= 1 and isinstance(r["kept"], bool) for r in records)
    assert "refinement skipped" not in caplog.text
    # the validation block is 120 frames: no window of 2 + 400 fits, which the log says, naming the model
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="flexid.fit"):
        skipped = _free_run_fit(tmp_path / "long", horizon_frames=400)
    assert all("skipped" in r for r in _simulation_error_records(skipped))
    assert re.search(
        r"narx: training: free_run refinement skipped \(no valid window of 402 frames in the training or "
        r"validation part\); the series-parallel fit is kept",
        caplog.text,
    ), caplog.text
    assert caplog.text.count("refinement skipped") == 1  # once, not once per candidate
