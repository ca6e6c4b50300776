"""`flexid bench lm`: one Levenberg–Marquardt epoch on the default forward model, four ways side by side in
one run on the same rows and weights: flexid's path (`lm`'s default `jacobian="gram"`: JᵀJ and Jᵀe from the
Jacobian's Kronecker structure, J never formed, `pipeline.nn.lm_gram`), the closed-form Jacobian written
into a chunk buffer kept across epochs (`jacobian="closed_form"`, bit for bit the fits before `gram`), the
torch.func path (vmap(jacrev) per chunk, its blocks concatenated: what every model without a closed form
gets, and what the forward model got before it had one; issue 26's "today"), and the naive analytic form
(the closed form built from einsum blocks and concatenated per chunk, a fresh Jacobian each time).

An epoch here is what `lm.train` does per epoch whose first try is accepted: the normal equations JᵀJ, Jᵀe
over every training row in chunks of `chunk_rows`, the damped solve, and the candidate's SSE. Timed as CPU
seconds of this process (one torch thread, as `fitting.seeded` pins), the four interleaved in each repeat
(the order rotated) so that the shared machine's load falls on all alike; medians.

Outputs checked equal: flexid's and the closed form's JᵀJ, Jᵀe and step against the torch.func path to
rounding (relative to the largest entry; the step within the damped system's condition number times that),
the closed form against the naive form bit for bit; then a short `lm.train` run each way, whose weights
must agree to rounding; and what `gram` does to a whole fit against the closed form (it sums in another
order): the test MSE's change and the epochs. Writes reports/bench/lm.json with the machine and its load.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.bench.fit import _data
from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.nn import fitting, lm, models

DEFAULT_TAPS = [0, 5, 10, 20, 40]  # params.yaml fit.models forward's input_taps
TARGET_RATIO = 1.3  # issue 26: an LM epoch at least 1.3x faster than the torch.func path
ROUNDING_RELATIVE = 1e-12  # float64 sums over ~3e4 residuals: measured ~1e-17 of the largest entry
# the step solves (JᵀJ + μI)Δ = −Jᵀe: a relative change ε in JᵀJ moves Δ by up to cond·ε (Higham 2002, §7.1),
# so the step is checked against that bound (×10 margin); a wrong Jacobian moves it by O(1)
STEP_MARGIN = 10.0
# a few epochs compound the step's rounding (measured 1e-11 to 1e-9 of the weights); a wrong Jacobian, or
# one from other weights, sends the trajectory elsewhere by more than 1e-3
TRAJECTORY_RELATIVE = 1e-6
TRAJECTORY_EPOCHS = 8
MU = 1e-3  # params.yaml fit.lm.mu: the first epoch's damping


class NaiveAnalytic(lm._Problem):
    """The closed form as it was built before the kept buffer: einsum blocks per parameter (the identities
    and zeros included), concatenated into a fresh J per chunk."""

    def _chunk_jacobian(self, params: dict[str, torch.Tensor], xs: torch.Tensor) -> torch.Tensor:
        core, z = self.model, xs
        n, n_out = len(z), core.out_features
        eye = torch.eye(n_out, dtype=z.dtype)
        blocks = []
        if core.linear is not None:
            blocks.append(torch.einsum("jk,im->ijkm", eye, z).reshape(n, n_out, -1))
            blocks.append(eye.expand(n, n_out, n_out))
        w1, b1, w2 = params["network.0.weight"], params["network.0.bias"], params["network.2.weight"]
        a = z @ w1.T + b1
        if isinstance(core.network[1], torch.nn.Sigmoid):
            s = torch.sigmoid(a)
            slope = s * (1 - s)
        else:
            s = torch.tanh(a)
            slope = 1 - s * s
        scaled = w2.unsqueeze(0) * slope.unsqueeze(1)
        blocks.append((scaled.unsqueeze(3) * z.unsqueeze(1).unsqueeze(2)).reshape(n, n_out, -1))
        blocks.append(scaled)
        blocks.append(torch.einsum("jk,ih->ijkh", eye, s).reshape(n, n_out, -1))
        if "network.2.bias" in params:
            blocks.append(eye.expand(n, n_out, n_out))
        return torch.cat(blocks, dim=2).reshape(n * n_out, -1)


def _epoch(problem: lm._Problem, params: dict[str, torch.Tensor], like: dict[str, torch.Tensor]):
    """One epoch's work with its first try accepted: normal equations, damped solve, the candidate's SSE."""
    jtj, jte, sse = problem.normal_equations(params)
    step = lm._solve(jtj, jte, MU)
    candidate_sse = problem.sse(lm._unflat(lm._flat(params) + step, like))
    return jtj, jte, sse, step, candidate_sse


def _condition(jtj: torch.Tensor) -> float:
    return float(torch.linalg.cond(jtj + MU * torch.eye(len(jtj), dtype=jtj.dtype)))


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.max(torch.abs(a - b)) / torch.max(torch.abs(b)))


def _core(structure: str, n_in: int, n_out: int, hidden: list[int], seed: int) -> models.StructuredCore:
    """A core at a random start with every weight non-zero (fitting.fit zeroes the output layer of a
    linear+network start, which would leave W₁ and b₁'s columns zero in the first epoch)."""
    fitting.seeded(seed)
    core = models.StructuredCore(n_in, n_out, structure, hidden, "logsig")
    with torch.no_grad():
        for p in core.parameters():
            p.copy_(0.5 * torch.randn_like(p))
    return core


def measure(
    X: torch.Tensor,
    Y: torch.Tensor,
    structure: str,
    hidden: list[int],
    repeat: int,
    chunk_rows: int,
    seed: int,
) -> dict:
    core = _core(structure, X.shape[1], Y.shape[1], hidden, seed)
    like = lm._params(core)
    paths = {
        "flexid": lm._Problem(core, X, Y, chunk_rows),  # the default: jacobian="gram"
        "closed_form": lm._Problem(core, X, Y, chunk_rows, jacobian="closed_form"),
        "torch_func": lm._Problem(core, X, Y, chunk_rows, jacobian="torch_func"),
        "naive_analytic": NaiveAnalytic(core, X, Y, chunk_rows, jacobian="torch_func"),
    }
    assert paths["flexid"].gram and paths["closed_form"].closed_form, "the core must take the closed forms"
    results = {name: _epoch(problem, like, like) for name, problem in paths.items()}  # warm-up, and checked
    cpu: dict[str, list[float]] = {name: [] for name in paths}
    wall: dict[str, list[float]] = {name: [] for name in paths}
    names = list(paths)
    for r in range(repeat):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            start_cpu, start_wall = time.process_time(), time.perf_counter()
            _epoch(paths[name], like, like)
            cpu[name].append(time.process_time() - start_cpu)
            wall[name].append(time.perf_counter() - start_wall)
    condition = _condition(results["torch_func"][0])

    def compare(ours, other) -> dict:
        return {
            "jtj_max_rel": _relative(ours[0], other[0]),
            "jte_max_rel": _relative(ours[1], other[1]),
            "step_max_rel": _relative(ours[3], other[3]),
            "sse_rel": abs(ours[2] - other[2]) / other[2],
            "step_bound_rel": STEP_MARGIN * condition * max(_relative(ours[0], other[0]), 1e-16),
            "bit_equal": bool(
                torch.equal(ours[0], other[0])
                and torch.equal(ours[1], other[1])
                and torch.equal(ours[3], other[3])
            ),
        }

    agreement = {
        "flexid_vs_torch_func": compare(results["flexid"], results["torch_func"]),
        "closed_form_vs_torch_func": compare(results["closed_form"], results["torch_func"]),
        "closed_form_vs_naive_analytic": compare(results["closed_form"], results["naive_analytic"]),
    }
    trajectory = _trajectory(X, Y, structure, hidden, chunk_rows, seed)
    median_cpu = {name: float(np.median(v)) for name, v in cpu.items()}
    return {
        "structure": structure,
        "hidden": hidden,
        "weights": sum(p.numel() for p in like.values()),
        "rows": len(X),
        "residuals": Y.numel(),
        "chunk_rows": chunk_rows,
        "damped_condition_number": condition,
        "repeats": repeat,
        "epoch_cpu_ms_median": {k: round(v * 1e3, 2) for k, v in median_cpu.items()},
        "epoch_wall_ms_median": {k: round(float(np.median(v)) * 1e3, 2) for k, v in wall.items()},
        "speedup_over_torch_func": round(median_cpu["torch_func"] / median_cpu["flexid"], 3),
        "speedup_over_naive_analytic": round(median_cpu["naive_analytic"] / median_cpu["flexid"], 3),
        "closed_form_speedup_over_torch_func": round(median_cpu["torch_func"] / median_cpu["closed_form"], 3),
        "agreement": agreement,
        "trajectory": trajectory,
    }


def _fit_sensitivity(x, y, hidden: list[int], seed: int) -> dict:
    """What `jacobian="gram"` does to a fit against "closed_form": `fitting.fit` of the default linear+network (λ 1e-6, the
    params' LM settings) on contiguous 70/15/15 % blocks of the rows, both ways from the same seed; the
    test MSE's relative change, the epochs, and each fit's CPU seconds."""
    n = len(x)
    parts = [np.arange(0, int(0.7 * n)), np.arange(int(0.7 * n), int(0.85 * n)), np.arange(int(0.85 * n), n)]
    fits = {}
    for jacobian in ("closed_form", "gram"):
        start = time.process_time()
        fitted = fitting.fit(
            x,
            y,
            parts,
            hidden,
            "logsig",
            lm.LMConfig(jacobian=jacobian),
            seed,
            structure="linear+network",
            regularisation=1e-6,
        )
        fits[jacobian] = (fitted, time.process_time() - start)
    (ours, ours_s), (gram, gram_s) = fits["closed_form"], fits["gram"]
    test_ours, test_gram = np.asarray(ours.mse["test"]), np.asarray(gram.mse["test"])
    return {
        "structure": "linear+network",
        "test_mse_max_rel_change": float(np.max(np.abs(test_gram - test_ours) / test_ours)),
        "epochs": [ours.result.epochs, gram.result.epochs],
        "best_epochs": [ours.result.best_epoch, gram.result.best_epoch],
        "fit_cpu_s": [round(ours_s, 3), round(gram_s, 3)],
        "fit_speedup": round(ours_s / gram_s, 3),
    }


def _trajectory(X, Y, structure, hidden, chunk_rows, seed) -> dict:
    """`lm.train` for a few epochs with each `jacobian` from the same start (the weights against torch.func's)."""
    weights = {}
    for jacobian in lm.JACOBIANS:
        core = _core(structure, X.shape[1], Y.shape[1], hidden, seed)
        config = lm.LMConfig(epochs=TRAJECTORY_EPOCHS, min_grad=0.0, chunk_rows=chunk_rows, jacobian=jacobian)
        result = lm.train(core, (X, Y), None, config)
        weights[jacobian] = (lm._flat(lm._params(core)), result.history["train"])
    (w_ours, mse_ours), (w_ref, mse_ref) = weights["gram"], weights["torch_func"]
    return {
        "epochs": TRAJECTORY_EPOCHS,
        "closed_form_weights_max_rel": _relative(weights["closed_form"][0], w_ref),
        "weights_max_rel": _relative(w_ours, w_ref),
        "train_mse_max_rel": float(np.max(np.abs(np.subtract(mse_ours, mse_ref)) / np.asarray(mse_ref))),
    }


def main(
    dataset: Path | None = Path("datasets/flexarm-aligned"),
    repeat: int = 15,
    hidden: list[int] | None = None,
    structures: list[str] | None = None,
    out_dir: Path = BENCH_DIR,
    seed: int = 0,
) -> dict:
    hidden = [10] if hidden is None else hidden  # params.yaml fit.network.hidden
    structures = ["network", "linear+network"] if structures is None else structures
    fitting.seeded(seed)
    x, y, what = _data(dataset, DEFAULT_TAPS)
    X = torch.from_numpy(np.asarray(x, dtype=np.float64))
    Y = torch.from_numpy(np.asarray(y, dtype=np.float64))
    # the trainer's units: regressors and outputs standardised, as fitting.fit does
    X = models.Standardiser(X.mean(0), X.std(0))(X)
    Y = models.Standardiser(Y.mean(0), Y.std(0))(Y)
    chunk_rows = lm.LMConfig().chunk_rows  # params.yaml fit.lm.chunk_rows
    load_before = os.getloadavg()
    rows = [measure(X, Y, s, hidden, repeat, chunk_rows, seed) for s in structures]
    sensitivity = _fit_sensitivity(x, y, hidden, seed)
    load_after = os.getloadavg()

    def within(check: dict) -> bool:
        return (
            check["jtj_max_rel"] <= ROUNDING_RELATIVE
            and check["jte_max_rel"] <= ROUNDING_RELATIVE
            and check["step_max_rel"] <= check["step_bound_rel"]
        )

    equal = all(
        within(row["agreement"]["flexid_vs_torch_func"])
        and within(row["agreement"]["closed_form_vs_torch_func"])
        and row["agreement"]["closed_form_vs_naive_analytic"]["bit_equal"]
        and row["trajectory"]["weights_max_rel"] <= TRAJECTORY_RELATIVE
        and row["trajectory"]["closed_form_weights_max_rel"] <= TRAJECTORY_RELATIVE
        for row in rows
    )
    report = {
        "data": what,
        "threads": torch.get_num_threads(),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in load_after],
        "target_speedup_over_torch_func": TARGET_RATIO,
        "tolerances": {
            "jtj_jte_relative": ROUNDING_RELATIVE,
            "step": f"{STEP_MARGIN:g} x condition number x JtJ's relative difference",
            "trajectory_weights_relative": TRAJECTORY_RELATIVE,
        },
        "equal": equal,
        "models": rows,
        "gram_fit_sensitivity": sensitivity,
        "note": (
            "epoch = normal equations over every row + damped solve + the candidate's SSE; CPU ms of one "
            "torch thread, medians of interleaved repeats. flexid: lm's default jacobian='gram', JtJ from the "
            "Jacobian's Kronecker structure without forming J; closed_form: the closed-form Jacobian in a kept "
            "chunk buffer (bit for bit the fits before 'gram'); torch_func: vmap(jacrev) blocks concatenated; "
            "naive_analytic: einsum blocks concatenated. gram sums in another order than closed_form: "
            "gram_fit_sensitivity says how far a fit moves"
        ),
    }
    path = write_bench("lm", report, out_dir)
    print(
        f"flexid bench lm: {what}; {len(X)} rows, chunks of {chunk_rows}, one thread, load {load_before[0]:.2f}"
    )
    for row in rows:
        ms, a = row["epoch_cpu_ms_median"], row["agreement"]
        print(
            f"  {row['structure']:<15} {row['weights']:>4} weights, per epoch: flexid (gram) {ms['flexid']:.1f} ms,"
            f" closed form {ms['closed_form']:.1f} ms, torch.func {ms['torch_func']:.1f} ms, naive analytic "
            f"{ms['naive_analytic']:.1f} ms: flexid x{row['speedup_over_torch_func']:.2f} torch.func "
            f"(closed form x{row['closed_form_speedup_over_torch_func']:.2f})"
        )
        print(
            f"    vs torch.func: JᵀJ {a['flexid_vs_torch_func']['jtj_max_rel']:.1e}, step "
            f"{a['flexid_vs_torch_func']['step_max_rel']:.1e} (bound {a['flexid_vs_torch_func']['step_bound_rel']:.1e}),"
            f" {TRAJECTORY_EPOCHS} epochs' weights {row['trajectory']['weights_max_rel']:.1e} (relative); closed "
            f"form vs naive analytic: "
            f"{'bit-equal' if a['closed_form_vs_naive_analytic']['bit_equal'] else 'NOT bit-equal'}"
        )
    print(
        f"  a fit with gram instead of the closed form (linear+network, contiguous split): test MSE moves by "
        f"{sensitivity['test_mse_max_rel_change']:.1e} (relative), epochs {sensitivity['epochs']}, "
        f"x{sensitivity['fit_speedup']:.2f} the fit's CPU"
    )
    print(f"  written to {path}")
    if not equal:
        raise SystemExit("bench lm: the paths disagree beyond rounding")
    return report
