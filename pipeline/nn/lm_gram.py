"""The normal equations JᵀJ, Jᵀe of `models.StructuredCore` (one hidden layer, with or without a linear term)
from the Jacobian's structure, without forming J: Levenberg–Marquardt's default, `jacobian="gram"`
(`pipeline.nn.lm`).

Per row, with z̃ = [z, 1], s̃ = [s, 1] (the 1 where the output layer has its bias) and u = σ' ⊗ z̃: the
weights that enter output k linearly (L, y₀, W₂, b₂) have derivatives δ_jk·φ with φ = [z̃, s̃], and those of
the hidden layer (W₁, b₁) have W₂[j,h]·u[h,·]. Summed over the outputs j,

    JᵀJ = I ⊗ ΦᵀΦ (the linear weights), (W₂ᵀW₂ ⊗ 11ᵀ) ⊙ UᵀU (the hidden layer), W₂ ⊙ ΦᵀU (between them),
    Jᵀe = EᵀΦ, and Σᵢ (EW₂)ᵢ ⊗ 1 ⊙ uᵢ,

Gram matrices of rows × H(I+1) and rows × (I+H+2) instead of one of (rows·outputs) × P: at the default
forward model (15 regressors, 10 hidden, 3 outputs) about a quarter of the products, and no J in memory.

What it changes: it equals the Jacobian's products to rounding (1e-16 of JᵀJ's largest entry) but sums in
another order than `jacobian="closed_form"` (the Jacobian in a buffer, then one BLAS product per chunk), so
a fit's trajectory moves in its last bits: measured by `flexid bench lm`, 5e-11 of a test MSE with the same
epochs; `flexid fit` rewrote reports/metrics/fit.json byte for byte (its numbers are rounded to six
digits), and `flexid real` moved the RLC verdict's unrounded R² by 1e-14.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call


def applies(model: nn.Module) -> bool:
    """A `StructuredCore` with one hidden layer (the structure this form is written for)."""
    has_closed_form = getattr(model, "has_closed_form_jacobian", None)
    return has_closed_form is not None and has_closed_form() and model.network is not None


def _indices(core: nn.Module, n_in: int, hidden: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Where φ's weights (per output k, in φ's order) and the hidden layer's (per unit h: W₁[h, :], b₁[h])
    sit in the flat `named_parameters` vector."""
    offsets, n_out = core._offsets(), core.out_features
    linear = []
    for k in range(n_out):
        row = []
        if core.linear is not None:
            row += [offsets["linear.weight"] + k * n_in + m for m in range(n_in)] + [
                offsets["linear.bias"] + k
            ]
        row += [offsets["network.2.weight"] + k * hidden + h for h in range(hidden)]
        row += [offsets["network.2.bias"] + k] if "network.2.bias" in offsets else []
        linear.append(row)
    layer = [
        [offsets["network.0.weight"] + h * n_in + m for m in range(n_in)] + [offsets["network.0.bias"] + h]
        for h in range(hidden)
    ]
    return torch.tensor(linear).reshape(-1), torch.tensor(layer).reshape(-1)


def normal_equations(
    core: nn.Module, params: dict[str, torch.Tensor], x: torch.Tensor, y: torch.Tensor, chunk_rows: int
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """JᵀJ, Jᵀe and the SSE over the rows x, y, in chunks of `chunk_rows` (memory O(chunk × H(I+1)))."""
    n_in, n_out = x.shape[1], y.shape[1]
    w1, b1, w2 = params["network.0.weight"], params["network.0.bias"], params["network.2.weight"]
    hidden, has_b2 = len(b1), "network.2.bias" in params
    linear_index, layer_index = _indices(core, n_in, hidden)
    features, width = len(linear_index) // n_out, hidden * (n_in + 1)
    phi_phi = torch.zeros(features, features, dtype=x.dtype)
    phi_u = torch.zeros(features, width, dtype=x.dtype)
    u_u = torch.zeros(width, width, dtype=x.dtype)
    e_phi = torch.zeros(n_out, features, dtype=x.dtype)
    v_u = torch.zeros(width, dtype=x.dtype)
    sse = 0.0
    sigmoid = isinstance(core.network[1], nn.Sigmoid)
    for start in range(0, len(x), chunk_rows):
        z, ys = x[start : start + chunk_rows], y[start : start + chunk_rows]
        with torch.no_grad():
            e = functional_call(core, params, (z,)) - ys
        a = z @ w1.T + b1
        s = torch.sigmoid(a) if sigmoid else torch.tanh(a)
        slope = s * (1 - s) if sigmoid else 1 - s * s
        ones = torch.ones(len(z), 1, dtype=z.dtype)
        z1 = torch.cat([z, ones], dim=1)
        phi = torch.cat(([z1] if core.linear is not None else []) + [s] + ([ones] if has_b2 else []), dim=1)
        u = (slope.unsqueeze(2) * z1.unsqueeze(1)).reshape(len(z), -1)
        phi_phi += phi.T @ phi
        phi_u += phi.T @ u
        u_u += u.T @ u
        e_phi += e.T @ phi
        v_u += ((e @ w2).repeat_interleave(n_in + 1, dim=1) * u).sum(0)
        sse += float(torch.sum(e * e))
    n_params = sum(p.numel() for p in params.values())
    jtj = torch.zeros(n_params, n_params, dtype=x.dtype)
    jte = torch.zeros(n_params, dtype=x.dtype)
    jtj[linear_index[:, None], linear_index[None, :]] = torch.block_diag(*([phi_phi] * n_out))
    layer_gram = (w2.T @ w2).repeat_interleave(n_in + 1, 0).repeat_interleave(n_in + 1, 1)
    jtj[layer_index[:, None], layer_index[None, :]] = layer_gram * u_u
    cross = (w2.repeat_interleave(n_in + 1, dim=1).unsqueeze(1) * phi_u.unsqueeze(0)).reshape(-1, width)
    jtj[linear_index[:, None], layer_index[None, :]] = cross
    jtj[layer_index[:, None], linear_index[None, :]] = cross.T
    jte[linear_index] = e_phi.reshape(-1)
    jte[layer_index] = v_u
    return jtj, jte, sse
