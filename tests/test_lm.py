"""The Levenberg–Marquardt trainer: a known least-squares solution, every stopping rule, best-validation
weights restored, and the same seed giving the same weights."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from pipeline.nn import lm, models
from pipeline.nn.fitting import fit, seeded


def _linear_problem(n=200, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, 3))
    w_true = np.array([[1.5, -0.5], [0.25, 2.0], [-1.0, 0.75]])
    y = x @ w_true + np.array([0.3, -0.2]) + 0.01 * rng.standard_normal((n, 2))
    return torch.from_numpy(x), torch.from_numpy(y)


def test_reaches_the_least_squares_solution_of_a_linear_model():
    x, y = _linear_problem()
    seeded(0)
    model = torch.nn.Linear(3, 2).double()
    result = lm.train(model, (x, y), None, lm.LMConfig(epochs=50, min_grad=1e-12))
    design = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], dim=1)
    solution = torch.linalg.lstsq(design, y).solution
    np.testing.assert_allclose(model.weight.detach().numpy(), solution[:3].T.numpy(), atol=1e-8)
    np.testing.assert_allclose(model.bias.detach().numpy(), solution[3].numpy(), atol=1e-8)
    assert result.epochs < 50  # a linear problem converges in a few steps, then the gradient vanishes


def _nonlinear(n=300, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 2))
    y = np.column_stack([np.sin(2 * x[:, 0]) * x[:, 1], x[:, 0] ** 2 - x[:, 1]])
    return x, y


@pytest.mark.parametrize(
    ("config", "reason"),
    [
        (lm.LMConfig(epochs=3), "maximum epochs reached"),
        (lm.LMConfig(goal=10.0), "performance goal met"),
        (lm.LMConfig(min_grad=1e6), "minimum gradient reached"),
        (lm.LMConfig(time_s=0.0, time_stops=True), "time limit reached"),  # the benchmark's clock only
    ],
)
def test_each_stopping_rule_triggers(config, reason):
    x, y = _nonlinear()
    seeded(0)
    core = models.mlp(2, [8], 2)
    result = lm.train(core, (torch.from_numpy(x), torch.from_numpy(y)), None, config)
    assert result.stop_reason == reason
    if reason == "maximum epochs reached":
        assert result.epochs == 3 and len(result.history["train"]) == 4  # the initial evaluation + 3 epochs
    if reason in ("performance goal met", "minimum gradient reached", "time limit reached"):
        assert result.epochs == 1 and len(result.history["train"]) == 1


def test_the_time_limit_fails_the_fit_with_its_reason():
    """`time_s` is a safety net: reaching it raises (naming the key), it never returns clock-cut weights."""
    x, y = _nonlinear()
    seeded(0)
    core = models.mlp(2, [8], 2)
    with pytest.raises(lm.FitTimeLimitError, match=r"fit\.lm\.time_s"):
        lm.train(core, (torch.from_numpy(x), torch.from_numpy(y)), None, lm.LMConfig(time_s=1e-9))


def test_maximum_mu_stops_at_a_minimum():
    """At the exact solution of a linear problem no step lowers the error: μ climbs by ×10 past mu_max."""
    x, y = _linear_problem()
    seeded(0)
    result = lm.train(
        torch.nn.Linear(3, 2).double(), (x, y), None, lm.LMConfig(epochs=500, min_grad=0.0, mu_max=1e6)
    )
    assert result.stop_reason == "maximum mu reached"
    assert result.epochs < 500


def test_validation_stop_restores_the_best_validation_weights():
    """Training data and validation data from different functions: validation gets worse as training
    improves, so it stops after max_fail epochs and hands back the best-validation weights."""
    x, y = _nonlinear(400)
    rng = np.random.default_rng(3)
    xv = rng.uniform(-1, 1, (100, 2))
    yv = -np.column_stack(
        [np.sin(2 * xv[:, 0]) * xv[:, 1], xv[:, 0] ** 2 - xv[:, 1]]
    )  # the opposite function
    seeded(0)
    core = models.mlp(2, [10], 2)
    config = lm.LMConfig(epochs=200, max_fail=4)
    result = lm.train(
        core, (torch.from_numpy(x), torch.from_numpy(y)), (torch.from_numpy(xv), torch.from_numpy(yv)), config
    )
    assert result.stop_reason.startswith("validation stop")
    history = result.history["val"]
    assert result.epochs - result.best_epoch == config.max_fail
    assert history[result.best_epoch] == min(history)
    with torch.no_grad():
        final_val = float(torch.mean((core(torch.from_numpy(xv)) - torch.from_numpy(yv)) ** 2))
    assert final_val == pytest.approx(history[result.best_epoch], rel=1e-12)
    assert final_val < history[-1]


def _train_nonlinear(hidden: list[int], **config) -> lm.LMResult:
    x, y = _nonlinear()
    seeded(0)
    return lm.train(
        models.mlp(2, hidden, 2), (torch.from_numpy(x), torch.from_numpy(y)), None, lm.LMConfig(**config)
    )


@pytest.mark.parametrize(("mu_dec", "mu_inc"), [(0.1, 10.0), (0.5, 3.0)])
def test_mu_schedule_follows_trainlm(mu_dec, mu_inc):
    """trainlm's rule: an epoch tries μ, μ·mu_inc, μ·mu_inc², … until a step lowers the training MSE, and
    the next epoch starts from the accepted μ times mu_dec. So from one recorded μ to the next the ratio is
    mu_inc^f · mu_dec, with f ≥ 0 failed tries: a whole number. The second, non-default pair tells the
    rule from a hard-coded ×0.1/×10 and from a μ not lowered after a success (3^f is never 3^f' · 0.5)."""
    result = _train_nonlinear([6], epochs=30, mu_dec=mu_dec, mu_inc=mu_inc)
    mu = result.history["mu"]
    assert mu[0] == 1e-3 and len(mu) == result.epochs + 1
    failed_tries = []
    for before, after in itertools.pairwise(mu):
        f = math.log(after / (before * mu_dec)) / math.log(mu_inc)
        assert abs(f - round(f)) < 1e-9 and round(f) >= 0, (before, after)
        failed_tries.append(round(f))
    # both branches are exercised: steps taken at the first try (μ falls) and after failed tries (μ rises)
    assert 0 in failed_tries and max(failed_tries) >= 2, failed_tries


def test_training_error_never_increases():
    result = _train_nonlinear([8], epochs=40)
    train = result.history["train"]
    assert all(b < a for a, b in itertools.pairwise(train))
    assert train[-1] < 1e-2 * train[0]


def test_chunked_normal_equations_equal_the_whole_jacobian():
    x, y = _nonlinear(257)
    seeded(0)
    core = models.mlp(2, [5], 2)
    params = {n: p.detach() for n, p in core.named_parameters()}
    whole = lm._Problem(core, torch.from_numpy(x), torch.from_numpy(y), 10_000).normal_equations(params)
    chunked = lm._Problem(core, torch.from_numpy(x), torch.from_numpy(y), 16).normal_equations(params)
    np.testing.assert_allclose(chunked[0].numpy(), whole[0].numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(chunked[1].numpy(), whole[1].numpy(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("structure", ["network", "linear+network"])
@pytest.mark.parametrize("activation", ["logsig", "tansig"])
def test_the_closed_forms_give_torch_funcs_normal_equations(structure, activation):
    """The structured Gram (lm._Problem's default for models.StructuredCore, pipeline.nn.lm_gram) and the
    closed form written into one chunk buffer kept across calls (`jacobian="closed_form"`) against
    vmap(jacrev): JᵀJ and Jᵀe over 3 chunks, the last one shorter (a prefix of the buffer), at two weight
    vectors in turn (the second call must overwrite every entry the weights move). Rounding of a Gram
    matrix over 300 rows is ~1e-15 of its largest entry; a block left stale, misplaced or missing, or a
    Kronecker factor transposed, moves entries by O(1)."""
    x, y = _nonlinear(300)
    x = np.column_stack([x, x[:, :1] * x[:, 1:]])
    seeded(0)
    core = models.StructuredCore(3, 2, structure, [6], activation)
    with torch.no_grad():
        for p in core.parameters():
            p.normal_()  # the output layer too (fitting.fit starts it at zero, which would hide W₁ and b₁)
    X, Y = torch.from_numpy(x), torch.from_numpy(y)
    closed = lm._Problem(core, X, Y, 128, jacobian="closed_form")
    gram = lm._Problem(core, X, Y, 128)  # the default
    reference = lm._Problem(core, X, Y, 128, jacobian="torch_func")
    assert closed.closed_form and not closed.gram and gram.gram and not reference.closed_form
    first = lm._params(core)
    second = {name: p + 0.5 * torch.randn_like(p) for name, p in first.items()}
    for params in (first, second, first):
        ref_jtj, ref_jte, ref_sse = reference.normal_equations(params)
        for problem in (closed, gram):
            jtj, jte, sse = problem.normal_equations(params)
            torch.testing.assert_close(jtj, ref_jtj, rtol=0, atol=1e-13 * float(ref_jtj.abs().max()))
            torch.testing.assert_close(jte, ref_jte, rtol=0, atol=1e-13 * float(ref_jte.abs().max()))
            assert sse == pytest.approx(ref_sse, rel=1e-13)
    assert closed._buffer is not None and closed._buffer.shape[0] == 128  # one chunk's rows, not 300


def test_same_seed_same_weights_and_scaling_round_trip():
    x, y = _nonlinear()
    y = y * np.array([1e-3, 50.0]) + np.array([0.8, -3.0])  # physical units far from [-1, 1]
    parts = [np.arange(0, 200), np.arange(200, 250), np.arange(250, 300)]
    a = fit(x, y, parts, [6], "logsig", lm.LMConfig(epochs=20), seed=5)
    b = fit(x, y, parts, [6], "logsig", lm.LMConfig(epochs=20), seed=5)
    for pa, pb in zip(a.net.state_dict().values(), b.net.state_dict().values(), strict=True):
        assert torch.equal(pa, pb)
    c = fit(x, y, parts, [6], "logsig", lm.LMConfig(epochs=20), seed=6)
    assert not torch.equal(a.net.core.network[0].weight, c.net.core.network[0].weight)
    # errors are reported in physical units: the second output's scale is 5e4 times the first's
    assert a.mse["test"][1] > 100 * a.mse["test"][0]


def test_jacobian_memory_follows_the_chunk_within_the_bound():
    """Peak memory of one pass of the normal equations (a fresh process per chunk size, pipeline.nn.lm_memory)
    against lm.py's bound B = 8 bytes × (chunk·outputs·P + P²), at P = 1143 weights where the chunk term
    (14 and 56 MB) is as large as JᵀJ (10 MB) or dominates it.

    The tolerance comes from the bound's constant factors, not from a run: J itself and JᵀJ must both exist,
    so the peak is at least B; a chunk's Jacobian blocks and their concatenation are alive together, and
    JᵀJ beside one chunk's product, so it is at most 2 B, plus the chunk's activations and per-output
    gradients ((inputs + hidden)/P ≈ 7 % of the chunk term) — at most 2.3 B. The chunk term's share alone
    (the difference between the two chunks, in which JᵀJ cancels) is between 1 and 2.3 copies of the chunk's
    Jacobian: a trainer that built the whole Jacobian (no chunking) has the same peak at both chunk sizes,
    and one that kept a previous chunk's J alive beside the next shows three copies."""
    from pipeline.nn import lm_memory

    small, large = (lm_memory.measure(chunk, 2048, 15, 60, 3) for chunk in (512, 2048))
    for row in (small, large):
        assert row["params"] == 1143
        assert 1.0 <= row["peak_mb"] / row["bound_mb"] <= 2.3, row
    copies = (large["peak_mb"] - small["peak_mb"]) / (large["chunk_term_mb"] - small["chunk_term_mb"])
    assert 1.0 <= copies <= 2.3, (copies, small, large)
