"""What the operator station can observe of the link, packet by packet, with unsynchronised clocks.

Every control tick (2 ms) the station sends command k stamped with its own clock, T1 = c_o(t_k). Every tick
the robot sends its state back, stamped with the robot's clock: T3 = c_r(t_m), and echoing the newest
command it has received with that command's T1 and the robot's receive stamp T2 = c_r(arrival). From the
newest reply it has received, the station can compute (and only this):

- the round trip of the echoed command, (T4 − T1) − (T3 − T2): send to receive on its own clock, less the
  time the robot held the echo on the robot's clock. Offsets cancel; drift leaves ppm × ms, nanoseconds.
- the apparent one-way delays T2 − T1 and T4 − T3: each carries the clock offset (tens of ms) and the drift
  (tens of ppm × time), so a receiver that took them for one-way delays would be wrong by that much.
- the age of the echoed command, now − T1, on its own clock.

The target (`target_rtt_s`): the network round trip the command sent at this tick will have, forward delay
plus the backward delay of the reply that echoes it, d_f(t_k) + d_b(t_m(k)), with t_m(k) the robot tick
that first sees it. It is what a compensator at the station needs: the feedback of the command it sends now
comes back after exactly this long (a Smith predictor's dead time; the operator's predictive display), and
it is measurable after the fact without synchronised clocks, whereas the split into one-way delays is not
(an offset cannot be told from an asymmetric path). Under the usual symmetric-path assumption the forward
delay is half of it.

This models the same link as `pipeline.delay.network.Channel` (same delays, same losses, newest-packet-wins
receivers), vectorised over a whole episode because the send schedule does not depend on the robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.delay.network import Clock


@dataclass
class StationLog:
    """Per control tick, what the station knows (s; NaN before the first reply) and, for tests and reports
    only, the truth."""

    period_s: float
    rtt_s: np.ndarray  # round trip of the newest echoed command
    new: np.ndarray  # a new reply arrived this tick (bool)
    age_s: np.ndarray  # now − T1 of the newest echoed command, on the station's clock
    fwd_apparent_s: np.ndarray  # T2 − T1: forward delay + clock offset (+ drift)
    bwd_apparent_s: np.ndarray  # T4 − T3: backward delay − clock offset (− drift)
    echo_seq: np.ndarray  # index of the newest echoed command (−1: none yet)
    reply_seq: np.ndarray  # index of the newest reply (−1: none yet)
    # ground truth: read by tests, the oracle and the metrics only, never by an estimator
    target_rtt_s: np.ndarray
    true_forward_s: np.ndarray
    true_backward_s: np.ndarray

    def __len__(self) -> int:
        return len(self.rtt_s)

    def observed(self) -> dict[str, np.ndarray]:
        """The station-side columns only (what an estimator may read)."""
        return {
            "rtt_s": self.rtt_s,
            "new": self.new,
            "age_s": self.age_s,
            "fwd_apparent_s": self.fwd_apparent_s,
            "bwd_apparent_s": self.bwd_apparent_s,
            "echo_seq": self.echo_seq,
        }

    def window(self, start: int) -> StationLog:
        return StationLog(self.period_s, *(getattr(self, f)[start:] for f in FIELDS))


FIELDS = (
    "rtt_s",
    "new",
    "age_s",
    "fwd_apparent_s",
    "bwd_apparent_s",
    "echo_seq",
    "reply_seq",
    "target_rtt_s",
    "true_forward_s",
    "true_backward_s",
)


def newest_received(send_index: np.ndarray, arrival_s: np.ndarray, query_s: np.ndarray) -> np.ndarray:
    """For each query time, the highest send index among packets arrived by then (−1: none)."""
    order = np.argsort(arrival_s, kind="stable")
    running = np.maximum.accumulate(send_index[order]) if len(order) else np.array([], dtype=np.int64)
    position = np.searchsorted(arrival_s[order], query_s + 1e-12, side="right") - 1
    out = np.full(len(query_s), -1, dtype=np.int64)
    seen = position >= 0
    out[seen] = running[position[seen]]
    return out


def simulate(
    forward_s: np.ndarray,
    backward_s: np.ndarray,
    period_s: float,
    station: Clock,
    robot: Clock,
    lost_forward: np.ndarray,
    lost_backward: np.ndarray,
    ticks: int,
) -> StationLog:
    """The station's view of `ticks` control ticks. forward_s/backward_s give each tick's one-way delay and
    must reach beyond `ticks` by the longest round trip (the target looks ahead)."""
    n_all = len(forward_s)
    if len(backward_s) != n_all or len(lost_forward) != n_all or len(lost_backward) != n_all:
        raise ValueError("forward/backward delays and loss masks must have one entry per tick")
    t = np.arange(n_all) * period_s
    arrival = t + forward_s
    ok = ~lost_forward
    seq = np.arange(n_all)
    # the robot, at each tick, holds the newest command that has arrived (a stale one is dropped)
    echo_at_robot = newest_received(seq[ok], arrival[ok], t)
    reply_arrival = t + backward_s
    reply_ok = ~lost_backward & (echo_at_robot >= 0)
    t_q = t[:ticks]
    reply = newest_received(seq[reply_ok], reply_arrival[reply_ok], t_q)
    have = reply >= 0
    m = np.where(have, reply, 0)
    e = np.where(have, echo_at_robot[m], 0)
    t1 = station.read(t[e])
    t2 = robot.read(arrival[e])
    t3 = robot.read(t[m])
    t4 = station.read(reply_arrival[m])
    nan = np.where(have, 1.0, np.nan)
    rtt = ((t4 - t1) - (t3 - t2)) * nan
    new = np.concatenate([[have[0]], reply[1:] != reply[:-1]]) & have
    # the target: the command sent at tick k reaches the robot at the first tick at or after its arrival
    robot_tick = np.ceil(arrival[:ticks] / period_s - 1e-9).astype(np.int64)
    if robot_tick.max() >= n_all:
        raise ValueError(
            "the delay arrays do not reach far enough beyond the episode for its last round trip"
        )
    target = forward_s[:ticks] + backward_s[robot_tick]
    return StationLog(
        period_s=period_s,
        rtt_s=rtt,
        new=new,
        age_s=(station.read(t_q) - t1) * nan,
        fwd_apparent_s=(t2 - t1) * nan,
        bwd_apparent_s=(t4 - t3) * nan,
        echo_seq=np.where(have, e, -1),
        reply_seq=reply,
        target_rtt_s=target,
        true_forward_s=forward_s[:ticks].copy(),
        true_backward_s=backward_s[:ticks].copy(),
    )
