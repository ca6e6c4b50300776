"""The seed-001 rig in Exudyn: a 2-link, 3-DOF arm with flexible links and compliant harmonic drives.

Model, joint by joint (i = 1, 2, 3):
- the *carrier* is the body the motor housing sits on (ground, the turret, the end of link 1);
- the *rotor* is a rigid body on a revolute joint to the carrier, carrying the motor's and the drive's
  input inertia reflected through the gear (N² · J), spinning at link speed;
- the servo is a P position loop around a fast velocity loop. With velocity-loop gain D (N·m·s/rad) and
  position gain Kv (1/s) the motor torque is D·(Kv·(q_cmd − q_motor) − q̇_motor): a torsional
  spring-damper between carrier and rotor with stiffness D·Kv, damping D and `offset` = the command, set
  each step by a pre-step function from a table of the interpolated commands computed once per episode. D = bandwidth · rotor inertia. At low frequency this loop is a first-
  order lag of time constant 1/Kv, which is where the seed's 0.3 s tip lag comes from;
- the harmonic drive is a second torsional spring-damper from rotor to the link (its compliance);
- the links are solid round bars of geometrically exact 3-D beam elements (ObjectBeamGeometricallyExact on
  NodeRigidBodyEP nodes), under gravity, with the elbow motor's housing and the tip weight as rigid
  masses on the beam end nodes.

The geometry is built in the posed configuration of the first command (rigid inverse kinematics), so the
static solve only has to find the gravity sag; every angle sensor reads relative to that pose and q0 is
added back. Modelling simplifications, stated: the reflected rotor inertia spins at link speed (its
gyroscopic reaction on the carrier is N times the real one, a few 0.01 N·m here); the servo torque is not
saturated (the peak is reported against the motor's rating instead); the seed's counterweights are left out.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from pipeline.errors import ParamsError, PhysicsError, SimulationError
from pipeline.params import RigParams
from pipeline.sim import kinematics
from pipeline.sim.trajectories import Trajectory

# A static tip sag beyond this is not a flexible arm any more but a collapsed one.
COLLAPSE_TIP_SAG_M = 0.10
# Drive twist under the worst-case gravity torque beyond which the arm cannot hold itself up.
COLLAPSE_DRIVE_TWIST_RAD = 0.2
SANE_DRIVE_STIFFNESS_NM_PER_RAD = (1e3, 2e4)
# A link that sags more than this fraction of its length under its payload is not a structure.
COLLAPSE_LINK_SAG_FRACTION = 0.1
# how the pre-step finds each step's servo set-points (FlexArm.run)
PreStepPath = Literal["table", "interpolate"]


# ---------------------------------------------------------------------------------------------- checks
def _section(link) -> tuple[float, float]:
    area = math.pi * link.radius_m**2
    second_moment = math.pi * link.radius_m**4 / 4
    return area, second_moment


def reflected_inertia_kg_m2(rig: RigParams) -> np.ndarray:
    j = rig.joints
    return (np.asarray(j.motor_inertia_kg_m2) + np.asarray(j.drive_input_inertia_kg_m2)) * np.asarray(
        j.gear_ratio
    ) ** 2


def servo_gains(rig: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """(stiffness D·Kv in N·m/rad, damping D in N·m·s/rad) of each joint's position loop, link side."""
    damping = np.asarray(rig.joints.velocity_loop_bandwidth_rad_s) * reflected_inertia_kg_m2(rig)
    return damping * np.asarray(rig.joints.position_gain_per_s), damping


def worst_case_gravity_torque_nm(rig: RigParams) -> np.ndarray:
    """Gravity torque on each joint with the arm stretched out horizontally (link side, N·m)."""
    g = rig.gravity_m_s2
    (l1, l2) = (rig.links[0].length_m, rig.links[1].length_m)
    m1 = rig.links[0].density_kg_m3 * _section(rig.links[0])[0] * l1
    m2 = rig.links[1].density_kg_m3 * _section(rig.links[1])[0] * l2
    elbow = rig.joints.motor_mass_kg[2]
    tau2 = g * (m1 * l1 / 2 + elbow * l1 + m2 * (l1 + l2 / 2) + rig.tip_mass_kg * (l1 + l2))
    tau3 = g * (m2 * l2 / 2 + rig.tip_mass_kg * l2)
    return np.array([0.0, tau2, tau3])


