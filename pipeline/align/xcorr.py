"""Delay between a reference (what was commanded) and a response (what a sensor saw), by normalised
cross-correlation, with a block-bootstrap confidence interval and an explicit 'no reliable estimate'.

How, and why written here rather than called: scipy.signal.correlate (FFT) does the correlation, but no
library offers the rest that a delay *measurement* needs: per-lag normalisation over the overlapping valid
samples (so tracker dropouts are masked, not zeroed in), sub-sample peak interpolation, a confidence
interval that respects autocorrelation (moving-block bootstrap), and refusing to answer when the peak is
weak, at the window's edge, or ambiguous because the signal is periodic. MATLAB's finddelay returns 0 in
those cases; this returns the reason instead.

Each lag's value is a true Pearson coefficient over the samples that overlap and are valid (means and
energies per lag, not of the whole series: removing one straight line from each signal separately biases
a slow signal's delay by milliseconds). The series is cut into blocks; for each block the six sums behind
the coefficient are computed for every lag in the window, using response samples beyond the block's end so
that no lag mixes two blocks. The point estimate pools all blocks; a bootstrap replicate pools a
multinomial resample of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import interpolate, signal, stats


@dataclass
class DelayEstimate:
    """`delay_s` and `ci_s` are None whenever `reason` says why there is no reliable estimate; the lag at
    which the (refused) correlation peaked stays in `peak_lag_s` for plots only, never in a metric."""

    delay_s: float | None
    ci_s: tuple[float, float] | None
    peak_corr: float | None
    reason: str | None
    lags_s: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    corr: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    second_peak_corr: float | None = None
    peak_lag_s: float | None = None
    bootstrap_ci_s: tuple[float, float] | None = None  # before the sub-window check widened it
    consistency: dict | None = None

    @property
    def reliable(self) -> bool:
        return self.reason is None

    def refuse(self, reason: str) -> DelayEstimate:
        """No reliable estimate: the reason, and no number that could be mistaken for one."""
        self.reason = reason
        self.delay_s = None
        self.ci_s = None
        return self

    def to_json(self) -> dict:
        out = {
            "delay_s": None if self.delay_s is None else round(self.delay_s, 6),
            "ci_s": None if self.ci_s is None else [round(self.ci_s[0], 6), round(self.ci_s[1], 6)],
            "peak_corr": None if self.peak_corr is None else round(self.peak_corr, 4),
        }
        if self.reason is not None:
            out["no_reliable_estimate"] = self.reason
        if self.second_peak_corr is not None:
            out["second_peak_corr"] = round(self.second_peak_corr, 4)
        if self.consistency is not None:
            out["consistency"] = self.consistency
            if self.consistency.get("non_stationary") and self.bootstrap_ci_s is not None:
                out["bootstrap_ci_s"] = [round(self.bootstrap_ci_s[0], 6), round(self.bootstrap_ci_s[1], 6)]
        return out


@dataclass(frozen=True)
class Settings:
    window_s: tuple[float, float] = (0.0, 1.0)
    min_peak_corr: float = 0.5
    max_ci_s: float = 0.05
    ambiguity_ratio: float = 0.9
    detrend: str = "mean"  # "mean": per-lag means over the overlap (Pearson); "linear": also a fitted line
    prewhiten: bool = False
    ar_order: int = 8
    bootstrap: int = 200
    block_s: float = 1.0
    seed: int = 0
    # sub-window consistency check: this many equal parts of each record (fewer when a part would hold
    # fewer than MIN_BLOCKS_PER_WINDOW bootstrap blocks, never fewer than the two halves); 0 turns it off
    windows: int = 4


MIN_BLOCKS_PER_WINDOW = 5


def _detrend(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Remove a straight line fitted to the valid samples; invalid samples become 0 (masked anyway)."""
    n = np.arange(len(x), dtype=float)
    out = np.zeros(len(x))
    if valid.sum() >= 2:
        slope, intercept = np.polyfit(n[valid], x[valid], 1)
        out[valid] = x[valid] - (slope * n[valid] + intercept)
    return out


def _whitening_filter(x: np.ndarray, order: int) -> np.ndarray:
    """AR(order) least-squares fit to the reference: the FIR filter [1, -a1, ..., -ap] that whitens it."""
    if len(x) <= 3 * order:
        return np.array([1.0])
    lagged = np.column_stack([x[order - k - 1 : len(x) - k - 1] for k in range(order)])
    coefficients, *_ = np.linalg.lstsq(lagged, x[order:], rcond=None)
    return np.concatenate([[1.0], -coefficients])


