"""Seed-000's teleoperation world: a scripted operator, a network channel each way, and the simulated iiwa
under inverse-dynamics feedforward plus PD, with an optional per-joint torque correction (the DQN's action).

Tasks: `hold` (press 5 N on a wall at one point), `contour` (follow 3 m of contour on the wall at 0.5 m/s,
circles of 0.16 m radius, while pressing 5 N), `press_turn` (press a compliant block with 5 N and turn the wrist by 60°). The operator
sends joint targets (position, velocity, acceleration, by inverse kinematics of the task's path) at 500 Hz;
the robot runs 1 kHz physics, controls at 500 Hz from the newest command packet it has, and sends its
state and force back at 500 Hz.

The seed's force error is E_f = RMS(f̂ − f): the force rendered to the operator (the delayed feedback, or a
predictor's estimate) against the true contact force now, i.e. haptic transparency; `step` reports it as
`render_error_n` and the seed's cost uses it. The task's force-tracking error (contact force against the
desired 5 N) is kept as `force_error_n`, a second, labelled metric (teleop-sim records it).

Two operators: the recording operator of teleop-sim (`OperatorSettings` None: a slow integral force loop,
kept as it was because datasets/teleop and the delay models downstream were made with it), and the
benchmark's operator (`OperatorSettings`: a human-bandwidth integral force loop with its gain derived
from the zero-delay loop's phase margin, `operator_gain`), for which the loop delay actually hurts.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
from scipy.optimize import brentq

from pipeline.delay import baselines, episodes, link, network, rtt_traces
from pipeline.sim import iiwa

TASKS = ("hold", "contour", "press_turn")
CONTROL_HZ = 500
PHYSICS_HZ = 1000
DESIRED_FORCE_N = 5.0
# The seed's five action levels are *increments* of the correction (its "corrective torque increments"
# Δτ(t), with τ(t-1) in the state, and a ±2 N·m gate that 0.5 N·m absolute levels could never reach): the
# correction is c(t) = gate(c(t-1) + Δτ(t)), and the gate clips the accumulated correction per joint.
TORQUE_LEVELS_NM = np.array([-0.5, -0.25, 0.0, 0.25, 0.5])
SAFETY_GATE_NM = 2.0
Q_HOME = np.array([0.0, 0.6, 0.0, -1.4, 0.0, 1.1, 0.0])


@dataclass(frozen=True)
class OperatorSettings:
    """The benchmark operator: a human closing the force loop through the force it is rendered.

    bandwidth_hz: the operator's output bandwidth, a first-order low-pass on the commanded depth. 2 Hz is
    the top of the 1–2 Hz band of motion/force commands a person generates in response to unexpected
    signals (Brooks 1990, "Telerobotic response requirements", IEEE SMC; 2–5 Hz only for periodic or
    learned ones). phase_margin_deg: the margin the zero-delay loop keeps (the gain follows from it,
    `operator_gain`); 60° is the usual well-damped design target (Åström & Murray, Feedback Systems, §10.3).
    """

    bandwidth_hz: float = 2.0
    phase_margin_deg: float = 60.0


@dataclass(frozen=True)
class TeleopConfig:
    task: str = "hold"
    regime: str = "variable"
    duration_s: float = 6.6  # contour: 0.5 s approach, a 0.2 s ramp, then 3 m at 0.5 m/s
    loss: float = 0.01
    randomise: float = 0.1
    force_weight: float = 1.0  # the seed's cost: force error² + λ1 joint error² + λ2 correction²
    joint_weight: float = 100.0
    torque_weight: float = 0.01
    natural_frequency_rad_s: float = 25.0  # PD bandwidth per joint, from the mass matrix's diagonal
    # the channel (pipeline.delay.network): the ends' clocks, the variable regime's shape, the trace regime
    clock_offset_s: float = 0.03
    clock_drift_ppm: float = 50.0
    variable_mean_s: float = 0.11
    variable_sigma_s: float = 0.01
    variable_correlation_s: float = 0.7
    trace: str | None = None  # the trace regime: which real trace (e.g. "036") ...
    trace_start_s: float = 0.0  # ... from where in it
    trace_dir: str = "../shared/data/real/network_rtt"
    zero_delay: bool = False  # no network at all (no delay, no loss): the floor a compensator aims at
    operator: OperatorSettings | None = None  # None: teleop-sim's recording operator
    # the `jump` regime (the seed's stability test): one-way delay jump_s[0] each way until jump_at_s, then
    # jump_s[1]; built here, not in pipeline.delay.network, because only the stability trial uses it
    jump_at_s: float = 1.5
    jump_s: tuple[float, float] = (0.01, 0.3)

    def shape(self) -> network.RegimeShape:
        return network.RegimeShape(
            variable_mean_s=self.variable_mean_s,
            variable_sigma_s=self.variable_sigma_s,
            variable_correlation_s=self.variable_correlation_s,
        )


CONTOUR_RADIUS_M = 0.16
CONTOUR_SPEED_M_S = 0.5
CONTOUR_START_S = 0.5


def contour_arc_m(t: np.ndarray) -> np.ndarray:
    """Distance along the contour: 0 until the approach ends, then 0.5 m/s after a 0.2 s speed ramp."""
    moving = np.clip(t - CONTOUR_START_S, 0, None)
    ramp = 0.2
    return CONTOUR_SPEED_M_S * np.where(moving < ramp, moving**2 / (2 * ramp), moving - ramp / 2)


def task_path(
    task: str, duration_s: float, rate_hz: float, start_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Desired flange positions (n, 3) and wrist angle offsets (n,) at rate_hz."""
    t = np.arange(round(duration_s * rate_hz) + 1) / rate_hz
    ramp = np.clip(t / 0.5, 0, 1) ** 2 * (3 - 2 * np.clip(t / 0.5, 0, 1))
    path = np.repeat(start_m[None, :], len(t), axis=0)
    turn = np.zeros(len(t))
    if task in ("hold", "contour"):
        push = DESIRED_FORCE_N / iiwa.WALL.stiffness_n_per_m
        surface_x = iiwa.WALL.point_m[0]
        path[:, 0] = start_m[0] + (surface_x + push - start_m[0]) * ramp
        if task == "contour":
            # circles of 0.16 m radius on the wall at 0.5 m/s along the arc, after the approach: 3 m in 6 s
            arc = contour_arc_m(t)
            angle = arc / CONTOUR_RADIUS_M
            path[:, 1] = start_m[1] + CONTOUR_RADIUS_M * np.sin(angle)
            path[:, 2] = start_m[2] + CONTOUR_RADIUS_M * (1 - np.cos(angle))
    elif task == "press_turn":
        push = DESIRED_FORCE_N / iiwa.BLOCK.stiffness_n_per_m
        surface_z = iiwa.BLOCK.point_m[2]
        path[:, 2] = start_m[2] + (surface_z - push - start_m[2]) * ramp
        turn = np.deg2rad(60) * np.clip((t - 0.8) / max(duration_s - 1.2, 1e-6), 0, 1)
    else:
        raise ValueError(f"unknown task {task!r}; use one of {TASKS}")
    return path, turn


