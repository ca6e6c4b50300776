"""`flexid ingest --inspect`: what a .mat's layout says (time fields, rate, orientation) and LeRobot datasets
from any of their files, v2.1 ones included."""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.io

from pipeline.errors import IngestError
from pipeline.sources import registry
from tests.ingest_helpers import real
from tests.lerobot_v21 import write_v21


def _line(lines: list[str], field: str) -> str:
    matches = [line for line in lines if line.split()[0] == field]
    assert len(matches) == 1, (field, lines)
    return matches[0]


def test_mat_time_field_rate_and_orientation():
    lines = registry.inspect(real("kuka_kr300", "recorded_FF_A_08ms.mat"))
    text = "\n".join(lines)
    assert "time field rec.time_cont: 2501 samples, 250 Hz" in text
    assert "counter field rec.time_disc" in text  # 0, 1, 2, ...: an index, not seconds
    assert "time field rec.time_disc" not in text
    assert _line(lines, "rec.act_pos_se_deg").endswith("channels × samples (6 channels): transpose: true")
    assert _line(lines, "ref_kin.phi_r_all").endswith("samples × channels (6 channels)")
    assert "transpose" not in _line(lines, "para.u")  # a vector of per-axis constants has no orientation


def test_mat_rate_from_a_millisecond_time_field_and_without_one(tmp_path):
    t_ms = np.arange(500) * 2.0  # 500 Hz in milliseconds
    path = tmp_path / "log.mat"
    scipy.io.savemat(path, {"t": t_ms, "volts": np.zeros((500, 3)), "currents": np.zeros((2, 500))})
    text = "\n".join(registry.inspect(path))
    assert re.search(
        r"time field t: 500 samples, 0\.5 Hz if in seconds", text
    )  # 500 Hz with time_scale 0.001
    assert re.search(r"currents .*channels × samples \(2 channels\): transpose: true", text)
    assert re.search(r"volts .*samples × channels \(3 channels\)", text)

    bare = tmp_path / "bare.mat"
    scipy.io.savemat(bare, {"signals": np.zeros((4, 1000))})
    text = "\n".join(registry.inspect(bare))
    assert "no time field" in text and "rate_hz" in text
    assert re.search(r"signals .*channels × samples\? \(4 channels\): transpose: true", text)


@pytest.mark.parametrize(
    "relative",
    ["", "meta/info.json", "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"],
)
def test_lerobot_v3_from_any_of_its_files(relative):
    root = real("lerobot_v30_so101")
    lines = registry.inspect(root / relative if relative else root)
    assert lines[0].startswith(f"{root}: LeRobot dataset v3.0, 4 episodes, 1492 frames at 30 fps")
    assert any(line.split()[0] == "observation.state" for line in lines[1:])


def test_lerobot_v21_partial_copy(tmp_path):
    root = write_v21(tmp_path / "v21", [40, 50, 60], present=[0, 2])
    for target in (root, root / "meta" / "info.json", root / "data" / "chunk-000" / "episode_000002.parquet"):
        lines = registry.inspect(target)
        assert lines[0].startswith(f"{root}: LeRobot dataset v2.1, 3 episodes (2 present here), 150 frames")
        assert "converts it to v3.0 offline" in lines[1]


def test_parquet_outside_a_dataset(tmp_path):
    lone = tmp_path / "x" / "file.parquet"
    lone.parent.mkdir()
    lone.write_bytes(b"PAR1")
    with pytest.raises(IngestError, match=r"not inside a LeRobot dataset \(no meta/info.json"):
        registry.inspect(lone)
