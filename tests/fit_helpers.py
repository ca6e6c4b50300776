"""Small LeRobot datasets for the fit tests: a known nonlinear system (the truth is exact) and the DaISy
robot arm, written through flexid's own writer with provenance that names each feature's unit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.lerobot_io import writer


def write_dataset(
    root: Path, episodes: list[dict[str, np.ndarray]], names: dict[str, list[str]], units: dict[str, str]
) -> Path:
    features = {k: writer.float_feature(v) for k, v in names.items()}
    provenance = {
        "repo_id": f"test/{root.name}",
        "episodes": [
            {"index": i, "streams": {k: {"unit": units[k]} for k in names}} for i in range(len(episodes))
        ],
    }
    rows = [
        writer.Episode(
            f"ep{i}", {k: np.asarray(v, dtype=np.float32).reshape(len(v), -1) for k, v in e.items()}
        )
        for i, e in enumerate(episodes)
    ]
    writer.write(root, provenance["repo_id"], 100, features, rows, "test", "test", provenance)
    return root


def nonlinear_system(n: int, seed: int, amplitude: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """y(t) = 1.2 y(t−1) − 0.5 y(t−2) − 0.1 y(t−1)³ + 0.6 tanh(2 u(t−1)): a saturating actuator into a
    lightly damped second-order plant, driven by a held random input (5 frames a level)."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-amplitude, amplitude, n // 5 + 1), 5)[:n]
    y = np.zeros(n)
    for t in range(2, n):
        y[t] = 1.2 * y[t - 1] - 0.5 * y[t - 2] - 0.1 * y[t - 1] ** 3 + 0.6 * np.tanh(2 * u[t - 1])
    return u, y


def nonlinear_dataset(root: Path, episodes: int, frames: int, seed: int, amplitude: float = 1.0) -> Path:
    data = []
    for k in range(episodes):
        u, y = nonlinear_system(frames, seed + k, amplitude)
        data.append({"observation.force": u, "observation.position": y})
    return write_dataset(
        root,
        data,
        {"observation.force": ["drive"], "observation.position": ["carriage"]},
        {"observation.force": "N", "observation.position": "m"},
    )