def start_position(task: str) -> np.ndarray:
    return np.array([0.55, 0.0, 0.55]) if task in ("hold", "contour") else np.array([0.5, 0.0, 0.40])


RECORDING_GAIN_M_PER_NS = 3e-4  # teleop-sim's operator: stable with a 600 ms round trip, and slow
DEPTH_LIMIT_M = 0.05  # the operator never pushes the target more than 5 cm past the path


def contact_stiffness_n_per_m(
    robot: iiwa.Iiwa, q: np.ndarray, kp: np.ndarray, contact: iiwa.Contact
) -> float:
    """The stiffness from the operator's commanded depth to the pressing force: the surface in series with
    the robot's position loop seen at the flange along the normal, 1 / (1/k_s + nᵀ J K_p⁻¹ Jᵀ n) (joint
    stiffness K_p mapped through the position Jacobian J; the feedforward does not know the contact)."""
    jac = robot.jacobian(q)[:3]
    normal = np.asarray(contact.normal)
    robot_compliance = float(normal @ jac @ np.diag(1.0 / kp) @ jac.T @ normal)
    return 1.0 / (1.0 / contact.stiffness_n_per_m + robot_compliance)


def operator_gain(
    stiffness_n_per_m: float, bandwidth_rad_s: float, phase_margin_rad: float, dead_time_s: float
) -> tuple[float, float]:
    """The operator's integral gain (m/(N·s)) and the loop's crossover (rad/s) for a given zero-delay margin.

    The operator's force loop at zero delay, from the force error it perceives to the force it causes:

        L(s) = K_i/s · ω_h/(s + ω_h) · k_c · e^(−s·T0)

    integral action K_i (depth per newton-second), its own output bandwidth ω_h, the contact stiffness k_c
    (`contact_stiffness_n_per_m`; the contact mode of the position loop rings well above the crossover and
    is left out), and the loop's dead time T0 without a network (one control period: the force is rendered
    the tick after it is measured). Its phase at the crossover ω_c is −π/2 − atan(ω_c/ω_h) − ω_c·T0, so a
    phase margin φ_m requires

        atan(ω_c/ω_h) + ω_c·T0 = π/2 − φ_m,

    whose left side rises monotonically in ω_c: one root, found by bisection (scipy's brentq). The gain
    makes |L(jω_c)| = 1: K_i = ω_c·sqrt(1 + (ω_c/ω_h)²)/k_c. A round-trip delay d then removes ω_c·d of
    margin: the loop is worse than the floor at every delay and loses stability at d = φ_m/ω_c (the
    argument a Smith predictor removes)."""
    if not 0 < phase_margin_rad < np.pi / 2:
        raise ValueError(f"the phase margin must lie in (0, 90°), got {np.rad2deg(phase_margin_rad):.1f}°")

    def excess(w: float) -> float:
        return np.arctan(w / bandwidth_rad_s) + w * dead_time_s - (np.pi / 2 - phase_margin_rad)

    crossover = brentq(excess, 1e-9, 1e6)
    gain = crossover * np.sqrt(1 + (crossover / bandwidth_rad_s) ** 2) / stiffness_n_per_m
    return float(gain), float(crossover)


