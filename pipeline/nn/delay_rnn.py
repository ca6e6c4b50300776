"""The delay estimator of seed 000: a GRU that reads a window of packet timing (the one-way delay of the
newest packet received, and its age) and force errors, and predicts the current one-way delay; and the
baselines it must beat on the same frames: the last observed delay, TCP's smoothed estimate (EWMA, α = 1/8)
and recursive least squares on an AR model of the observed delays."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

FEATURES = ("observation.delay_observed", "observation.packet_age", "observation.force_error")
SCALE = np.array([10.0, 10.0, 0.1])  # delays in 0.1 s, force errors in 10 N: inputs of order one


class DelayGRU(nn.Module):
    def __init__(self, hidden: int = 32):
        super().__init__()
        self.gru = nn.GRU(len(FEATURES), hidden, batch_first=True)
        self.head = nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (batch, window, features) -> (batch,) seconds
        out, _ = self.gru(x)
        return self.head(out[:, -1]).squeeze(-1) / 10.0


def windows(features: np.ndarray, window: int) -> np.ndarray:
    """Every full window ending at t = window-1 .. n-1: (n - window + 1, window, k)."""
    from numpy.lib.stride_tricks import sliding_window_view

    return sliding_window_view(features * SCALE, (window, features.shape[1]))[:, 0]


def train(
    x: np.ndarray, y: np.ndarray, hidden: int, epochs: int, lr: float, batch: int, seed: int, progress=None
) -> DelayGRU:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    model = DelayGRU(hidden)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    X, Y = torch.from_numpy(x.astype(np.float32)), torch.from_numpy(y.astype(np.float32))
    generator = torch.Generator().manual_seed(seed)
    for epoch in range(epochs):
        order = torch.randperm(len(X), generator=generator)
        total = 0.0
        for start in range(0, len(X), batch):
            index = order[start : start + batch]
            optimiser.zero_grad()
            loss = torch.mean((model(X[index]) - Y[index]) ** 2)
            loss.backward()
            optimiser.step()
            total += float(loss) * len(index)
        if progress is not None:
            progress(epoch, total / len(X))
    return model.eval()


def predict(model: DelayGRU, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(x.astype(np.float32))).numpy().astype(float)


def ewma(observed: np.ndarray, alpha: float = 0.125) -> np.ndarray:
    """TCP's smoothed RTT recursion, SRTT ← (1 − α) SRTT + α sample, on the observed delays."""
    out = np.empty(len(observed))
    state = observed[0]
    for i, sample in enumerate(observed):
        state = (1 - alpha) * state + alpha * sample
        out[i] = state
    return out


def rls_ar(observed: np.ndarray, order: int = 3, forgetting: float = 0.99) -> np.ndarray:
    """One-step-ahead forecast of an AR(order) model of the observed delays, fitted online by RLS."""
    n = len(observed)
    theta = np.zeros(order + 1)
    theta[1] = 1.0  # start as 'the last value'
    p = np.eye(order + 1) * 100.0
    out = np.array(observed, dtype=float).copy()
    for t in range(order, n):
        phi = np.concatenate([[1.0], observed[t - order : t][::-1]])
        out[t] = float(phi @ theta)  # the forecast made before seeing observed[t]
        gain = p @ phi / (forgetting + phi @ p @ phi)
        theta = theta + gain * (observed[t] - phi @ theta)
        p = (p - np.outer(gain, phi @ p)) / forgetting
    # the estimate of the current delay at t: the forecast for t + 1 from data up to t
    forecast = np.empty(n)
    forecast[:-1] = out[1:]
    forecast[-1] = out[-1]
    return forecast
