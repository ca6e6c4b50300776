"""The tracked estimator (issue 23): the station follows the expert whose returned round trips say it is best,
keeps the median until one is, reads no reply after its tick; the lagged line's least-absolute-deviation
fit finds the weights that made the target; a long test trace gets its sessions, a short one is shared out."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.delay import baselines, episodes, network, rtt_traces, tracking

DT = 0.002


def _link(ticks: int = 4000, rtt_ticks: int = 50, seed: int = 0) -> dict:
    """A station whose replies arrive every tick and echo the command sent rtt_ticks earlier, round trips
    i.i.d. around 0.1 s."""
    rng = np.random.default_rng(seed)
    rtt = 0.1 * rng.lognormal(0.0, 0.2, size=ticks)
    echo = np.arange(ticks) - rtt_ticks
    new = echo >= 0
    return {
        "rtt_s": np.where(new, rtt, np.nan),
        "new": new,
        "echo_seq": np.where(new, echo, -1),
        "age_s": np.full(ticks, rtt_ticks * DT),
    }


def test_the_leader_is_the_expert_whose_returned_round_trips_it_predicted_best():
    obs = _link()
    truth = np.roll(obs["rtt_s"], -50)  # what each command's reply will carry
    exact = np.where(np.isfinite(truth), truth, 0.1)
    off = exact + 0.02
    # the newest sample: what a reply scored against the estimate of its arrival tick, not of its echoed
    # command's send tick, would call exact (its own round trip)
    newest = np.where(np.isfinite(obs["rtt_s"]), obs["rtt_s"], 0.1)
    points = np.vstack([off, exact, newest, exact + 0.05])
    estimate, leader = tracking.follow_the_leader(obs, points)
    # before the first reply is scored (tick 50) the first expert, the incumbent; then the exact one
    assert np.all(leader[:50] == 0) and np.all(leader[50:] == 1)
    np.testing.assert_array_equal(estimate[50:], exact[50:])


def test_a_reply_counts_once_however_long_the_next_one_takes():
    # replies at ticks 10 (echoing 0) and 100 (echoing 5), none between: the station holds the first one's
    # round trip for 90 ticks, and scoring it again at each would weigh it by the wait
    ticks = 200
    new = np.zeros(ticks, dtype=bool)
    new[[10, 100]] = True
    echo = np.full(ticks, -1)
    echo[10:100], echo[100:] = 0, 5
    rtt = np.full(ticks, np.nan)
    rtt[10:100], rtt[100:] = 0.10, 0.20
    obs = {"rtt_s": rtt, "new": new, "echo_seq": echo}
    a = np.full(ticks, 0.11)  # 0.01 off the first reply, 0.09 off the second
    b = np.full(ticks, 0.12)
    b[5] = 0.20  # 0.02 off the first, exact on the second
    _, leader = tracking.follow_the_leader(obs, np.vstack([a, b]))
    assert np.all(leader[:100] == 0) and np.all(leader[100:] == 1)


def test_ties_keep_the_incumbent_and_one_expert_is_itself():
    obs = _link()
    level = baselines.median(obs, 30.0, DT)
    _, leader = tracking.follow_the_leader(obs, np.vstack([level, level, level]))
    assert np.all(leader == 0)
    estimate, _ = tracking.follow_the_leader(obs, level[None, :])
    np.testing.assert_array_equal(estimate, level)


def test_the_tracked_estimate_reads_no_reply_after_its_tick():
    obs = _link()
    lagged = tracking.LaggedLine((0.0, 0.5), (0.3, 0.1))
    before = tracking.tracked(obs, 30.0, [0.2, 0.5], lagged, DT)
    later = {k: v.copy() for k, v in obs.items()}
    later["rtt_s"][2500:] = later["rtt_s"][2500:] * 3.0
    after = tracking.tracked(later, 30.0, [0.2, 0.5], lagged, DT)
    assert np.array_equal(before[:2500], after[:2500], equal_nan=True)
    assert not np.array_equal(before, after, equal_nan=True)


def _session(obs: dict, target: np.ndarray, group: str):
    scored = np.zeros(len(target), dtype=bool)
    scored[400:] = True
    log = SimpleNamespace(observed=lambda: obs, target_rtt_s=target)
    return SimpleNamespace(log=log, scored=scored, group=group, regime="trace", fold=group)


def test_the_lagged_lines_fit_recovers_the_weights_that_made_the_target():
    weights = (0.3, 0.0, 0.2)
    truth = tracking.LaggedLine((0.0, 0.25, 0.5), weights)
    sessions = []
    for k, scale in enumerate((1.0, 0.3)):
        obs = _link(seed=k)
        obs["rtt_s"] = obs["rtt_s"] * scale
        target = truth.run(obs, 30.0, DT)
        sessions.append(_session(obs, target, f"trace_00{k}"))
    fitted = tracking.fit_lagged(sessions, [0.0, 0.25, 0.5], 30.0, DT, 2000, np.random.default_rng(0))
    np.testing.assert_allclose(fitted.weights, weights, atol=1e-4)
    names, points = tracking.experts(sessions[0].log.observed(), 30.0, [0.2], fitted, DT)
    assert names == ["median", "line slope=0.2", "lagged line"]
    np.testing.assert_allclose(points[-1], truth.run(sessions[0].log.observed(), 30.0, DT), atol=1e-6)


def _trace(tmp_path, seconds: float, name: str) -> rtt_traces.Trace:
    rtt_ms = np.full(int(seconds / 0.02), 20.0)
    (tmp_path / f"{rtt_traces.TRACE_FILES[name]}.csv").write_text("\n".join(f"{v:.1f}" for v in rtt_ms))
    return rtt_traces.load(tmp_path, name)


@pytest.mark.parametrize(("seconds", "expected"), [(400.0, 16), (150.0, 7), (40.0, 4)])
def test_a_long_test_trace_gets_its_sessions_and_a_short_one_is_shared_out(tmp_path, seconds, expected):
    trace = _trace(tmp_path, seconds, "010")
    counts = {"test": 16, "short_test": 4}
    assert episodes.test_sessions_on(trace, 20.0, counts) == expected
    spec = episodes.LinkSpec(DT, 3.0, 0.5, 0.0, 0.03, 50.0, network.RegimeShape())
    built = episodes.build([], {}, 3.0, {"010": ("test", trace)}, counts, 20.0, spec, 0)
    assert len(built.test) == expected
    lengths = {round(len(s.log) * DT, 3) for s in built.test}
    assert len(lengths) == 1 and max(lengths) <= 20.0 + 1e-9  # equal shares, never longer than asked


def test_the_bound_reads_under_coverage_to_the_calibration_tolerance_then_takes_the_narrowest():
    from pipeline.delay import selection

    def row(low: float, width: float) -> dict:
        return {"coverage": {"a": low, "b": 0.98}, "median_relative_width": width}

    settings = [("absolute", 0.005), ("age", 0.005), ("marginal_quantile", 0.005)]
    # no setting is calibrated on every group (b over-covers); the worst groups fall 0.0124 and 0.0131
    # short, one tolerance each: a tie, so the narrower; 0.027 short is three tolerances, out however narrow
    table = {
        "absolute 0.005": row(0.9376, 0.338),
        "age 0.005": row(0.9369, 0.326),
        "marginal_quantile 0.005": row(0.923, 0.1),
    }
    assert selection.pick_bound(table, settings, 0.95) == ("age", 0.005)
    # a clearly smaller shortfall wins over width
    table["absolute 0.005"] = row(0.9465, 0.9)
    assert selection.pick_bound(table, settings, 0.95) == ("absolute", 0.005)
    # calibrated everywhere: the narrowest of those
    calibrated = {
        k: {"coverage": {"a": 0.95}, "median_relative_width": w}
        for k, w in zip(table, (0.5, 0.4, 0.45), strict=True)
    }
    assert selection.pick_bound(calibrated, settings, 0.95) == ("age", 0.005)
    # over-covering a group by more than the tolerance is not calibrated, however narrow
    calibrated["marginal_quantile 0.005"] = {"coverage": {"a": 0.95, "b": 0.99}, "median_relative_width": 0.1}
    assert selection.pick_bound(calibrated, settings, 0.95) == ("age", 0.005)


def test_a_lag_of_a_fraction_of_the_median_reads_the_sample_seen_that_long_ago():
    # round trips coded by their tick (0.2 s + 10 ns per tick, the median staying within 20 µs of 0.2 s): the sample a lag reads names its tick
    ticks = 2000
    obs = _link(ticks)
    obs["rtt_s"] = np.where(obs["new"], 0.2 + 1e-8 * np.arange(ticks), np.nan)
    lagged = tracking.LaggedLine((0.0, 0.5, 1.0), (0.0, 0.0, 0.0))
    level = baselines.median(obs, 30.0, DT)
    x = lagged.features(obs, level, DT)
    k = np.arange(ticks)
    for j, f in enumerate(lagged.fractions):
        lag = np.round(f * np.nan_to_num(level) / DT).astype(int)
        assert np.all(lag[50:] == round(f * 0.2 / DT))  # 0, 50 and 100 ticks at a 0.2 s median
        source = k - lag
        seen = (source >= 0) & np.isfinite(level)
        expected = np.where(seen, obs["rtt_s"][np.maximum(source, 0)], np.nan) - level
        np.testing.assert_array_equal(x[:, j], expected)
        # never a sample from after the tick: the sample read is the one seen `lag` ticks before it
        tick_read = np.round((x[:, j] + level - 0.2) / 1e-8)
        fine = np.isfinite(tick_read)
        assert np.all(tick_read[fine] == k[fine] - lag[fine]) and np.all(tick_read[fine] <= k[fine])
    # before the first reply there is no level and every lag is NaN; the run is then the median's NaN
    assert np.all(np.isnan(x[:50])) and np.all(np.isnan(lagged.run(obs, 30.0, DT)[:50]))


def _ar_network(phi: float, seed: int, ticks: int = 4000, rtt_ticks: int = 50) -> tuple[dict, np.ndarray]:
    """A link whose round trips follow a log-AR(1) of coefficient phi per tick (the recent samples say
    something of the next round trip, more the larger phi), and its target: the round trip that the reply
    echoing each tick's command will carry."""
    rng = np.random.default_rng(seed)
    z = np.zeros(ticks + rtt_ticks)
    for k in range(1, len(z)):
        z[k] = phi * z[k - 1] + 0.1 * rng.standard_normal()
    r = 0.1 * np.exp(z)
    obs = _link(ticks, rtt_ticks, seed)
    obs["rtt_s"] = np.where(obs["new"], r[:ticks], np.nan)
    return obs, r[rtt_ticks:]