def horizontal_link_sag_m(rig: RigParams) -> np.ndarray:
    """Cantilever tip deflection of each link held horizontally under its own and its payload's weight."""
    g = rig.gravity_m_s2
    link1, link2 = rig.links
    a1, i1 = _section(link1)
    a2, i2 = _section(link2)
    w1, w2 = link1.density_kg_m3 * a1 * g, link2.density_kg_m3 * a2 * g
    l1, l2 = link1.length_m, link2.length_m
    sag2 = (rig.tip_mass_kg * g * l2**3 / 3 + w2 * l2**4 / 8) / (link2.youngs_modulus_pa * i2)
    end_force = g * (rig.joints.motor_mass_kg[2] + rig.tip_mass_kg) + w2 * l2
    end_moment = g * rig.tip_mass_kg * l2 + w2 * l2**2 / 2
    sag1 = (end_force * l1**3 / 3 + end_moment * l1**2 / 2 + w1 * l1**4 / 8) / (link1.youngs_modulus_pa * i1)
    return np.array([sag1, sag2])


def check_physical(rig: RigParams, key: str = "simulate.rig", links_key: str = "rig.links") -> list[str]:
    """Refuse a rig that would collapse under gravity, naming the parameter and the reason.

    Returns warnings for values that are physical but outside the usual range.
    """
    problems: list[str] = []
    torque = worst_case_gravity_torque_nm(rig)
    stiffness = np.asarray(rig.joints.drive_stiffness_nm_per_rad)
    for j in range(3):
        twist = torque[j] / stiffness[j]
        if twist > COLLAPSE_DRIVE_TWIST_RAD:
            problems.append(
                f"{key}.joints.drive_stiffness_nm_per_rad[{j}] = {stiffness[j]:.3g} N·m/rad: the gravity torque "
                f"on {rig.joints.names[j]} (up to {torque[j]:.2f} N·m) would twist the harmonic drive by "
                f"{twist:.3g} rad, so the arm collapses; harmonic drives of this size are "
                f"{SANE_DRIVE_STIFFNESS_NM_PER_RAD[0]:.0e}–{SANE_DRIVE_STIFFNESS_NM_PER_RAD[1]:.0e} N·m/rad"
            )
    servo_stiffness, _ = servo_gains(rig)
    for j in range(3):
        droop = torque[j] / servo_stiffness[j]
        if droop > 2 * COLLAPSE_DRIVE_TWIST_RAD:
            problems.append(
                f"{key}.joints: the position loop of {rig.joints.names[j]} (stiffness "
                f"{servo_stiffness[j]:.3g} N·m/rad = bandwidth × reflected inertia × Kv) would droop "
                f"{droop:.3g} rad under gravity; raise velocity_loop_bandwidth_rad_s or position_gain_per_s"
            )
    sag = horizontal_link_sag_m(rig)
    for i, link in enumerate(rig.links):
        if sag[i] > COLLAPSE_LINK_SAG_FRACTION * link.length_m:
            problems.append(
                f"{links_key}[{i}].radius_m = {link.radius_m:.3g} m: a {link.material} bar this thin would "
                f"sag {sag[i]:.3g} m under its payload held horizontally ({link.length_m} m long), so the arm "
                "collapses; a steel or aluminium link of this rig needs a radius of 4–10 mm"
            )
    if problems:
        raise PhysicsError("the rig is not physical:\n  " + "\n  ".join(problems))
    warnings = []
    for j in range(3):
        low, high = SANE_DRIVE_STIFFNESS_NM_PER_RAD
        if not low <= stiffness[j] <= high * 10:
            warnings.append(
                f"{key}.joints.drive_stiffness_nm_per_rad[{j}] = {stiffness[j]:.3g} N·m/rad is outside the usual "
                f"{low:.0e}–{high:.0e} N·m/rad of harmonic drives"
            )
    return warnings


