"""Moving a response in time: each column advanced by its own (sub-sample) delay, by linear interpolation,
and the aligned dataset's episodes built that way.

Why linear interpolation: the delays are fractions of a frame and the signals are sampled well above their
bandwidth (100 fps against a servo loop of a few hertz), so the interpolation error is far below the sensor
noise, and a bool validity column can be shifted the same way (a shifted frame is valid only where both
frames it is interpolated from are). Nothing is extrapolated: an episode loses the frames its largest
advance runs past.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline import parallel
from pipeline.errors import FlexidError
from pipeline.lerobot_io import writer
from pipeline.parallel import SERIAL, Workers


def advance_episode(values: np.ndarray, delays_frames: np.ndarray) -> np.ndarray:
    """Each column advanced by its own (sub-sample) number of frames: column k at t + delay_k."""
    out = np.empty_like(values, dtype=float)
    n = len(values)
    for k in range(values.shape[1]):
        out[:, k] = np.interp(np.arange(n) + delays_frames[k], np.arange(n), values[:, k])
    return out


def shift_episode(values: np.ndarray, valid: np.ndarray, frames: float) -> tuple[np.ndarray, np.ndarray]:
    """values(t + frames) by linear interpolation; past the end (or between invalid frames) invalid."""
    n = len(values)
    shifted = advance_episode(np.nan_to_num(values), np.full(values.shape[1], frames))
    both = advance_episode(valid[:, None].astype(float), np.array([frames]))[:, 0] >= 1.0 - 1e-9
    inside = np.arange(n) + frames <= n - 1
    return shifted, both & inside


def applied_advances(
    joint_feature: str, joints: dict, tip_feature: str | None, tip_entry: dict | None
) -> dict[str, list[float | None]]:
    """What the aligned dataset applies, per feature and channel: reliable delays only. A channel without
    one stays where it is and its advance is None (not 0: zero would read as a measured 'no delay'); the
    tip's advance is the tracker clock estimate plus the tip's delay, the same on its three axes."""
    applied: dict[str, list[float | None]] = {
        joint_feature: [j["delay_s"] for j in joints.values()]  # None where refused
    }
    if tip_entry is not None:
        clock_s = tip_entry["_clock_shift_s"]
        tip_delay = tip_entry["delay_s"]
        if clock_s or tip_delay is not None:
            total = clock_s + (tip_delay or 0.0)
            applied[tip_feature] = [total] * 3
    return applied


def _aligned_episode(
    features: dict, delays: dict[str, np.ndarray], fps: float, cut: int, item: tuple[int, dict]
) -> writer.Episode:
    """One episode's responses advanced by their delays, less the last `cut` frames (a task of its own)."""
    index, columns = item
    n = len(next(iter(columns.values())))
    keep = n - cut
    frames = {}
    for name, feature in features.items():
        values = columns[name].reshape(n, -1)
        base = name[: -len("_valid")] if name.endswith("_valid") else name
        if base in delays:
            frames_delay = np.nan_to_num(np.asarray(delays[base], dtype=float)) * fps
            if feature["dtype"] == "bool":
                # a shifted frame is valid only if both frames it is interpolated from are
                shifted = advance_episode(values.astype(float), np.full(values.shape[1], frames_delay.max()))
                values = shifted >= 1.0 - 1e-9
            else:
                values = advance_episode(values, frames_delay)
        frames[name] = values[:keep].astype(np.float32 if feature["dtype"] == "float32" else bool)
    return writer.Episode(f"episode_{index:03d}", frames)


def _checked_cut(delays: dict[str, list[float | None]], fps: float, lengths: list[int]) -> int:
    """The frames every episode loses: those the largest advance runs past (no frame is extrapolated)."""
    largest = max((float(np.nanmax(np.asarray(d, dtype=float))) for d in delays.values()), default=0.0)
    largest = 0.0 if not np.isfinite(largest) else largest
    cut = int(np.ceil(max(largest, 0.0) * fps + 1e-9))
    for index, length in enumerate(lengths):
        if length - cut < 2:
            raise FlexidError(f"episode {index}: {length} frames cannot be advanced by {largest:.3f} s")
    return cut


def realigned_episodes(
    episodes: list[dict[str, np.ndarray]],
    dtypes: dict[str, str],
    delays: dict[str, list[float | None]],
    fps: float,
) -> list[dict[str, np.ndarray]]:
    """Unaligned episodes (feature -> columns, as `lerobot_io.dataset.load_dataset` reads them) advanced by
    `delays` exactly as `aligned_episodes` writes the aligned dataset: the same interpolation, the same cut
    (from the largest advance of every feature in `delays`, present or not) and the same float32/bool
    values, so that the aligned dataset's frames come back bit for bit from the delays it applied.
    `dtypes`: each feature's dtype (the dataset's `features[name]["dtype"]`). In-process: a fold's handful
    of episodes (fit's leave-one-episode-out folds apply the delays align estimated without their test
    episode)."""
    cut = _checked_cut(delays, fps, [len(next(iter(e.values()))) for e in episodes])
    features = {name: {"dtype": dtypes[name]} for name in episodes[0] if dtypes[name] in ("float32", "bool")}
    out = []
    for index, columns in enumerate(episodes):
        shifted = _aligned_episode(features, delays, fps, cut, (index, {k: columns[k] for k in features}))
        # the shape load_dataset reads back (a bool flag may be one-dimensional)
        out.append({k: v.reshape((len(v), *columns[k].shape[1:])) for k, v in shifted.frames.items()})
    return out


def aligned_episodes(
    dataset_cols: dict[str, np.ndarray],
    parts: list[slice],
    features: dict[str, dict],
    delays: dict[str, list[float | None]],
    fps: float,
    workers: Workers = SERIAL,
) -> list[writer.Episode]:
    """Responses advanced by their delays; every episode loses the frames its largest advance runs past.
    Episode by episode on `workers` (each episode's shift reads that episode only)."""
    cut = _checked_cut(delays, fps, [part.stop - part.start for part in parts])
    shifted = {k: v for k, v in features.items() if v["dtype"] in ("float32", "bool")}
    return parallel.map_items(
        functools.partial(_aligned_episode, shifted, delays, fps, cut),
        [(index, {name: dataset_cols[name][part] for name in shifted}) for index, part in enumerate(parts)],
        workers,
        desc="align: shifting episodes",
        names=[f"episode {i}" for i in range(len(parts))],
        unit="episode",
    )
