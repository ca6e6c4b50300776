"""The delay estimator, the wave priors and the lead sweep, on signals whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from pipeline.align import lead_sweep, wave, xcorr
from pipeline.params import LinkParams

DT = 0.01  # 100 Hz


def band_limited(rng, n, cutoff_hz=1.0, pad=300):
    sos = signal.butter(4, cutoff_hz, fs=1 / DT, output="sos")
    return signal.sosfiltfilt(sos, rng.standard_normal(n + pad))


def delayed_pair(rng, n, delay_s, noise, cutoff_hz=1.0):
    """x(t) and x(t − d) + noise, with d off the sample grid (exact fractional delay by interpolation)."""
    source = band_limited(rng, n, cutoff_hz)
    t_source = np.arange(len(source)) * DT - 1.5
    t = np.arange(n) * DT
    x = np.interp(t, t_source, source)
    y = np.interp(t - delay_s, t_source, source) + noise * np.std(source) * rng.standard_normal(n)
    return x, y


@settings(max_examples=40, deadline=None)
@given(
    delay_s=st.floats(0.0, 0.6),
    seed=st.integers(0, 10_000),
    cutoff_hz=st.floats(0.5, 5.0),
    noise=st.floats(0.0, 0.05),
    n=st.integers(2000, 4000),
)
def test_injected_delay_is_recovered_within_2_ms(delay_s, seed, cutoff_hz, noise, n):
    """Records of 20–40 s at 100 Hz, band-limited to 0.5–5 Hz, noise up to 5 % of the signal: a rig's
    encoders and tracker. (Shorter, slower or noisier records widen the interval, which then says so.)"""
    x, y = delayed_pair(np.random.default_rng(seed), n, delay_s, noise, cutoff_hz)
    estimate = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0), bootstrap=50))
    assert estimate.reliable, estimate.reason
    assert abs(estimate.delay_s - delay_s) < 0.002
    assert estimate.ci_s[0] - 0.002 <= delay_s <= estimate.ci_s[1] + 0.002


def test_pure_noise_has_no_reliable_estimate():
    rng = np.random.default_rng(5)
    estimate = xcorr.estimate([(rng.standard_normal(3000), rng.standard_normal(3000))], DT)
    assert not estimate.reliable and "peak correlation" in estimate.reason
    assert estimate.to_json()["no_reliable_estimate"] == estimate.reason


def test_periodic_signal_is_ambiguous():
    t = np.arange(3000) * DT
    x = np.sin(2 * np.pi * t / 0.4)
    estimate = xcorr.estimate(
        [(x, np.sin(2 * np.pi * (t - 0.05) / 0.4))], DT, xcorr.Settings(window_s=(-0.1, 1.0))
    )
    assert (
        not estimate.reliable
        and estimate.reason.startswith("ambiguous")
        and "period ≈ 0.400 s" in estimate.reason
    )
    # the same signal is fine once the window is shorter than the period
    narrow = xcorr.estimate(
        [(x, np.sin(2 * np.pi * (t - 0.05) / 0.4))], DT, xcorr.Settings(window_s=(-0.1, 0.25))
    )
    assert narrow.reliable and narrow.delay_s == pytest.approx(0.05, abs=1e-3)


def test_still_signal_and_window_edge_are_reported():
    still = xcorr.estimate([(np.ones(1000), np.ones(1000))], DT)
    assert "does not move" in still.reason
    x, y = delayed_pair(np.random.default_rng(1), 3000, 0.8, 0.0)
    edge = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(0.0, 0.5)))
    assert "edge of the search window" in edge.reason


def test_masked_dropouts_do_not_bias_the_estimate():
    rng = np.random.default_rng(11)
    x, y = delayed_pair(rng, 3000, 0.2345, 0.01)
    valid = np.ones(3000, bool)
    for start in rng.integers(0, 2900, 30):
        valid[start : start + 20] = False
    y_dropped = np.where(valid, y, 0.0)  # what an occluded tracker would leave
    masked = xcorr.estimate([(x, y_dropped)], DT, valid=[(np.ones(3000, bool), valid)])
    assert abs(masked.delay_s - 0.2345) < 0.002
    assert valid.mean() < 0.85


def test_pooled_episodes_agree_with_each():
    rng = np.random.default_rng(2)
    pairs = [delayed_pair(rng, 2000, 0.123, 0.02) for _ in range(3)]
    pooled = xcorr.estimate(pairs, DT)
    assert abs(pooled.delay_s - 0.123) < 0.002
    assert (
        pooled.ci_s[1] - pooled.ci_s[0] < min(np.diff(xcorr.estimate([p], DT).ci_s)[0] for p in pairs) * 1.5
    )  # three episodes narrow the interval (or at least do not widen it)


def test_correlation_matches_the_direct_computation():
    """Each lag's value is numpy's Pearson coefficient of the overlapping samples (an independent oracle)."""
    rng = np.random.default_rng(3)
    x, y = delayed_pair(rng, 600, 0.07, 0.05)
    y = y + 0.3 * np.arange(600) * DT  # a drift: per-lag means make it harmless
    estimate = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.2, 0.3), block_s=10.0))
    for lag_s, value in zip(estimate.lags_s[::7], estimate.corr[::7], strict=True):
        k = round(lag_s / DT)
        lo, hi = max(0, -k), min(len(x), len(x) - k)
        assert value == pytest.approx(np.corrcoef(x[lo:hi], y[lo + k : hi + k])[0, 1], abs=1e-9)


def test_prewhitening_sharpens_a_coloured_signal():
    """A strongly coloured reference (AR(1), pole 0.98) gives a broad correlation peak; whitening both
    series with the reference's AR fit (Box–Jenkins) makes it sharp and the interval narrower."""
    rng = np.random.default_rng(4)
    n, shift = 4000, 12  # a whole number of samples: linear interpolation is no pure delay for a rough signal
    delay = shift * DT
    source = signal.lfilter([1.0], [1.0, -0.98], rng.standard_normal(n + 100))
    x = source[50 : 50 + n]
    y = source[50 - shift : 50 - shift + n] + 0.01 * np.std(source) * rng.standard_normal(n)
    plain = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0)))
    white = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0), prewhiten=True, ar_order=4))
    assert white.reliable and abs(white.delay_s - delay) < 0.001
    assert plain.reliable and abs(plain.delay_s - delay) < 0.001
    # three samples off its peak the whitened curve has fallen by half; the plain one barely moves
    k_white = int(np.argmax(white.corr))
    k_plain = int(np.argmax(plain.corr))
    assert white.corr[k_white + 3] < 0.5 * white.corr[k_white]
    assert plain.corr[k_plain + 3] > 0.9 * plain.corr[k_plain]  # AR(1) autocorrelation 0.98³ = 0.94


