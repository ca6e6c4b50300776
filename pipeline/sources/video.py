"""Video files through OpenCV: frames (RGB, uint8) with their presentation timestamps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import IngestError
from pipeline.params import StreamSpec
from pipeline.sources.stream import Stream, require_file


@dataclass
class VideoStream(Stream):
    frames: np.ndarray | None = None  # (n, height, width, 3) uint8, RGB


def _capture(path: Path):
    import cv2

    require_file(path)
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise IngestError(f"{path}: OpenCV cannot open this video (corrupt or unknown codec)")
    return cv2, capture


def read(spec: StreamSpec, path: Path) -> list[Stream]:
    cv2, capture = _capture(path)
    frames, stamps = [], []
    try:
        nominal_fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            stamps.append(capture.get(cv2.CAP_PROP_POS_MSEC) / 1e3)
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise IngestError(f"{path}: the video has no decodable frames (truncated or corrupt?)")
    time_s = np.array(stamps)
    notes = []
    if len(time_s) > 1 and not np.all(np.diff(time_s) > 0):
        if nominal_fps <= 0:
            raise IngestError(f"{path}: frames carry no usable timestamps and the container no frame rate")
        time_s = np.arange(len(frames)) / nominal_fps
        notes.append(f"frame timestamps unusable; frame index / {nominal_fps:g} fps used")
    if spec.rate_hz is not None:
        time_s = np.arange(len(frames)) / spec.rate_hz
        notes.append(f"frame times from rate_hz = {spec.rate_hz:g}")
    stream = VideoStream(
        spec.feature,
        str(path),
        "video",
        time_s,
        np.arange(len(frames), dtype=float)[:, None],
        ["frame"],
        "1",
        frames=np.stack(frames),
    )
    stream.notes.extend(notes)
    return [stream]


def inspect(path: Path) -> list[str]:
    cv2, capture = _capture(path)
    try:
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = capture.get(cv2.CAP_PROP_FPS)
        width, height = (
            int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        )
    finally:
        capture.release()
    duration = count / fps if fps else float("nan")
    return [f"{path}: video, {count} frames at {fps:g} fps ({duration:.2f} s), {width}×{height}"]
