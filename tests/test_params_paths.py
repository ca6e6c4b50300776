"""Issue 25's params checks: a key that does not apply to a stream's format, a recording named twice, a
file outside its episode folder, `scale: 0` and over-long path components are refused before any file is
read, each naming its key path."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import ParamsError
from pipeline.params import parse_params

MCAP = {
    "feature": "action",
    "file": "rig.mcap",
    "format": "mcap",
    "topic": "/j",
    "field": "position",
    "unit": "rad",
}
RIG = {
    "links": [
        {
            "name": n,
            "material": "steel",
            "length_m": 0.44,
            "radius_m": 0.005,
            "youngs_modulus_pa": 1e11,
            "shear_modulus_pa": 7e10,
            "density_kg_m3": 8000,
        }
        for n in ("link1", "link2")
    ]
}


def _parse(stream: dict | None = None, **ingest):
    return parse_params({"rig": RIG, "ingest": {"streams": [stream or MCAP], **ingest}}, "test params")


@pytest.mark.parametrize(
    "key,value",
    [
        ("time_scale", 0.01),
        ("rate_hz", 100.0),
        ("columns", ["a"]),
        ("typestore", "ros2_humble"),
        ("rigid_body", "tip"),
    ],
)
def test_a_key_the_format_does_not_read_is_refused(key, value):
    with pytest.raises(ParamsError, match=rf"ingest\.streams\.0.*{key}: not read by format mcap"):
        _parse({**MCAP, key: value})


def test_the_keys_of_the_format_are_accepted():
    _parse({**MCAP, "typestore": "ros2_humble", "format": "ros"})
    _parse(
        {
            "feature": "action",
            "file": "log.csv",
            "format": "csv",
            "time": "t",
            "columns": ["q"],
            "time_scale": 0.001,
        }
    )


@pytest.mark.parametrize("again", ["circle_00", "./circle_00", "circle_00/"])
def test_a_recording_named_twice_is_refused(again):
    with pytest.raises(ParamsError, match=r"ingest\.episodes.*\['circle_00'\] named more than once"):
        _parse(episodes=["circle_00", "random_00", again])


@pytest.mark.parametrize("name", ["../circle_00", "/data/circle_00", "a/../../b"])
def test_an_episode_outside_episodes_dir_is_refused(name):
    with pytest.raises(ParamsError, match=r"ingest\.episodes.*an episode is a sub-folder of episodes_dir"):
        _parse(episodes=[name])


@pytest.mark.parametrize(
    "file", ["../random_00/rig.mcap", "/data/tracker.csv", "sub/../../x.mcap", "C:\\logs\\x.mcap"]
)
def test_a_file_outside_its_episode_folder_is_refused(file):
    with pytest.raises(ParamsError, match=r"ingest\.streams\.0.*: a file outside its episode folder"):
        _parse({**MCAP, "file": file})


def test_a_per_episode_file_outside_its_folder_is_refused_naming_the_episode():
    with pytest.raises(ParamsError, match=r"files\.circle_00 '\.\./random_00/rig\.mcap': a file outside"):
        _parse({**MCAP, "files": {"circle_00": "../random_00/rig.mcap"}})


def test_a_lerobot_source_may_name_its_dataset_anywhere():
    stream = {
        "feature": "action",
        "format": "lerobot",
        "field": "action",
        "file": "/data/so101",
        "unit": "deg",
    }
    _parse(stream)


def test_scale_zero_is_refused():
    with pytest.raises(ParamsError, match=r"ingest\.streams\.0\.scale.*scale 0 makes every value the offset"):
        _parse({**MCAP, "scale": 0.0})


@pytest.mark.parametrize(
    "where,ingest,stream",
    [
        ("episodes_dir", {"episodes_dir": "raw/" + "d" * 256}, None),
        (r"episodes\[0\]", {"episodes": ["e" * 300]}, None),
        (r"streams\[0\]\.file", {}, {**MCAP, "file": "f" * 252 + ".mcap"}),
        (r"streams\[0\]\.files\.circle_00", {}, {**MCAP, "files": {"circle_00": "g" * 256}}),
    ],
)
def test_a_path_component_longer_than_a_file_name_is_refused_with_its_key(where, ingest, stream):
    with pytest.raises(
        ParamsError, match=rf"ingest\.{where}: the path component .* is 2\d\d|ingest\.{where}.* is 300 bytes"
    ):
        _parse(stream, **ingest)


def test_a_reversed_plausible_range_is_refused():
    with pytest.raises(ParamsError, match=r"plausible_range.*lowest < highest"):
        _parse({**MCAP, "plausible_range": [5.0, -5.0]})


def test_one_recording_under_two_folder_names_is_refused(tmp_path):
    from pipeline.errors import IngestError
    from pipeline.ingestion import items

    (tmp_path / "circle_00").mkdir()
    (tmp_path / "circle_01").symlink_to(tmp_path / "circle_00", target_is_directory=True)
    ingest = _parse(episodes_dir=str(tmp_path)).ingest
    with pytest.raises(IngestError, match=r"circle_01: the same recording as .*circle_00"):
        items._episode_folders(ingest)


def test_a_log_linked_from_another_episode_folder_is_stated(tmp_path, caplog, monkeypatch):
    from pipeline.ingestion import items

    # the one-byte log holds no topic index: the name check before the read (tested in test_first_hour.py)
    # would refuse it, and this test is about the statement of the link alone
    monkeypatch.setattr(items.registry, "check_names", lambda spec, path: None)

    for name in ("circle_00", "random_00"):
        (tmp_path / name).mkdir()
    (tmp_path / "circle_00" / MCAP["file"]).write_bytes(b"x")
    (tmp_path / "random_00" / MCAP["file"]).symlink_to(Path("..") / "circle_00" / MCAP["file"])
    ingest = _parse(episodes_dir=str(tmp_path)).ingest
    with caplog.at_level("WARNING", logger="flexid.ingest"):
        items.preflight_files(ingest)
    stated = [r.getMessage() for r in caplog.records if "outside its episode folder" in r.getMessage()]
    assert len(stated) == 1 and "random_00" in stated[0], stated
