"""A Levenberg–Marquardt trainer for small torch networks that behaves like MATLAB's trainlm.

Why it is written here: torch's optimisers are first-order (or L-BFGS) and minimise a scalar loss; the
well-kept least-squares solvers (scipy.optimize.least_squares, torchmin) do Levenberg–Marquardt but have no
notion of a validation set, so none stops early on validation failures and returns the best-validation
weights, and none follows trainlm's μ schedule and stopping rules, which the seed's results depend on.

What it does, per epoch:
- JᵀJ and Jᵀe of the residuals e = f(x) − y with respect to every parameter, accumulated over chunks of
  rows, so memory is O(chunk × outputs × parameters + parameters²) float64 values, not samples × parameters.
  For `models.StructuredCore` with one hidden layer (what `flexid fit` trains) by default from the
  Jacobian's Kronecker structure, J never formed (`lm_gram`, `jacobian="gram"`: a Gram matrix of rows ×
  H(I+1) instead of rows·outputs × P). `jacobian="closed_form"` writes the closed-form J into one chunk
  buffer kept for the fit (`models.StructuredCore.jacobian_into`), bit for bit the fits before `gram`;
  models without a closed form get torch.func (vmap over samples of jacrev), whose per-parameter blocks and
  their concatenation are alive together, about twice the chunk term at the peak (measured against
  `chunk_rows` by pipeline/nn/lm_memory.py and `flexid bench scale-episodes`). All equal to rounding
  (1e-16 of JᵀJ); `gram` sums in another order, so a fit's trajectory differs from `closed_form`'s in its
  last bits (`flexid bench lm` times the paths side by side and measures that difference);
- the step (JᵀJ + μI)·Δ = −Jᵀe, solved by Cholesky, falling back to a least-squares solve when the damped
  matrix is not numerically positive definite;
- μ divided by `mu_dec` (× 0.1) after a step that lowers the training MSE, multiplied by `mu_inc` (× 10)
  and the step retried after one that does not;
- trainlm's stopping rules: `epochs`, `goal` (training MSE), `min_grad` (norm of the MSE's gradient,
  2·Jᵀe/N), `mu_max`, `max_fail` successive epochs without a new best validation MSE;
- `time_s` is a safety net, never a stopping rule: a fit that reaches it raises `FitTimeLimitError` with its
  reason (a result decided by the wall clock would depend on the machine's load, so none is returned);
  only `time_stops=True` (flexid bench fit, which compares trainers at equal wall-clock time) stops on it;
- on stopping, the weights of the best validation epoch are restored (trainlm returns that network).

Everything runs in float64 on the CPU; with torch's deterministic algorithms the same seed gives the same
weights.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from torch.func import functional_call, jacrev, vmap

from pipeline.errors import FlexidError
from pipeline.nn import lm_gram


class FitTimeLimitError(FlexidError):
    """Levenberg–Marquardt ran past `lm.time_s`: the fit failed (no clock-decided weights are returned)."""


@dataclass(frozen=True)
class LMConfig:
    epochs: int = 1000
    goal: float = 0.0
    min_grad: float = 1e-7
    mu: float = 1e-3
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10
    max_fail: int = 6
    time_s: float = math.inf
    # a benchmark at equal wall-clock time (flexid bench fit) stops on the clock on purpose; a fit never does
    time_stops: bool = False
    chunk_rows: int = 4096  # samples per Jacobian chunk
    jacobian: str = "gram"  # see JACOBIANS


@dataclass
class LMResult:
    stop_reason: str
    epochs: int
    best_epoch: int
    history: dict[str, list[float]] = field(default_factory=dict)


def _params(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: p.detach() for name, p in model.named_parameters()}


def _flat(params: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.cat([p.reshape(-1) for p in params.values()])


def _unflat(vector: torch.Tensor, like: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out, offset = {}, 0
    for name, p in like.items():
        out[name] = vector[offset : offset + p.numel()].reshape(p.shape)
        offset += p.numel()
    return out


def _load(model: torch.nn.Module, vector: torch.Tensor) -> None:
    with torch.no_grad():
        torch.nn.utils.vector_to_parameters(vector, model.parameters())


# gram (the default): JᵀJ from the Jacobian's structure without forming J (`lm_gram`) where it applies, else
# closed_form; closed_form: the model's closed-form Jacobian in a kept buffer where it has one (bit for bit the
# fits before `gram`), else torch_func; torch_func: vmap(jacrev) always
JACOBIANS = ("gram", "closed_form", "torch_func")


class _Problem:
    """Residuals and their Jacobian products for one data set, in chunks, by `jacobian` (see JACOBIANS):
    `"torch_func"` forces vmap(jacrev) even where the model has a closed form (the reference `flexid bench
    lm` times against)."""

    def __init__(
        self,
        model: torch.nn.Module,
        x: torch.Tensor,
        y: torch.Tensor,
        chunk_rows: int,
        jacobian: str = "gram",
    ):
        if jacobian not in JACOBIANS:
            raise ValueError(f"jacobian must be one of {JACOBIANS}, got {jacobian!r}")
        self.model, self.x, self.y, self.chunk = model, x, y, max(1, chunk_rows)
        has_closed_form = getattr(model, "has_closed_form_jacobian", None)
        self.closed_form = jacobian != "torch_func" and has_closed_form is not None and has_closed_form()
        self.gram = jacobian == "gram" and lm_gram.applies(model)
        self._buffer: torch.Tensor | None = None  # the closed form's chunk, allocated at the first use

        def single(params, xi):
            return functional_call(model, params, (xi.unsqueeze(0),)).squeeze(0)

        self._jac = vmap(jacrev(single), in_dims=(None, 0))

    def sse(self, params: dict[str, torch.Tensor]) -> float:
        with torch.no_grad():
            total = 0.0
            for start in range(0, len(self.x), self.chunk):
                e = (
                    functional_call(self.model, params, (self.x[start : start + self.chunk],))
                    - self.y[start : start + self.chunk]
                )
                total += float(torch.sum(e * e))
        return total

    def _chunk_jacobian(self, params: dict[str, torch.Tensor], xs: torch.Tensor) -> torch.Tensor:
        """J of one chunk, (rows × outputs, parameters), rows major: the closed form written into the
        kept buffer (a prefix of it for the last, shorter chunk), or torch.func's blocks concatenated."""
        rows, n_out = len(xs), self.y.shape[1]
        if self.closed_form:
            if self._buffer is None:
                self._buffer = self.model.jacobian_buffer(min(self.chunk, len(self.x)), self.x.dtype)
            block = self._buffer[:rows]
            self.model.jacobian_into(params, xs, block)
            return block.view(rows * n_out, -1)
        jac = self._jac(params, xs)  # name -> (rows, outputs, *shape)
        return torch.cat([jac[name].reshape(rows * n_out, -1) for name in params], dim=1)

    def normal_equations(self, params: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, float]:
        if self.gram:
            return lm_gram.normal_equations(self.model, params, self.x, self.y, self.chunk)
        n_params = sum(p.numel() for p in params.values())
        jtj = torch.zeros(n_params, n_params, dtype=self.x.dtype)
        jte = torch.zeros(n_params, dtype=self.x.dtype)
        sse = 0.0
        for start in range(0, len(self.x), self.chunk):
            xs, ys = self.x[start : start + self.chunk], self.y[start : start + self.chunk]
            with torch.no_grad():
                e = (functional_call(self.model, params, (xs,)) - ys).reshape(-1)
            j = self._chunk_jacobian(params, xs)
            # the chunk's products, then added: BLAS's in-place form (addmm_, beta = 1) adds the sum into
            # JᵀJ in another order and changes the last bits of every fit, for a P × P temporary it saves
            # (measured: 1e-17 relative; nothing of the epoch's time). torch.func's J is freed before the
            # next chunk's is built
            jtj += j.T @ j
            jte += j.T @ e
            sse += float(e @ e)
            del j
        return jtj, jte, sse

    @property
    def n_residuals(self) -> int:
        return self.y.numel()


