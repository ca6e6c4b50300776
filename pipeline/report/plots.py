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


def correlation_curves(path: Path, joints: dict, tip, priors: dict) -> None:
    """Normalised cross-correlation against lag for each joint (and the tip), with the estimate marked."""
    plt = _pyplot()
    panels = list(joints.items()) + ([("tip", tip)] if tip is not None else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (name, estimate) in zip(axes[0], panels, strict=True):
        if len(estimate.corr):
            ax.plot(estimate.lags_s, estimate.corr, lw=1.2)
        if estimate.delay_s is not None:
            ax.axvline(estimate.delay_s, color="C1", lw=1, label=f"peak {estimate.delay_s:.4f} s")
        if estimate.ci_s is not None:
            ax.axvspan(*estimate.ci_s, color="C1", alpha=0.25, label="95 % interval")
        if name in priors:
            ax.axvline(
                priors[name].prior_s,
                color="C2",
                ls="--",
                lw=1,
                label=f"wave prior {priors[name].prior_s:.4f} s",
            )
        title = name if estimate.reason is None else f"{name}: no reliable estimate"
        ax.set(title=title, xlabel="lag (s)", ylabel="normalised correlation")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[1]:  # a refused joint has no peak, interval or prior to label
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save(fig, path)
    plt.close(fig)


def lead_sweep(path: Path, sweep: dict) -> None:
    """The seed's Table 3 as a picture: MSE of a quick forward model per candidate lead."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, marker in (("train_mse", "o"), ("val_mse", "s"), ("test_mse", "^")):
        ax.semilogy(sweep["leads_s"], sweep[key], marker=marker, lw=1, label=key.replace("_mse", ""))
    ax.axvline(
        sweep["best_lead_s"], color="k", ls=":", lw=1, label=f"best (validation) {sweep['best_lead_s']:.3f} s"
    )
    if sweep.get("xcorr_tip_delay_s") is not None:
        ax.axvline(
            sweep["xcorr_tip_delay_s"],
            color="C3",
            ls="--",
            lw=1,
            label=f"cross-correlation {sweep['xcorr_tip_delay_s']:.3f} s",
        )
    ax.set(xlabel="lead of the response (s)", ylabel="MSE (m²)", title="lead sweep (seed Table 3)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    save(fig, path)
    plt.close(fig)


def training_curves(path: Path, curves: dict[str, dict]) -> None:
    """Training, validation and test MSE (scaled units) per epoch, as trainlm's performance plot."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(curves), figsize=(6 * len(curves), 4), squeeze=False)
    for ax, (kind, history) in zip(axes[0], curves.items(), strict=True):
        for key in ("train", "val", "test"):
            ax.semilogy(history[key], lw=1.2, label=key)
        best = int(np.nanargmin(history["val"])) if np.isfinite(history["val"]).any() else None
        if best is not None:
            ax.axvline(best, color="k", ls=":", lw=1, label=f"best validation (epoch {best})")
        ax.set(title=f"{kind} model: Levenberg–Marquardt", xlabel="epoch", ylabel="MSE (scaled units)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, path)
    plt.close(fig)


def finetune_learning(path: Path, curves: list[dict]) -> None:
    """The DQN's learning curves: return per episode (pre-training, then fine-tuning) and the mean TD loss."""
    plt = _pyplot()
    fig, (ax_return, ax_loss) = plt.subplots(1, 2, figsize=(12, 4))
    x = np.arange(len(curves))
    for phase, colour in (("pretrain", "C0"), ("finetune", "C1")):
        index = [i for i, row in enumerate(curves) if row["phase"] == phase]
        label = "pre-training (nominal robot)" if phase == "pretrain" else "fine-tuning (randomised ±10 %)"
        ax_return.plot(x[index], [curves[i]["return"] for i in index], "o-", ms=3, color=colour, label=label)
        losses = [(i, curves[i]["td_loss"]) for i in index if curves[i]["td_loss"] is not None]
        if losses:
            ax_loss.semilogy(*zip(*losses, strict=True), "o-", ms=3, color=colour, label=label)
    ax_return.set(xlabel="episode", ylabel="return (−Σ cost per decision)", title="episode return")
    ax_loss.set(xlabel="episode", ylabel="mean Huber TD loss", title="TD loss")
    for ax in (ax_return, ax_loss):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    save(fig, path)
    plt.close(fig)


def force_error_traces(path: Path, time_s: np.ndarray, traces: dict[str, np.ndarray], title: str) -> None:
    """Force error over time, one line per controller (seed 000's Figure 1)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, (name, force_error_n) in enumerate(traces.items()):
        style = {"color": "k", "ls": "--", "lw": 1.0} if name == "floor" else {"color": f"C{i}", "lw": 1.0}
        ax.plot(time_s[: len(force_error_n)], force_error_n, label=name, **style)
    ax.set(xlabel="time (s)", ylabel="|contact force − desired| (N)", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, path)
    plt.close(fig)
