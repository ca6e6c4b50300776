"""The environment the policy trains and every controller is evaluated in: `Teleop`'s world under the
benchmark operator (`teleop.OperatorSettings`), the station's delay estimate from the delay estimator (never
the channel's truth, except for the labelled oracle), the controllers of the comparison, the safety gate,
and decisions at the delay estimator's rate (every `action_every` control periods; the learned correction is
an increment applied once per decision and held, through the gate).

Controllers (`CONTROLLERS`), all on the same world for a seed:
- ``floor``: no compensation without a network (no delay, no loss): the bound a compensator aims at;
- ``no_comp``: rnea feedforward + PD on the newest command as it arrives, the feedback rendered as it comes;
- ``smith``: a Smith predictor at the operator on the delay estimator's round trip (the seed's baseline);
- ``smith_oracle``: the same on the channel's true round trip (an upper bound, not deployable);
- ``smith_echo``: the Smith predictor aligned by the echoed command (`pipeline.rl.smith`);
- ``shifted_ff``: the command moved forward by half the estimated round trip (the seed's feedforward);
- ``force_loop``: a robot-side force loop (`ForceLoop`) through the ±2 N·m gate;
- ``smith_echo_force``: both: the echo-aligned predictor at the operator and the force loop at the robot;
- ``smith_exact_model``: the echo-aligned predictor running the trial's true (randomised) robot as its
  model: not deployable, a diagnostic: what is left of smith_echo's E_f when the model is exact is the
  share no robot-side correction that makes the robot behave like its model could remove;
- ``passivity``: the time-domain passivity approach over the channel (`pipeline.rl.passivity`), the
  delayed force rendered through its operator-end controller, the command through its robot-end one;
- ``flexid``: the learned residual (the DQN's gated increments) over a base controller (`FinetuneEnv.base`).
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import ClassVar

import gymnasium as gym
import numpy as np

from pipeline.rl.estimator import OnlineEstimator
from pipeline.rl.passivity import TimeDomainPassivity
from pipeline.rl.smith import SmithPredictor
from pipeline.sim import iiwa, teleop


@dataclass(frozen=True)
class Scheme:
    """What a controller does: the Smith alignment at the operator (None: none), the shifted command, the
    robot-side force loop, the passivity scheme over the channel, and whether it runs without a network."""

    smith: str | None = None
    exact_model: bool = False  # the predictor runs the trial's true robot (a diagnostic, not deployable)
    shift: bool = False
    force_loop: bool = False
    passivity: bool = False
    zero_delay: bool = False

    @property
    def uses_estimate(self) -> bool:
        return self.smith == "estimate" or self.shift


SCHEMES = {
    "floor": Scheme(zero_delay=True),
    "no_comp": Scheme(),
    "smith": Scheme(smith="estimate"),
    "smith_oracle": Scheme(smith="oracle"),
    "smith_echo": Scheme(smith="echo"),
    "shifted_ff": Scheme(shift=True),
    "force_loop": Scheme(force_loop=True),
    "smith_echo_force": Scheme(smith="echo", force_loop=True),
    "smith_exact_model": Scheme(smith="echo", exact_model=True),
    "passivity": Scheme(passivity=True),
}
CLASSICAL = tuple(SCHEMES)
# the controllers a best classical controller is chosen among: deployable ones with a network
DEPLOYABLE = ("no_comp", "smith", "smith_echo", "shifted_ff", "force_loop", "smith_echo_force", "passivity")
CONTROLLERS = (*CLASSICAL, "flexid")
OBS_DIM = 7 + 7 + 7 + 3 + 1 + 7 + 3
BOUND_WINDOW_S = 0.5  # the delay bound in the observation: the largest round trip seen in this window
BOUND_WINDOW_TICKS = round(BOUND_WINDOW_S * teleop.CONTROL_HZ)
REWARD_FLOOR = (
    -100.0
)  # a diverging step costs 1e6 and more; clipped so one blow-up does not swamp the TD loss


@dataclass(frozen=True)
class ForceGains:
    """The robot-side force loop's gains: proportional (N per N of force error) and integral (1/s)."""

    proportional: float = 0.0
    integral_per_s: float = 0.0


NO_FORCE_GAINS = ForceGains()


class ForceLoop:
    """A force loop at the robot, which measures its own contact force without delay: the pressing-force
    error e = F_d − n·f (F_d the task's desired force once it applies) drives a wrench −n·(k_p·e + k_i·∫e)
    on the flange, mapped to joints through the nominal model's position Jacobian (τ = Jᵀw), updated once
    per decision (100 Hz) and clipped to the safety gate per joint. The integral stops while the gate clips
    (conditional integration, the usual anti-windup)."""

    def __init__(self, gains: ForceGains, gate_nm: float, period_s: float):
        self.gains, self.gate_nm, self.period_s = gains, gate_nm, period_s
        self.integral_ns = 0.0
        self.torque_nm = np.zeros(iiwa.N_JOINTS)

    def update(self, world: teleop.Teleop) -> np.ndarray:
        normal = np.asarray(world.robot.contact.normal)
        desired = float(np.dot(world.desired_force(), normal))
        if desired == 0.0:
            self.torque_nm = np.zeros(iiwa.N_JOINTS)
            return self.torque_nm
        error = desired - float(np.dot(world.robot.force_world, normal))
        integral = self.integral_ns + error * self.period_s
        push = self.gains.proportional * error + self.gains.integral_per_s * integral
        wanted = world.nominal.jacobian(world.robot.q)[:3].T @ (-normal * push)
        self.torque_nm = np.clip(wanted, -self.gate_nm, self.gate_nm)
        if np.array_equal(self.torque_nm, wanted):
            self.integral_ns = integral
        return self.torque_nm


