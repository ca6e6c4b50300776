"""The real traces' references and the reply-gap posterior (issue 23): the best constant in hindsight is the
best constant, the gap reference is cross-fitted (a session's own truth never enters its own reference),
the gap posterior is the sliding median until a gap is overdue and then the remaining gap its own history
says, causally; and the fit-delay stage makes every choice without reading a test session's truth."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from pipeline.delay import baselines, episodes, gap, network, rtt_traces, scoring

DT = 0.002


def _trace_file(folder, rtt_ms: np.ndarray, name: str) -> rtt_traces.Trace:
    (folder / f"{rtt_traces.TRACE_FILES[name]}.csv").write_text("\n".join(f"{v:.3f}" for v in rtt_ms) + "\n")
    return rtt_traces.load(folder, name)


def _sessions(tmp_path, splits: dict[str, tuple[str, float]], seed: int = 41) -> episodes.Sessions:
    """Sessions of log-normal traces (name → (split, median ms)), 3 s each after a 0.5 s warm-up."""
    rng = np.random.default_rng(seed)
    traces = {
        name: (split, _trace_file(tmp_path, scale * rng.lognormal(0.0, 0.4, size=3000), name))
        for name, (split, scale) in splits.items()
    }
    spec = episodes.LinkSpec(DT, 3.0, 0.5, 0.01, 0.03, 50.0, network.RegimeShape())
    counts = {"train": 2, "validation": 1, "test": 3}
    return episodes.build([], {}, 3.0, traces, counts, 4.0, spec, 0)


def _stalled(ticks: int = 6000, stalls: tuple = ((400, 20), (700, 20), (1000, 200), (3000, 200))) -> dict:
    """A path that delivers a 10 ms round trip every tick but for stalls (first tick, ticks without a reply)."""
    new = np.ones(ticks, dtype=bool)
    for start, length in stalls:
        new[start : start + length] = False
    return {"rtt_s": np.full(ticks, 0.01), "new": new, "age_s": np.full(ticks, 0.012)}


def test_the_gap_posterior_is_the_median_until_a_gap_is_overdue_then_the_remaining_gap():
    obs = _stalled()
    est = gap.gap_posterior(obs, 30.0, DT)
    level = 0.01
    # before any completed gap longer than a tick, no evidence: the median (no tail invented)
    assert np.all(est[:420] == level)
    # the stall at 3000: its history holds gaps of 21, 21 and 201 ticks (replies at 399 then 420, ...).
    # g ticks into the silence the remaining gap is the median of G − g over the gaps longer than g:
    # 21 − g while all three are, 201 − g once only the long one is; the command sent now returns half a
    # round trip after the link does (a one-tick gap is the reply grid itself: the median)
    g = np.arange(1, 201)
    remaining = np.where(g < 21, 21 - g, 201 - g)
    expected = np.where(g >= 2, np.maximum(level, remaining * DT + 0.5 * level), level)
    np.testing.assert_allclose(est[3000:3200], expected, rtol=0, atol=1e-15)
    assert est[3001] == pytest.approx(0.043) and est[3020] == pytest.approx(0.365) and est[3199] == level
    assert np.all(est >= level)  # never below the sliding median
    # a window shorter than the time since the earlier stalls forgets them: the median again
    assert np.all(gap.gap_posterior(obs, 3.0, DT)[3000:3200] == level)


def test_the_gap_posterior_reads_no_reply_after_its_tick():
    obs = _stalled()
    before = gap.gap_posterior(obs, 30.0, DT)
    later = {k: v.copy() for k, v in obs.items()}
    rng = np.random.default_rng(3)
    later["new"][3100:] = rng.random(len(obs["new"]) - 3100) < 0.3
    later["rtt_s"][3100:] = 0.5
    after = gap.gap_posterior(later, 30.0, DT)
    assert np.array_equal(before[:3100], after[:3100]) and not np.array_equal(before, after)


def test_the_best_constant_in_hindsight_is_the_sessions_own_median(tmp_path):
    data = _sessions(tmp_path, {"036": ("test", 40.0)})
    for s in data.test:
        truth, ok = s.log.target_rtt_s, s.scored
        hindsight = scoring.hindsight_constant(s)
        assert np.all(hindsight == hindsight[0])
        best = np.abs(hindsight - truth)[ok].mean()
        constants = np.concatenate([np.quantile(truth[ok], np.linspace(0.05, 0.95, 37)), [truth[ok].mean()]])
        others = [np.abs(c - truth)[ok].mean() for c in constants]
        assert best <= min(others) + 1e-15
        assert best < np.abs(truth[ok].mean() - truth)[ok].mean()  # skewed: the mean is not it
    # the network's constant: one value for all its sessions, the best one for them pooled, so no better
    # than each session's own on that session
    network = scoring.network_constant(data.test)
    assert len({float(n[0]) for n in network}) == 1
    for s, n in zip(data.test, network, strict=True):
        own = np.abs(scoring.hindsight_constant(s) - s.log.target_rtt_s)[s.scored].mean()
        assert np.abs(n - s.log.target_rtt_s)[s.scored].mean() >= own


def test_the_gap_reference_is_fitted_on_the_other_sessions_only(tmp_path):
    data = _sessions(tmp_path, {"036": ("test", 40.0)})
    sessions = data.test
    assert len(sessions) == 3
    base = [baselines.median(s.log.observed(), 2.0, DT) for s in sessions]
    before = scoring.gap_reference(sessions, base)
    changed = copy.deepcopy(sessions)
    changed[0].log.target_rtt_s = changed[0].log.target_rtt_s * 3.0
    after = scoring.gap_reference(changed, base)
    assert np.array_equal(before[0], after[0], equal_nan=True)  # its own truth is not in its reference
    assert not np.array_equal(before[1], after[1], equal_nan=True)
    assert not np.array_equal(before[2], after[2], equal_nan=True)


def test_fit_delay_makes_every_choice_without_the_test_sessions_truth(tmp_path, monkeypatch):
    # the stage run twice, the test sessions' truth (what scoring reads) tripled the second time: every
    # choice (tuned settings, best baseline, chosen estimator, bound, GRU seed) must stay as it was, and
    # the test scores must move (so the test sessions are scored at all)
    from pipeline.params.load import load_params
    from pipeline.stages import fit_delay

    data = _sessions(tmp_path, {"005": ("train", 8.0), "006": ("train", 40.0), "023": ("train", 90.0)})
    test = _sessions(tmp_path, {"036": ("test", 20.0)}, seed=42).test
    params = load_params("params.yaml")
    cfg = params.fit_delay.model_copy(
        update={
            "seeds": [0],
            "epochs": 1,
            "hidden": 2,
            "bootstrap": 20,
            "batch_chunks": 8,
            "aci_gammas": [0.02],
        }
    )
    params = params.model_copy(update={"fit_delay": cfg})

    def run(truth_scale: float) -> dict:
        sessions = copy.deepcopy(test)
        for s in sessions:
            s.log.target_rtt_s = s.log.target_rtt_s * truth_scale
        built = episodes.Sessions(copy.deepcopy(data.train), copy.deepcopy(data.validation), sessions, {})
        monkeypatch.setattr(fit_delay, "build_sessions", lambda _params: built)
        out = tmp_path / f"x{truth_scale:g}"
        return fit_delay.run(params, out / "models", out / "delay_rnn.json")

    first, second = run(1.0), run(3.0)
    assert first["selection"] == second["selection"] and first["gru"] == second["gru"]
    for key in ("best_baseline", "chosen", "best_baseline_setting"):
        assert first["groups"]["trace_036"][key] == second["groups"]["trace_036"][key]
    assert first["mae_ms"]["trace_036"] != second["mae_ms"]["trace_036"]


def test_reply_gaps_find_a_stall_and_its_share_of_the_error(tmp_path):
    # a 20 ms path with one 2 s round trip (a 1 s one-way stall each way) in each session: the station
    # hears nothing for about a second, ~1/3 of a 3 s session, and those ticks carry most of the error
    rng = np.random.default_rng(43)
    rtt = 20.0 * rng.lognormal(0.0, 0.1, size=1200)
    rtt[[100, 500, 900]] = 2000.0
    trace = _trace_file(tmp_path, rtt, "036")
    spec = episodes.LinkSpec(DT, 3.0, 0.5, 0.0, 0.03, 50.0, network.RegimeShape())
    calm = _sessions(tmp_path, {"010": ("test", 20.0)}).test
    sessions = episodes.build([], {}, 3.0, {"036": ("test", trace)}, {"test": 1}, 5.0, spec, 0).test + calm
    base = [baselines.median(s.log.observed(), 2.0, DT) for s in sessions]
    gaps = scoring.reply_gaps(sessions, base)
    assert gaps["trace_010"] == {"tick_share": 0.0, "error_share": 0.0}
    stalled = gaps["trace_036"]
    assert 0.1 < stalled["tick_share"] < 0.5 and stalled["error_share"] > 0.8, stalled


def test_every_estimator_is_paired_with_the_best_baseline_on_the_same_blocks(tmp_path):
    sessions = _sessions(tmp_path, {"010": ("test", 20.0)}).test
    estimates = {
        "median": [baselines.median(s.log.observed(), 2.0, DT) for s in sessions],
        "last": [s.log.rtt_s.copy() for s in sessions],
        "far": [baselines.median(s.log.observed(), 2.0, DT) * 1.5 for s in sessions],
    }
    upper = [e * 2 for e in estimates["median"]]
    entry = scoring.score_group(
        sessions, estimates, "median", "last", upper, 1.0, np.random.default_rng(0), 200
    )
    rows = entry["estimators"]
    assert "minus_best_baseline" not in rows["median"]
    assert rows["last"]["minus_best_baseline"]["ci95_ms"] == entry["chosen_minus_best_baseline"]["ci95_ms"]
    far = rows["far"]["minus_best_baseline"]
    assert far["mae_ms"] == pytest.approx(rows["far"]["mae_ms"] - rows["median"]["mae_ms"], abs=1e-4)
    assert far["ci95_ms"][0] > 0  # 50 % above the median everywhere: a clear loss
