"""The delay estimator's parts: the station's view of the link with unsynchronised clocks, the baselines
(batch and online, windows in seconds), the OU bound and the line predictor that reaches it, continuous
sessions that score round trips longer than any episode, the conformal upper bound, the real-trace replay,
and the GRU's zero correction and its numpy step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.delay import baselines, conformal, episodes, link, network, oracle, rtt_traces, scoring
from pipeline.errors import IngestError
from pipeline.nn import delay_rnn

from .conftest import SHARED

DT = 0.002
TRACES = SHARED / "data" / "real" / "network_rtt"
SPEC = episodes.LinkSpec(DT, 3.0, 0.5, 0.02, 0.03, 50.0, network.RegimeShape())


def constant_log(
    station: network.Clock, robot: network.Clock, ticks: int = 2000, loss: float = 0.0
) -> link.StationLog:
    n_all = ticks + 500
    f = np.full(n_all, 0.04)
    b = np.full(n_all, 0.06)
    rng = np.random.default_rng(0)
    return link.simulate(f, b, DT, station, robot, rng.random(n_all) < loss, rng.random(n_all) < loss, ticks)


def test_the_oracle_closed_form_mae_on_a_long_ou_trace():
    sigma, tau = 0.01, 0.7
    d = network.ou_path(2_000_000, DT, 0.11, sigma, tau, np.random.default_rng(3))  # 4000 s, ~5700 τ
    lag = round(tau / DT)
    observed, truth = d[:-lag], d[lag:]
    mae = np.mean(np.abs(oracle.ou_conditional_mean(observed, lag * DT, 0.11, tau) - truth))
    closed = float(oracle.ou_mae(lag * DT, sigma, tau))
    assert mae == pytest.approx(closed, rel=0.05)
    # and the closed form separates the oracle from the last value (21 % worse at Δ = τ): not any predictor fits
    assert np.mean(np.abs(observed - truth)) > 1.1 * closed


def test_the_burst_posterior_table_matches_simulated_spells():
    shape = network.RegimeShape()
    table = oracle.level_table(150, 750, 300)
    assert np.all(table[:, 0] == 1.0)
    assert table[0, 149] == 1.0 and table[10, 100] == 1.0  # no spell ends before 150 ticks
    d, age = network.burst_path(1_000_000, DT, np.random.default_rng(4), shape)
    for a, h in ((300, 200), (600, 100), (100, 300)):
        at = np.flatnonzero(age[:-h] == a)
        same = np.mean(d[at + h] == d[at])
        se = np.sqrt(table[a, h] * (1 - table[a, h]) / len(at)) + 1e-3
        assert abs(same - table[a, h]) < 4 * se, (a, h, same, table[a, h])


def test_clock_offset_and_drift_reach_the_apparent_delays_but_not_the_round_trip():
    synced = constant_log(network.Clock(), network.Clock())
    skewed = constant_log(network.Clock(0.0, 0.0), network.Clock(0.03, 50.0))
    seen = skewed.echo_seq >= 0
    t_arrival = skewed.echo_seq[seen] * DT + 0.04
    # T2 − T1 carries the robot clock's offset and its drift times the time of arrival
    np.testing.assert_allclose(
        (skewed.fwd_apparent_s - synced.fwd_apparent_s)[seen], 0.03 + 50e-6 * t_arrival, atol=1e-9
    )
    # a receiver that assumed synchronised clocks takes T2 − T1 for the forward delay: 30 ms wrong
    naive_error = np.nanmean(np.abs(skewed.fwd_apparent_s - skewed.true_forward_s))
    assert naive_error > 0.025
    # the round trip needs no synchronised clocks: equal to the truth within ppm × hold (nanoseconds)
    np.testing.assert_allclose(skewed.rtt_s[200:], 0.1, atol=1e-6)
    np.testing.assert_allclose(skewed.rtt_s[200:], skewed.target_rtt_s[200:], atol=1e-6)
    # a station clock running fast stretches the round trip it measures by exactly its drift
    fast = constant_log(network.Clock(0.0, 100.0), network.Clock())
    np.testing.assert_allclose(fast.rtt_s[200:], 0.1 * (1 + 100e-6), atol=3e-7)


def test_no_estimator_reads_the_truth():
    ep = episodes.synthetic("burst", SPEC, np.random.default_rng(5), "burst")
    obs = ep.log.observed()
    assert not {"target_rtt_s", "true_forward_s", "true_backward_s"} & set(obs)
    choices = [c for cs in baselines.grid([0.25], [0.5], [2], [0.99]).values() for c in cs]
    before = {c.label(): c.run(obs, DT) for c in choices}
    # scramble the truth in the log: nothing the estimators return may change
    ep.log.target_rtt_s[:] = 9.0
    ep.log.true_forward_s[:] = 9.0
    ep.log.true_backward_s[:] = 9.0
    for c in choices:
        np.testing.assert_array_equal(c.run(ep.log.observed(), DT), before[c.label()])
    base = before["age_aware"]
    x = delay_rnn.features(ep.log.observed(), base, DT)
    assert np.all(np.isfinite(x))


def test_srtt_is_updated_once_per_sample_with_its_alpha():
    # samples every 5 ticks: 50 ms then 300 ms; SRTT after n samples of 300 is 300 − 250·(1 − α)^n
    n = 400
    new = np.zeros(n, dtype=bool)
    new[::5] = True
    rtt = np.where(np.arange(n) < 100, 0.05, 0.3)
    obs = {"rtt_s": rtt, "new": new}
    for alpha in (0.125, 0.25):
        out = baselines.srtt(obs, alpha)
        samples_of_300 = np.cumsum(new & (rtt == 0.3))
        expected = np.where(np.arange(n) < 100, 0.05, 0.3 - 0.25 * (1 - alpha) ** samples_of_300)
        np.testing.assert_allclose(out, expected, rtol=1e-12)
    # the two αs differ by far more than the tolerance: the test would catch a wrong α
    assert abs(baselines.srtt(obs, 0.125)[110] - baselines.srtt(obs, 0.25)[110]) > 0.02
    # per sample, not per tick: a sample held for 5 ticks is one update, not five
    assert baselines.srtt(obs, 0.125)[104] == pytest.approx(0.3 - 0.25 * 0.875)


@pytest.mark.parametrize("regime", ["burst", "variable"])
def test_online_baselines_equal_the_batch_ones(regime):
    ep = episodes.synthetic(regime, SPEC, np.random.default_rng(6), regime)
    obs = ep.log.observed()
    choices = [c for cs in baselines.grid([0.25], [0.5, 0.0013], [2], [0.99]).values() for c in cs]
    choices += [
        baselines.Choice("line", (("slope", 0.6), ("window_s", 0.5))),
        baselines.Choice("line", (("slope", 0.7), ("level_s", 0.2))),
    ]
    for c in choices:
        batch = c.run(obs, DT)
        est = c.online(DT)
        est.reset()
        online = np.array([est.update(baselines.StationTick.from_log(obs, k)) for k in range(len(ep.log))])
        np.testing.assert_allclose(online, batch, rtol=1e-9, atol=1e-12, err_msg=c.label())


def test_rls_learns_the_horizon_of_a_ramp():
    # a delay rising 1 ms per 10 ms: the round trip of the command sent now is ahead of the newest sample by
    # about one round trip's worth of ramp; RLS at the true horizon learns that, the last value cannot
    n_all = 3000
    f = 0.05 + 0.1 * np.arange(n_all) * DT
    log = link.simulate(
        f, f.copy(), DT, network.Clock(), network.Clock(), np.zeros(n_all, bool), np.zeros(n_all, bool), 2000
    )
    obs = log.observed()
    late = slice(1500, 2000)
    rls_err = np.mean(np.abs(baselines.rls(obs, 2, 0.999)[late] - log.target_rtt_s[late]))
    last_err = np.mean(np.abs(baselines.last(obs)[late] - log.target_rtt_s[late]))
    assert last_err > 0.02 and rls_err < 0.05 * last_err


def test_age_aware_bounds_the_round_trip_of_an_unanswered_command():
    ep = episodes.synthetic("burst", SPEC, np.random.default_rng(7), "burst")
    obs = ep.log.observed()
    est = baselines.age_aware(obs, DT)
    m = ep.scored
    assert np.mean(np.abs(est - ep.log.target_rtt_s)[m]) < np.mean(
        np.abs(obs["rtt_s"] - ep.log.target_rtt_s)[m]
    )


def _trained_looking_gru(hidden: int = 8) -> delay_rnn.DelayGRU:
    """A GRU with a non-zero head (a fresh one's head is zero by design), as a trained one has."""
    torch.manual_seed(0)
    model = delay_rnn.DelayGRU(hidden).double().eval()
    with torch.no_grad():
        model.head.weight.normal_(0.0, 0.5)
    return model


def test_a_fresh_gru_is_its_base_exactly():
    # the head starts at zero: before training the estimator is the base, so training can only improve on it
    model = delay_rnn.DelayGRU(8).double().eval()
    ep = episodes.synthetic("burst", SPEC, np.random.default_rng(8), "burst")
    obs = ep.log.observed()
    base = baselines.age_aware(obs, DT)
    est = delay_rnn.predict(model, delay_rnn.features(obs, base, DT)[None], base[None])[0]
    np.testing.assert_array_equal(est, base)


def test_the_numpy_gru_step_is_torch_to_1e12():
    model = _trained_looking_gru(16)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1, 300, 4))
    with torch.no_grad():
        g_torch, h_torch = model(torch.from_numpy(x))
    step = delay_rnn.NumpyGRU(model)
    h = np.zeros(16)
    g = []
    for t in range(300):
        value, h = step.step(x[0, t], h)
        g.append(value)
    np.testing.assert_allclose(g, g_torch.numpy()[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(h, h_torch.numpy()[0, 0], rtol=0, atol=1e-12)
    assert np.max(np.abs(g)) > 0.05  # not a trivially zero comparison


def test_gru_correction_is_zero_on_a_constant_delay_and_online_equals_batch():
    model = _trained_looking_gru()
    log = constant_log(network.Clock(0.01, 0.0), network.Clock(-0.02, 0.0), ticks=1000)
    obs = log.observed()
    base = baselines.age_aware(obs, DT)
    x = delay_rnn.features(obs, base, DT)
    est = delay_rnn.predict(model, x[None], base[None])[0]
    ok = ~np.isnan(base)
    # no bias anywhere: zero inputs give a zero correction (to rounding; a bias would show at the % level)
    np.testing.assert_allclose(est[ok], base[ok], rtol=1e-12)
    # on a varying delay the correction is not zero, and the online form reproduces the batch one
    ep = episodes.synthetic("burst", SPEC, np.random.default_rng(8), "burst")
    obs = ep.log.observed()
    base = baselines.age_aware(obs, DT)
    batch = delay_rnn.predict(model, delay_rnn.features(obs, base, DT)[None], base[None])[0]
    online = delay_rnn.GRUDelayEstimator(model, baselines.AgeAware(DT), DT)
    online.reset()
    values = np.array([online.update(baselines.StationTick.from_log(obs, k)) for k in range(len(ep.log))])
    np.testing.assert_allclose(values, batch, rtol=1e-9, equal_nan=True)
    assert np.nanmax(np.abs(batch - base)) > 1e-4


def test_the_in_loop_update_is_the_vectorised_features_and_numpy_step_bit_for_bit():
    """GRUDelayEstimator.update (the loop's per-tick path: Python-float features, non-finite ones zeroed
    before the compression) against the documented computation, `features` over the whole session then
    `NumpyGRU.step` every STEP_TICKS ticks: equal bit for bit, NaN ticks before the first reply included.
    Teleop's and finetune's metrics depend on these estimates, so a faster update may not move a bit; a
    feature left uncompressed, a NaN not zeroed, or the running minimum reset, shows at 1e-3 or more."""
    model = _trained_looking_gru(16)
    ep = episodes.synthetic("burst", SPEC, np.random.default_rng(3), "burst")
    obs = ep.log.observed()
    base = baselines.age_aware(obs, DT)
    x = delay_rnn.features(obs, base, DT)
    step, h, g = delay_rnn.NumpyGRU(model), np.zeros(16), 0.0
    expected = np.empty(len(ep.log))
    for k in range(len(ep.log)):
        if k % delay_rnn.STEP_TICKS == 0:
            g, h = step.step(x[k], h)
        expected[k] = base[k] * (1.0 + g)
    online = delay_rnn.GRUDelayEstimator(model, baselines.AgeAware(DT), DT)
    values = np.array([online.update(baselines.StationTick.from_log(obs, k)) for k in range(len(ep.log))])
    assert np.isnan(values[0]) and np.isfinite(values[-1])  # the session starts before the first reply
    np.testing.assert_array_equal(values, expected)
    assert np.nanmax(np.abs(values - base)) > 1e-4  # the correction moves: not a trivially equal comparison


def test_real_traces_load_describe_and_replay_without_reordering():
    described = {name: rtt_traces.describe(rtt_traces.load(TRACES, name)) for name in ("003", "023", "036")}
    # the README's description: 003 uncorrelated, 023 correlated, 036 heavy-tailed around 4.9 ms
    assert abs(described["003"]["lag1_correlation"]) < 0.05
    assert described["023"]["lag1_correlation"] == pytest.approx(0.55, abs=0.02)
    assert described["036"]["rtt_ms"]["median"] == pytest.approx(4.92, abs=0.05)
    assert described["036"]["rtt_ms"]["max"] > 1000 * described["036"]["rtt_ms"]["median"]
    trace = rtt_traces.load(TRACES, "036")
    d = rtt_traces.one_way_delay(trace, 0.0, 200.0, DT)
    assert np.all(d[1:] + DT >= d[:-1] - 1e-12)  # FIFO: a later packet never overtakes an earlier one
    assert d[0] == pytest.approx(trace.rtt_s[0] / 2)
    # a stall drains at one second per second (from the last tick at the stall's peak on)
    k = len(d) - 1 - int(np.argmax(d[::-1]))
    np.testing.assert_allclose(np.diff(d[k + 1 : k + 50]), -DT, atol=1e-9)


def test_a_bad_trace_is_named_with_its_line(tmp_path):
    (tmp_path / "tyrell_roundtrip036.csv").write_text("4.9\n5.1\nabc\n")
    with pytest.raises(IngestError, match=r"tyrell_roundtrip036.csv, line 3: round trip 'abc'"):
        rtt_traces.load(tmp_path, "036")
    with pytest.raises(IngestError, match="not found"):
        rtt_traces.load(tmp_path, "005")


def test_the_ou_line_predictor_reaches_the_ou_bound_within_2_percent():
    # the bound (the conditional median given the true one-way delays) and the scoring agree: the station's
    # one-line predictor 2μ + a·(rtt − 2μ), fitted on a training session, scores within 2 % of it
    shape = network.RegimeShape()
    spec = episodes.LinkSpec(DT, 60.0, 1.0, 0.01, 0.03, 50.0, shape)
    train = episodes.synthetic("variable", spec, np.random.default_rng(20), "train")
    fitted = baselines.fit_line(
        [train.log.observed()], [train.log.target_rtt_s], [train.scored], ["variable"], None, DT
    )
    slope, level = dict(fitted.params)["slope"], dict(fitted.params)["level_s"]
    # e^(−Δ/τ) with Δ about one round trip (0.22 s): 0.73; 60 s of training is only ~85 τ of the process
    assert slope == pytest.approx(np.exp(-0.22 / 0.7), abs=0.1)
    assert level == pytest.approx(2 * shape.variable_mean_s, abs=0.005)
    line_err, bound_err, last_err = [], [], []
    for seed in (21, 22):
        test = episodes.synthetic("variable", spec, np.random.default_rng(seed), "test")
        truth, m = test.log.target_rtt_s, test.scored
        bound, _ = oracle.predict("variable", test.log, shape, loss=0.01)
        line_err.append(np.abs(fitted.run(test.log.observed(), DT) - truth)[m])
        bound_err.append(np.abs(bound - truth)[m])
        last_err.append(np.abs(test.log.rtt_s - truth)[m])
    ratio = np.mean(np.concatenate(line_err)) / np.mean(np.concatenate(bound_err))
    assert 0.98 < ratio <= 1.02
    # and the ratio separates: the last value is ≥ 5 % above the bound (a wrong bound would not show this)
    assert np.mean(np.concatenate(last_err)) / np.mean(np.concatenate(bound_err)) > 1.05


def _trace_file(folder, rtt_ms: np.ndarray, name: str = "036"):
    (folder / f"{rtt_traces.TRACE_FILES[name]}.csv").write_text("\n".join(f"{v:.3f}" for v in rtt_ms) + "\n")
    return rtt_traces.load(folder, name)


def test_a_trace_whose_round_trips_outlast_a_block_is_scored(tmp_path):
    # a 4G-like path with 12 s round trips: longer than the 5 s blocks and than any old 7.6 s episode.
    # A continuous session scores it from its first reply on (the old episodes gave zero scored ticks)
    rng = np.random.default_rng(30)
    trace = _trace_file(tmp_path, 12000.0 * rng.lognormal(0.0, 0.2, size=80))
    spec = episodes.LinkSpec(DT, 60.0, 1.0, 0.01, 0.03, 50.0, network.RegimeShape())
    built = episodes.build([], {}, 60.0, {"036": ("test", trace)}, {"test": 2}, 100.0, spec, 0)
    sessions = built.test
    assert len(sessions) == 2 and built.traces["036"]["session_s"] == pytest.approx(100.0)
    for s in sessions:
        first_reply = np.flatnonzero(s.log.echo_seq >= 0)[0] * DT
        assert 6.0 < first_reply < 40.0  # the first reply alone takes longer than a block
        assert s.scored.sum() > 0.5 * len(s.log)
    estimates = {
        "last": [s.log.rtt_s for s in sessions],
        "median": [baselines.median(s.log.observed(), 30.0, DT) for s in sessions],
    }
    upper = [
        conformal.aci_upper(s.log.observed(), p, 0.05, 0.01, 30.0, DT)
        for s, p in zip(sessions, estimates["last"], strict=True)
    ]
    entry = scoring.score_group(
        sessions, estimates, "last", "median", upper, 5.0, np.random.default_rng(0), 50
    )
    assert entry["test_ticks"] == sum(int(s.scored.sum()) for s in sessions)
    for row in entry["estimators"].values():
        assert 100.0 < row["mae_ms"] < 12000.0 and np.all(np.isfinite(row["mae_ci95_ms"]))
    assert 0.5 < entry["upper_bound"]["coverage"] <= 1.0


def _shifted_log(seed: int, ticks: int = 40000) -> link.StationLog:
    """An OU path whose spread triples half-way (a network that changes under the station)."""
    rng = np.random.default_rng(seed)
    n_all = ticks + 2000
    f = network.ou_path(n_all, DT, 0.05, 0.004, 0.3, rng)
    b = network.ou_path(n_all, DT, 0.05, 0.004, 0.3, rng)
    half = ticks // 2
    f[half:] = 0.05 + 3 * (f[half:] - 0.05)
    b[half:] = 0.05 + 3 * (b[half:] - 0.05)
    none = np.zeros(n_all, dtype=bool)
    return link.simulate(f, b, DT, network.Clock(), network.Clock(), none, none, ticks)


def test_the_conformal_bound_keeps_95_percent_where_a_fixed_one_does_not():
    log = _shifted_log(40)
    obs = log.observed()
    point = baselines.last(obs)
    upper = conformal.aci_upper(obs, point, 0.05, 0.01, 10.0, DT)
    half = len(log) // 2
    late = slice(half + 5000, len(log))  # 10 s after the shift
    ok = np.isfinite(upper)
    assert ok[1000:].all()
    covered = log.target_rtt_s <= upper
    assert 0.93 <= covered[1000:].mean() <= 0.97
    assert 0.92 <= covered[late].mean() <= 0.98
    # a bound calibrated once on the first half (split conformal) under-covers after the shift
    residual = (log.target_rtt_s - point)[1000:half]
    fixed = point + np.quantile(residual, 0.95)
    assert (log.target_rtt_s <= fixed)[late].mean() < 0.85
    # and the bound is not trivially wide: well under the spread of the round trip itself
    assert np.mean((upper - point)[late]) < 4 * np.std(log.target_rtt_s[late])


def test_the_sliding_median_window_is_in_seconds_at_any_reply_rate():
    # 0.2 s is 100 ticks: the median of the samples received in those 100 ticks, whether a reply comes every
    # tick or every 7th (a window counted in replies would span 7× more time on the slower path)
    rng = np.random.default_rng(9)
    n = 3000
    rtt = rng.lognormal(np.log(0.05), 0.5, n)
    for every in (1, 7):
        new = np.zeros(n, dtype=bool)
        new[::every] = True
        held = baselines.ffill(np.where(new, rtt, np.nan), new)
        out = baselines.median({"rtt_s": held, "new": new}, 0.2, DT)
        for k in (2500, 2999):
            in_window = new & (np.arange(n) > k - 100) & (np.arange(n) <= k)
            assert out[k] == pytest.approx(np.median(rtt[in_window]), rel=1e-12)
        assert out[2500] != pytest.approx(np.median(rtt[new][:2501][-100:]), rel=1e-6) or every == 1


def _three_training_traces(tmp_path) -> episodes.Sessions:
    # three networks whose scales differ 10-fold, as the real training traces do
    rng = np.random.default_rng(31)
    traces = {
        name: ("train", _trace_file(tmp_path, scale * rng.lognormal(0.0, 0.3, size=4000), name))
        for name, scale in (("005", 8.0), ("006", 40.0), ("023", 90.0))
    }
    spec = episodes.LinkSpec(DT, 3.0, 0.5, 0.01, 0.03, 50.0, network.RegimeShape())
    return episodes.build([], {}, 3.0, traces, {"train": 2, "validation": 1}, 4.0, spec, 0)


def test_trace_choices_are_validated_on_networks_the_fitted_parts_never_saw(tmp_path):
    # leave-one-network-out: every stretch of each training trace is validation, scored by parts fitted
    # without its trace. Tripling one trace's truth (what fitting reads, not what the station sees) must
    # leave its own out-of-fold estimates exactly as they were and move the other traces' ones
    from pipeline.delay import selection
    from pipeline.nn import delay_correction

    data = _three_training_traces(tmp_path)
    held = selection.network_folds(data.train, data.validation)
    assert (
        held is not None
        and len(held) == 9
        and {s.group for s in held} == {"trace_005", "trace_006", "trace_023"}
    )
    one = [s for s in data.train + data.validation if s.group == "trace_023"]
    assert (
        selection.network_folds([s for s in data.train if s in one], [s for s in data.validation if s in one])
        is None
    )
    base = baselines.Choice("median", (("window_s", 2.0),))
    settings = {"hidden": 4, "epochs": 2, "lr": 3e-2, "batch_chunks": 4}

    def out_of_fold():
        chosen = selection.select(data.train, data.validation, {"median": [base]}, [0.1, 2.0], DT)
        gru = delay_correction.network_held_out(data.train, data.validation, held, base, 0, 0, settings)
        return chosen.line_points["trace"], gru

    line_before, gru_before = out_of_fold()
    for s in data.train + data.validation:
        if s.group == "trace_005":
            s.log.target_rtt_s = s.log.target_rtt_s * 3.0
    line_after, gru_after = out_of_fold()
    for i, s in enumerate(held):
        same = s.group == "trace_005"
        for before, after in ((line_before, line_after), (gru_before, gru_after)):
            ok = np.isfinite(before[i])
            assert np.array_equal(before[i][ok], after[i][ok]) == same, (s.name, same)


def _echoed_after(y_s: np.ndarray, lag_ticks: int) -> dict[str, np.ndarray]:
    """A station's view of round trips y_s learnt a fixed lag later (every command echoed in order)."""
    n = len(y_s)
    echo = np.arange(n) - lag_ticks
    rtt = np.where(echo >= 0, y_s[np.maximum(echo, 0)], np.nan)
    return {
        "echo_seq": echo,
        "new": echo >= 0,
        "rtt_s": rtt,
        "age_s": np.full(n, lag_ticks * DT),
        "fwd_apparent_s": rtt / 2,
        "bwd_apparent_s": rtt / 2,
    }


def test_the_bound_and_the_marginal_reach_a_known_quantile():
    # i.i.d. log-normal round trips: the 95 % quantile is exp(μ + 1.645 σ). ACI over the median covers 95 %
    # and its bound sits at that quantile; the marginal model's 95 % quantile finds it without calibration
    from pipeline.delay import marginal

    rng = np.random.default_rng(50)
    mu, sigma, n = np.log(0.1), 0.3, 60000
    y = np.exp(mu + sigma * rng.standard_normal(n))
    known = np.exp(mu + 1.6449 * sigma)
    obs = _echoed_after(y, 20)  # labels 40 ms on: a stall's floor (age − period) below almost every y
    upper = conformal.aci_upper(obs, np.full(n, np.exp(mu)), 0.05, 0.005, 30.0, DT, "absolute", 1e-3)
    late = slice(20000, n)
    covered = conformal.covered_fraction(y, upper, 1e-3)[late]
    assert 0.94 <= covered.mean() <= 0.96
    assert np.median(upper[late]) == pytest.approx(known, rel=0.03)
    q = marginal.conditional_quantiles(obs, (0.5, 0.95), 30.0, DT)
    assert np.median(q[0][late]) == pytest.approx(np.exp(mu), rel=0.03)
    assert np.median(q[1][late]) == pytest.approx(known, rel=0.03)
    # a bound one σ-step too low (the 90 % quantile) is told apart
    assert (y <= np.exp(mu + 1.2816 * sigma))[late].mean() < 0.92


def test_a_constant_delay_is_covered_95_percent_at_its_resolution_not_100():
    # a constant round trip has residuals all zero: read exactly, every bound at or above it covers 100 %.
    # Read to 1 ms (the round trip somewhere in its cell), the bound covers 95 %, 0.45 ms above the point
    n = 20000
    y = np.full(n, 0.1)
    obs = _echoed_after(y, 50)
    exact = conformal.aci_upper(obs, y.copy(), 0.05, 0.005, 10.0, DT, "absolute", 0.0)
    assert conformal.covered_fraction(y, exact, 0.0)[1000:].mean() == 1.0
    upper = conformal.aci_upper(obs, y.copy(), 0.05, 0.005, 10.0, DT, "absolute", 1e-3)
    coverage = conformal.covered_fraction(y, upper, 1e-3)[1000:]
    assert 0.94 <= coverage.mean() <= 0.96
    assert np.median(upper[1000:] - 0.1) == pytest.approx(0.45e-3, abs=0.05e-3)


def test_a_pooled_win_that_loses_clearly_on_one_held_out_network_is_not_taken(tmp_path):
    # the chosen estimator deviates from the best baseline only where every held-out network pays or ties:
    # a candidate exact on two networks and 35 % off on the third wins the pooled score, yet on a network
    # like the third it would be a significant loss, so the baseline (or the line) stays; exact everywhere,
    # it is taken
    from pipeline.delay import selection
    from pipeline.params import FitDelayParams

    data = _three_training_traces(tmp_path)
    cfg = FitDelayParams(bootstrap=50, aci_gammas=[0.01], block_s=1.0, aci_window_s=2.0)
    candidates = {"median": [baselines.Choice("median", (("window_s", 2.0),))]}

    def chosen_with(points_of) -> str:
        picked = selection.select(data.train, data.validation, candidates, [2.0], DT)
        sessions = picked.sessions["trace"]
        gru = {"trace": [points_of(s) for s in sessions]}
        selection.choose_models(picked, gru, "candidate", cfg, DT, np.random.default_rng(0))
        return picked.chosen["trace"], picked.chosen_by["trace"]

    def exact_but_023(s):
        return s.log.target_rtt_s * (1.35 if s.fold == "trace_023" else 1.0)

    pick, trail = chosen_with(exact_but_023)
    step = next(v for k, v in trail.items() if k.startswith("candidate"))
    assert step["ci95"][1] < 0 and step["clear_loss_on"] == ["trace_023"], step
    assert pick != "candidate"
    pick, _ = chosen_with(lambda s: s.log.target_rtt_s.copy())
    assert pick == "candidate"


def test_a_training_trace_is_replayed_faster_as_the_same_network_and_a_too_short_copy_is_skipped(tmp_path):
    # 0.1× the round trips: a network ten times faster in the same fold (held out together); 0.001×
    # leaves 0.3 s of trace, too short for its sessions: skipped and said so
    rng = np.random.default_rng(32)
    trace = _trace_file(tmp_path, 40.0 * rng.lognormal(0.0, 0.3, size=8000), "005")
    spec = episodes.LinkSpec(DT, 3.0, 0.5, 0.01, 0.03, 50.0, network.RegimeShape())
    built = episodes.build(
        [], {}, 3.0, {"005": ("train", trace)}, {"train": 2, "validation": 1}, 4.0, spec, 0, [1.0, 0.1, 0.001]
    )
    sessions = built.train + built.validation
    groups = {s.group for s in sessions}
    assert groups == {"trace_005", "trace_005_x0.1"} and {s.fold for s in sessions} == {"trace_005"}
    assert "skipped" in built.traces["005"]["time_scales"]["x0.001"]
    median = {
        g: np.median(np.concatenate([s.log.target_rtt_s[s.scored] for s in sessions if s.group == g]))
        for g in groups
    }
    assert median["trace_005_x0.1"] == pytest.approx(0.1 * median["trace_005"], rel=0.2)