class Operator:
    """The scripted operator. It follows the task's path and, like a person, closes the force loop through
    the force it is rendered: it pushes the target further into the surface by an integral of the force
    error it perceives. Joint targets come from inverse kinematics of the nominal robot, online,
    warm-started from the previous target.

    gain_m_per_ns: the integral gain; bandwidth_rad_s: a first-order low-pass on the commanded depth (the
    operator's own bandwidth; None for none, teleop-sim's recording operator)."""

    def __init__(
        self,
        robot: iiwa.Iiwa,
        task: str,
        duration_s: float,
        contact: iiwa.Contact,
        gain_m_per_ns: float = RECORDING_GAIN_M_PER_NS,
        bandwidth_rad_s: float | None = None,
    ):
        self.robot, self.contact = robot, contact
        self.normal = np.asarray(contact.normal, dtype=float)
        self._normal_xyz = tuple(self.normal.tolist())
        self.path, self.turn = task_path(task, duration_s, CONTROL_HZ, start_position(task))
        self._turn_rad = self.turn.tolist()  # Python floats: the same values, cheaper scalar arithmetic
        self._path_xyz = self.path.tolist()  # the path's rows as floats, for the target's arithmetic
        # the command's scalar divisors and clip bounds as 7-vectors of the same values (an array operand
        # skips numpy's conversion of a Python float; the quotients and the clip are the same)
        dt = 1.0 / CONTROL_HZ
        self._dt_joints = np.full(iiwa.N_JOINTS, dt)
        self._dt2_joints = np.full(iiwa.N_JOINTS, dt**2)
        self._qdd_low, self._qdd_high = np.full(iiwa.N_JOINTS, -50.0), np.full(iiwa.N_JOINTS, 50.0)
        self.q = robot.inverse_kinematics(self.path[0], Q_HOME, iterations=300)
        self.history = [self.q.copy(), self.q.copy(), self.q.copy()]
        self.integral_m = 0.0  # the integral of the perceived force error, times the gain
        self.depth_m = 0.0  # the depth commanded, after the operator's low-pass
        self.set_loop(gain_m_per_ns, bandwidth_rad_s)

    def set_loop(self, gain_m_per_ns: float, bandwidth_rad_s: float | None) -> None:
        self.gain_m_per_ns = gain_m_per_ns
        # backward-Euler step of the low-pass (unconditionally stable): y += a·(u − y), a = ω·dt/(1 + ω·dt)
        dt = 1.0 / CONTROL_HZ
        self.smoothing = (
            None if bandwidth_rad_s is None else bandwidth_rad_s * dt / (1 + bandwidth_rad_s * dt)
        )

    def command(self, k: int, perceived_force: np.ndarray, in_contact_phase: bool) -> np.ndarray:
        k = min(k, len(self.path) - 1)
        normal = self.normal
        if in_contact_phase:
            # the surface pushes the flange along its normal: that component is the pressing force
            error = DESIRED_FORCE_N - float(np.asarray(perceived_force).dot(normal))  # np.dot's product
            wanted = self.integral_m + self.gain_m_per_ns * error / CONTROL_HZ
            self.integral_m = min(max(wanted, -DEPTH_LIMIT_M), DEPTH_LIMIT_M)  # np.clip on a float
            if self.smoothing is None:
                self.depth_m = self.integral_m
            else:
                self.depth_m += self.smoothing * (self.integral_m - self.depth_m)
        # path[k] − depth·n, component by component in floats (the same products and differences)
        depth = self.depth_m
        px, py, pz = self._path_xyz[k]
        nx, ny, nz = self._normal_xyz
        target = np.array([px - depth * nx, py - depth * ny, pz - depth * nz])
        h = self.history
        q = self.robot.inverse_kinematics(target, h[2], iterations=4)
        turn = self._turn_rad
        h = self.history = [h[1], h[2], q]
        dt = 1.0 / CONTROL_HZ
        qd = (q - h[1]) / self._dt_joints
        # 2·h₁ as h₁ + h₁ (doubling is exact either way), the divisions by vectors of dt and dt²
        qdd = (q - (h[1] + h[1]) + h[0]) / self._dt2_joints
        if k > 0:
            qd[6] += (turn[k] - turn[k - 1]) / dt
        # np.clip's definition; the wrist's turn added to the command's copy of q (q itself stays the IK's)
        command = np.concatenate([q, qd, np.minimum(np.maximum(qdd, self._qdd_low), self._qdd_high)])
        command[6] += turn[k]
        return command

    def plan(self) -> np.ndarray:
        """Joint targets of the path without force feedback (the nominal trajectory for the joint error)."""
        rows, q = [], self.q.copy()
        for k in range(len(self.path)):
            q = self.robot.inverse_kinematics(self.path[k], q, iterations=4)
            target = q.copy()
            target[6] += self.turn[k]
            rows.append(target)
        return np.array(rows)