def _networks() -> tuple[list, list, list]:
    """Three training networks of different dependence, two training and one validation session each, and
    one test session (fold = network)."""
    train, validation = [], []
    for n, phi in enumerate((0.999, 0.99, 0.95)):
        for k in range(3):
            obs, target = _ar_network(phi, seed=10 * n + k)
            s = _session(obs, target, f"trace_00{n}")
            (train if k < 2 else validation).append(s)
    obs, target = _ar_network(0.99, seed=99)
    return train, validation, [_session(obs, target, "trace_099")]


def _tracked_everywhere(train: list, validation: list, test: list):
    cfg = SimpleNamespace(tracked_slopes=[0.3], lag_fractions=[0.0, 0.5, 1.0], lag_rows_per_network=1500)
    median = baselines.Choice("median", (("window_s", 30.0),))
    selection = SimpleNamespace(tuned={"trace": {"median": median}}, sessions={"trace": train + validation})
    data = SimpleNamespace(train=train, test=test)
    return tracking.on_sessions(data, selection, cfg, DT, 0)


def _spoil(sessions: list) -> None:
    for s in sessions:
        s.log.target_rtt_s = s.log.target_rtt_s * np.random.default_rng(7).uniform(0.5, 3.0, len(s.scored))


def test_the_lagged_line_of_a_held_out_network_never_reads_its_round_trips_nor_validation_or_test_ones():
    train, validation, test = _networks()
    choice, _, record, _ = _tracked_everywhere(train, validation, test)
    held = record["lagged_line_weights_held_out"]
    assert set(held) == {"trace_000", "trace_001", "trace_002"}
    # the networks differ: a line fitted with the held-out one would differ from the one fitted without it
    assert (
        max(abs(a - b) for a, b in zip(held["trace_000"], record["lagged_line_weights"], strict=True)) > 0.02
    )
    # the validation and test sessions' truth, and the held-out network's training truth, spoiled
    _spoil(validation + test + [s for s in train if s.fold == "trace_000"])
    choice_2, _, record_2, _ = _tracked_everywhere(train, validation, test)
    assert record_2["lagged_line_weights_held_out"]["trace_000"] == held["trace_000"]
    assert record_2["lagged_line_weights"] != record["lagged_line_weights"]  # the test line: training only
    for s, a, b in zip(train + validation, choice["trace"], choice_2["trace"], strict=True):
        if s.fold == "trace_000":
            np.testing.assert_array_equal(a, b)
    # each held-out network's sessions are estimated with the line fitted without it, and differ from what
    # the line fitted on every network gives them
    final = tracking.LaggedLine((0.0, 0.5, 1.0), tuple(record["lagged_line_weights"]))
    for s, a in zip(train + validation, choice["trace"], strict=True):
        line = tracking.LaggedLine((0.0, 0.5, 1.0), tuple(held[s.fold]))
        np.testing.assert_array_equal(a, tracking.tracked(s.log.observed(), 30.0, [0.3], line, DT))
    s = validation[0]
    assert not np.array_equal(choice["trace"][6], tracking.tracked(s.log.observed(), 30.0, [0.3], final, DT))


