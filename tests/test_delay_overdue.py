"""The overdue floor (issue 23): on a replayed stall it cuts the sliding median's error by the 17 % its
derivation says, with the least error at the derived slope; it never acts on a path that answers in
time and reads no reply after its tick; the stall windows hold every slow sample of a training trace, and
the floor is kept only where those windows pay for it."""

from __future__ import annotations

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
