"""The passivity-based anchor: the time-domain passivity approach over the delayed channel (Ryu & Preusche,
"Stable bilateral control of teleoperators under time-varying communication delay: time domain passivity
approach", ICRA 2007; Artigas, Ryu & Preusche, "Time domain passivity control for position-force
multilateral teleoperation", Robotica 2016), along the contact normal.

The channel is a two-port network (the time-delay power network): at the operator's end the operator puts
in a velocity v_m and is rendered a force F_m; at the robot's end the channel delivers the commanded
velocity v_d and receives the measured force F_s. Both velocities are the commands' flange velocity along
the penetration direction (−n, the surface's normal n pointing out of it), through the nominal model's
position Jacobian; both forces the pressing force n·f. Power F·v splits into the energy each end puts in
(where positive) and takes out (where negative):

    operator end: E_in^M = Σ max(F_m v_m, 0) dt        E_out^M = Σ max(−F_m v_m, 0) dt
    robot end:    E_in^S = Σ max(−F_s v_d, 0) dt       E_out^S = Σ max(F_s v_d, 0) dt

Each end sends its cumulative input energy with its packets (here: read from the sender's record at the
held packet's send tick, the same delay and loss as the payload), and the channel is passive when neither
end takes out more than the other has put in by the time it was sent. The passivity observers are

    W_S(k) = E_in^M(received) − E_out^S(k),    W_M(k) = E_in^S(received) − E_out^M(k),

and each passivity controller, where its end's tentative output would make its observer negative, removes
just the excess: at the robot (admittance type) by slowing the commanded penetration, v_d' = v_d + Δv with
F_s v_d' dt = W_S(k−1) (the change integrated into an offset of the joint target along the normal, mapped by
the minimum-norm inverse of the position Jacobian); at the operator (impedance type) by lowering the
rendered force, F_m' with −F_m' v_m dt = W_M(k−1). Both observers are then ≥ 0 after every tick, and the
modification is bounded (at most to zero output power: v_d' = 0, F_m' = 0), so no damping gain can blow up.
The known price is position drift at the robot (the offset is not recovered) and a rendered force below the
measured one while the operator withdraws.

TDPA has no gain; the choice made on the tuning seeds is which ends are controlled (`PORTS`: "master",
"slave" or "both"; "none" observes only, for tests), the lowest mean E_f winning (`pipeline.rl.tune`).
"""

from __future__ import annotations

import numpy as np

from pipeline.sim import teleop

PORTS = ("none", "master", "slave", "both")


class TimeDomainPassivity:
    def __init__(self, world: teleop.Teleop, ports: str = "both"):
        if ports not in PORTS:
            raise ValueError(f"unknown passivity ports {ports!r}; use one of {PORTS}")
        self.world, self.ports = world, ports
        self.normal = np.asarray(world.robot.contact.normal, dtype=float)
        self.dt_s = 1.0 / teleop.CONTROL_HZ
        self.master_in_j: list[float] = []  # E_in^M after operator tick k, by k
        self.slave_in_j: list[float] = []  # E_in^S after robot tick k, by k
        self.master_out_j = self.slave_out_j = 0.0
        self.master_observed_j: list[float] = []  # W_M after the controller acted, per tick
        self.slave_observed_j: list[float] = []  # W_S after the controller acted, per tick
        self.dissipated_master_j = self.dissipated_slave_j = 0.0
        self.offset_m = 0.0  # the robot controller's accumulated change of the penetration (m)

    def _penetration_velocity(self, q: np.ndarray, qd: np.ndarray) -> float:
        return float(-self.normal @ (self.world.nominal.jacobian(q)[:3] @ qd))

    def _along_normal(self, q: np.ndarray, penetration_m: float) -> np.ndarray:
        """Joint change that moves the flange by `penetration_m` into the surface (minimum norm)."""
        jac = self.world.nominal.jacobian(q)[:3]
        return jac.T @ np.linalg.solve(jac @ jac.T, -self.normal * penetration_m)

    @staticmethod
    def _received(record: list[float], sent_tick: int) -> float:
        """The cumulative energy a packet sent at `sent_tick` carried (the sender's value when it sent)."""
        return record[min(sent_tick, len(record) - 1)] if sent_tick >= 0 and record else 0.0

    def robot_command(
        self, q_cmd: np.ndarray, qd_cmd: np.ndarray, command_tick: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The robot end, before its physics: observe and, if needed, slow the commanded penetration.
        command_tick: the send tick of the command held (−1 before the first); the operator's packet sent at
        tick j carries E_in^M as of tick j − 1 (it is sent before the operator's tick-j power is known)."""
        received = self._received(self.master_in_j, command_tick - 1)
        force = float(self.normal @ self.world.robot.force_world)
        velocity = self._penetration_velocity(q_cmd, qd_cmd)
        change = 0.0
        power = force * velocity
        if self.ports in ("slave", "both") and power > 0:
            allowed = received - self.slave_out_j  # ≥ 0: what the operator's energy still covers
            if power * self.dt_s > allowed:
                change = allowed / (force * self.dt_s) - velocity  # F_s (v_d + Δv) dt = allowed
                power = force * (velocity + change)
                self.dissipated_slave_j += -force * change * self.dt_s
        self.offset_m += change * self.dt_s
        previous_in = self.slave_in_j[-1] if self.slave_in_j else 0.0
        self.slave_out_j += max(power, 0.0) * self.dt_s
        self.slave_in_j.append(previous_in + max(-power, 0.0) * self.dt_s)
        self.slave_observed_j.append(received - self.slave_out_j)
        if self.offset_m == 0.0:
            return q_cmd, qd_cmd
        return (
            q_cmd + self._along_normal(q_cmd, self.offset_m),
            qd_cmd + self._along_normal(q_cmd, change),
        )

    def render(self, sent: np.ndarray, force_n: np.ndarray, feedback_tick: int) -> np.ndarray:
        """The operator end, after the reply: observe and, if needed, lower the rendered pressing force.
        sent: the command sent this tick (its velocity is the operator's); force_n: the force to render;
        feedback_tick: the send tick of the reply held (−1 before the first; it carries E_in^S as of then)."""
        received = self._received(self.slave_in_j, feedback_tick)
        q, qd, _ = teleop.shift_command(sent, 0.0)  # the command's parts
        velocity = self._penetration_velocity(q, qd)
        pressing = float(self.normal @ force_n)
        rendered = np.asarray(force_n, dtype=float).copy()
        if self.ports in ("master", "both") and -pressing * velocity > 0:
            allowed = received - self.master_out_j
            if -pressing * velocity * self.dt_s > allowed:
                lowered = -allowed / (velocity * self.dt_s)  # −F_m' v_m dt = allowed, 0 ≤ F_m' < F_m
                self.dissipated_master_j += (pressing - lowered) * -velocity * self.dt_s
                rendered += (lowered - pressing) * self.normal
                pressing = lowered
        power = pressing * velocity
        previous_in = self.master_in_j[-1] if self.master_in_j else 0.0
        self.master_out_j += max(-power, 0.0) * self.dt_s
        self.master_in_j.append(previous_in + max(power, 0.0) * self.dt_s)
        self.master_observed_j.append(received - self.master_out_j)
        return rendered
