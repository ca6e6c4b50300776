"""The overdue floor (issue 23): on a replayed stall it cuts the sliding median's error by the 17 % its
derivation says, with the least error at the derived slope; it never acts on a path that answers in
time and reads no reply after its tick; the stall windows hold every slow sample of a training trace, and
the floor is kept only where those windows pay for it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.delay import baselines, episodes, gap, network, rtt_traces, selection
from pipeline.params.fit_delay import FitDelayParams

DT = 0.002
WINDOW_S = 30.0


def _trace(folder, rtt_ms: np.ndarray, name: str = "005") -> rtt_traces.Trace:
    (folder / f"{rtt_traces.TRACE_FILES[name]}.csv").write_text("\n".join(f"{v:.3f}" for v in rtt_ms) + "\n")
    return rtt_traces.load(folder, name)


def _spec(duration_s: float, warmup_s: float = 0.5) -> episodes.LinkSpec:
    return episodes.LinkSpec(DT, duration_s, warmup_s, 0.0, 0.03, 50.0, network.RegimeShape())


def _stalled_session(tmp_path, stall_ms: float = 4000.0, seed: int = 5) -> episodes.Session:
    """A 20 ms path (log-normal, 10 % spread) with one stall of `stall_ms` round trip 40 s in."""
    rng = np.random.default_rng(seed)
    rtt = 20.0 * rng.lognormal(0.0, 0.1, size=4000)
    rtt[2000] = stall_ms
    trace = _trace(tmp_path, rtt)
    start = float(trace.send_s[2000]) - 35.0
    return episodes.from_trace(trace, start, _spec(45.0), np.random.default_rng(seed), "stall")


def _stall_error(session: episodes.Session, estimate: np.ndarray) -> float:
    """The absolute error summed over the ticks where no reply has come for over 5 round trips."""
    gap_s = gap.gap_ticks(session.log.new) * DT
    in_stall = session.scored & (gap_s > 0.1)
    return float(np.abs(estimate - session.log.target_rtt_s)[in_stall].sum())


def test_on_a_replayed_stall_the_floor_cuts_the_medians_error_by_the_derived_share(tmp_path):
    # in a stall of length D the median accumulates D²/2 of error and the floor (√2 − 1)·g + median/2
    # accumulates (√2 − 1)·D²: 17 % less; a 2 s one-way stall on a 20 ms path leaves the onset
    # (1.2 round trips) and the median's own error a few per mille of it
    session = _stalled_session(tmp_path)
    obs = session.log.observed()
    level = baselines.median(obs, WINDOW_S, DT)
    floored = gap.overdue(obs, level, WINDOW_S, DT)
    ratio = _stall_error(session, floored) / _stall_error(session, level)
    assert ratio == pytest.approx(2 * (np.sqrt(2) - 1), abs=0.02), ratio


def test_the_derived_slope_is_the_best_one_on_a_replayed_stall(tmp_path, monkeypatch):
    session = _stalled_session(tmp_path)
    obs = session.log.observed()
    level = baselines.median(obs, WINDOW_S, DT)
    shipped = _stall_error(session, gap.overdue(obs, level, WINDOW_S, DT))
    errors = {}
    for slope in (0.2, 0.3, np.sqrt(2) - 1, 0.55, 0.7, 1.0):
        monkeypatch.setattr(gap, "OVERDUE_SLOPE", slope)
        errors[round(slope, 3)] = _stall_error(session, gap.overdue(obs, level, WINDOW_S, DT))
    assert min(errors, key=errors.get) == round(np.sqrt(2) - 1, 3), errors
    assert shipped <= min(errors.values()) * (1 + 1e-9)  # the floor as shipped has that slope
    # the Lindy rule (remaining = elapsed) is no better than the median itself
    assert errors[1.0] == pytest.approx(_stall_error(session, level), rel=0.03)


def test_the_floor_never_acts_on_a_path_that_answers_in_time(tmp_path):
    # a jittery 20 ms path (30 % spread, no stall): no gap reaches 1.2 round trips
    rng = np.random.default_rng(2)
    trace = _trace(tmp_path, 20.0 * rng.lognormal(0.0, 0.3, size=4000))
    session = episodes.from_trace(trace, 5.0, _spec(40.0), np.random.default_rng(2), "calm")
    obs = session.log.observed()
    point = baselines.median(obs, WINDOW_S, DT)
    np.testing.assert_array_equal(gap.overdue(obs, point, WINDOW_S, DT), point)


def test_the_floor_reads_no_reply_after_its_tick(tmp_path):
    session = _stalled_session(tmp_path)
    obs = session.log.observed()
    before = gap.overdue(obs, baselines.median(obs, WINDOW_S, DT), WINDOW_S, DT)
    cut = len(before) // 2
    later = {k: v.copy() for k, v in obs.items()}
    rng = np.random.default_rng(0)
    later["rtt_s"][cut:] *= rng.uniform(0.3, 3.0, len(before) - cut)
    later["new"][cut:] = rng.random(len(before) - cut) < 0.3
    after = gap.overdue(later, baselines.median(later, WINDOW_S, DT), WINDOW_S, DT)
    np.testing.assert_array_equal(before[:cut], after[:cut])


def test_stall_windows_hold_every_slow_sample_and_merge_the_close_ones(tmp_path):
    rng = np.random.default_rng(7)
    rtt = 20.0 * rng.lognormal(0.0, 0.1, size=30000)  # 600 s
    slow = [5000, 5100, 15000, 29990]  # two close ones, a lone one, one too near the end to replay
    rtt[slow] = 300.0
    trace = _trace(tmp_path, rtt)
    windows = episodes.stall_windows(trace, 1.0, 60.0, 5.0, _spec(60.0), 0)
    assert len(windows) == 2
    for w in windows:
        assert w.group == "trace_005_stalls" and w.network == "trace_005" and w.split == "validation"
        # the slow sample (a 150 ms one-way stall) is among the window's scored targets, with a full minute of
        # history before the scoring starts
        assert w.log.target_rtt_s[w.scored].max() > 0.15
        assert w.warmup_ticks * DT >= 60.0 - 5.0
    # the first window holds both close samples: two stalls' worth of slow targets
    slow_ticks = windows[0].log.target_rtt_s[windows[0].scored] > 0.1
    assert np.count_nonzero(np.diff(slow_ticks.astype(int)) == 1) == 2
    # a trace with no slow sample has no window
    assert (
        episodes.stall_windows(_trace(tmp_path, np.full(30000, 20.0)), 1.0, 60.0, 5.0, _spec(60.0), 0) == []
    )


def _cfg() -> FitDelayParams:
    return FitDelayParams(bootstrap=400)


def test_the_floor_is_kept_where_the_stall_windows_pay_and_refused_where_they_do_not(tmp_path):
    windows = []
    for k in range(3):
        (tmp_path / str(k)).mkdir()
        windows.append(_stalled_session(tmp_path / str(k), seed=k))
        windows[-1].group = "trace_005_stalls"
    rng = np.random.default_rng(1)
    calm_trace = _trace(tmp_path, 20.0 * rng.lognormal(0.0, 0.3, size=4000), "006")
    calm = [episodes.from_trace(calm_trace, 5.0, _spec(40.0), np.random.default_rng(3), "calm")]
    level = [baselines.median(s.log.observed(), WINDOW_S, DT) for s in windows]
    calm_points = [baselines.median(s.log.observed(), WINDOW_S, DT) for s in calm]
    floored, record = selection.overdue_step(
        calm, calm_points, windows, level, WINDOW_S, _cfg(), DT, np.random.default_rng(0)
    )
    assert floored is not None and record["stall_windows"]["ci95"][1] < 0 and not record["clear_loss_on"]
    # under a pick that already knows each stall (the truth itself), the floor can only add error: refused
    truth = [w.log.target_rtt_s.copy() for w in windows]
    refused, record = selection.overdue_step(
        calm, calm_points, windows, truth, WINDOW_S, _cfg(), DT, np.random.default_rng(0)
    )
    assert refused is None and record["stall_windows"]["relative_mae"] > 0
    # no stall window at all: nothing pays for it
    assert (
        selection.overdue_step(calm, calm_points, [], [], WINDOW_S, _cfg(), DT, np.random.default_rng(0))[0]
        is None
    )


def test_in_a_replayed_stall_the_target_is_the_remaining_gap_plus_about_a_round_trip_and_a_half(tmp_path):
    # the derivation's premise, read off the replay (`rtt_traces.one_way_delay`, `link.simulate`): the
    # command sent at gap age g comes back after the remaining gap D − g plus a constant, the round trips
    # the queue's last commands still need once the link is back (about 1.5 of them here, not the 0.5 of a
    # lone backward leg). Against D = 100 round trips the constant is a per-cent, which is why the share
    # above is the long-stall limit; the replay also halves a lone slow sample: a 4 s probe, 2 s of gap
    session = _stalled_session(tmp_path)
    gap_s = gap.gap_ticks(session.log.new) * DT
    in_stall = np.flatnonzero(session.scored & (gap_s > 0.1))
    start = in_stall[0] - round(gap_s[in_stall[0]] / DT)
    length_s = gap_s[in_stall[-1]] + DT
    assert length_s == pytest.approx(2.0, abs=0.05)
    # the probe's own replayed round trip: half of its 4 s and half of the next sample's 20 ms
    assert session.log.target_rtt_s.max() == pytest.approx(2.01, abs=0.01)
    g = (np.arange(start, in_stall[-1]) - start) * DT
    offset = session.log.target_rtt_s[start : in_stall[-1]] - (length_s - g)
    median_s = 0.020
    assert 0.9 * median_s < np.median(offset) < 2.0 * median_s
    assert np.ptp(offset[g > 2 * median_s]) < median_s  # a constant, not a share of the gap


def test_the_17_percent_is_the_long_stall_limit_a_stall_of_a_few_round_trips_gains_less(tmp_path):
    # the floor acts only after median / (2c) of gap and the target keeps its constant of about a round trip
    # and a half: over a stall of two round trips (a 100 ms probe on a 20 ms path) the floor gains a few per
    # cent and a slope of 1 gains more; over one of four and a half a slope of 0.7 still beats √2 − 1
    def shares(stall_ms: float) -> dict[float, float]:
        (tmp_path / str(stall_ms)).mkdir()
        session = _stalled_session(tmp_path / str(stall_ms), stall_ms)
        obs = session.log.observed()
        level = baselines.median(obs, WINDOW_S, DT)
        ticks = gap.gap_ticks(session.log.new)
        end = int(np.argmax(ticks))
        stall = slice(
            end - int(ticks[end]), end + round(0.04 / DT)
        )  # the gap and the two round trips after it
        error = np.abs(level - session.log.target_rtt_s)[stall].sum()
        out = {}
        for slope in (np.sqrt(2) - 1, 0.7, 1.0):
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(gap, "OVERDUE_SLOPE", slope)
                floored = gap.overdue(obs, level, WINDOW_S, DT)
            out[round(slope, 3)] = 1 - np.abs(floored - session.log.target_rtt_s)[stall].sum() / error
        return out

    two = shares(100.0)
    assert two[0.414] < 0.08 and two[1.0] > two[0.414] + 0.1, two
    four = shares(200.0)
    assert 0.08 < four[0.414] < 0.16 and four[0.7] > four[0.414] + 0.02, four
    assert shares(4000.0)[0.414] == pytest.approx(1 - 2 * (np.sqrt(2) - 1), abs=0.01)


def test_without_a_clear_win_on_the_stall_windows_the_floor_is_refused_though_it_loses_nowhere(tmp_path):
    # windows where no reply is ever overdue: the floor changes nothing (an interval of exactly zero), and
    # no loss is not a win
    rng = np.random.default_rng(4)
    calm_trace = _trace(tmp_path, 20.0 * rng.lognormal(0.0, 0.3, size=4000), "006")
    windows = [
        episodes.from_trace(calm_trace, start, _spec(20.0), np.random.default_rng(k), f"w{k}")
        for k, start in enumerate((1.0, 25.0, 50.0))
    ]
    for w in windows:
        w.group = "trace_006_stalls"
    points = [baselines.median(w.log.observed(), WINDOW_S, DT) for w in windows]
    floored, record = selection.overdue_step(
        windows, points, windows, points, WINDOW_S, _cfg(), DT, np.random.default_rng(0)
    )
    assert record["stall_windows"]["ci95"] == [0.0, 0.0] and not record["clear_loss_on"]
    assert floored is None


def _paying_windows(tmp_path, count: int = 4) -> tuple[list, list]:
    windows = []
    for k in range(count):
        (tmp_path / f"pay{k}").mkdir()
        windows.append(_stalled_session(tmp_path / f"pay{k}", seed=k))
        windows[-1].group = "trace_005_stalls"
    return windows, [baselines.median(w.log.observed(), WINDOW_S, DT) for w in windows]


def test_a_clear_loss_on_one_window_group_or_one_held_out_network_refuses_a_pooled_win(tmp_path):
    # the floor over a point that already knows the stall adds error there: in a window group of its own
    # that is a clear loss (the pooled windows still win), and so it is on a held-out network's choice
    # sessions (the windows win)
    windows, under = _paying_windows(tmp_path, 6)
    knowing = []
    for k in range(6):  # a loss is one block per window: six of them make it clear
        (tmp_path / f"lose{k}").mkdir()
        knowing.append(_stalled_session(tmp_path / f"lose{k}", 2000.0, seed=10 + k))
        knowing[-1].group = "trace_006_stalls"
    exact = [w.log.target_rtt_s.copy() for w in knowing]
    rng = np.random.default_rng(1)
    calm_trace = _trace(tmp_path, 20.0 * rng.lognormal(0.0, 0.3, size=4000), "006")
    calm = episodes.from_trace(calm_trace, 5.0, _spec(40.0), np.random.default_rng(3), "calm")
    calm_point = baselines.median(calm.log.observed(), WINDOW_S, DT)
    floored, record = selection.overdue_step(
        [calm], [calm_point], windows + knowing, under + exact, WINDOW_S, _cfg(), DT, np.random.default_rng(0)
    )
    assert record["stall_windows"]["ci95"][1] < 0, record["stall_windows"]
    assert record["clear_loss_on"] == ["trace_006_stalls"] and floored is None
    # the same stall as a held-out network's choice session, the windows paying alone
    for w in knowing:
        w.group = "trace_006"
    floored, record = selection.overdue_step(
        [calm, *knowing], [calm_point, *exact], windows, under, WINDOW_S, _cfg(), DT, np.random.default_rng(0)
    )
    assert record["stall_windows"]["ci95"][1] < 0 and record["clear_loss_on"] == ["trace_006"]
    assert floored is None


def test_the_stall_windows_are_the_training_traces_at_every_speed_and_never_a_test_one():
    # params.yaml's traces, the split moved: every window belongs to a training trace, at each time scale
    # fit-delay replays it at, and none to a test trace (whose stalls are what the floor is scored on)
    from pipeline.params.load import load_params
    from pipeline.stages.fit_delay import PERIOD_S

    params = load_params("params.yaml")
    cfg = params.fit_delay
    default = episodes.stall_windows_from_params(params, PERIOD_S)
    assert {w.network for w in default} == {f"trace_{n}" for n in cfg.train_traces}
    moved = cfg.model_copy(update={"train_traces": ["005"], "test_traces": ["006", "023", *cfg.test_traces]})
    windows = episodes.stall_windows_from_params(params.model_copy(update={"fit_delay": moved}), PERIOD_S)
    assert {w.network for w in windows} == {"trace_005"}
    assert {w.group for w in windows} == {
        f"{episodes.scaled_group('005', scale)}_stalls" for scale in cfg.trace_time_scales
    }
    assert {w.split for w in windows} == {"validation"}


def _three_networks(tmp_path) -> episodes.Sessions:
    """Three training networks (8, 40 and 90 ms, 10 % spread, no loss: no reply is ever overdue) as
    `episodes.build` deals them out."""
    rng = np.random.default_rng(31)
    traces = {
        name: ("train", _trace(tmp_path, scale * rng.lognormal(0.0, 0.1, size=4000), name))
        for name, scale in (("005", 8.0), ("006", 40.0), ("023", 90.0))
    }
    spec = episodes.LinkSpec(DT, 3.0, 0.5, 0.0, 0.03, 50.0, network.RegimeShape())
    return episodes.build([], {}, 3.0, traces, {"train": 2, "validation": 1}, 4.0, spec, 0)


def test_the_floor_is_weighed_over_the_tracked_pick_only(tmp_path):
    # choose_models: where the tracked estimator is the pick, the floor over it is kept (the windows pay,
    # the choice sessions have no stall to lose on); where validation keeps the median or the line, the
    # windows' estimates of the tracked estimator say nothing of the floor over another pick: no floor
    from pipeline.delay import tracking

    (tmp_path / "networks").mkdir()
    data = _three_networks(tmp_path / "networks")
    cfg = FitDelayParams(bootstrap=200, aci_gammas=[0.01], aci_window_s=2.0)
    candidates = {"median": [baselines.Choice("median", (("window_s", 2.0),))]}
    windows, under = _paying_windows(tmp_path, 3)

    def chosen_with(tracked_of) -> tuple[str, dict]:
        picked = selection.select(data.train, data.validation, candidates, [2.0], DT)
        sessions = picked.sessions["trace"]
        worse = {"trace": [s.log.target_rtt_s * 1.5 for s in sessions]}
        station = {tracking.NAME: {"trace": [tracked_of(s) for s in sessions]}}
        stalls = {"trace": (windows, {tracking.NAME: under})}
        selection.choose_models(
            picked, worse, "gru", cfg, DT, np.random.default_rng(0), None, station, stalls
        )
        return picked.chosen["trace"], picked.chosen_by["trace"]

    pick, trail = chosen_with(lambda s: s.log.target_rtt_s.copy())
    assert pick == f"{tracking.NAME}+{gap.OVERDUE}", trail
    assert trail[f"{tracking.NAME}+{gap.OVERDUE} - {tracking.NAME}"]["stall_windows"]["ci95"][1] < 0
    pick, trail = chosen_with(lambda s: s.log.target_rtt_s * 1.5)
    assert pick in ("median", "line") and not any(gap.OVERDUE in k for k in trail), trail


def _ar_trace(folder, name: str, phi: float, scale_ms: float, seed: int) -> rtt_traces.Trace:
    """A trace whose log round trips follow an AR(1) of coefficient phi per sample (networks that differ in
    what their recent samples say, so lagged lines fitted with and without one of them differ)."""
    rng = np.random.default_rng(seed)
    z = np.zeros(6000)
    for k in range(1, len(z)):
        z[k] = phi * z[k - 1] + 0.15 * rng.standard_normal()
    return _trace(folder, scale_ms * np.exp(z), name)


def test_the_stall_windows_are_estimated_out_of_fold_and_no_test_or_window_truth_is_read(tmp_path):
    # station_candidates: a window of a training network is estimated by the lagged line fitted without
    # that network (not the one fitted on all of them); the test traces' floored estimate is the floor
    # over their tracked one at the tuned window; spoiling the test sessions' and the windows' truth
    # changes nothing any choice reads
    from pipeline.delay import tracking

    traces = {}
    for name, phi, seed in (("005", 0.999, 1), ("006", 0.9, 2), ("023", 0.3, 3)):
        (tmp_path / name).mkdir()
        traces[name] = ("train", _ar_trace(tmp_path / name, name, phi, 20.0, seed))
    spec = episodes.LinkSpec(DT, 8.0, 0.5, 0.01, 0.03, 50.0, network.RegimeShape())
    built = episodes.build([], {}, 8.0, traces, {"train": 2, "validation": 1}, 10.0, spec, 0)
    windows, _ = _paying_windows(tmp_path, 2)
    for w in windows:
        w.network, w.split = "trace_005", "validation"
    (tmp_path / "test").mkdir()
    test = [_stalled_session(tmp_path / "test", seed=7)]
    test[0].group, test[0].network = "trace_036", "trace_036"
    window_s = 2.0
    cfg = FitDelayParams(tracked_slopes=[0.3], lag_fractions=[0.0, 0.5, 1.0], lag_rows_per_network=1500)
    median = baselines.Choice("median", (("window_s", window_s),))
    chosen = SimpleNamespace(
        tuned={"trace": {"median": median}}, sessions={"trace": built.train + built.validation}
    )
    data = SimpleNamespace(train=built.train, test=test)

    def candidates():
        return tracking.station_candidates(data, chosen, cfg, DT, 0, windows)

    before = candidates()
    held = before.record["lagged_line_weights_held_out"]["trace_005"]
    lags = tuple(cfg.lag_fractions)
    on_windows = before.stalls["trace"][1][tracking.NAME]
    for w, points in zip(windows, on_windows, strict=True):
        out_of_fold = tracking.tracked(
            w.log.observed(), window_s, [0.3], tracking.LaggedLine(lags, tuple(held)), DT
        )
        np.testing.assert_array_equal(points, out_of_fold)
    final = tracking.LaggedLine(lags, tuple(before.record["lagged_line_weights"]))
    assert not np.array_equal(
        on_windows[0], tracking.tracked(windows[0].log.observed(), window_s, [0.3], final, DT)
    )
    floored = before.test[f"{tracking.NAME}+{gap.OVERDUE}"][0]
    tracked_test = before.test[tracking.NAME][0]
    np.testing.assert_array_equal(floored, gap.overdue(test[0].log.observed(), tracked_test, window_s, DT))
    assert np.count_nonzero(floored > tracked_test) > 100  # the test session's stall: the floor acts
    spoil = np.random.default_rng(8)
    for s in test + windows:  # each tick's truth anywhere from a twentieth to three times what it was
        s.log.target_rtt_s = s.log.target_rtt_s * spoil.uniform(0.05, 3.0, len(s.log.target_rtt_s))
        s.log.true_forward_s = s.log.true_forward_s * 3.0
    after = candidates()
    assert after.record == before.record
    for name, per_session in before.test.items():
        for a, b in zip(per_session, after.test[name], strict=True):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(on_windows, after.stalls["trace"][1][tracking.NAME], strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(before.choice[tracking.NAME]["trace"], after.choice[tracking.NAME]["trace"], strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_floor_passes_the_median_after_half_a_round_trip_over_its_slope(tmp_path):
    # max(point, c·g + median/2) leaves a point at the median until c·g = median/2: a gap of
    # 1/(2√2 − 2) ≈ 1.21 round trips, and from there it climbs at c per second of gap
    session = _stalled_session(tmp_path)
    obs = session.log.observed()
    level = baselines.median(obs, WINDOW_S, DT)
    floored = gap.overdue(obs, level, WINDOW_S, DT)
    raised = np.flatnonzero(floored > level)
    first = raised[0]
    gap_s = gap.gap_ticks(session.log.new) * DT
    assert gap_s[first] / level[first] == pytest.approx(
        1 / (2 * np.sqrt(2) - 2), abs=DT / level[first] + 1e-9
    )
    later = raised[raised - first < 100]
    slope = np.polyfit(gap_s[later], floored[later], 1)[0]
    assert slope == pytest.approx(np.sqrt(2) - 1, rel=1e-3)  # the median drifts as its window slides


def test_a_pooled_gain_whose_interval_reaches_zero_is_not_a_clear_win(tmp_path):
    # one stall in one window: the floor gains there (a negative pooled difference), but the gain sits in
    # one block of the window's nine, and an interval over blocks reaches zero: not kept
    windows, under = _paying_windows(tmp_path, 1)
    floored, record = selection.overdue_step(
        windows, under, windows, under, WINDOW_S, _cfg(), DT, np.random.default_rng(0)
    )
    assert record["stall_windows"]["relative_mae"] < 0 and record["stall_windows"]["ci95"][1] >= 0, record
    assert floored is None


def test_on_a_real_test_trace_the_tracked_and_floored_estimate_reads_neither_the_future_nor_the_truth():
    # 036's test sessions as params.yaml builds them: cut where the floor is raising the estimate, at its
    # onset and in calm stretches, perturb every column the station observes from the cut on: the
    # estimates before the cut are the same bits; the simulator's truth changes none of them
    from pipeline.delay import tracking
    from pipeline.params.load import load_params
    from pipeline.stages.fit_delay import PERIOD_S, build_sessions

    params = load_params("params.yaml")
    cfg = params.fit_delay
    lagged = tracking.LaggedLine(tuple(cfg.lag_fractions), (0.77, -0.15, -0.37, 0.08, 0.17, 0.01))
    window = 120.0
    session = next(s for s in build_sessions(params).test if s.group == "trace_036")

    def estimate(obs: dict) -> np.ndarray:
        return gap.overdue(
            obs, tracking.tracked(obs, window, cfg.tracked_slopes, lagged, PERIOD_S), window, PERIOD_S
        )

    obs = session.log.observed()
    before = estimate(obs)
    point = tracking.tracked(obs, window, cfg.tracked_slopes, lagged, PERIOD_S)
    acting = np.flatnonzero(before > point)
    assert len(acting) > 0.1 * len(before)  # 036 stalls: the floor acts on a good share of its ticks
    onsets = acting[np.flatnonzero(np.diff(acting, prepend=-2) > 1)]
    n = len(before)
    rng = np.random.default_rng(11)
    for cut in [int(acting[len(acting) // 2]), int(onsets[1]), int(onsets[1]) + 1, n // 7, n - 500]:
        later = {k: v.copy() for k, v in obs.items()}
        later["rtt_s"][cut:] *= rng.uniform(0.3, 3.0, n - cut)
        later["new"][cut:] = rng.random(n - cut) < 0.3
        later["age_s"][cut:] *= 2.0
        later["echo_seq"][cut:] = np.maximum(later["echo_seq"][cut:] - rng.integers(0, 50, n - cut), 0)
        after = estimate(later)
        assert np.array_equal(before[:cut], after[:cut], equal_nan=True), cut
        assert not np.array_equal(before[cut:], after[cut:], equal_nan=True), cut
    for field in ("target_rtt_s", "true_forward_s", "true_backward_s"):
        setattr(session.log, field, getattr(session.log, field) * 5.0)
    assert np.array_equal(before, estimate(session.log.observed()), equal_nan=True)