STEEL = LinkParams(
    name="link1",
    material="steel",
    length_m=0.44,
    radius_m=0.005,
    youngs_modulus_pa=193e9,
    shear_modulus_pa=74e9,
    density_kg_m3=8000,
)
ALUMINIUM = LinkParams(
    name="link2",
    material="aluminium",
    length_m=0.44,
    radius_m=0.004,
    youngs_modulus_pa=69e9,
    shear_modulus_pa=26e9,
    density_kg_m3=2700,
)


def test_wave_speeds_by_hand():
    assert wave.torsional_speed_m_s(STEEL) == pytest.approx(math.sqrt(74e9 / 8000))  # 3041 m/s, not sqrt(E/ρ)
    # c_p = sqrt(ω) (EI/ρA)^(1/4); for a round bar EI/ρA = E r² / (4 ρ)
    expected = math.sqrt(2 * math.pi * 0.2) * (69e9 * 0.004**2 / (4 * 2700)) ** 0.25
    assert wave.bending_phase_speed_m_s(ALUMINIUM, 0.2) == pytest.approx(expected)
    # dispersive: four times the frequency, twice the speed
    assert wave.bending_phase_speed_m_s(ALUMINIUM, 0.8) == pytest.approx(2 * expected)


def test_prior_of_the_seed_rig_and_its_caveat():
    p3 = wave.prior("joint3", wave.ARM_PATHS["joint3"], [STEEL, ALUMINIUM], 0.2)
    assert p3.prior_s == pytest.approx(0.44 / (2 * wave.bending_phase_speed_m_s(ALUMINIUM, 0.2)))
    assert 0.03 < p3.prior_s < 0.1  # the seed printed 0.073 s
    assert p3.quasi_static  # a 0.2 Hz bending wave is ~18 m long: the 0.44 m link moves quasi-statically
    p2 = wave.prior("joint2", wave.ARM_PATHS["joint2"], [STEEL, ALUMINIUM], 0.2)
    assert p2.prior_s > p3.prior_s and p2.seed_s == 0.109
    high = wave.prior("joint3", (1,), [STEEL, ALUMINIUM], 400.0)
    assert not high.quasi_static


def test_dominant_frequency():
    t = np.arange(0, 50, DT)
    assert wave.dominant_frequency_hz([np.sin(2 * np.pi * 0.2 * t) + 0.1 * t], 1 / DT) == pytest.approx(
        0.2, abs=0.02
    )


