"""The Smith predictor at the operator (Smith 1959; the seed's baseline).

The operator station runs a model of the remote robot and its contact (the nominal iiwa under the robot's own
controller, against the known surface), driven by the commands as they are sent, with no delay. The force
the operator feels is the delayed measured force plus the model's undelayed force minus the model's force
delayed by the estimated round trip:

    f̂(t) = f(t − d_b) + f_m(t) − f_m(t − d̂),    d̂ = the delay estimator's round trip

(the station's estimator estimates the round trip of the command sent now; no synchronised clocks needed).
With an exact model and exact delays the two delayed terms cancel, and the operator feels f_m(t): the force
of the loop without delay.
"""

from __future__ import annotations

import numpy as np

from pipeline.sim import iiwa, teleop


class SmithPredictor:
    def __init__(self, world: teleop.Teleop, model: iiwa.Iiwa | None = None):
        """world: the episode it serves (its controller gains, the nominal model, the initial pose).
        model: the robot model to run (default: the nominal iiwa with the world's contact)."""
        self.world = world
        self.model = model if model is not None else iiwa.Iiwa(None, 0.0, world.robot.contact)
        self.model.q = world.operator.q.copy()
        self.model.qd = np.zeros(iiwa.N_JOINTS)
        self.forces: list[np.ndarray] = []
        self.round_trip_s = 0.0  # set by the controller each period from the delay estimator
        self.rest_force = np.zeros(3)  # the model's force before the first command (off the surface)

    def perceive(self, sent: np.ndarray, feedback_force: np.ndarray) -> np.ndarray:
        q_cmd, qd_cmd, qdd_cmd = np.split(np.asarray(sent, dtype=float), 3)
        for _ in range(teleop.PHYSICS_HZ // teleop.CONTROL_HZ):
            self.model.step(self.world.control_torque(self.model, q_cmd, qd_cmd, qdd_cmd))
        self.forces.append(self.model.force_world.copy())
        now = len(self.forces) - 1
        lag = round(self.round_trip_s * teleop.CONTROL_HZ)
        delayed = self.forces[now - lag] if 0 <= lag <= now else self.rest_force
        return np.asarray(feedback_force) + self.forces[now] - delayed
