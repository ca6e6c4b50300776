"""Plots written by the stages. Matplotlib runs headless (Agg) and every figure is saved atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.fsutil import atomic_file


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(figure, path: Path) -> None:
    with atomic_file(path, "wb") as handle:
        figure.savefig(handle, format=path.suffix.lstrip(".") or "png", dpi=110, bbox_inches="tight")


def circle_tracking(
    path: Path,
    time_s: np.ndarray,
    target_m: np.ndarray,
    tip_m: np.ndarray,
    tracker_time_s: np.ndarray,
    tracker_m: np.ndarray,
    lag_s: float,
    expected_lag_s: float,
) -> None:
    """The circle in the Y–Z plane (target, true tip, tracked samples) and Z over time, showing the lag."""
    plt = _pyplot()
    fig, (ax_plane, ax_time) = plt.subplots(1, 2, figsize=(12, 5))
    ax_plane.plot(target_m[:, 1], target_m[:, 2], "k--", lw=1, label="target (IK input)")
    ax_plane.plot(
        tracker_m[:, 1], tracker_m[:, 2], ".", color="C1", ms=1.5, alpha=0.35, label="tracker samples"
    )
    ax_plane.plot(tip_m[:, 1], tip_m[:, 2], "C0", lw=1.0, label="tip (simulated)")
    ax_plane.set(xlabel="Y (m)", ylabel="Z (m)", title="tip in the Y–Z plane", aspect="equal")
    ax_plane.legend(loc="upper right", fontsize=8)
    ax_time.plot(time_s, target_m[:, 2], "k--", lw=1, label="target Z")
    ax_time.plot(time_s, tip_m[:, 2], "C0", lw=1.2, label="tip Z")
    ax_time.set(
        xlabel="time (s)",
        ylabel="Z (m)",
        title=f"tip lags the target by {lag_s:.3f} s (1/Kv = {expected_lag_s:.3f} s)",
    )
    ax_time.legend(fontsize=8)
    ax_time.grid(alpha=0.3)
    save(fig, path)
    plt.close(fig)
