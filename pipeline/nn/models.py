"""The fit stage's models: y = y₀ + Lᵀφ + N(φ) on standardised regressors φ (the structure of MATLAB's
nonlinear ARX with `idSigmoidNetwork`: a linear term, an offset and a sigmoid network beside them), and the
seed's network (`ScaledNet`, inputs and outputs mapped to [-1, 1] as MATLAB's mapminmax; loaded from older
model folders).

Why the linear term: a sigmoid network saturates outside its training range, and most real test rows of a
flexible arm lie partly outside it; the linear term carries the prediction there. Started from the least-
squares solution with the network's output layer at zero (`fitting.fit`), Levenberg–Marquardt begins at the
best linear model and moves away from it only as far as the training rows pay for, and the validation stop
keeps what the validation rows pay for.

The scaling lives in the module as buffers, so an exported model maps physical units to physical units;
training works on the scaled core (`StructuredCore`), as trainlm does."""

from __future__ import annotations

import torch
from torch import nn

ACTIVATIONS = {"logsig": nn.Sigmoid, "tansig": nn.Tanh}
STRUCTURES = ("linear", "network", "linear+network")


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


class Standardiser(nn.Module):
    """x → (x − mean) / std per column, from the training rows (a constant column keeps std 1)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", torch.where(std > 0, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean


def mlp(n_in: int, hidden: list[int], n_out: int, activation: str = "logsig") -> nn.Sequential:
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
        width = h
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers).double()


class StructuredCore(nn.Module):
    """On scaled regressors z: y₀ + Lᵀz (`linear`, whose bias is y₀) plus N(z) (`network`), either term
    absent by the structure. With both, the network's output layer has no bias (y₀ is the linear term's)."""

    def __init__(self, n_in: int, n_out: int, structure: str, hidden: list[int], activation: str):
        super().__init__()
        if structure not in STRUCTURES:
            raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
        self.structure = structure
        self.linear = nn.Linear(n_in, n_out).double() if structure != "network" else None
        self.network = mlp(n_in, hidden, n_out, activation) if structure != "linear" else None
        if self.network is not None and self.linear is not None:
            last = self.network[-1]
            self.network[-1] = nn.Linear(last.in_features, last.out_features, bias=False).double()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if self.network is None:
            return self.linear(z)
        if self.linear is None:
            return self.network(z)
        return self.linear(z) + self.network(z)

    def jacobian(self, params: dict[str, torch.Tensor], z: torch.Tensor) -> torch.Tensor | None:
        """d outputs / d parameters per row, (rows, outputs, parameters) in `named_parameters` order, in
        closed form for no or one hidden layer (None for deeper networks: the trainer falls back to
        torch.func). Levenberg–Marquardt spends most of an epoch building this Jacobian; the closed form
        is several times faster than vmap(jacrev) and equal to it to rounding (tests/test_structure.py)."""
        n, n_out = len(z), self.out_features
        if self.network is not None and len(self.network) != 3:
            return None
        eye = torch.eye(n_out, dtype=z.dtype)
        blocks = []
        if self.linear is not None:
            blocks.append(torch.einsum("jk,im->ijkm", eye, z).reshape(n, n_out, -1))  # L
            blocks.append(eye.expand(n, n_out, n_out))  # y0
        if self.network is not None:
            w1, b1 = params["network.0.weight"], params["network.0.bias"]
            w2 = params["network.2.weight"]
            a = z @ w1.T + b1
            if isinstance(self.network[1], nn.Sigmoid):
                s = torch.sigmoid(a)
                slope = s * (1 - s)
            else:
                s = torch.tanh(a)
                slope = 1 - s * s
            scaled = w2.unsqueeze(0) * slope.unsqueeze(1)  # (rows, outputs, hidden)
            blocks.append((scaled.unsqueeze(3) * z.unsqueeze(1).unsqueeze(2)).reshape(n, n_out, -1))  # W1
            blocks.append(scaled)  # b1
            blocks.append(torch.einsum("jk,ih->ijkh", eye, s).reshape(n, n_out, -1))  # W2
            if "network.2.bias" in params:
                blocks.append(eye.expand(n, n_out, n_out))
        return torch.cat(blocks, dim=2)

    @property
    def out_features(self) -> int:
        return self.linear.out_features if self.linear is not None else self.network[-1].out_features


class StructuredNet(nn.Module):
    """Physical regressors → standardised → `StructuredCore` → physical outputs. `x_low`/`x_high` are the
    training rows' range (no part of the map: what `training_range` reports and export's example uses)."""

    def __init__(
        self,
        core: StructuredCore,
        x_scaler: Standardiser,
        y_scaler: Standardiser,
        low: torch.Tensor,
        high: torch.Tensor,
    ):
        super().__init__()
        self.core, self.x_scaler, self.y_scaler = core, x_scaler, y_scaler
        self.register_buffer("x_low", low.clone())
        self.register_buffer("x_high", high.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.y_scaler.inverse(self.core(self.x_scaler(x)))

    def training_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.x_low, self.x_high


class ScaledNet(nn.Module):
    """The seed's network: physical inputs → [-1, 1] → core MLP → unscaled physical outputs."""

    def __init__(self, core: nn.Module, x_scaler: Scaler, y_scaler: Scaler):
        super().__init__()
        self.core, self.x_scaler, self.y_scaler = core, x_scaler, y_scaler

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.y_scaler.inverse(self.core(self.x_scaler(x)))

    def training_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.x_scaler.low, self.x_scaler.low + self.x_scaler.span


def output_scale(net: nn.Module) -> torch.Tensor:
    """Per output, the unit the trainer's errors are measured in (half the [-1, 1] span, or the std)."""
    if isinstance(net, StructuredNet):
        return net.y_scaler.std
    return net.y_scaler.span / 2


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