def _solve(jtj: torch.Tensor, jte: torch.Tensor, mu: float) -> torch.Tensor:
    damped = jtj + mu * torch.eye(len(jtj), dtype=jtj.dtype)
    factor, info = torch.linalg.cholesky_ex(damped)
    if int(info) == 0:
        return -torch.cholesky_solve(jte.unsqueeze(1), factor).squeeze(1)
    return -torch.linalg.lstsq(damped, jte.unsqueeze(1)).solution.squeeze(1)


def train(
    model: torch.nn.Module,
    train_xy: tuple[torch.Tensor, torch.Tensor],
    val_xy: tuple[torch.Tensor, torch.Tensor] | None,
    config: LMConfig = LMConfig(),
    test_xy: tuple[torch.Tensor, torch.Tensor] | None = None,
    progress=None,
    penalty: torch.Tensor | None = None,
) -> LMResult:
    """Train `model` in place; returns why it stopped, the epochs run and the per-epoch history (MSE).

    `penalty` (one λ ≥ 0 per parameter, in `named_parameters` order): minimise MSE + Σ λᵢ wᵢ² instead of the
    MSE (Tikhonov regularisation; Sjöberg and Ljung 1995, "Overtraining, regularization and searching for
    a minimum", Int. J. Control 62). The damped system gains N·diag(λ) and the gradient N·λ⊙w (N residuals);
    the recorded training history stays the MSE, the steps and `goal` use the penalised objective."""
    problem = _Problem(model, *train_xy, config.chunk_rows, config.jacobian)
    val = _Problem(model, *val_xy, config.chunk_rows) if val_xy is not None and len(val_xy[0]) else None
    test = _Problem(model, *test_xy, config.chunk_rows) if test_xy is not None and len(test_xy[0]) else None
    like = _params(model)
    w = _flat(like).clone()
    mu = config.mu
    history: dict[str, list[float]] = {"train": [], "val": [], "test": [], "mu": [], "gradient": []}
    start = time.perf_counter()
    n = problem.n_residuals
    lam = torch.zeros_like(w) if penalty is None else penalty.to(w.dtype)

    def penalised(jtj, jte, sse, w):
        """The normal equations and objective of MSE + Σλw² (unchanged where λ = 0)."""
        return jtj + torch.diag(n * lam), jte + n * lam * w, sse / n + float(torch.sum(lam * w * w))

    jtj, jte, sse = problem.normal_equations(like)
    jtj, jte, perf = penalised(jtj, jte, sse, w)
    best_w, best_val, best_epoch, fails = w.clone(), math.inf, 0, 0

    def record(epoch_mse: float, params) -> float:
        history["train"].append(epoch_mse)
        v = val.sse(params) / val.n_residuals if val is not None else math.nan
        history["val"].append(v)
        history["test"].append(test.sse(params) / test.n_residuals if test is not None else math.nan)
        history["mu"].append(mu)
        history["gradient"].append(float(torch.linalg.norm(2 * jte / problem.n_residuals)))
        return v

    val_perf = record(sse / n, like)
    if val is not None:
        best_val = val_perf
    reason, epoch = "maximum epochs reached", 0
    for epoch in range(1, config.epochs + 1):
        gradient = history["gradient"][-1]
        if perf <= config.goal:
            reason = "performance goal met"
            break
        if gradient < config.min_grad:
            reason = "minimum gradient reached"
            break
        elapsed = time.perf_counter() - start
        if elapsed > config.time_s and config.time_stops:
            reason = "time limit reached"
            break
        if elapsed > config.time_s:
            raise FitTimeLimitError(
                f"Levenberg–Marquardt stopped at epoch {epoch} after {elapsed:.1f} s, past fit.lm.time_s = "
                f"{config.time_s:g} s (a safety net: a fit cut by the clock would depend on the machine's load). "
                "Raise fit.lm.time_s, or lower fit.lm.epochs or the model's size."
            )
        stepped = False
        while mu <= config.mu_max:
            candidate = w + _solve(jtj, jte, mu)
            candidate_perf = problem.sse(_unflat(candidate, like)) / n + float(torch.sum(lam * candidate**2))
            if candidate_perf < perf:
                w, perf, mu, stepped = candidate, candidate_perf, mu * config.mu_dec, True
                break
            mu *= config.mu_inc
        if not stepped:
            reason = "maximum mu reached"
            epoch -= 1
            break
        params = _unflat(w, like)
        jtj, jte, sse = problem.normal_equations(params)
        jtj, jte, perf = penalised(jtj, jte, sse, w)
        val_perf = record(sse / n, params)
        if progress is not None:
            progress(epoch, perf, val_perf)
        if val is None or val_perf < best_val:
            best_w, best_val, best_epoch, fails = w.clone(), val_perf, epoch, 0
        else:
            fails += 1
            if fails >= config.max_fail:
                reason = "validation stop (maximum validation failures)"
                break
    _load(model, best_w if val is not None else w)
    return LMResult(reason, epoch, best_epoch if val is not None else epoch, history)