# ---------------------------------------------------------------------------------------------- model
@dataclass
class SimResult:
    """What the simulated rig did, sampled at every solver step. Angles are absolute (q0 added back)."""

    time_s: np.ndarray
    command_rad: np.ndarray  # the controller's set-points, interpolated between samples (not delayed)
    command_applied_rad: np.ndarray  # the command the servo saw (after the transport delay)
    motor_angle_rad: np.ndarray  # motor side, link units (rotor angle)
    link_angle_rad: np.ndarray  # link side of each joint, relative to its (deformed) carrier
    motor_torque_nm: np.ndarray  # servo torque at the link side
    tip_position_m: np.ndarray
    tip_rotation: np.ndarray  # (n, 3, 3) orientation of the tip section
    curvature_per_m: np.ndarray  # (n, 2 links, 3): torsion, out-of-plane bending, in-plane bending
    static_tip_displacement_m: np.ndarray
    rigid_tip_m: np.ndarray  # tip of the rigid arm at the first command
    wall_s: float  # the dynamic solve's wall time
    cpu_s: float  # and its process CPU time (the steadier measure on a loaded machine)
    steps: int
    newton_iterations: int  # of the dynamic solve, all steps together
    warnings: list[str] = field(default_factory=list)

    @property
    def realtime_factor(self) -> float:
        return float(self.time_s[-1] / self.wall_s) if self.wall_s > 0 else float("inf")

    @property
    def realtime_factor_cpu(self) -> float:
        return float(self.time_s[-1] / self.cpu_s) if self.cpu_s > 0 else float("inf")


def held_command(
    command_rad: np.ndarray, rate_hz: float, t: float | np.ndarray, delay_s: np.ndarray
) -> np.ndarray:
    """The set-point each servo tracks at time t: the controller's samples (`command_rad`, one row per
    sample at `rate_hz` from t = 0) interpolated linearly (the drive's fine interpolation, as industrial
    servo drives do between set-point packets), read `delay_s` seconds in the past. Interpolating the
    command history makes any transport delay exact: holding each sample instead would move a delay that
    falls between two solver steps to the next step (an odd number of ms at 2 ms steps is 1 ms off).

    Element-wise arithmetic only, so a row computed for an array of times equals, bit for bit, the same
    time computed alone: the pre-step's table relies on it."""
    n_cmd = len(command_rad)
    at = (np.asarray(t, dtype=float)[..., None] - delay_s) * rate_hz  # fractional sample index
    index = np.clip(np.floor(at).astype(int), 0, n_cmd - 1)
    following = np.clip(index + 1, 0, n_cmd - 1)
    weight = np.clip(at - index, 0.0, 1.0)
    columns = np.arange(command_rad.shape[1])
    return (1.0 - weight) * command_rad[index, columns] + weight * command_rad[following, columns]


def solver_step_times_s(step_s: float, end_time_s: float) -> np.ndarray:
    """The times Exudyn's fixed-step integrator passes to the pre-step function, one per step: the end of
    each step, accumulated as `t += h` from h (measured on Exudyn 1.13: this, not k·h, to the last bit),
    the last one clamped to the end time. A time that differs is no error: the pre-step then computes
    the set-point instead of looking it up (`FlexArm.run`)."""
    steps = max(1, round(end_time_s / step_s))
    times = np.add.accumulate(np.full(steps, step_s))  # sequential, like the integrator's own sum
    times[-1] = end_time_s
    return times


def _import_exudyn():
    import exudyn
    from exudyn import itemInterface as items  # noqa: N813 (exudyn names its module in camelCase)
    from exudyn.rigidBodyUtilities import RotationMatrix2EulerParameters

    return exudyn, items, RotationMatrix2EulerParameters


@contextlib.contextmanager
def _quiet_exudyn(exu) -> Iterator[None]:
    before = exu.config.printToConsole
    exu.config.printToConsole = False
    try:
        yield
    finally:
        exu.config.printToConsole = before


