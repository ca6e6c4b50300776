"""Fit one scaled network with the Levenberg–Marquardt trainer and measure it on every split."""

from __future__ import annotations

from dataclasses import dataclass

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
        torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64)),
        torch.from_numpy(np.ascontiguousarray(y, dtype=np.float64)),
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