@functools.lru_cache(maxsize=16)
def nominal_plan(task: str, duration_s: float) -> np.ndarray:
    """`Operator.plan` of the nominal robot for a task and an episode length: the joint targets the joint
    error is measured against. It depends on nothing else (the nominal iiwa, the task's path, the IK from
    Q_HOME; no randomisation, no seed), so a process computes it once per (task, length) and every episode
    reads the same array (read-only), the same numbers a fresh plan gives: the plan is most of an episode's
    reset (3,301 IK solves for teleop-sim's 6.6 s)."""
    contact = iiwa.BLOCK if task == "press_turn" else iiwa.WALL
    plan = Operator(iiwa.Iiwa(None, 0.0, None), task, duration_s, contact).plan()
    plan.setflags(write=False)
    return plan


class SafetyGate:
    """The safety gate on the learned correction: c(t) = clip(c(t-1) + Δτ(t), -limit, +limit) per joint.
    Every joint-step whose sum lay beyond the limit is a clip; `clips` counts them per joint and
    `clipped_nm` sums the torque removed, so a report can say how often the gate acted."""

    def __init__(self, limit_nm: float = SAFETY_GATE_NM, n_joints: int = iiwa.N_JOINTS):
        if not limit_nm > 0:
            raise ValueError(f"the safety gate's limit must be > 0 N·m, got {limit_nm}")
        self.limit_nm = float(limit_nm)
        self.correction_nm = np.zeros(n_joints)
        self.clips = np.zeros(n_joints, dtype=int)
        self.clipped_nm = 0.0
        self.steps = 0

    def apply(self, increment_nm: np.ndarray) -> np.ndarray:
        wanted = self.correction_nm + np.asarray(increment_nm, dtype=float)
        passed = np.minimum(np.maximum(wanted, -self.limit_nm), self.limit_nm)  # np.clip's definition
        over = passed != wanted
        self.clips += over
        self.clipped_nm += float(np.add.reduce(np.abs(wanted - passed)))  # np.sum's reduction
        self.steps += 1
        self.correction_nm = passed
        return passed.copy()