def test_lead_sweep_finds_the_lead_it_was_built_with():
    rng = np.random.default_rng(6)
    n, lead = 4000, 0.29
    command = np.column_stack([band_limited(rng, n, 0.8, pad=0) for _ in range(3)])
    # the tip is a smooth function of the command, 0.29 s later
    shifted = lead_sweep.advance(command, -lead / DT)
    valid = np.all(np.isfinite(shifted), axis=1) & (np.arange(n) > lead / DT + 1)
    shifted = np.nan_to_num(shifted)
    tip = np.column_stack(
        [np.sin(shifted[:, 0]) + shifted[:, 1] ** 2, shifted[:, 2], shifted[:, 0] * shifted[:, 1]]
    )
    result = lead_sweep.sweep(
        [(command, tip, valid)], 1 / DT, [0.27, 0.28, 0.29, 0.30, 0.31], 3, (0.7, 0.15, 0.15), 0
    )
    assert result["best_lead_s"] == pytest.approx(0.29)
    assert result["val_mse"][2] < 0.1 * min(result["val_mse"][0], result["val_mse"][4])


def drifting_offset_pair(seed: int, drift: float, n: int = 3000, delay_s: float = 0.137):
    """A robot-like reference (an out-and-back slow move plus band-limited motion) and its response delayed
    by 13.7 samples, whose sensor offset drifts linearly by `drift` (in units of the slow move) over the record."""
    rng = np.random.default_rng(seed)
    source = band_limited(rng, n + 400, 1.0)
    t_source = np.arange(len(source)) * DT - 2.0
    t = np.arange(n) * DT

    def move(at):
        return 0.1 * np.interp(at, t_source, source) + np.interp(at, [0, t[-1] / 2, t[-1]], [0, 1, 0])

    return move(t), move(t - delay_s) + drift * t / t[-1]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_drifting_offset_is_flagged_and_the_interval_widened_to_cover_the_parts(seed):
    """A 1 % offset drift moves the whole-record peak by ~27 ms (to 0.164 s), far outside its bootstrap
    interval (±7 ms), while every quarter of the record still says 0.137 s (within 1 ms): the check flags it
    and widens the interval down to the quarters' estimates."""
    x, y = drifting_offset_pair(seed, 0.01)
    estimate = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 0.5)))
    assert estimate.reliable, estimate.reason
    low, high = estimate.bootstrap_ci_s
    assert estimate.delay_s - 0.137 > 0.015 and low > 0.137  # the bias the bootstrap cannot see
    check = estimate.consistency
    assert check["non_stationary"] and check["windows"] == 4
    assert all(abs(d - 0.137) < 0.001 for d in check["window_delay_s"])
    assert check["disagreeing_windows"] == [0, 1, 2, 3]
    assert estimate.ci_s[0] == min(check["window_delay_s"]) and estimate.ci_s[1] == high
    assert check["spread_ms"] == pytest.approx(
        (estimate.delay_s - min(check["window_delay_s"])) * 1e3, abs=0.01
    )
    public = estimate.to_json()
    assert public["consistency"]["non_stationary"] and public["bootstrap_ci_s"] == [
        round(low, 6),
        round(high, 6),
    ]
    # the same record without the drift: stationary, the interval is the bootstrap's
    still = xcorr.estimate([drifting_offset_pair(seed, 0.0)], DT, xcorr.Settings(window_s=(-0.1, 0.5)))
    assert not still.consistency["non_stationary"] and still.ci_s == still.bootstrap_ci_s
    assert abs(still.delay_s - 0.137) < 0.0005


def test_stationary_records_are_rarely_flagged():
    """Bonferroni-corrected windows: of 20 stationary records (the property test's range), at most two are
    flagged (the expected rate is below 5 %; one in 60 was flagged when this was written)."""
    rng = np.random.default_rng(123)
    flagged = 0
    for _ in range(20):
        x, y = delayed_pair(rng, int(rng.integers(2000, 4000)), float(rng.uniform(0, 0.6)), 0.02)
        estimate = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0), bootstrap=100))
        flagged += estimate.consistency["non_stationary"]
    assert flagged <= 2


@pytest.mark.parametrize("samples", [13.7, 6.1, 21.3])
def test_fractional_delays_are_recovered_within_half_a_ms(samples):
    """Off-grid delays of a band-limited signal (exact by interpolation): within 0.5 ms (0.05 sample)."""
    x, y = delayed_pair(np.random.default_rng(int(samples * 10)), 3000, samples * DT, 0.01)
    estimate = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0), bootstrap=50))
    assert abs(estimate.delay_s - samples * DT) < 0.0005


def test_a_refused_estimate_carries_no_number():
    rng = np.random.default_rng(5)
    estimate = xcorr.estimate([(rng.standard_normal(3000), rng.standard_normal(3000))], DT)
    public = estimate.to_json()
    assert public["delay_s"] is None and public["ci_s"] is None and "no_reliable_estimate" in public
    assert estimate.peak_lag_s is not None  # kept for the plot only