class FlexArm:
    """The Exudyn system of the arm, posed at the joint angles q0, ready to solve."""

    def __init__(self, rig: RigParams, q0: np.ndarray, elements_per_link: tuple[int, int] | None = None):
        self.rig = rig
        self.q0 = np.asarray(q0, dtype=float)
        self.warnings = check_physical(rig)
        exu, items, to_ep = _import_exudyn()
        self._exu = exu
        self.container = exu.SystemContainer()
        mbs = self.mbs = self.container.AddSystem()
        self.elements = elements_per_link or tuple(link.elements for link in rig.links)
        gravity = [0.0, 0.0, -rig.gravity_m_s2]
        lengths = (rig.links[0].length_m, rig.links[1].length_m)

        def rigid_body(position, rotation, mass, inertia_diag):
            node = mbs.AddNode(
                items.NodeRigidBodyEP(referenceCoordinates=list(position) + list(to_ep(rotation)))
            )
            body = mbs.AddObject(
                items.ObjectRigidBody(mass=mass, inertia=[*list(inertia_diag), 0, 0, 0], nodeNumber=node)
            )
            if mass > 0:
                add_gravity(body)
            return node, body

        def add_gravity(body):
            marker = mbs.AddMarker(items.MarkerBodyMass(bodyNumber=body))
            mbs.AddLoad(items.LoadMassProportional(markerNumber=marker, loadVector=gravity))

        def body_marker(body, rotation_local):
            return mbs.AddMarker(
                items.MarkerBodyRigid(
                    bodyNumber=body, localHT=exu.HT(rotation=rotation_local, translation=[0, 0, 0])
                )
            )

        def node_marker(node, rotation_local):
            return mbs.AddMarker(
                items.MarkerNodeRigid(
                    nodeNumber=node, localHT=exu.HT(rotation=rotation_local, translation=[0, 0, 0])
                )
            )

        # posed geometry
        q = self.q0
        yaw = np.array([[math.cos(q[0]), -math.sin(q[0]), 0], [math.sin(q[0]), math.cos(q[0]), 0], [0, 0, 1]])
        axis = kinematics.joint_axis_world(q[0])
        d1, d2 = kinematics.link_directions(q)

        def link_frame(direction):
            y = np.cross(axis, direction)
            return np.column_stack([direction, y, axis])

        frame1, frame2 = link_frame(d1), link_frame(d2)
        shoulder = np.array([0.0, 0.0, rig.shoulder_height_m])
        elbow = shoulder + lengths[0] * d1
        self.rigid_tip_m = elbow + lengths[1] * d2

        rotor_inertia = reflected_inertia_kg_m2(rig)
        servo_k, servo_d = servo_gains(rig)
        joints = rig.joints
        small = 1e-6  # transverse inertia of a rotor (kg·m²) and mass of massless helpers (kg)

        ground = mbs.AddObject(items.ObjectGround(referencePosition=[0, 0, 0]))
        ground_marker = mbs.AddMarker(
            items.MarkerBodyRigid(bodyNumber=ground, localHT=exu.HT(rotation=yaw, translation=list(shoulder)))
        )
        # turret: link side of joint 1, carries motor 2's housing
        _, turret = rigid_body(shoulder, yaw, joints.motor_mass_kg[1] + small, [1e-3, 1e-3, 1e-3])

        # beams
        self.link_nodes: list[list[int]] = []
        self.link_elements: list[list[int]] = []
        for i, (start, direction, frame) in enumerate([(shoulder, d1, frame1), (elbow, d2, frame2)]):
            link = rig.links[i]
            n_el = self.elements[i]
            area, second_moment = _section(link)
            polar = 2 * second_moment
            section = exu.BeamSection()
            k_shear = link.shear_modulus_pa * area * link.shear_correction
            stiffness = np.diag(
                [
                    link.youngs_modulus_pa * area,
                    k_shear,
                    k_shear,
                    link.shear_modulus_pa * polar,
                    link.youngs_modulus_pa * second_moment,
                    link.youngs_modulus_pa * second_moment,
                ]
            )
            section.stiffnessMatrix = stiffness
            section.dampingMatrix = link.stiffness_damping_s * stiffness
            section.inertia = link.density_kg_m3 * np.diag([polar, second_moment, second_moment])
            section.massPerLength = link.density_kg_m3 * area
            ep = list(to_ep(frame))
            nodes = [
                mbs.AddNode(
                    items.NodeRigidBodyEP(
                        referenceCoordinates=list(start + link.length_m * k / n_el * direction) + ep
                    )
                )
                for k in range(n_el + 1)
            ]
            elements = []
            for k in range(n_el):
                element = mbs.AddObject(
                    items.ObjectBeamGeometricallyExact(
                        nodeNumbers=[nodes[k], nodes[k + 1]], length=link.length_m / n_el, sectionData=section
                    )
                )
                add_gravity(element)
                elements.append(element)
            self.link_nodes.append(nodes)
            self.link_elements.append(elements)

        # point masses on beam end nodes: motor 3's housing at the elbow, the tip weight
        for node, mass in [
            (self.link_nodes[0][-1], joints.motor_mass_kg[2]),
            (self.link_nodes[1][-1], rig.tip_mass_kg),
        ]:
            if mass > 0:
                body = mbs.AddObject(
                    items.ObjectRigidBody(mass=mass, inertia=[small] * 3 + [0] * 3, nodeNumber=node)
                )
                add_gravity(body)

        # joints: (carrier marker, output marker, joint frame in world, position)
        eye = np.eye(3)
        turret_joint1 = body_marker(turret, eye)  # turret frame is `yaw` in the world = the joint-1 frame
        carriers = [
            (ground_marker, turret_joint1, yaw, shoulder),
            (body_marker(turret, yaw.T @ frame1), node_marker(self.link_nodes[0][0], eye), frame1, shoulder),
            (
                node_marker(self.link_nodes[0][-1], frame1.T @ frame2),
                node_marker(self.link_nodes[1][0], eye),
                frame2,
                elbow,
            ),
        ]
        self.servo_springs, self.drive_springs, self.link_joints = [], [], []
        for j, (carrier, output, frame, position) in enumerate(carriers):
            _, rotor = rigid_body(position, frame, small, [small, small, rotor_inertia[j]])
            rotor_marker = body_marker(rotor, eye)
            self.link_joints.append(
                mbs.AddObject(items.ObjectJointRevoluteZ(markerNumbers=[carrier, output]))
            )
            mbs.AddObject(items.ObjectJointRevoluteZ(markerNumbers=[carrier, rotor_marker]))
            self.servo_springs.append(
                mbs.AddObject(
                    items.ObjectConnectorTorsionalSpringDamper(
                        markerNumbers=[carrier, rotor_marker],
                        stiffness=float(servo_k[j]),
                        damping=float(servo_d[j]),
                    )
                )
            )
            self.drive_springs.append(
                mbs.AddObject(
                    items.ObjectConnectorTorsionalSpringDamper(
                        markerNumbers=[rotor_marker, output],
                        stiffness=float(joints.drive_stiffness_nm_per_rad[j]),
                        damping=float(joints.drive_damping_nms_per_rad[j]),
                    )
                )
            )

        # sensors, stored in memory every step
        out = exu.OutputVariableType

        def sensor(kind, number, variable, **extra):
            cls = {"object": items.SensorObject, "node": items.SensorNode, "body": items.SensorBody}[kind]
            key = {"object": "objectNumber", "node": "nodeNumber", "body": "bodyNumber"}[kind]
            return mbs.AddSensor(
                cls(
                    **{key: number},
                    outputVariableType=variable,
                    storeInternal=True,
                    writeToFile=False,
                    **extra,
                )
            )

        self.tip_node = self.link_nodes[1][-1]
        self.sensors = {
            "motor_angle": [sensor("object", s, out.Rotation) for s in self.servo_springs],
            "servo_torque": [sensor("object", s, out.TorqueLocal) for s in self.servo_springs],
            "link_angle": [sensor("object", o, out.Rotation) for o in self.link_joints],
            "tip_position": sensor("node", self.tip_node, out.Position),
            "tip_rotation": sensor("node", self.tip_node, out.RotationMatrix),
            "curvature": [],
        }
        mbs.Assemble()

    # ------------------------------------------------------------------------------------------ solving
    def add_gauges(self, position_from_root_m: float) -> None:
        """Curvature sensors at the gauge position of each link (curvature is constant per element)."""
        exu, items, _ = _import_exudyn()
        for i, link in enumerate(self.rig.links):
            if not 0.0 <= position_from_root_m <= link.length_m:
                # a gauge past the link's end would silently read the last element: refuse it instead
                raise ParamsError(
                    f"simulate.sensors.gauge_position_from_root_m = {position_from_root_m} m: beyond link "
                    f"{i + 1}'s length of {link.length_m} m (rig.links[{i}].length_m)"
                )
            n_el = self.elements[i]
            element_length = link.length_m / n_el
            k = min(int(position_from_root_m // element_length), n_el - 1)
            local_x = position_from_root_m - (k + 0.5) * element_length
            self.sensors["curvature"].append(
                self.mbs.AddSensor(
                    items.SensorBody(
                        bodyNumber=self.link_elements[i][k],
                        localPosition=[
                            float(np.clip(local_x, -element_length / 2, element_length / 2)),
                            0,
                            0,
                        ],
                        outputVariableType=exu.OutputVariableType.CurvatureLocal,
                        storeInternal=True,
                        writeToFile=False,
                    )
                )
            )
        self.mbs.Assemble()

    def settings(self, step_s: float, end_time_s: float, tolerance: float):
        exu = self._exu
        settings = exu.SimulationSettings()
        settings.linearSolver.solverType = exu.LinearSolverType.EigenSparse
        settings.solution.file.write = False
        settings.solution.sensors.writePeriod = step_s
        settings.staticSolver.newton.relativeTolerance = tolerance
        settings.staticSolver.newton.absoluteTolerance = tolerance * 1e-2
        settings.staticSolver.numberOfLoadSteps = 4
        settings.staticSolver.verboseMode = 0
        settings.timeIntegration.numberOfSteps = max(1, round(end_time_s / step_s))
        settings.timeIntegration.endTime = end_time_s
        settings.timeIntegration.generalizedAlpha.spectralRadius = 0.8
        settings.timeIntegration.newton.relativeTolerance = tolerance
        settings.timeIntegration.newton.absoluteTolerance = tolerance
        settings.timeIntegration.verboseMode = 0
        settings.show.statistics = False
        settings.show.computationTime = False
        return settings

    def solve_static(self, tolerance: float = 1e-6) -> np.ndarray:
        """Gravity equilibrium at q0; returns the tip displacement from the rigid pose (m)."""
        exu = self._exu
        settings = self.settings(1e-3, 1e-3, tolerance)
        with _quiet_exudyn(exu):
            try:
                ok = self.mbs.SolveStatic(settings, updateInitialValues=True)
            except Exception as error:  # exudyn raises RuntimeError/ValueError with its own message
                raise SimulationError(f"static solve failed: {error}") from None
        displacement = (
            np.asarray(self.mbs.GetNodeOutput(self.tip_node, exu.OutputVariableType.Position))
            - self.rigid_tip_m
        )
        if not ok or not np.all(np.isfinite(displacement)):
            raise SimulationError("static solve did not converge (Newton failed); the rig may be unstable")
        if np.linalg.norm(displacement) > COLLAPSE_TIP_SAG_M:
            raise PhysicsError(
                f"the arm collapses under gravity: the tip sags {np.linalg.norm(displacement):.3f} m from the "
                "rigid pose in the static solve; check the link radii (rig.links) and drive stiffnesses (simulate.rig.joints)"
            )
        return displacement

    def run(
        self,
        trajectory: Trajectory,
        step_s: float,
        joint_delay_s: np.ndarray,
        tolerance: float = 1e-6,
        progress: Callable[[float], None] | None = None,
        pre_step_path: PreStepPath = "table",
        static_tolerance: float = 1e-6,
    ) -> SimResult:
        """Static solve at the first command (Newton tolerance `static_tolerance`), then follow the
        commanded trajectory with the P loops (Newton tolerance `tolerance`).

        `pre_step_path` is how the pre-step function finds each step's servo set-points: "table" looks
        them up in a table computed once, vectorised, for the times Exudyn will pass
        (`solver_step_times_s`); "interpolate" computes them in the step, as flexid did before. Both give
        the same set-points bit for bit (the same float operations on the same times), so the same tip;
        the table saves the per-step numpy calls, which were about a fifth of the solve (issue 26)."""
        exu = self._exu
        delays = np.asarray(joint_delay_s, dtype=float)
        rate = 1.0 / float(trajectory.time_s[1] - trajectory.time_s[0])
        command = trajectory.command_rad
        static = self.solve_static(static_tolerance)

        def held(t: float | np.ndarray, delay: np.ndarray) -> np.ndarray:
            return held_command(command, rate, t, delay)

        springs = self.servo_springs
        q0 = self.q0
        mbs = self.mbs
        report_every = max(1, round(0.5 / step_s))
        step_counter = [0]
        if pre_step_path not in ("table", "interpolate"):
            raise ValueError(f"pre_step_path must be 'table' or 'interpolate', got {pre_step_path!r}")
        # the implicit integrator evaluates forces at the end of the step: hold the command for t + h
        use_table = pre_step_path == "table"
        if use_table:
            step_times = solver_step_times_s(step_s, trajectory.duration_s)
            targets = (held(step_times + step_s, delays) - q0).tolist()
            steps_per_s = 1.0 / step_s
            n_table = len(step_times)
            table_times = step_times.tolist()

        def pre_step(mbs_, t):
            target = None
            if use_table:
                k = round(t * steps_per_s) - 1
                # a table row holds the command at exactly the time Exudyn passes; any other time (a
                # reduced step, a time that accumulated differently) is interpolated as before
                if 0 <= k < n_table and table_times[k] == t:
                    target = targets[k]
            if target is None:
                target = (held(t + step_s, delays) - q0).tolist()
            for j in range(3):
                mbs_.SetObjectParameter(springs[j], "offset", target[j])
            step_counter[0] += 1
            if progress is not None and step_counter[0] % report_every == 0:
                progress(t)
            return True

        mbs.SetPreStepUserFunction(pre_step)
        settings = self.settings(step_s, trajectory.duration_s, tolerance)
        start, start_cpu = time.perf_counter(), time.process_time()
        with _quiet_exudyn(exu):
            try:
                ok = mbs.SolveDynamic(settings)
            except Exception as error:
                raise SimulationError(
                    f"dynamic solve failed in episode {trajectory.name}: {error}; try a smaller simulate.step_s"
                ) from None
        wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
        if not ok:
            raise SimulationError(f"dynamic solve did not reach the end of episode {trajectory.name}")
        if progress is not None:
            progress(trajectory.duration_s)

        def stored(sensor_number):
            return np.asarray(mbs.GetSensorStoredData(sensor_number))

        tip = stored(self.sensors["tip_position"])
        time_s = tip[:, 0]
        # the revolute joint reports a rotation vector, of which z is the angle; springs report a scalar
        motor = np.column_stack([stored(s)[:, 1] for s in self.sensors["motor_angle"]]) + q0
        link = np.column_stack([stored(s)[:, 3] for s in self.sensors["link_angle"]]) + q0
        # the spring's torque acts on the rotor against its deflection; the servo's torque is its opposite
        torque = -np.column_stack([stored(s)[:, -1] for s in self.sensors["servo_torque"]])
        rotation = stored(self.sensors["tip_rotation"])[:, 1:10].reshape(-1, 3, 3)
        if self.sensors["curvature"]:
            curvature = np.stack([stored(s)[:, 1:4] for s in self.sensors["curvature"]], axis=1)
        else:
            curvature = np.zeros((len(time_s), 0, 3))
        result = SimResult(
            time_s=time_s,
            command_rad=held(time_s, np.zeros(3)),
            command_applied_rad=held(time_s, delays),
            motor_angle_rad=motor,
            link_angle_rad=link,
            motor_torque_nm=torque,
            tip_position_m=tip[:, 1:4],
            tip_rotation=rotation,
            curvature_per_m=curvature,
            static_tip_displacement_m=static,
            rigid_tip_m=self.rigid_tip_m,
            wall_s=wall,
            cpu_s=cpu,
            steps=int(settings.timeIntegration.numberOfSteps),
            newton_iterations=int(mbs.sys["dynamicSolver"].it.newtonStepsCount),
            warnings=list(self.warnings),
        )
        if not np.all(np.isfinite(result.tip_position_m)):
            raise SimulationError(f"episode {trajectory.name}: the solution became NaN; try a smaller step")
        return result


def simulate_episode(
    rig: RigParams,
    trajectory: Trajectory,
    step_s: float,
    joint_delay_s: list[float] | np.ndarray,
    gauge_position_from_root_m: float = 0.03,
    tolerance: float = 1e-6,
    progress: Callable[[float], None] | None = None,
    elements_per_link: tuple[int, int] | None = None,
    static_tolerance: float = 1e-6,
    pre_step_path: PreStepPath = "table",
) -> SimResult:
    """Build the arm at the episode's first command and run it through the episode (`FlexArm.run`)."""
    arm = FlexArm(rig, trajectory.command_rad[0], elements_per_link)
    arm.add_gauges(gauge_position_from_root_m)
    return arm.run(
        trajectory,
        step_s,
        np.asarray(joint_delay_s),
        tolerance,
        progress,
        pre_step_path=pre_step_path,
        static_tolerance=static_tolerance,
    )
