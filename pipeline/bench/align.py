"""`flexid bench align`: the FFT cross-correlation against direct numpy.correlate over growing lengths
(time ratio per length, same correlation), and the estimator's accuracy against injected delays."""

from __future__ import annotations

import time

import numpy as np
from scipy import signal

from pipeline.align import xcorr

DT = 0.01


def _pair(rng, n, delay_s, noise=0.01):
    sos = signal.butter(4, 1.0, fs=1 / DT, output="sos")
    source = signal.sosfiltfilt(sos, rng.standard_normal(n + 200))
    t_source = np.arange(n + 200) * DT - 1.0
    t = np.arange(n) * DT
    return np.interp(t, t_source, source), np.interp(
        t - delay_s, t_source, source
    ) + noise * rng.standard_normal(n)


def _timed(func, repeat):
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        func()
        best = min(best, time.perf_counter() - start)
    return best


def speed_rows(lengths: list[int], repeat: int) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for n in lengths:
        x, y = _pair(rng, n, 0.2)
        direct_s = _timed(lambda x=x, y=y: np.correlate(y, x, mode="full"), repeat)
        fft_s = _timed(lambda x=x, y=y: signal.correlate(y, x, mode="full", method="fft"), repeat)
        difference = np.max(
            np.abs(np.correlate(y, x, mode="full") - signal.correlate(y, x, mode="full", method="fft"))
        )
        estimate_s = _timed(lambda x=x, y=y: xcorr.estimate([(x, y)], DT, xcorr.Settings(bootstrap=200)), 1)
        rows.append(
            {
                "n": n,
                "direct_s": direct_s,
                "fft_s": fft_s,
                "ratio": direct_s / fft_s,
                "max_abs_difference": float(difference),
                "estimate_with_bootstrap_s": estimate_s,
            }
        )
    return rows


def accuracy_rows(delays_s: list[float], trials: int) -> list[dict]:
    rng = np.random.default_rng(1)
    rows = []
    for delay in delays_s:
        errors, covered = [], 0
        for _ in range(trials):
            x, y = _pair(rng, 3000, delay)
            e = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0), bootstrap=100))
            errors.append(e.delay_s - delay)
            covered += e.ci_s is not None and e.ci_s[0] <= delay <= e.ci_s[1]
        errors = np.array(errors)
        rows.append(
            {
                "delay_s": delay,
                "mean_error_ms": float(errors.mean() * 1e3),
                "max_abs_error_ms": float(np.abs(errors).max() * 1e3),
                "ci_coverage": covered / trials,
            }
        )
    return rows


def main(lengths: list[int], repeat: int, trials: int) -> dict:
    speed = speed_rows(lengths, repeat)
    print(
        "flexid bench align: cross-correlation of n samples, direct numpy.correlate against FFT (scipy), best of",
        repeat,
    )
    print(f"{'n':>8}{'direct s':>12}{'FFT s':>12}{'direct / FFT':>14}{'max |diff|':>12}{'estimate+CI s':>15}")
    for r in speed:
        print(
            f"{r['n']:>8}{r['direct_s']:>12.5f}{r['fft_s']:>12.5f}{r['ratio']:>14.1f}{r['max_abs_difference']:>12.2e}"
            f"{r['estimate_with_bootstrap_s']:>15.4f}"
        )
    accuracy = accuracy_rows([0.0123, 0.0567, 0.1, 0.2905, 0.5], trials)
    print(
        f"accuracy at 100 Hz on 30 s band-limited (1 Hz) signals with 1 % noise, {trials} trials per delay:"
    )
    print(f"{'delay s':>10}{'mean error ms':>15}{'max |error| ms':>16}{'95 % CI covers':>16}")
    for r in accuracy:
        print(
            f"{r['delay_s']:>10.4f}{r['mean_error_ms']:>15.3f}{r['max_abs_error_ms']:>16.3f}{r['ci_coverage']:>16.0%}"
        )
    return {"speed": speed, "accuracy": accuracy}
