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

    def has_closed_form_jacobian(self) -> bool:
        """Whether `jacobian_into` applies: no hidden layer (linear), or one (deeper: torch.func)."""
        return self.network is None or len(self.network) == 3

    def _offsets(self) -> dict[str, int]:
        """Each parameter's first column in the flat `named_parameters` order (the trainer's layout)."""
        offsets, offset = {}, 0
        for name, p in self.named_parameters():
            offsets[name] = offset
            offset += p.numel()
        offsets["end"] = offset
        return offsets

    def jacobian_buffer(self, rows: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """A (rows, outputs, parameters) buffer for `jacobian_into`: zero, but for the entries that are the
        same for every row and every weight, the derivatives by the offset y₀ and the output layer's bias
        (the identity), written here once. A prefix `buffer[:n]` serves a shorter chunk."""
        n_out, offsets = self.out_features, self._offsets()
        buffer = torch.zeros(rows, n_out, offsets["end"], dtype=dtype)
        for name in ("linear.bias", "network.2.bias"):
            if name in offsets:
                for k in range(n_out):
                    buffer[:, k, offsets[name] + k] = 1.0
        return buffer

    def jacobian_into(self, params: dict[str, torch.Tensor], z: torch.Tensor, out: torch.Tensor) -> None:
        """d outputs / d parameters per row, written into `out` (rows, outputs, parameters; from
        `jacobian_buffer`, whose zeros and identities stay as they are): only the entries that depend on
        the rows or the weights are written, with no temporaries of the Jacobian's size and no
        concatenation. Per row i and output j, with a = W₁z + b₁, s = σ(a), σ' its slope:
        ∂y_j/∂L_jm = z_m, ∂y_j/∂b₁h = W₂[j,h]·σ'_h, ∂y_j/∂W₁[h,m] = W₂[j,h]·σ'_h·z_m, ∂y_j/∂W₂[j,h] = s_h.
        Levenberg–Marquardt spends most of an epoch building this Jacobian and its Gram matrix; the values
        are those `jacobian` always gave (the same products in the same order), equal to vmap(jacrev) to
        rounding (tests/test_structure.py)."""
        n_in, n_out, offsets = z.shape[1], self.out_features, self._offsets()
        if self.linear is not None:
            first = offsets["linear.weight"]
            for k in range(n_out):  # L: row k of the weight sees only output k
                out[:, k, first + k * n_in : first + (k + 1) * n_in].copy_(z)
        if self.network is None:
            return
        w1, b1, w2 = params["network.0.weight"], params["network.0.bias"], params["network.2.weight"]
        hidden = len(b1)
        a = z @ w1.T + b1
        if isinstance(self.network[1], nn.Sigmoid):
            s = torch.sigmoid(a)
            slope = s * (1 - s)
        else:
            s = torch.tanh(a)
            slope = 1 - s * s
        first_b1 = offsets["network.0.bias"]
        scaled = out[:, :, first_b1 : first_b1 + hidden]  # b1: W₂[j,h]·σ'_h, (rows, outputs, hidden)
        torch.mul(w2.unsqueeze(0), slope.unsqueeze(1), out=scaled)
        first_w1 = offsets["network.0.weight"]
        w1_block = out[:, :, first_w1 : first_w1 + hidden * n_in].unflatten(2, (hidden, n_in))
        torch.mul(scaled.unsqueeze(3), z.unsqueeze(1).unsqueeze(2), out=w1_block)
        first_w2 = offsets["network.2.weight"]
        for k in range(n_out):  # W₂: row k of the weight sees only output k
            out[:, k, first_w2 + k * hidden : first_w2 + (k + 1) * hidden].copy_(s)

    def jacobian(self, params: dict[str, torch.Tensor], z: torch.Tensor) -> torch.Tensor | None:
        """d outputs / d parameters per row, (rows, outputs, parameters) in `named_parameters` order, in
        closed form for no or one hidden layer (None for deeper networks: the trainer falls back to
        torch.func). A fresh buffer each call; the trainer keeps one per chunk (`jacobian_into`)."""
        if not self.has_closed_form_jacobian():
            return None
        out = self.jacobian_buffer(len(z), z.dtype)
        self.jacobian_into(params, z, out)
        return out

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
