"""Align's per-episode work (correlation sums, forward kinematics, shifted episodes) on two Ray workers gives
the bytes it gives serially: the same align.json and the same aligned dataset."""

from __future__ import annotations

import shutil

import numpy as np

from pipeline.lerobot_io import writer
from pipeline.params import parse_params
from pipeline.sim import kinematics
from pipeline.stages import align
from tests.conftest import with_updates

FPS = 100


def _smooth(rng: np.random.Generator, n: int, width: int) -> np.ndarray:
    kernel = np.hanning(width) / np.hanning(width).sum()
    return np.stack([np.convolve(rng.normal(size=n + width), kernel, "same")[:n] for _ in range(3)], axis=1)


def _rig_dataset(root, params, episodes: int = 4, frames: int = 700) -> None:
    """Commands, encoders 8 frames behind them, and a tracked tip (rigid FK of the encoders, noisy, with
    dropouts) 3 frames behind that: enough motion for every estimate align makes."""
    rng = np.random.default_rng(3)
    lengths = (params.rig.links[0].length_m, params.rig.links[1].length_m)
    out = []
    for index in range(episodes):
        command = 0.3 * _smooth(rng, frames + 20, 60) / 0.05 + np.array([0.0, 0.6, -0.8])
        state = command[12:-8]
        tip = kinematics.forward(command[9:-11], lengths, params.rig.shoulder_height_m)
        tip = tip + rng.normal(scale=1e-4, size=tip.shape)
        valid = rng.random(frames) > 0.02
        out.append(
            writer.Episode(
                f"ep{index}",
                {
                    "action": command[20:].astype(np.float32),
                    "observation.state": state.astype(np.float32),
                    "observation.tip_position": tip.astype(np.float32),
                    "observation.tip_position_valid": valid[:, None],
                },
            )
        )
    joints = ["joint1", "joint2", "joint3"]
    features = {
        "action": writer.float_feature(joints),
        "observation.state": writer.float_feature(joints),
        "observation.tip_position": writer.float_feature(["x", "y", "z"]),
        "observation.tip_position_valid": writer.valid_feature(),
    }
    provenance = {"created_by": "flexid test ingest", "repo_id": "test/rig", "params": {"task": "t"}}
    writer.write(root, "test/rig", FPS, features, out, "t", "test", provenance)


def test_align_gives_the_same_bytes_on_two_workers_as_serially(tmp_path, default_raw, ray_two_workers):
    raw = with_updates(
        default_raw,
        {"align.bootstrap": 40, "align.lead_sweep.bootstrap": 100, "align.lead_sweep.range_s": [0.0, 0.2]},
    )
    params = parse_params(raw, "params.yaml")
    _rig_dataset(tmp_path / "ds", params)
    outputs = {}
    for label, workers in (("serial", align.SERIAL), ("ray", ray_two_workers)):
        # the same output paths both times: align.json names the aligned dataset's path
        metrics = align.run(
            params,
            tmp_path / "ds",
            tmp_path / "aligned",
            tmp_path / "align.json",
            tmp_path / "plots",
            workers,
        )
        shutil.move(tmp_path / "aligned", tmp_path / f"aligned_{label}")
        outputs[label] = (metrics, (tmp_path / "align.json").read_bytes())
    serial, ray = outputs["serial"], outputs["ray"]
    # the estimates are the injected ones (a refused or wrong estimate would make this a comparison of nulls
    # or of errors), within half a frame: encoders 8 frames behind the commands, the tracked tip 3 frames
    # behind the encoders (the tracker clock's lag), so 8 frames behind the commands on the encoders' clock
    for joint in ("joint1", "joint2", "joint3"):
        assert abs(serial[0]["joints"][joint]["delay_s"] - 8 / FPS) < 0.5 / FPS, joint
    assert abs(serial[0]["tracker_clock_offset"]["residual_lag_s"] - 3 / FPS) < 0.5 / FPS
    assert abs(serial[0]["tip"]["delay_s"] - 8 / FPS) < 0.5 / FPS
    # then equal bytes
    assert serial[1] == ray[1]
    files = sorted(
        p.relative_to(tmp_path / "aligned_serial") for p in (tmp_path / "aligned_serial").rglob("*")
    )
    data_files = [f for f in files if f.suffix in (".parquet", ".json")]
    assert any(f.suffix == ".parquet" for f in data_files)
    for f in data_files:
        assert (tmp_path / "aligned_serial" / f).read_bytes() == (
            tmp_path / "aligned_ray" / f
        ).read_bytes(), f
