"""Fit one scaled network with the Levenberg–Marquardt trainer and measure it on every split."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from pipeline.nn import lm, models


@dataclass
class Fitted:
    net: models.ScaledNet
    result: lm.LMResult
    mse: dict[str, list[float]]  # per split, per output, physical units squared
    hidden: list[int]
    activation: str
    free_run: dict | None = field(default=None)  # the free-run tuning's record, where it ran


def seeded(seed: int) -> None:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)


def fit(
    x: np.ndarray,
    y: np.ndarray,
    parts: list[np.ndarray],
    hidden: list[int],
    activation: str,
    config: lm.LMConfig,
    seed: int,
    progress=None,
) -> Fitted:
    seeded(seed)
    X, Y = (
        # writable (a copy only where needed): arrays a Ray task receives from the object store are read-only
        torch.from_numpy(np.require(x, np.float64, ["C", "W"])),
        torch.from_numpy(np.require(y, np.float64, ["C", "W"])),
    )
    train, val, test = (torch.from_numpy(p) for p in parts)
    x_scaler = models.Scaler(X[train].min(0).values, X[train].max(0).values)
    y_scaler = models.Scaler(Y[train].min(0).values, Y[train].max(0).values)
    core = models.mlp(X.shape[1], hidden, Y.shape[1], activation)
    Xs, Ys = x_scaler(X), y_scaler(Y)
    result = lm.train(
        core,
        (Xs[train], Ys[train]),
        (Xs[val], Ys[val]) if len(val) else None,
        config,
        (Xs[test], Ys[test]) if len(test) else None,
        progress,
    )
    net = models.ScaledNet(core, x_scaler, y_scaler).eval()
    with torch.no_grad():
        error = (net(X) - Y).numpy()
    mse = {
        name: (error[p] ** 2).mean(axis=0).tolist() if len(p) else []
        for name, p in zip(("train", "val", "test"), parts, strict=True)
    }
    return Fitted(net, result, mse, list(hidden), activation)


def _windows(spec, episodes, segments, horizon: int):
    """Windows of memory + horizon frames from the segments (non-overlapping), as tensors (W, L, n)."""
    us, ys = [], []
    length = spec.memory + horizon
    for e, lo, hi in segments:
        ep = episodes[e]
        for start in range(lo, hi - length + 1, horizon):
            us.append(ep.u[start : start + length])
            ys.append(ep.y[start : start + length])
    if not us:
        return None
    return torch.from_numpy(np.stack(us)), torch.from_numpy(np.stack(ys))


def _simulate_windows(net: models.ScaledNet, spec, u: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Free-run over every window at once: measured outputs for the first `memory` frames, then the
    network's own outputs feed its output taps. Returns the simulated outputs after the memory frames."""
    m = spec.memory
    history = [y[:, t] for t in range(m)]
    for t in range(m, u.shape[1]):
        parts = [u[:, t - k] for k in spec.input_taps] + [history[t - k] for k in spec.output_taps]
        history.append(net(torch.cat(parts, dim=1)))
    return torch.stack(history[m:], dim=1)


def tune_free_run(net: models.ScaledNet, spec, episodes, split, params, seed: int) -> dict:
    """Tune a NARX on its simulation error over short horizons (the error that matters when the model
    runs on its own outputs), with Adam: backpropagation through `horizon_frames` steps of its own
    feedback has no cheap Jacobian for LM. Validation windows stop it (`max_fail` epochs without a new
    best); the best-validation weights are kept. Errors are in scaled output units."""
    seeded(seed)
    train_segments = split.train_segments
    val_segments = [(e, 0, len(episodes[e].y)) for e in split.episodes.get("val", [])]
    if split.scheme == "blocks":
        return {"skipped": "free-run tuning needs whole validation episodes (split by episode)"}
    train_w = _windows(spec, episodes, train_segments, params.horizon_frames)
    val_w = _windows(spec, episodes, val_segments, params.horizon_frames)
    if train_w is None or val_w is None:
        return {"skipped": f"no window of {spec.memory + params.horizon_frames} frames in the episodes"}
    y_scale = net.y_scaler.span / 2

    def loss(windows) -> torch.Tensor:
        u, y = windows
        simulated = _simulate_windows(net, spec, u, y)
        return torch.mean(((simulated - y[:, spec.memory :]) / y_scale) ** 2)

    optimiser = torch.optim.Adam(net.core.parameters(), lr=params.lr)
    with torch.no_grad():
        best, start_val = float(loss(val_w)), float(loss(val_w))
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    fails, epoch, history = 0, 0, []
    for epoch in range(1, params.epochs + 1):  # noqa: B007 (the count is reported)
        optimiser.zero_grad()
        value = loss(train_w)
        value.backward()
        optimiser.step()
        with torch.no_grad():
            v = float(loss(val_w))
        history.append([float(value.detach()), v])
        if v < best:
            best, fails = v, 0
            best_state = {k: t.clone() for k, t in net.state_dict().items()}
        else:
            fails += 1
            if fails >= params.max_fail:
                break
    net.load_state_dict(best_state)
    net.eval()
    return {
        "optimiser": "Adam",
        "horizon_frames": params.horizon_frames,
        "windows": {"train": len(train_w[0]), "val": len(val_w[0])},
        "epochs": epoch,
        "stopped": "validation stop" if fails >= params.max_fail else "epoch limit",
        "val_mse_scaled": {"before": start_val, "after": best},
    }
