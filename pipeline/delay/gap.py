"""The reply-gap posterior: the sliding median, raised while no reply has come for longer than the network's
recent gaps say is normal.

What the station knows during a stall is how long it has heard nothing: g, the time since the newest reply
arrived. On a FIFO path whose both directions stall together (036: the moving robot's Wi-Fi dropping out;
`pipeline.delay.rtt_traces` replays a stall as a queue that drains when the link returns) the command sent
now comes back no earlier than the link does, so its round trip is about the remaining gap R plus the
backward leg after it (half the round trip on a symmetric path, the convention of the target's doc). The
station's own history gives R's law: the completed gaps G between consecutive replies of the last W
seconds, one per reply (a renewal view: each gap counted once, not once per tick it lasted, which would
bias the law towards long gaps), and given that the current one has lasted g,

    R | g  ~  G − g | G > g,

whose median is the MAE-optimal point of the remaining gap. The estimate is

    max(median_W, median(G − g | G > g) + median_W / 2),

the sliding median whenever the gap is not overdue (a path that delivers every tick, or the posterior
remaining below half a round trip). Where the window holds no completed gap longer than g the law has no
support there and the estimate is the sliding median: the station does not invent a tail it has not seen
(a Pareto tail of index 1 would issue g, the Lindy rule; an assumption about a network, not evidence).

It has no fitted parts; its window is the tuned sliding median's. It competes on the traces beside the
line, the marginal model and the GRU (`pipeline.delay.selection.choose_models`), chosen only where the
held-out networks pay for it. Gaps of one tick are the reply grid itself and are not stalls
(`MIN_GAP_TICKS`).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from pipeline.delay.baselines import median

NAME = "gap_posterior"
OVERDUE = "overdue"  # the floor's suffix: "tracked+overdue" is the tracked estimate with the overdue floor
# the scale-free rule's slope (`overdue`): derived, no network's stall lengths in it
OVERDUE_SLOPE = math.sqrt(2.0) - 1.0
MIN_GAP_TICKS = 2  # a reply every tick is a gap of one tick: no evidence of anything
BACKWARD_SHARE = 0.5  # the backward leg after the link returns: half a round trip (symmetric path)


def gap_ticks(new: np.ndarray) -> np.ndarray:
    """Per tick, the ticks since the newest reply arrived (0 at a tick with a reply; 0 before the first)."""
    index = np.arange(len(new))
    last = np.maximum.accumulate(np.where(new, index, -1))
    return np.where(last >= 0, index - last, 0)


def completed_gaps(new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gaps between consecutive replies (ticks) and the tick each became known (its closing reply)."""
    arrivals = np.flatnonzero(new)
    return np.diff(arrivals), arrivals[1:]


def remaining_median(sorted_gaps, g: int) -> float:
    """median(G − g | G > g) over a `sortedcontainers.SortedList` of gaps (ticks); NaN where none is longer
    than g."""
    above = len(sorted_gaps) - sorted_gaps.bisect_right(g)
    if above == 0:
        return float("nan")
    return float(sorted_gaps[len(sorted_gaps) - above + above // 2] - g)


def gap_posterior(obs: dict[str, np.ndarray], window_s: float, period_s: float) -> np.ndarray:
    """The estimate above at every tick (s), causal: tick k reads the replies up to k only."""
    from sortedcontainers import SortedList

    level = median(obs, window_s, period_s)
    out = level.copy()
    new = np.asarray(obs["new"], dtype=bool)
    window_ticks = max(1, round(window_s / period_s))
    gaps, known_at = completed_gaps(new)
    keep = gaps >= MIN_GAP_TICKS
    gaps, known_at = gaps[keep], known_at[keep]
    current = gap_ticks(new)
    window: SortedList = SortedList()
    held: deque[tuple[int, int]] = deque()
    j = 0
    for k in np.flatnonzero(current >= MIN_GAP_TICKS):
        while j < len(gaps) and known_at[j] <= k:
            window.add(int(gaps[j]))
            held.append((int(known_at[j]), int(gaps[j])))
            j += 1
        while held and held[0][0] <= k - window_ticks:
            window.remove(held.popleft()[1])
        remaining = remaining_median(window, int(current[k]))
        if np.isfinite(remaining) and np.isfinite(level[k]):
            out[k] = max(level[k], remaining * period_s + BACKWARD_SHARE * level[k])
    return out


def on_sessions(sessions: list, tuned: dict, period_s: float) -> list[np.ndarray | None]:
    """The posterior on each trace session, its window the trace domain's tuned median's (`tuned`: domain →
    family → setting, `pipeline.delay.selection.Selection.tuned`); None on a synthetic session (a regime's
    bound or reference is known; the stalls are the real networks')."""
    window = dict(tuned["trace"]["median"].params)["window_s"] if "trace" in tuned else None
    return [
        gap_posterior(s.log.observed(), window, period_s) if s.regime == "trace" and window else None
        for s in sessions
    ]


def overdue(obs: dict[str, np.ndarray], point: np.ndarray, window_s: float, period_s: float) -> np.ndarray:
    """`point` with the overdue floor: max(point, (√2 − 1)·g + median_W / 2), g the time since the newest
    reply arrived (s), median_W the sliding median over `window_s`. Causal: it reads the replies up to each
    tick.

    Why this rule. In a stall of length D on a FIFO path (`pipeline.delay.rtt_traces`), the command sent at
    gap age g comes back after the remaining D − g plus a constant of the order of a round trip (about one and
    a half in the replay: tests/test_delay_overdue.py), which against a long stall is nothing. A station that
    knows nothing of the network's stall lengths must answer alike at every scale: its estimate of the
    remaining gap is scale-equivariant, and a function of g alone that is has the form c·g. Over one stall
    the absolute error it accumulates is ∫₀ᴰ |D − (1 + c)·g| dg = D²·(1/(1 + c) + (c − 1)/2), which for every
    D at once is least at (1 + c)² = 2: c = √2 − 1 leaves 0.414·D² of the 0.5·D² the sliding median
    accumulates (about 17 % less error in a stall many round trips long), where the Lindy rule (c = 1,
    the median remaining gap of a Pareto tail of index 1) leaves 0.5·D² too and c = 2 leaves 0.83·D², more
    than the median. That is the long-stall limit: the floor's onset (below) and the constant above are
    what a stall of a few round trips is made of, and there the share is smaller and a steeper slope
    does better. So the slope is derived, not fitted: no validation network stalls for seconds, and the
    training ones' rare slow samples (`pipeline.delay.episodes.stall_windows`), a few round trips long,
    judge whether the floor is kept, not what it is (a slope fitted there would be steeper, the wrong one
    for a long stall).

    The max is its own change detector: the floor passes a point near the median only once the gap exceeds
    median_W / (2c), about 1.2 round trips without a reply, so on a path that answers in time it never acts."""
    level = median(obs, window_s, period_s)
    gap_s = gap_ticks(np.asarray(obs["new"], dtype=bool)) * period_s
    floor = OVERDUE_SLOPE * gap_s + BACKWARD_SHARE * level
    return np.where(np.isfinite(floor) & (floor > point), floor, point)