def test_validation_and_test_truth_changes_nothing():
    train, validation, test = _networks()
    before = _tracked_everywhere(train, validation, test)
    _spoil(validation + test)
    after = _tracked_everywhere(train, validation, test)
    assert before[2] == after[2]
    for a, b in zip(before[0]["trace"] + before[1], after[0]["trace"] + after[1], strict=True):
        np.testing.assert_array_equal(a, b)


def test_every_network_weighs_alike_in_the_lagged_lines_fit_whatever_its_speed():
    # one network at 0.1 s wants weight 0.3 on the newest sample, two at 1 ms want 0.6: in units of each
    # one's median round trip two networks of three outvote one (0.6); in seconds the slow one's residuals,
    # a hundred times larger, would decide alone (0.3)
    sessions = []
    for k, (scale, weight) in enumerate(((1.0, 0.3), (0.01, 0.6), (0.01, 0.6))):
        obs = _link(seed=k)
        obs["rtt_s"] = obs["rtt_s"] * scale
        target = tracking.LaggedLine((0.0,), (weight,)).run(obs, 30.0, DT)
        sessions.append(_session(obs, target, f"trace_00{k}"))
    fitted = tracking.fit_lagged(sessions, [0.0], 30.0, DT, 2000, np.random.default_rng(0))
    np.testing.assert_allclose(fitted.weights, (0.6,), atol=1e-4)


