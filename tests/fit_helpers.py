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


# the nonlinear system's features as a dataset holds them (meta/info.json) and their units (meta/flexid.json)
NONLINEAR_NAMES = {"observation.force": ["drive"], "observation.position": ["carriage"]}
NONLINEAR_UNITS = {"observation.force": "N", "observation.position": "m"}
NONLINEAR_FEATURES = {k: {"shape": [1], "names": v} for k, v in NONLINEAR_NAMES.items()}
NONLINEAR_PROVENANCE = {"units": NONLINEAR_UNITS}


def nonlinear_dataset(root: Path, episodes: int, frames: int, seed: int, amplitude: float = 1.0) -> Path:
    data = []
    for k in range(episodes):
        u, y = nonlinear_system(frames, seed + k, amplitude)
        data.append({"observation.force": u, "observation.position": y})
    return write_dataset(root, data, NONLINEAR_NAMES, NONLINEAR_UNITS)


def channel_spreads(root: Path, feature: str) -> dict[str, float]:
    """Each channel's standard deviation over a dataset's frames, keyed as fit.json names channels."""
    from pipeline.lerobot_io import reader

    dataset = reader.open_dataset(root)
    values = np.asarray(reader.columns(dataset, [feature])[feature], dtype=float).reshape(len(dataset), -1)
    names = dataset.features[feature]["names"]
    return {f"{feature}[{name}]": float(np.nanstd(values[:, k])) for k, name in enumerate(names)}


# An error ten times the output's own spread is a model that has left the data: a one-step or free-run
# prediction that bad is reported as diverged, or it is a defect (a 1e11 mm N4SID is not a baseline).
SANE_ERROR_SPREADS = 10.0


def assert_anchors_sane(anchors: dict, spread: float | dict[str, float]) -> None:
    """Every anchor either failed and says why, or, in each mode, scored rows and is reported diverged (no
    numbers), or has finite per-channel RMSEs under SANE_ERROR_SPREADS times the output's standard deviation
    (`spread`: one number, or one per channel name as fit.json names them)."""
    assert anchors, "no anchor ran"
    for name, anchor in anchors.items():
        if "failed" in anchor:
            assert anchor["failed"].strip(), name
            continue
        for mode in ("one_step", "free_run"):
            score = anchor[mode]
            assert score["rows"] > 0, (name, mode)
            for channel, entry in score["channels"].items():
                if score["diverged"]:
                    assert entry["rmse"] is None and entry["fit_percent"] is None, (name, mode, channel)
                    continue
                bound = SANE_ERROR_SPREADS * (spread[channel] if isinstance(spread, dict) else spread)
                rmse = entry["rmse"]
                assert rmse is not None and np.isfinite(rmse) and rmse < bound, (
                    f"anchor {name} {mode} {channel}: RMSE {rmse} against a bound of {bound:.3g} "
                    f"({SANE_ERROR_SPREADS:g} times the output's spread), and not reported as diverged"
                )
