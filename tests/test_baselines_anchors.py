"""The anchors at full strength (issue 22, item 5) and the metrics people compare (item 7).

- N4SID: nfoursid's time-varying Kalman recursion blows up on near-deterministic data (the flexarm's
  one-step reached 6.6e11 mm) and is reported as diverged; the steady-state predictor from scipy's DARE on
  the same (A, B, C, D, Q, R, S) predicts to the noise level.
- N4SID's order is chosen on the validation rows: a poisoned test episode changes neither the choice nor
  the validation table; an order below the system's is not chosen.
- An anchor that cannot run is refused with its reason, not raised and not hidden.
- The per-output metrics on a case worked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.evaluation import baselines, scoring, splits
from pipeline.nn import spec as specs
from pipeline.params import AnchorParams, ModelSpecParams, SignalParams

NOISE = 1e-6  # output noise: small enough that nfoursid's covariance recursion loses definiteness
FEATURES = {
    "observation.force": {"shape": [2], "names": ["f0", "f1"]},
    "observation.position": {"shape": [3], "names": ["p0", "p1", "p2"]},
}
PROVENANCE = {"units": {"observation.force": "N", "observation.position": "rad"}}


def _system(frames: int, seed: int, noise: float = NOISE) -> tuple[np.ndarray, np.ndarray]:
    """A lightly damped 4-state, 2-input, 3-output system driven by slow random walks (like joint
    commands), its outputs with white noise of `noise`."""
    rng = np.random.default_rng(seed)
    u = np.cumsum(rng.standard_normal((frames, 2)), axis=0) * 0.05
    a = 0.99 * np.array([[1.8, -0.9, 0, 0], [1, 0, 0, 0], [0, 0, 1.5, -0.7], [0, 0, 1, 0]])
    b = np.array([[1, 0], [0, 0], [0, 1], [0, 0.0]])
    c = np.array([[1, 0.5, 0, 0], [0, 0, 1, 0.2], [0.3, 0, 0.3, 0.0]])
    x, y = np.zeros(4), np.zeros((frames, 3))
    for t in range(frames):
        y[t] = c @ x
        x = a @ x + b @ u[t]
    return u, y + noise * rng.standard_normal(y.shape)


def _spec() -> specs.Spec:
    model = ModelSpecParams(
        name="ss",
        inputs=[SignalParams(feature="observation.force")],
        outputs=[SignalParams(feature="observation.position")],
        input_taps=[0, 4],
    )
    return specs.resolve(model, FEATURES, PROVENANCE, "test")


def _identified_at(order: int, frames: int = 2000):
    u, y = _system(frames, 0)
    identified = baselines._identify(u, y, 20)
    return identified, baselines._state_space(identified, order)


def test_nfoursids_recursion_diverges_where_the_dare_predictor_does_not():
    from nfoursid.utils import Decomposition

    spec = _spec()
    identified, model = _identified_at(6)
    left, values, right = identified.svd
    identified.identifier.x_dim = 6
    ss, covariance = identified.identifier._identify_state_space(
        Decomposition(left[:, :6], np.diag(values[:6]), right[:6])
    )
    u, y = _system(3000, 1)
    uc, yc = u - model.u_mean, y - model.y_mean
    old = scoring.scores(spec, y, baselines.time_varying_one_step(ss, covariance, uc, yc) + model.y_mean)
    assert old["diverged"] and scoring.headline(old) is None  # a blow-up is no score
    x0 = baselines.initial_state(model, uc[:4], yc[:4])
    new = scoring.scores(spec, y[4:], (baselines.one_step(model, x0, uc, yc) + model.y_mean)[4:])
    assert not new["diverged"]
    # the predictor of the true order's system predicts to the noise, within a factor for estimation error
    assert scoring.headline(new) < 3 * NOISE


def _dataset(poison_test: float | None = None):
    spec = _spec()
    raw = []
    for k in range(4):
        u, y = _system(700, 10 + k)
        if poison_test is not None and k == 0:
            u, y = u.copy(), y.copy()
            u[300:], y[300:] = poison_test, poison_test
        raw.append({"observation.force": u, "observation.position": y})
    episodes = specs.episodes_for(spec, raw)
    rows = specs.rows(spec, episodes)
    split = splits.by_episode(rows, [len(e.y) for e in episodes], [1], [0])
    return spec, episodes, rows, split


def test_n4sids_order_is_chosen_on_validation_and_never_reads_the_test_episode():
    settings = AnchorParams(sysidentpy=False, n4sid_orders=[2, 4, 6])
    spec, episodes, rows, split = _dataset()
    clean = baselines.n4sid(spec, episodes, rows, split, settings)
    spec, episodes_p, rows_p, split_p = _dataset(poison_test=1e9)
    poisoned = baselines.n4sid(spec, episodes_p, rows_p, split_p, settings)
    assert clean.settings["validation"] == poisoned.settings["validation"]
    assert clean.settings["order"] == poisoned.settings["order"]
    # order 2 cannot represent the 4-state system: its validation error is larger, so it is not chosen
    table = clean.settings["validation"]
    assert clean.settings["order"] in (4, 6)
    assert table["2"]["free_run"] > 1.3 * table[str(clean.settings["order"])]["free_run"]


def test_n4sids_one_step_comes_from_the_order_chosen_on_validation_one_step_error():
    """A Kalman predictor's one-step error and a simulation's free-run error choose different orders (on the
    flexarm 10 and 2: one order for both reported the one-step baseline at 12.4 mm where its validation
    winner predicts at 0.25 mm). Here free run prefers 4 and one-step 6; each mode is scored at its own."""
    spec, episodes, rows, split = _dataset()
    both = baselines.n4sid(spec, episodes, rows, split, AnchorParams(sysidentpy=False, n4sid_orders=[4, 6]))
    table = both.settings["validation"]
    assert table["6"]["one_step"] < table["4"]["one_step"] and table["4"]["free_run"] < table["6"]["free_run"]
    alone = {
        n: baselines.n4sid(spec, episodes, rows, split, AnchorParams(sysidentpy=False, n4sid_orders=[n]))
        for n in (4, 6)
    }
    for e, (lo, one, free) in both.series.items():
        assert lo == alone[6].series[e][0] == alone[4].series[e][0]
        np.testing.assert_array_equal(one, alone[6].series[e][1])  # one-step: order 6
        np.testing.assert_array_equal(free, alone[4].series[e][2])  # free run: order 4
    assert (both.settings["order"], both.settings["one_step_order"]) == (4, 6)


def test_an_order_is_chosen_on_the_series_the_reported_model_is_estimated_on():
    """By episode, the order is chosen on models estimated on the whole training episodes, the series the
    reported model is then estimated on (a series 20 frames shorter per episode turned the flexarm's
    chosen order-2 model unstable when re-estimated: a 16 m free run on test). Where the split's series run
    through the validation block (`series_through_validation`), the choice keeps to the training rows'
    stretch and never reads a validation frame."""
    spec, episodes, _, _ = _dataset()
    # rows from a later frame than the model's memory (a regressor grid's longest memory, as on the rig)
    rows = specs.rows(spec, episodes, spec.memory + 20)
    lengths = [len(e.y) for e in episodes]
    split = splits.by_episode(rows, lengths, [1], [0])
    view = baselines.validation_view(rows, split, spec.memory)
    assert view.train_segments == split.train_segments == [(e, 0, 700) for e in (2, 3)]
    through = splits.contiguous(
        rows, lengths, [(400, 550)] * 4, spec.memory, "blocks", "test", series_through_validation=True
    )
    view = baselines.validation_view(rows, through, spec.memory)
    assert through.train_segments[0] == (0, 0, 550)
    assert all(hi <= 400 for _, _, hi in view.train_segments)


def test_an_anchor_that_cannot_run_is_refused_with_its_reason():
    spec, episodes, rows, split = _dataset()
    episodes[2].u[50] = np.nan  # a training episode with a hole: N4SID cannot take it
    out = baselines.anchors_for(spec, episodes, rows, split, AnchorParams(sysidentpy=False))
    assert (
        out["n4sid"]["failed"].startswith("refused: N4SID cannot run")
        and "non-finite" in out["n4sid"]["failed"]
    )
    # an order the block rows cannot give is refused in the validation table, the others still compete
    settings = AnchorParams(sysidentpy=False, n4sid_orders=[4, 40], n4sid_block_rows=10)
    spec, episodes, rows, split = _dataset()
    anchor = baselines.n4sid(spec, episodes, rows, split, settings)
    assert "exceeds block rows" in anchor.settings["validation"]["40"]["refused"]
    assert anchor.settings["order"] == 4


def test_the_per_output_metrics_on_a_case_worked_by_hand():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    y_hat = np.array([1.5, 2.0, 3.0, 3.5])
    m = scoring.channel_metrics(y, y_hat)
    # ‖e‖ = √0.5, ‖y − ȳ‖ = √5, ‖y‖ = √30, RMSE = √(0.5 / 4)
    assert m["nrmse"] == pytest.approx(np.sqrt(0.5 / 5), rel=1e-12)
    assert m["fit_percent"] == pytest.approx(100 * (1 - np.sqrt(0.1)), rel=1e-12)
    assert m["r2"] == pytest.approx(0.9, rel=1e-12)
    assert m["relative_error"] == pytest.approx(np.sqrt(0.5 / 30), rel=1e-12)
    assert m["rmse"] == pytest.approx(np.sqrt(0.125), rel=1e-12)
    constant = scoring.channel_metrics(np.full(4, 2.0), np.full(4, 2.5))
    assert constant["fit_percent"] is None and constant["nrmse"] is None and constant["r2"] is None
    assert constant["relative_error"] == pytest.approx(0.25) and constant["rmse"] == pytest.approx(0.5)


def test_the_steady_state_gain_solves_the_scalar_riccati_equation():
    """x(t+1) = 0.9 x + w, y = x + v, Q = R = 1, S = 0: P = 0.81 P + 1 − 0.81 P² / (P + 1), so
    P² − 0.81 P − 1 = 0, P = (0.81 + √4.6561) / 2 and K = 0.9 P / (P + 1)."""
    p = (0.81 + np.sqrt(4.6561)) / 2
    gain = baselines.steady_state_gain(
        np.array([[0.9]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[0.0]])
    )
    assert gain[0, 0] == pytest.approx(0.9 * p / (p + 1), rel=1e-9)
    with pytest.raises(baselines.AnchorRefusedError, match="no stabilising Riccati solution"):
        # an unobservable unstable mode (C = 0): no stabilising solution exists
        baselines.steady_state_gain(
            np.array([[1.2]]), np.array([[0.0]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[0.0]])
        )


def test_a_single_listed_order_is_fitted_without_a_choice():
    spec, episodes, rows, split = _dataset()
    anchor = baselines.n4sid(spec, episodes, rows, split, AnchorParams(sysidentpy=False, n4sid_orders=[4]))
    assert anchor.settings["order"] == 4 and anchor.settings["order_criterion"] == "the only order listed"
