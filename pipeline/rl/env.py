"""The environment the policy trains and every controller is evaluated in: `TeleopEnv`'s world, with the
robot's delay estimate from the delay estimator (never the channel's truth), the five controllers of the
comparison, the safety gate, and decisions at the delay estimator's rate (every `action_every` control
periods; the correction is an increment applied once per decision and held, through the gate).

Controllers (`CONTROLLERS`), all on the same world for a seed:
- ``no_comp``: rnea feedforward + PD on the newest command as it arrives;
- ``smith``: the same robot, and a Smith predictor at the operator (`pipeline.rl.smith`);
- ``shifted_ff``: rnea feedforward + PD on the command moved forward by the delay estimate;
- ``flexid``: ``shifted_ff`` plus the policy's corrections through the gate;
- ``floor``: ``no_comp`` without a network (no delay, no loss): the bound a compensator aims at.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import gymnasium as gym
import numpy as np

from pipeline.rl.estimator import OnlineEstimator
from pipeline.rl.smith import SmithPredictor
from pipeline.sim import iiwa, teleop

CONTROLLERS = ("no_comp", "smith", "shifted_ff", "flexid", "floor")
USES_ESTIMATE = ("smith", "shifted_ff", "flexid")
OBS_DIM = 7 + 7 + 7 + 3 + 1 + 7
REWARD_FLOOR = (
    -100.0
)  # a diverging step costs 1e6 and more; clipped so one blow-up does not swamp the TD loss


class FinetuneEnv(gym.Env):
    """Observation (float64, each part scaled to order one): q, q̇, 10·(target − q), 0.1·(contact force −
    desired force), 10·round-trip estimate (s), correction / gate. Action: per joint, the index of the increment
    in `levels_nm`. Reward: −reward_scale × the seed's cost averaged over the decision's control periods."""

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
    ):
        super().__init__()
        if controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; use one of {CONTROLLERS}")
        if action_every < 1:
            raise ValueError(f"action_every must be >= 1, got {action_every}")
        self.config, self.estimator, self.controller = config, estimator, controller
        self.action_every, self.gate_nm, self.reward_scale = action_every, gate_nm, reward_scale
        self.levels_nm = np.asarray(levels_nm, dtype=float)
        self.zero_action = int(np.flatnonzero(self.levels_nm == 0.0)[0])
        self.record = record
        self.action_space = gym.spaces.MultiDiscrete([len(self.levels_nm)] * iiwa.N_JOINTS)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), dtype=np.float64)
        self.world: teleop.Teleop | None = None

    # ---------------------------------------------------------------------------------------------- gym
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """options: ``task``, ``regime`` and ``randomise`` override the config for this episode; ``rng`` (a
        numpy Generator) replaces the seeded one, so callers can use their own seed sequences."""
        super().reset(seed=seed)
        options = options or {}
        config = replace(
            self.config,
            task=options.get("task", self.config.task),
            regime=options.get("regime", self.config.regime),
            randomise=options.get("randomise", self.config.randomise),
            zero_delay=self.controller == "floor",
        )
        rng = options.get("rng", self.np_random)
        # only the controllers that use an estimate run the estimator (the GRU is a fair share of a period)
        self.world = teleop.Teleop(config, rng, self.estimator if self.controller in USES_ESTIMATE else None)
        if self.controller == "smith":
            self.world.smith = SmithPredictor(self.world)
        self.gate = teleop.SafetyGate(self.gate_nm)
        self.estimate_s = 0.0
        self.first_event_s: float | None = None
        self.trace: dict[str, list[float]] = {
            k: []
            for k in ("force_error_n", "joint_error_rad", "render_error_n", "estimate_s", "true_delay_s")
        }
        return self._observation(), {
            "controller": self.controller,
            "task": config.task,
            "regime": config.regime,
        }

    def step(self, action):
        w = self.world
        increment = np.zeros(iiwa.N_JOINTS)
        if self.controller == "flexid":
            increment = self.levels_nm[np.asarray(action, dtype=int)]
        correction = self.gate.apply(increment)
        total, ticks, info = 0.0, 0, {}
        for _ in range(self.action_every):
            info = self._tick(correction)
            total += info["cost"]
            ticks += 1
            if info["unstable"] or w.k >= w.steps:
                break
        reward = max(-self.reward_scale * total / ticks, REWARD_FLOOR)
        terminated = bool(info["unstable"])
        truncated = w.k >= w.steps and not terminated
        info["gate_clips"] = int(self.gate.clips.sum())
        return self._observation(), reward, terminated, truncated, info

    # ------------------------------------------------------------------------------------------ inside
    def _tick(self, correction: np.ndarray) -> dict:
        w = self.world
        # the station's round-trip estimate; the command at the robot is about half a round trip old (one
        # way cannot be observed without synchronised clocks)
        shift_s = 0.5 * self.estimate_s if self.controller in ("shifted_ff", "flexid") else 0.0
        if w.smith is not None:
            w.smith.round_trip_s = self.estimate_s
        k = w.k
        info = w.step(correction, shift_s)
        if self.controller in USES_ESTIMATE:
            self.estimate_s = max(0.0, w.delay_estimate_s)  # for the next period
        if self.first_event_s is None and (info["unstable"] or w.saturated):
            self.first_event_s = w.time_s
        if self.record:
            forward = float(w.forward_delay[min(k, len(w.forward_delay) - 1)])
            back = min(k + round(forward * teleop.CONTROL_HZ), len(w.backward_delay) - 1)
            self.trace["force_error_n"].append(info["force_error_n"])
            self.trace["joint_error_rad"].append(info["joint_error_rad"])
            self.trace["render_error_n"].append(
                float(np.linalg.norm(w.perceived_force - w.robot.force_world))
            )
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
            ]
        )