def test_on_a_real_test_trace_the_tracked_estimate_reads_neither_the_future_nor_the_truth():
    # the real sessions params.yaml builds: every reply echoes a command already sent; and on a 010 test
    # session (where the lagged line leads most of the time) the estimates before a tick are untouched by
    # anything the station observes from that tick on, and by the simulator's truth everywhere
    from pipeline.params.load import load_params
    from pipeline.stages.fit_delay import PERIOD_S, build_sessions

    params = load_params("params.yaml")
    cfg = params.fit_delay
    built = build_sessions(params)
    trace = [s for s in built.train + built.validation + built.test if s.regime == "trace"]
    assert trace
    for s in trace:
        echo = s.log.echo_seq
        assert np.all(echo <= np.arange(len(echo))) and np.all(np.diff(echo) >= 0), s.name
        assert not np.any(s.log.new & (echo < 0)), s.name
    session = next(s for s in built.test if s.group == "trace_010")
    # the committed fit's weights (reports/metrics/delay_rnn.json, selection.tracked), rounded
    lagged = tracking.LaggedLine(tuple(cfg.lag_fractions), (0.77, -0.15, -0.37, 0.08, 0.17, 0.01))
    window = 120.0
    obs = session.log.observed()
    before = tracking.tracked(obs, window, cfg.tracked_slopes, lagged, PERIOD_S)
    _, leader = tracking.follow_the_leader(
        obs, tracking.experts(obs, window, cfg.tracked_slopes, lagged, PERIOD_S)[1]
    )
    assert np.mean(leader == len(cfg.tracked_slopes) + 1) > 0.5  # the lagged line leads: its lags are read
    cut = len(before) // 2
    rng = np.random.default_rng(3)
    later = {k: v.copy() for k, v in obs.items()}
    later["rtt_s"][cut:] *= rng.uniform(0.3, 3.0, len(before) - cut)
    later["new"][cut:] = rng.random(len(before) - cut) < 0.5
    later["echo_seq"][cut:] = np.maximum(later["echo_seq"][cut:] - rng.integers(0, 50, len(before) - cut), 0)
    after = tracking.tracked(later, window, cfg.tracked_slopes, lagged, PERIOD_S)
    assert np.array_equal(before[:cut], after[:cut], equal_nan=True)
    assert not np.array_equal(before[cut:], after[cut:], equal_nan=True)
    for field in ("target_rtt_s", "true_forward_s", "true_backward_s"):
        setattr(session.log, field, getattr(session.log, field) * 5.0)
    assert np.array_equal(
        before,
        tracking.tracked(session.log.observed(), window, cfg.tracked_slopes, lagged, PERIOD_S),
        equal_nan=True,
    )
