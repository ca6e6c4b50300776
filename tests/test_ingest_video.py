"""Video through OpenCV into a LeRobot video feature, read back through lerobot (PyAV backend)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import IngestError
from pipeline.lerobot_io import reader
from pipeline.stages import ingest
from tests.ingest_helpers import ingest_params

pytestmark = pytest.mark.slow
FPS = 20
FRAMES = 40


def _write_video(path, frames=FRAMES, fps=FPS):
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (64, 48))
    assert writer.isOpened()
    for k in range(frames):
        image = np.full((48, 64, 3), 40 + 4 * k, dtype=np.uint8)  # brightness encodes the frame number
        writer.write(image)
    writer.release()


def _episode(tmp_path):
    folder = tmp_path / "episodes" / "take"
    folder.mkdir(parents=True)
    _write_video(folder / "camera.mp4")
    (folder / "enc.csv").write_text("t,q\n" + "".join(f"{k / 100:.2f},{k / 100:.2f}\n" for k in range(200)))
    return folder


def _params(default_raw, tmp_path):
    """The encoder log as the reference clock and the camera as a video feature, from _episode's folder."""
    streams = [
        {
            "feature": "observation.state",
            "file": "enc.csv",
            "format": "csv",
            "time": "t",
            "columns": ["q"],
            "unit": "rad",
        },
        {"feature": "observation.images.wrist", "file": "camera.mp4", "format": "video"},
    ]
    return ingest_params(
        default_raw, streams, fps=FPS, episodes_dir=str(tmp_path / "episodes"), reference="observation.state"
    )


def test_video_feature_round_trip(default_raw, tmp_path):
    _episode(tmp_path)
    params = _params(default_raw, tmp_path)
    metrics = ingest.run(params, tmp_path / "ds", tmp_path / "m.json")
    dataset = reader.open_dataset(tmp_path / "ds")
    assert dataset.features["observation.images.wrist"]["dtype"] == "video"
    assert dataset.features["observation.images.wrist"]["shape"] == (48, 64, 3)
    assert len(dataset) == FRAMES  # the camera's 2 s at 20 fps: the span both streams cover
    entry = metrics["per_episode"]["take"]["streams"]["observation.images.wrist"]
    assert entry["samples"] == FRAMES and entry["native_rate_hz"] == pytest.approx(FPS, rel=1e-3)
    for k in (0, 13, FRAMES - 1):
        image = dataset[k]["observation.images.wrist"]  # (3, H, W) float in [0, 1], decoded by PyAV
        assert tuple(image.shape) == (3, 48, 64)
        assert float(image.mean()) * 255 == pytest.approx(40 + 4 * k, abs=8)  # AV1 is lossy: ±8/255


def test_corrupt_video_is_refused(default_raw, tmp_path):
    folder = _episode(tmp_path)
    data = (folder / "camera.mp4").read_bytes()
    (folder / "camera.mp4").write_bytes(data[:200])
    params = _params(default_raw, tmp_path)
    with pytest.raises(
        IngestError, match=r"camera\.mp4: (OpenCV cannot open|the video has no decodable frames)"
    ):
        ingest.run(params, tmp_path / "ds", tmp_path / "m.json")
    assert not (tmp_path / "ds").exists()