class FinetuneEnv(gym.Env):
    """Observation (float64, each part scaled to order one): q, q̇, 10·(target − q), 0.1·(contact force −
    desired force), 10·round-trip estimate (s), correction / gate, and what the base controllers do not
    use: 10·the echo's age (s, how old the newest echoed command is at the station), 10·a delay bound (the
    largest round trip the station saw in the last `BOUND_WINDOW_S`), and 0.1·the rendering error the robot
    can know, n·(f̂ − f): the force the operator was rendered when the command the robot holds was sent
    (it rides with the command) against the pressing force now. Action: per joint, the index of the increment
    in `levels_nm` (used by ``flexid`` only; the others hold). Reward: −reward_scale × the seed's cost
    (rendered-force error² + λ1 joint error² + λ2 correction²) averaged over the decision's control periods.

    base: the classical controller ``flexid`` corrects; operator: the benchmark operator; force_gains: the
    force loop's gains; passivity_ports: which ends the passivity scheme controls (`passivity.PORTS`);
    residual: False runs ``flexid`` with its correction held at zero (its base exactly), for regimes where
    the correction was not kept."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        config: teleop.TeleopConfig,
        estimator: OnlineEstimator,
        controller: str = "flexid",
        action_every: int = 5,
        levels_nm: np.ndarray | list[float] = teleop.TORQUE_LEVELS_NM,
        gate_nm: float = teleop.SAFETY_GATE_NM,
        reward_scale: float = 1.0,
        record: bool = False,
        base: str = "smith_echo",
        force_gains: ForceGains = NO_FORCE_GAINS,
        residual: bool = True,
        passivity_ports: str = "both",
    ):
        super().__init__()
        if controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; use one of {CONTROLLERS}")
        if base not in DEPLOYABLE:
            raise ValueError(f"flexid's base must be one of {DEPLOYABLE}, got {base!r}")
        if action_every < 1:
            raise ValueError(f"action_every must be >= 1, got {action_every}")
        self.config, self.estimator, self.controller = config, estimator, controller
        self.scheme = SCHEMES[base if controller == "flexid" else controller]
        self.learned = controller == "flexid" and residual
        self.action_every, self.gate_nm, self.reward_scale = action_every, gate_nm, reward_scale
        self.force_gains, self.passivity_ports = force_gains, passivity_ports
        self.levels_nm = np.asarray(levels_nm, dtype=float)
        self.zero_action = int(np.flatnonzero(self.levels_nm == 0.0)[0])
        self.record = record
        self.action_space = gym.spaces.MultiDiscrete([len(self.levels_nm)] * iiwa.N_JOINTS)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), dtype=np.float64)
        self.world: teleop.Teleop | None = None

    # ---------------------------------------------------------------------------------------------- gym
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """options: ``task``, ``regime``, ``randomise``, ``trace`` and ``trace_start_s`` override the config
        for this episode; ``rng`` (a numpy Generator) replaces the seeded one, so callers can use their own
        seed sequences."""
        super().reset(seed=seed)
        options = options or {}
        config = replace(
            self.config,
            task=options.get("task", self.config.task),
            regime=options.get("regime", self.config.regime),
            randomise=options.get("randomise", self.config.randomise),
            trace=options.get("trace", self.config.trace),
            trace_start_s=options.get("trace_start_s", self.config.trace_start_s),
            zero_delay=self.scheme.zero_delay,
        )
        rng = options.get("rng", self.np_random)
        # the robot is the world's first draw: a copy of the generator draws the same one again
        twin = copy.deepcopy(rng) if self.scheme.exact_model else None
        # only the controllers that use an estimate run the estimator (the GRU is a fair share of a period);
        # flexid's observation holds the estimate, so it always runs it
        runs_estimator = self.scheme.uses_estimate or self.controller == "flexid"
        self.world = teleop.Teleop(config, rng, self.estimator if runs_estimator else None)
        if self.scheme.smith is not None:
            model = iiwa.Iiwa(twin, config.randomise, self.world.robot.contact) if twin is not None else None
            self.world.smith = SmithPredictor(self.world, model=model, alignment=self.scheme.smith)
        if self.scheme.passivity:
            self.world.passivity = TimeDomainPassivity(self.world, self.passivity_ports)
        self.force_loop = (
            ForceLoop(self.force_gains, self.gate_nm, self.action_every / teleop.CONTROL_HZ)
            if self.scheme.force_loop
            else None
        )
        self.gate = teleop.SafetyGate(self.gate_nm)
        self.estimate_s = 0.0
        self.round_trips_s: list[float] = []  # the station's newest round-trip sample, per tick
        # the window's maximum kept as it slides (a deque of (tick, sample), samples decreasing): the same
        # value as max() over the window's last samples, without rescanning 250 of them every decision
        self._bound_window: deque[tuple[int, float]] = deque()
        self.rendered_n: list[float] = []  # the pressing force rendered to the operator, per tick
        self.first_event_s: float | None = None
        self.trace: dict[str, list[float]] = {
            k: []
            for k in (
                "render_error_n",
                "force_error_n",
                "joint_error_rad",
                "pressing_force_n",
                "estimate_s",
                "true_delay_s",
            )
        }
        return self._observation(), {
            "controller": self.controller,
            "task": config.task,
            "regime": config.regime,
        }

    def step(self, action):
        w = self.world
        increment = np.zeros(iiwa.N_JOINTS)
        if self.learned:
            increment = self.levels_nm[np.asarray(action, dtype=int)]
        correction = self.gate.apply(increment)
        robot_torque = self.force_loop.update(w) if self.force_loop is not None else None
        total, ticks, info = 0.0, 0, {}
        for _ in range(self.action_every):
            info = self._tick(correction, robot_torque)
            total += info["cost"]
            ticks += 1
            if info["unstable"] or w.k >= w.steps:
                break
        reward = max(-self.reward_scale * total / ticks, REWARD_FLOOR)
        terminated = bool(info["unstable"])
        truncated = w.k >= w.steps and not terminated
        info["gate_clips"] = int(np.add.reduce(self.gate.clips))  # ndarray.sum's reduction
        return self._observation(), reward, terminated, truncated, info

    # ------------------------------------------------------------------------------------------ inside
    def _tick(self, correction: np.ndarray, robot_torque: np.ndarray | None) -> dict:
        w = self.world
        # the station's round-trip estimate; the command at the robot is about half a round trip old (one
        # way cannot be observed without synchronised clocks)
        shift_s = 0.5 * self.estimate_s if self.scheme.shift else 0.0
        if w.smith is not None:
            w.smith.round_trip_s = self.estimate_s
        k = w.k
        info = w.step(correction, shift_s, robot_torque)
        self._slide_bound(w.observed_delay)
        normal = w.operator.normal  # the surface's normal as an array (the robot's contact)
        self.rendered_n.append(float(np.asarray(w.perceived_force).dot(normal)))  # np.dot's product
        if w.estimator is not None:
            self.estimate_s = max(0.0, w.delay_estimate_s)  # for the next period
        if self.first_event_s is None and (info["unstable"] or w.saturated):
            self.first_event_s = w.time_s
        if self.record:
            forward = float(w.forward_delay[min(k, len(w.forward_delay) - 1)])
            back = min(k + round(forward * teleop.CONTROL_HZ), len(w.backward_delay) - 1)
            for key in ("render_error_n", "force_error_n", "joint_error_rad"):
                self.trace[key].append(info[key])
            self.trace["pressing_force_n"].append(float(np.dot(w.robot.force_world, normal)))
            self.trace["estimate_s"].append(self.estimate_s)
            self.trace["true_delay_s"].append(forward + float(w.backward_delay[back]))  # round trip, ±2 ms
        return info

    def _observation(self) -> np.ndarray:
        w = self.world
        return np.concatenate(
            [
                w.robot.q,
                w.robot.qd,
                10.0 * (w.target - w.robot.q),
                0.1 * (w.robot.force_world - w.desired_force()),
                [10.0 * self.estimate_s],
                self.gate.correction_nm / self.gate_nm,
                [10.0 * self._echo_age_s(), 10.0 * self._bound_s(), 0.1 * self._known_render_error_n()],
            ]
        )

    def _echo_age_s(self) -> float:
        tick = self.world.station_tick
        return 0.0 if tick is None or not math.isfinite(tick.age_s) else float(tick.age_s)

    def _slide_bound(self, sample_s: float) -> None:
        """Record a tick's round-trip sample (never NaN: the station keeps its last sample) and slide the
        bound's window over it."""
        tick = len(self.round_trips_s)
        self.round_trips_s.append(sample_s)
        window = self._bound_window
        while window and window[-1][1] <= sample_s:
            window.pop()
        window.append((tick, sample_s))
        while window[0][0] <= tick - BOUND_WINDOW_TICKS:
            window.popleft()

    def _bound_s(self) -> float:
        """The largest round-trip sample of the last BOUND_WINDOW_S: max(round_trips_s[-window:])."""
        window = self._bound_window
        return window[0][1] if window else 0.0

    def _known_render_error_n(self) -> float:
        w = self.world
        sent = w.command_tick - 1  # the command sent at tick j left before tick j's rendering
        rendered = self.rendered_n[sent] if 0 <= sent < len(self.rendered_n) else 0.0
        return rendered - float(w.robot.force_world.dot(w.operator.normal))  # np.dot's product
