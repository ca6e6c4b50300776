"""The seed's networks: sigmoid hidden layers, a linear output, inputs and outputs scaled to [-1, 1]
(MATLAB's mapminmax). The scaling lives in the module as buffers, so an exported model maps physical
units to physical units; training works on the scaled core, as trainlm does."""

from __future__ import annotations

import torch
from torch import nn

ACTIVATIONS = {"logsig": nn.Sigmoid, "tansig": nn.Tanh}


class Scaler(nn.Module):
    """x → 2 (x − min) / (max − min) − 1, per column, from the training data."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        span = torch.where(high - low > 0, high - low, torch.ones_like(high))
        self.register_buffer("low", low.clone())
        self.register_buffer("span", span)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 2 * (x - self.low) / self.span - 1

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        return (z + 1) / 2 * self.span + self.low


def mlp(n_in: int, hidden: list[int], n_out: int, activation: str = "logsig") -> nn.Sequential:
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
        width = h
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers).double()


class ScaledNet(nn.Module):
    """Physical inputs → scaled → core MLP → unscaled physical outputs."""

    def __init__(self, core: nn.Module, x_scaler: Scaler, y_scaler: Scaler):
        super().__init__()
        self.core, self.x_scaler, self.y_scaler = core, x_scaler, y_scaler

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.y_scaler.inverse(self.core(self.x_scaler(x)))


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