def _block_terms(x, y, mx, my, lags, block):
    """Per-block sums for each lag, shape (n_blocks, 6, n_lags): Σxy, Σx, Σy, Σx², Σy², n over the overlap
    of valid samples, so that each lag's correlation is a true Pearson coefficient of what overlaps; and
    each block's centre as a fraction of the record (which sub-window it belongs to)."""
    n = len(x)
    lo, hi = int(lags[0]), int(lags[-1])
    rows, centres = [], []
    for start in range(0, n, block):
        stop = min(start + block, n)
        if stop - start < max(4, block // 4):
            continue
        a, b = max(0, start + lo), min(n, stop + hi)
        xs, ms = x[start:stop] * mx[start:stop], mx[start:stop]
        ys, ns = y[a:b] * my[a:b], my[a:b]
        # correlate(u, v)[j] = sum_n u[n + j] v[n]; full_lags turns j into the lag relative to the block start
        pairs = ((ys, xs), (ns, xs), (ys, ms), (ns, xs * xs), (ys * ys, ms), (ns, ms))  # masks are 0/1
        full_lags = signal.correlation_lags(len(ys), len(xs), mode="full") + (a - start)
        pick = np.searchsorted(full_lags, lags)
        inside = (pick < len(full_lags)) & (full_lags[np.clip(pick, 0, len(full_lags) - 1)] == lags)
        row = np.zeros((6, len(lags)))
        for i, (u, v) in enumerate(pairs):
            row[i, inside] = signal.correlate(u, v, mode="full", method="fft")[pick[inside]]
        rows.append(row)
        centres.append(0.5 * (start + stop) / n)
    return np.array(rows), np.array(centres)


def _corr(sums: np.ndarray) -> np.ndarray:
    """Pearson correlation per lag from pooled sums (6, n_lags)."""
    sxy, sx, sy, sxx, syy, count = sums
    with np.errstate(invalid="ignore", divide="ignore"):
        count = np.where(count > 1, count, np.nan)
        cov = sxy - sx * sy / count
        var = (sxx - sx * sx / count) * (syy - sy * sy / count)
        r = cov / np.sqrt(np.clip(var, 0, None))
    return np.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0)


SPLINE_HALF_WIDTH = 4  # samples either side of the integer peak that the interpolating spline passes through


def _subsample_peak(corr: np.ndarray, k: int) -> float:
    """The maximum of a cubic interpolating spline (scipy CubicSpline) through the correlation around its
    integer peak. A three-point parabola is biased towards whole lags (a correlation peak is not a
    parabola: at 0.3–0.7 samples off the grid it errs by up to ~0.1 sample on a band-limited signal); the
    spline's error falls with the fourth power of the sample spacing relative to the peak's width."""
    if k <= 0 or k >= len(corr) - 1:
        return float(k)
    lo, hi = max(0, k - SPLINE_HALF_WIDTH), min(len(corr), k + SPLINE_HALF_WIDTH + 1)
    if hi - lo < 4:
        left, mid, right = corr[k - 1], corr[k], corr[k + 1]
        curvature = left - 2 * mid + right
        return float(k) if curvature >= 0 else float(k + 0.5 * (left - right) / curvature)
    spline = interpolate.CubicSpline(np.arange(lo, hi), corr[lo:hi])
    roots = spline.derivative().roots(extrapolate=False)
    roots = roots[(roots >= k - 1) & (roots <= k + 1)]
    if len(roots) == 0:
        return float(k)
    return float(roots[np.argmax(spline(roots))])


def _peak_s(corr: np.ndarray, lo: int, dt_s: float) -> float:
    return (lo + _subsample_peak(corr, int(np.argmax(corr)))) * dt_s


def _bootstrap(blocks: np.ndarray, lo: int, dt_s: float, replicates: int, rng) -> np.ndarray:
    """Delays of `replicates` moving-block bootstrap resamples (multinomial weights over the blocks)."""
    n_blocks = len(blocks)
    out = np.empty(replicates)
    for r in range(replicates):
        weights = rng.multinomial(n_blocks, np.full(n_blocks, 1.0 / n_blocks)).astype(float)
        out[r] = _peak_s(_corr(np.tensordot(weights, blocks, axes=1)), lo, dt_s)
    return out