def shift_command(command: np.ndarray, shift_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The command (q, q̇, q̈) moved forward by shift_s along its own second-order Taylor expansion: where the
    operator's target is now if the packet is shift_s old (the seed's delay-shifted desired trajectory)."""
    command = np.asarray(command, dtype=float)
    n = len(command) // 3
    q, qd, qdd = command[:n], command[n : 2 * n], command[2 * n :]  # np.split's views, without its dispatch
    if shift_s == 0.0:
        return q, qd, qdd
    return q + qd * shift_s + 0.5 * qdd * shift_s**2, qd + qdd * shift_s, qdd


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


def _any_beyond(vector: np.ndarray, limit: float) -> bool:
    """any(|x| > limit) over the vector's entries (NaN entries compare False, as in numpy)."""
    return any(abs(x) > limit for x in vector.tolist())


class Teleop:
    """One episode of the world, advanced one control period (2 ms) at a time."""

    def __init__(
        self,
        config: TeleopConfig,
        rng: np.random.Generator,
        estimator: baselines.OnlineEstimator | None = None,
    ):
        if config.task not in TASKS:
            raise ValueError(f"unknown task {config.task!r}; use one of {TASKS}")
        self.config = config
        contact = iiwa.BLOCK if config.task == "press_turn" else iiwa.WALL
        self.robot = iiwa.Iiwa(rng, config.randomise, contact)
        self.nominal = iiwa.Iiwa(None, 0.0, None)  # the controller's model: the nominal robot
        self.operator = Operator(self.nominal, config.task, config.duration_s, contact)
        self.nominal_q = nominal_plan(config.task, config.duration_s)
        dt = 1.0 / CONTROL_HZ
        self.forward_delay, self.backward_delay = self._delays(config, rng, dt)
        n_all = len(self.forward_delay)
        lost_forward = rng.random(n_all) < config.loss
        lost_backward = rng.random(n_all) < config.loss
        if config.zero_delay:  # everything was still drawn, so the rest of the rng stream is the same
            self.forward_delay, self.backward_delay = 0 * self.forward_delay, 0 * self.backward_delay
            lost_forward, lost_backward = np.zeros_like(lost_forward), np.zeros_like(lost_backward)
        # the two ends' clocks: neither knows the other's offset or drift
        self.station_clock = network.Clock.draw(rng, config.clock_offset_s, config.clock_drift_ppm)
        self.robot_clock = network.Clock.draw(rng, config.clock_offset_s, config.clock_drift_ppm)
        self.to_robot = network.Channel(self.forward_delay, dt, config.loss, rng, lost=lost_forward)
        self.to_operator = network.Channel(self.backward_delay, dt, config.loss, rng, lost=lost_backward)
        # what the operator station sees of the link, tick by tick (the same delays and losses as the
        # channels that carry the payloads; the send schedule does not depend on the robot)
        self.station = link.simulate(
            self.forward_delay,
            self.backward_delay,
            dt,
            self.station_clock,
            self.robot_clock,
            lost_forward,
            lost_backward,
            self.steps + 1,
        )
        # the station's columns as Python lists once: a tick's view is then six list reads, the same values
        # `StationTick.from_log` takes from the arrays (float64 → float, bool, int64 → int)
        observed = self.station.observed()
        self._station_rows = list(
            zip(
                *(
                    observed[f].tolist()
                    for f in ("rtt_s", "new", "age_s", "fwd_apparent_s", "bwd_apparent_s", "echo_seq")
                ),
                strict=True,
            )
        )
        self.estimator = estimator
        if estimator is not None:
            estimator.reset()
        self.robot.q = self.operator.q.copy()
        self.robot.qd = np.zeros(iiwa.N_JOINTS)
        diag = np.diag(self.nominal.mass_matrix(self.robot.q))
        w = config.natural_frequency_rad_s
        self.kp, self.kd = diag * w * w, diag * 2 * w
        self.operator_crossover_rad_s: float | None = None
        if config.operator is not None:
            # the operator's gain from the zero-delay loop's margin, on the nominal model it knows
            stiffness = contact_stiffness_n_per_m(self.nominal, self.operator.q, self.kp, contact)
            bandwidth = 2 * np.pi * config.operator.bandwidth_hz
            gain, self.operator_crossover_rad_s = operator_gain(
                stiffness, bandwidth, np.deg2rad(config.operator.phase_margin_deg), dt
            )
            self.operator.set_loop(gain, bandwidth)
        self.k = 0
        self.command = np.concatenate([self.operator.q, np.zeros(14)])
        # the feedforward of commands as they were sent, by send tick, when an operator-side model computed it
        # already (`sent_feedforward`): the robot reuses it when that command arrives unshifted (rnea is a
        # function of the command alone, and pinocchio returns a fresh array); ticks before the robot's
        # command are dropped, since the robot only ever moves to newer commands
        self._sent_feedforward: dict[int, np.ndarray] = {}
        self._oldest_sent_feedforward = 0
        self.last_correction = np.zeros(iiwa.N_JOINTS)
        self.applied = np.zeros(iiwa.N_JOINTS)
        self.station_tick: baselines.StationTick | None = None
        self.observed_delay = 0.0  # the newest round-trip sample (s), 0 until the first reply
        self.packet_age = 0.0  # now − send stamp of the newest echoed command, station clock (s)
        self.delay_estimate_s = 0.0  # the estimator's round trip (s), else the newest sample
        self.feedback_force = np.zeros(3)
        self.perceived_force = np.zeros(3)  # what the operator reacts to: the feedback, or a predictor's
        self.smith = None  # an operator-side predictor with perceive(sent, feedback) (pipeline.rl.smith)
        # a passivity scheme over the channel (pipeline.rl.passivity): robot_command(q, q̇, tick) at the robot,
        # render(sent, force, tick) at the operator, each told the send tick of the packet it holds
        self.passivity = None
        self.command_tick = -1  # the send tick of the command the robot holds (-1: none yet)
        self.feedback_tick = -1  # the send tick of the reply the operator holds
        self.target = self.command[:7].copy()  # the joint target the robot tracked in the last step
        self.energy_nm2s = 0.0  # ∫|τ|² dt of the applied joint torques
        self.saturated = False  # a torque limit cut the commanded torque

    @staticmethod
    def _delays(config: TeleopConfig, rng: np.random.Generator, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if config.regime == "jump":
            n_all = round((config.duration_s + 2.0) / dt) + 1
            one_way = np.where(np.arange(n_all) * dt < config.jump_at_s, *config.jump_s)
            # the draws a synthetic regime would make are not needed: loss masks come next from the same rng
            return one_way, one_way.copy()
        if config.regime == "trace":
            if config.trace is None:
                raise ValueError("the trace regime needs TeleopConfig.trace (e.g. '036')")
            trace = rtt_traces.load(config.trace_dir, config.trace)
            one_way = episodes.trace_delays(trace, config.trace_start_s, config.duration_s + 1.0, dt)
            return one_way, one_way.copy()
        n_all = round((config.duration_s + 2.0) / dt) + 1
        forward, backward, _ = episodes.synthetic_delays(config.regime, n_all, dt, rng, config.shape())
        return forward, backward

    @property
    def time_s(self) -> float:
        return self.k / CONTROL_HZ

    @property
    def steps(self) -> int:
        return round(self.config.duration_s * CONTROL_HZ)

    def desired_force(self) -> np.ndarray:
        normal = self.operator.normal  # the robot's surface (the operator is told the same one)
        return DESIRED_FORCE_N * normal if self.time_s > 0.6 else np.zeros(3)  # force on the flange

    def _observe_link(self) -> None:
        """The station's view after this tick's replies: the newest round-trip sample, the echoed command's
        age, and the estimator's round trip (all station-computable; `pipeline.delay.link`)."""
        rows = self._station_rows
        tick = baselines.StationTick(*rows[min(self.k, len(rows) - 1)])
        self.station_tick = tick
        if not math.isnan(tick.rtt_s):  # a float: math's test, not numpy's dispatch
            self.observed_delay = tick.rtt_s
            self.packet_age = tick.age_s
        estimate = self.estimator.update(tick) if self.estimator is not None else tick.rtt_s
        if not math.isnan(estimate):
            self.delay_estimate_s = float(estimate)

    def control_torque(
        self,
        robot: iiwa.Iiwa,
        q_cmd: np.ndarray,
        qd_cmd: np.ndarray,
        qdd_cmd: np.ndarray,
        feedforward_nm: np.ndarray | None = None,
    ) -> np.ndarray:
        """The robot's controller: rnea feedforward of the nominal model on the target, plus PD.
        feedforward_nm: that rnea term when the caller has it already: it depends on the command alone, so
        the physics steps of one control period share it (`feedforward`)."""
        if feedforward_nm is None:
            feedforward_nm = self.feedforward(q_cmd, qd_cmd, qdd_cmd)
        return feedforward_nm + self.kp * (q_cmd - robot.q) + self.kd * (qd_cmd - robot.qd)

    def feedforward(self, q_cmd: np.ndarray, qd_cmd: np.ndarray, qdd_cmd: np.ndarray) -> np.ndarray:
        """The nominal model's inverse dynamics (rnea) on the target: the controller's feedforward torque."""
        return self.nominal.inverse_dynamics(q_cmd, qd_cmd, qdd_cmd)

    def sent_feedforward(self, q_cmd: np.ndarray, qd_cmd: np.ndarray, qdd_cmd: np.ndarray) -> np.ndarray:
        """`feedforward` of the command sent this period (its three parts, unshifted), kept by its send tick
        so that the robot's controller reads it when the command arrives instead of computing it again."""
        feedforward = self.nominal.inverse_dynamics(q_cmd, qd_cmd, qdd_cmd)
        self._sent_feedforward[self.k] = feedforward
        return feedforward

    def step(
        self, correction_nm: np.ndarray, shift_s: float = 0.0, robot_torque_nm: np.ndarray | None = None
    ) -> dict:
        """One control period. correction_nm: the (already gated) learned torque correction, within the gate's
        limit; shift_s: move the newest command forward by this much (a delay estimate), 0 for none;
        robot_torque_nm: a robot-side controller's torque (a force loop), also within the gate's limit."""
        correction = np.asarray(correction_nm, dtype=float)
        # the checks below test `any(|x| > a)` on the vectors' Python floats (a NaN entry fails its own
        # comparison and hides nothing), without a ufunc reduction's call on 3- and 7-vectors
        limit = SAFETY_GATE_NM + 1e-12
        if _any_beyond(correction, limit):
            raise ValueError(f"correction {correction} N·m is beyond the ±{SAFETY_GATE_NM} N·m gate")
        if robot_torque_nm is not None:
            robot_torque_nm = np.asarray(robot_torque_nm, dtype=float)
            if _any_beyond(robot_torque_nm, limit):
                raise ValueError(
                    f"robot-side torque {robot_torque_nm} N·m is beyond the ±{SAFETY_GATE_NM} N·m gate"
                )
            added = correction + robot_torque_nm
        else:
            added = correction
        t = self.k / CONTROL_HZ  # self.time_s
        sent = self.operator.command(self.k, self.perceived_force, t > 0.6)
        self.sent = sent
        self.to_robot.send(t, sent)
        packet = self.to_robot.receive(t)
        if packet is not None:
            self.command = packet.payload
            self.command_tick = round(packet.send_s * CONTROL_HZ)
        q_cmd, qd_cmd, qdd_cmd = shift_command(self.command, shift_s)
        if self.passivity is not None:
            q_cmd, qd_cmd = self.passivity.robot_command(q_cmd, qd_cmd, self.command_tick)
        self.target = q_cmd
        robot = self.robot
        dt_physics = 1.0 / PHYSICS_HZ
        # the command's feedforward, the same every physics step: the one an operator-side model computed for
        # this command when it was sent (the same rnea of the same three parts), else computed here
        feedforward = None
        kept = self._sent_feedforward
        if kept:
            command_tick = self.command_tick
            while self._oldest_sent_feedforward < command_tick:
                kept.pop(self._oldest_sent_feedforward, None)
                self._oldest_sent_feedforward += 1
            if shift_s == 0.0 and self.passivity is None:
                feedforward = kept.get(command_tick)
        if feedforward is None:
            feedforward = self.feedforward(q_cmd, qd_cmd, qdd_cmd)
        kp, kd = self.kp, self.kd
        for _ in range(PHYSICS_HZ // CONTROL_HZ):
            # `control_torque` inline: the same sums in the same order
            tau = feedforward + kp * (q_cmd - robot.q) + kd * (qd_cmd - robot.qd) + added
            applied = robot.step(tau)
            self.applied = applied
            self.energy_nm2s += dt_physics * float(applied.dot(applied))  # `@` of two vectors is this dot
            # a limit cut a torque: the lists differ where the arrays do (NaN != NaN in both)
            self.saturated = self.saturated or applied.tolist() != tau.tolist()
        # the force as is: `Iiwa.step` assigns a new array each step, never writes into the one sent
        self.to_operator.send(t, robot.force_world)
        back = self.to_operator.receive(t)
        if back is not None:
            self.feedback_force = back.payload
            self.feedback_tick = round(back.send_s * CONTROL_HZ)
        self._observe_link()  # before the predictor: it aligns by the echo of the reply that just arrived
        if self.smith is None:
            self.perceived_force = self.feedback_force
        else:
            self.perceived_force = self.smith.perceive(sent, self.feedback_force)
        if self.passivity is not None:
            self.perceived_force = self.passivity.render(sent, self.perceived_force, self.feedback_tick)
        self.last_correction = correction
        self.k += 1
        q_des = self.nominal_q[min(self.k, len(self.nominal_q) - 1)]
        force = robot.force_world
        # desired_force() with the time read once
        force_error = force - (
            DESIRED_FORCE_N * self.operator.normal if self.k / CONTROL_HZ > 0.6 else _ZERO3
        )
        render_error = self.perceived_force - force  # f̂ − f: the seed's E_f
        joint_error = robot.q - q_des
        c = self.config
        # `x @ x` of two vectors is x.dot(x), the same product, without matmul's gufunc dispatch
        cost = (
            c.force_weight * float(render_error.dot(render_error))
            + c.joint_weight * float(np.add.reduce(joint_error**2))  # np.sum's reduction
            + c.torque_weight * float(correction.dot(correction))
        )
        # the norms as np.linalg.norm computes a real vector's (sqrt of x·x), without its dispatch
        return {
            "cost": cost,
            "render_error_n": math.sqrt(render_error.dot(render_error)),
            "force_error_n": math.sqrt(force_error.dot(force_error)),
            "joint_error_rad": math.sqrt(joint_error.dot(joint_error)),
            "true_delay_s": self.to_robot.delay_at(t),
            "unstable": bool(
                not all(map(math.isfinite, robot.q.tolist()))
                or _any_beyond(robot.qd, 10.0)
                or math.sqrt(force.dot(force)) > 500.0
            ),
        }


class TeleopEnv(gym.Env):
    """Gymnasium environment of the seed's tasks, one control period a step. Action: a per-joint increment of
    the torque correction from {-0.5, -0.25, 0, 0.25, 0.5} N·m (MultiDiscrete), through the ±2 N·m safety
    gate (`SafetyGate`); the DQN trains in `pipeline.rl.env.FinetuneEnv` over the same world. Observation: q, q̇, contact force, the delay estimate
    (the round trip of the command sent now, s, from `estimator` if given, else the newest round-trip
    sample the station has; no synchronised clocks assumed) and the last corrections. Reward: the seed's
    negative cost (rendered-force error² + λ1 joint error² + λ2 correction²)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self, config: TeleopConfig | None = None, estimator: baselines.OnlineEstimator | None = None
    ):
        super().__init__()
        self.config = config or TeleopConfig()
        self.estimator = estimator
        self.action_space = gym.spaces.MultiDiscrete([len(TORQUE_LEVELS_NM)] * iiwa.N_JOINTS)
        high = np.full(7 + 7 + 3 + 1 + 7, np.inf, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.world: Teleop | None = None

    def _observation(self) -> np.ndarray:
        w = self.world
        return np.concatenate(
            [w.robot.q, w.robot.qd, w.robot.force_world, [w.delay_estimate_s], w.last_correction]
        ).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.world = Teleop(self.config, self.np_random, self.estimator)
        self.gate = SafetyGate()
        return self._observation(), {"true_delay_s": float(self.world.forward_delay[0])}

    def step(self, action):
        correction = self.gate.apply(TORQUE_LEVELS_NM[np.asarray(action, dtype=int)])
        info = self.world.step(correction)
        info["gate_clips"] = int(self.gate.clips.sum())
        terminated = info["unstable"]
        truncated = self.world.k >= self.world.steps
        return self._observation(), -info["cost"], terminated, truncated, info
