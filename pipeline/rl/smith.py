"""The Smith predictor at the operator (Smith 1959; the seed's baseline), in three alignments.

The operator station runs a model of the remote robot and its contact (the nominal iiwa under the robot's own
controller, against the known surface), driven by the commands as they are sent, with no delay. The force
the operator is rendered is the delayed measured force plus the model's undelayed force minus the model's
force as of the command the measurement answers:

    f̂(t) = f(t − d_b) + f_m(t) − f_m(t − lag)

With an exact model the two delayed terms cancel when f_m(t − lag) is the model's force for the very command
the robot was executing when it measured f: the operator is rendered f_m(t), the force of the loop without
delay. How `lag` is found:

- ``estimate``: the delay estimator's round trip of the command sent now (the textbook predictor: one dead
  time, as if every reply answered the command one round trip old);
- ``oracle``: the channel's true round trip of the command sent now (what the estimate aims at; tests and
  an upper bound only, never a deployable controller);
- ``echo``: the command the arriving reply echoes (`StationTick.echo_seq`, known exactly at the station:
  each reply carries the sequence number of the newest command the robot held). Under a varying delay the
  round trip of the command sent now is not the age of the reply arriving now, so only this alignment
  cancels exactly under bursts and reordering (issue 24: 0.667 N mismatch against 0.079 N).
"""

from __future__ import annotations

import numpy as np

from pipeline.sim import iiwa, teleop

ALIGNMENTS = ("estimate", "oracle", "echo")
PHYSICS_STEPS = teleop.PHYSICS_HZ // teleop.CONTROL_HZ  # the model's physics steps a control period


class SmithPredictor:
    def __init__(self, world: teleop.Teleop, model: iiwa.Iiwa | None = None, alignment: str = "estimate"):
        """world: the episode it serves (its controller gains, the nominal model, the initial pose, the
        station's view of the link). model: the robot model to run (default: the nominal iiwa with the
        world's contact). alignment: one of `ALIGNMENTS`."""
        if alignment not in ALIGNMENTS:
            raise ValueError(f"unknown Smith alignment {alignment!r}; use one of {ALIGNMENTS}")
        self.world, self.alignment = world, alignment
        self.model = model if model is not None else iiwa.Iiwa(None, 0.0, world.robot.contact)
        self.model.q = world.operator.q.copy()
        self.model.qd = np.zeros(iiwa.N_JOINTS)
        self.forces: list[np.ndarray] = []  # the model's force after command j, by command index j
        self.round_trip_s = 0.0  # the estimate alignment's round trip, set by the controller each period
        self.rest_force = np.zeros(3)  # the model's force before the first command (off the surface)

    def _lag_ticks(self, now: int) -> int:
        if self.alignment == "echo":
            tick = self.world.station_tick
            echoed = -1 if tick is None else tick.echo_seq
            return now - echoed if echoed >= 0 else now + 1  # no reply yet: the rest force
        if self.alignment == "oracle":
            target = self.world.station.target_rtt_s
            return round(float(target[min(now, len(target) - 1)]) * teleop.CONTROL_HZ)
        return round(self.round_trip_s * teleop.CONTROL_HZ)

    def perceive(self, sent: np.ndarray, feedback_force: np.ndarray) -> np.ndarray:
        world, model = self.world, self.model
        q_cmd, qd_cmd, qdd_cmd = teleop.shift_command(sent, 0.0)  # the command's three parts
        # shared by the period's physics steps, and kept for the robot's controller when the command arrives
        feedforward = world.sent_feedforward(q_cmd, qd_cmd, qdd_cmd)
        kp, kd = world.kp, world.kd
        for _ in range(PHYSICS_STEPS):
            # the world's `control_torque` inline: the same sums in the same order
            model.step(feedforward + kp * (q_cmd - model.q) + kd * (qd_cmd - model.qd))
        # the model's force, held as is: `Iiwa.step` assigns a new array each step, never writes into one
        forces = self.forces
        force = model.force_world
        forces.append(force)
        now = len(forces) - 1
        lag = self._lag_ticks(now)
        delayed = forces[now - lag] if 0 <= lag <= now else self.rest_force
        return np.asarray(feedback_force) + force - delayed