def consistency_check(
    blocks: np.ndarray,
    centres: np.ndarray,
    whole_s: float,
    whole_ci_s: tuple[float, float],
    lo: int,
    dt_s: float,
    settings: Settings,
    rng,
) -> dict | None:
    """Estimate the delay on equal sub-windows of the record(s) (window w pools the w-th part of every
    episode) and test each against the whole-record estimate.

    The block bootstrap of the whole record sees sampling noise only: a drifting offset or a changing delay
    moves the whole-record peak to where no part of the record puts it (KUKA A3: −7.7 ms over the record,
    −2.9 and −3.0 ms on its halves). A window disagrees when |d_w − d| exceeds z·σ_w, σ_w its own bootstrap
    scale (half its 16–84 % range) and z the two-sided 95 % point Bonferroni-corrected for the number of windows (σ_w
    alone, not sqrt(σ_w² − σ²) of nested estimates: conservative, so a stationary record is rarely flagged),
    and only a window whose estimate also lies outside the whole record's bootstrap interval counts: one
    inside it is already covered.
    """
    windows = settings.windows
    while windows > 2 and len(blocks) < MIN_BLOCKS_PER_WINDOW * windows:
        windows -= 1
    if settings.windows < 2 or len(blocks) < 2 * 2:
        return None
    which = np.minimum((centres * windows).astype(int), windows - 1)
    delays, sds = [], []
    for w in range(windows):
        part = blocks[which == w]
        delays.append(None)
        sds.append(None)
        if len(part) < 2:
            continue
        corr = _corr(part.sum(axis=0))
        k = int(np.argmax(corr))
        if k == 0 or k == len(corr) - 1 or corr[k] < settings.min_peak_corr:
            continue  # this part alone has no estimate (it barely moves, or peaks at the edge)
        boots = _bootstrap(part, lo, dt_s, max(50, settings.bootstrap // 2), rng)
        low, q16, q84, high = np.percentile(boots, [2.5, 16, 84, 97.5])
        if high - low > settings.max_ci_s:
            continue  # too uncertain on its own to say anything against the whole
        delays[w] = _peak_s(corr, lo, dt_s)
        # a robust scale (half the 16–84 % range): a resample of a few blocks now and then jumps to
        # another peak, and one such jump would inflate a standard deviation several-fold
        sds[w] = max(float(q84 - q16) / 2, 0.01 * dt_s)
    usable = [w for w in range(windows) if delays[w] is not None]
    z_crit = float(stats.norm.ppf(1 - 0.05 / (2 * windows)))
    z = {w: abs(delays[w] - whole_s) / sds[w] for w in usable}
    disagreeing = [w for w in usable if z[w] > z_crit and not whole_ci_s[0] <= delays[w] <= whole_ci_s[1]]
    known = [delays[w] for w in usable]
    return {
        "windows": windows,
        "window_delay_s": [None if d is None else round(float(d), 6) for d in delays],
        "window_scale_s": [None if v is None else round(float(v), 6) for v in sds],
        "spread_ms": round(float(np.ptp([*known, whole_s]) * 1e3), 3),
        "max_z": round(float(max(z.values(), default=0.0)), 3),
        "z_crit": round(z_crit, 3),
        "disagreeing_windows": disagreeing,
        "non_stationary": bool(disagreeing),
        "note": "a window is null where it alone has no reliable estimate (too still, too short or too "
        "uncertain); it then carries no evidence either way",
    }


def _local_maxima(corr: np.ndarray) -> np.ndarray:
    peaks, _ = signal.find_peaks(corr)
    return peaks


@dataclass
class PairTerms:
    """One (reference, response) pair's share of a pooled estimate: its per-block correlation sums
    (n_blocks, 6, n_lags), each block's centre as a fraction of the record, and whether both series move.
    Computed per pair (per episode and axis) and pooled by `pooled`, so a stage can compute the pairs of
    different episodes in different processes and get the same estimate."""

    blocks: np.ndarray
    centres: np.ndarray
    moving: bool


def _lag_grid(dt_s: float, settings: Settings) -> tuple[int, int, np.ndarray, int]:
    lo = int(np.floor(settings.window_s[0] / dt_s))
    hi = int(np.ceil(settings.window_s[1] / dt_s))
    block = max(round(settings.block_s / dt_s), hi - lo + 4)  # a block is never shorter than the window
    return lo, hi, np.arange(lo, hi + 1), block


def pair_terms(
    x: np.ndarray,
    y: np.ndarray,
    dt_s: float,
    settings: Settings = Settings(),
    valid: tuple[np.ndarray, np.ndarray] | None = None,
) -> PairTerms:
    """The block sums of one (reference, response) pair, with its validity masks (both valid if None)."""
    _lo, _hi, lags, block = _lag_grid(dt_s, settings)
    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    mx, my = (np.ones(len(x), bool), np.ones(len(y), bool)) if valid is None else valid
    mx, my = np.asarray(mx, bool).ravel() & np.isfinite(x), np.asarray(my, bool).ravel() & np.isfinite(y)
    x, y = np.where(mx, np.nan_to_num(x), 0.0), np.where(my, np.nan_to_num(y), 0.0)
    if settings.detrend == "linear":
        x, y = _detrend(x, mx), _detrend(y, my)
    moving = bool(
        np.std(x[mx]) > 1e-12 * max(1.0, np.abs(x).max())
        and np.std(y[my]) > 1e-12 * max(1.0, np.abs(y).max())
    )
    if settings.prewhiten:
        fir = _whitening_filter(x[mx] if mx.all() else x, settings.ar_order)
        x, y = signal.lfilter(fir, [1.0], x), signal.lfilter(fir, [1.0], y)
        edge = len(fir)
        mx, my = mx.copy(), my.copy()
        mx[:edge], my[:edge] = False, False
    blocks, centres = _block_terms(x, y, mx.astype(float), my.astype(float), lags, block)
    return PairTerms(blocks, centres, moving)


def estimate(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    dt_s: float,
    settings: Settings = Settings(),
    valid: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> DelayEstimate:
    """Delay d such that response(t) ≈ reference(t − d), from one or more episodes (and axes) at once.

    `pairs` are (reference, response) series sampled every dt_s; `valid` optional masks of the same
    shapes. Episodes and axes are pooled: their correlation terms add before normalisation.
    """
    terms = [
        pair_terms(x, y, dt_s, settings, None if valid is None else valid[index])
        for index, (x, y) in enumerate(pairs)
    ]
    return pooled(terms, dt_s, settings)


def pooled(terms: list[PairTerms], dt_s: float, settings: Settings = Settings()) -> DelayEstimate:
    """The estimate from every pair's block sums (in the order given): what `estimate` computes, from
    terms that may have been computed elsewhere (`pair_terms`)."""
    lo, _hi, lags, _block = _lag_grid(dt_s, settings)
    moving = any(t.moving for t in terms)
    terms = [(t.blocks, t.centres) for t in terms]
    lags_s = lags * dt_s
    if not moving:
        return DelayEstimate(
            None, None, None, "the reference or the response does not move (no variance)", lags_s
        )
    blocks = np.concatenate([t[0] for t in terms if len(t[0])])
    centres = np.concatenate([t[1] for t in terms if len(t[0])])
    corr = _corr(blocks.sum(axis=0))
    k = int(np.argmax(corr))
    peak = float(corr[k])
    delay = (lo + _subsample_peak(corr, k)) * dt_s
    result = DelayEstimate(delay, None, peak, None, lags_s, corr, peak_lag_s=delay)

    peaks = _local_maxima(corr)
    others = [p for p in peaks if abs(p - k) > 2]
    if others:
        second = max(others, key=lambda p: corr[p])
        result.second_peak_corr = float(corr[second])
    if k == 0 or k == len(corr) - 1:
        return result.refuse(
            f"the correlation peaks at the edge of the search window [{settings.window_s[0]:g}, "
            f"{settings.window_s[1]:g}] s; widen it (align.max_lag_s) or check the pairing"
        )
    if peak < settings.min_peak_corr:
        return result.refuse(
            f"peak correlation {peak:.3f} is below {settings.min_peak_corr:g}: no clear delay"
        )
    if result.second_peak_corr is not None and result.second_peak_corr >= settings.ambiguity_ratio * peak:
        second_lag = lags_s[max(others, key=lambda p: corr[p])]
        return result.refuse(
            f"ambiguous: peaks at {delay:.4f} s ({peak:.3f}) and {second_lag:.4f} s ({result.second_peak_corr:.3f}); "
            f"a periodic signal (period ≈ {abs(second_lag - delay):.3f} s) cannot tell them apart: narrow the "
            "window below the period or add an aperiodic excitation"
        )

    rng = np.random.default_rng(settings.seed)
    boots = _bootstrap(blocks, lo, dt_s, settings.bootstrap, rng)
    low, high = (float(v) for v in np.percentile(boots, [2.5, 97.5]))
    result.ci_s = result.bootstrap_ci_s = (low, high)
    result.consistency = consistency_check(blocks, centres, delay, (low, high), lo, dt_s, settings, rng)
    if result.consistency is not None and result.consistency["non_stationary"]:
        # the interval has to cover what the disagreeing parts of the record say, not only the sampling
        # noise (a part that agrees within its own scale, however far off, carries no evidence)
        parts = [result.consistency["window_delay_s"][w] for w in result.consistency["disagreeing_windows"]]
        low, high = min(low, *parts), max(high, *parts)
        result.ci_s = (low, high)
    if high - low > settings.max_ci_s:
        return result.refuse(f"95 % interval [{low:.4f}, {high:.4f}] s is wider than {settings.max_ci_s:g} s")
    return result


def direct_correlation(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The naive O(n²) cross-correlation (numpy.correlate), for the benchmark and as a test oracle."""
    return np.correlate(y, x, mode="full")
