"""The KUKA LBR iiwa 7 R800 in pinocchio: forward dynamics (aba) at 1 kHz with viscous and Coulomb joint
friction and torque limits, inverse dynamics (rnea) for the feedforward, and contact at the flange with a
wall and a compliant block modelled as spring-dampers. Mass, inertia and friction can be randomised (±10 %).

The URDF (`pipeline/assets/iiwa7_r800.urdf`) carries the published parameters and cites them.

Speed (issue 26): a physics step and an IK iteration make one kinematic pass (the frame Jacobian places the
flange on its way), the IK's 3×3 solve goes to LAPACK without np.linalg's wrapper, and constants are built
once; the contact force's 3-vector arithmetic runs on Python floats (the same IEEE products and sums as
numpy's elementwise ufuncs), scalar factors are held as vectors, and the Jacobian products call ndarray.dot
(the BLAS call `@` makes, `MATMUL_DOT`); every one of these computes the same floating-point operations as
the textbook calls it replaced, so trajectories are the same to the bit (tests/test_iiwa_fast_path.py,
tests/test_teleop_step_speed.py; `flexid bench teleop` measures the step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

try:
    # the gufunc `np.linalg.solve` itself calls for a vector right-hand side (LAPACK dgesv): the public
    # wrapper spends 7 of its 8 µs on checks and an errstate context the IK's damped, symmetric positive
    # definite 3×3 never needs, and the gufunc's arithmetic is the wrapper's, so the bits are the same
    # (tests/test_iiwa_fast_path.py compares the two along the tasks' paths)
    from numpy.linalg._umath_linalg import solve1 as _solve3
except ImportError:  # a numpy that moved it: the public call, slower, the same answer
    _solve3 = np.linalg.solve

N_JOINTS = 7
URDF = "iiwa7_r800.urdf"
FLANGE = "iiwa_flange"
# joint friction at the output, of the order identified for the iiwa (Stürz et al. 2017): N·m·s/rad, N·m
VISCOUS_NMS = np.array([0.8, 0.8, 0.5, 0.5, 0.3, 0.15, 0.15])
COULOMB_NM = np.array([1.0, 1.0, 0.6, 0.6, 0.4, 0.2, 0.2])
# motor rotor inertia reflected through the harmonic drives (kg·m²), pinocchio's `armature`: it dominates the
# wrist's tiny link inertia, and without it explicit 1 kHz integration of the wrist's friction diverges
ARMATURE_KG_M2 = np.array([0.4, 0.4, 0.3, 0.3, 0.2, 0.1, 0.1])
IK_DAMPING = 1e-4 * np.eye(3)  # damped least squares' λ·I, built once (the same matrix every call)
IK_TOLERANCE_M = 1e-6
# MATMUL_DOT: for a float64 matrix with a unit stride times a vector or its own transpose, `a @ b` and
# a.dot(b) make the same BLAS call (dgemv; dsyrk for A·Aᵀ) on the same operands, so the bits are the same
# (tests/test_teleop_step_speed.py checks them on random Jacobians); ndarray.dot skips matmul's gufunc
# dispatch, about 0.4 µs of a 3×7 product's 0.8–1 µs


def urdf_path() -> str:
    return str(resources.files("pipeline.assets").joinpath(URDF))


def load_model():
    import pinocchio as pin

    return pin.buildModelFromUrdf(urdf_path())


@dataclass(frozen=True)
class Contact:
    """A planar spring-damper surface: force k·δ + c·δ̇ along `normal` when the flange is δ past the plane.
    `torsion_nm_per_rad` resists turning about the normal while in contact (a compliant block pressed and
    turned); `friction` is a viscous tangential drag (N·s/m)."""

    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]  # pointing out of the surface, toward the robot
    stiffness_n_per_m: float
    damping_ns_per_m: float
    friction_ns_per_m: float = 5.0
    torsion_nm_per_rad: float = 0.0


WALL = Contact((0.6, 0.0, 0.0), (-1.0, 0.0, 0.0), 5000.0, 40.0)
BLOCK = Contact((0.0, 0.0, 0.35), (0.0, 0.0, 1.0), 2000.0, 30.0, 5.0, 2.0)


class Iiwa:
    """One (possibly randomised) iiwa: call `step` with joint torques; it integrates 1 ms (semi-implicit Euler)."""

    def __init__(
        self,
        rng: np.random.Generator | None = None,
        randomise: float = 0.0,
        contact: Contact | None = None,
        dt_s: float = 1e-3,
    ):
        import pinocchio as pin

        self.pin = pin
        self.model = load_model()
        self.model.armature = ARMATURE_KG_M2.copy()
        self.scale = {"mass": np.ones(N_JOINTS), "friction": np.ones(N_JOINTS)}
        if randomise > 0:
            if rng is None:
                raise ValueError("randomise needs a seeded rng")
            for i in range(1, self.model.njoints):
                s = 1 + rng.uniform(-randomise, randomise)
                inertia = self.model.inertias[i]
                self.model.inertias[i] = pin.Inertia(inertia.mass * s, inertia.lever, inertia.inertia * s)
                self.scale["mass"][i - 1] = s
            self.scale["friction"] = 1 + rng.uniform(-randomise, randomise, N_JOINTS)
        self.data = self.model.createData()
        self.flange = self.model.getFrameId(FLANGE)
        self.viscous = VISCOUS_NMS * self.scale["friction"]
        self.coulomb = COULOMB_NM * self.scale["friction"]
        self.tau_max = np.asarray(self.model.effortLimit, dtype=float)
        self.dt = dt_s
        self.tau_min = -self.tau_max
        # the step's scalar factors as 7-vectors of the same value: an array operand skips numpy's per-call
        # conversion of a Python float (a third of a small multiply), and x·s is the same product either way
        self._dt_joints = np.full(N_JOINTS, dt_s)
        self._coulomb_width = np.full(N_JOINTS, 1e-2)
        self.contact = contact
        self._world_aligned = pin.LOCAL_WORLD_ALIGNED
        # the flange's placement in data.oMf, held: pinocchio returns a reference into the vector it updates,
        # so reading it costs a third of indexing oMf again
        self._flange_placement = self.data.oMf[self.flange]
        # and its translation, held too: eigenpy's view of the placement's own memory, which every kinematic
        # call rewrites in place (reading `.translation` builds a new view each time, 0.36 µs)
        self._flange_translation = self._flange_placement.translation
        # every joint revolute (as many coordinates as velocities): pinocchio's integrate is then q + v, the
        # same sum (checked bit for bit in tests/test_iiwa_fast_path.py), without the call
        self._vector_configuration = self.model.nq == self.model.nv
        self.q = np.zeros(N_JOINTS)
        self.qd = np.zeros(N_JOINTS)
        self.force_world = np.zeros(3)
        self.contact_angle0: float | None = None

    @property
    def contact(self) -> Contact | None:
        return self._contact

    @contact.setter
    def contact(self, contact: Contact | None) -> None:
        # the surface's geometry as arrays once, not per physics step
        self._contact = contact
        self._normal = None if contact is None else np.asarray(contact.normal, dtype=float)
        self._point_m = None if contact is None else np.asarray(contact.point_m, dtype=float)
        # the normal's components as floats, for the wrench's per-component arithmetic
        self._normal_xyz = None if contact is None else tuple(float(n) for n in self._normal)

    # --------------------------------------------------------------------------------------- kinematics
    def flange_pose(self, q: np.ndarray | None = None):
        pin = self.pin
        q = self.q if q is None else q
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.flange)
        return self.data.oMf[self.flange]

    def jacobian(self, q: np.ndarray | None = None) -> np.ndarray:
        pin = self.pin
        q = self.q if q is None else q
        return pin.computeFrameJacobian(self.model, self.data, q, self.flange, pin.LOCAL_WORLD_ALIGNED)

    def pose_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The flange's position (m, world) and its 6×7 Jacobian (LOCAL_WORLD_ALIGNED) at q in one pass:
        pinocchio's frame Jacobian runs the forward kinematics and places the frame on its way, giving the
        same position `flange_pose` computes (bit for bit: the same products in the same order; checked in
        tests/test_iiwa_fast_path.py), so a physics step or an IK iteration needs one kinematic pass, not two. The
        position is pinocchio's own vector (as `flange_pose` returns its placement): valid until the next
        kinematic call on this robot's data."""
        jac = self.pin.computeFrameJacobian(self.model, self.data, q, self.flange, self._world_aligned)
        return self._flange_translation, jac

    def inverse_kinematics(self, target_m: np.ndarray, q0: np.ndarray, iterations: int = 100) -> np.ndarray:
        """Damped least squares on the flange position (orientation free), from q0: q += Jᵀ(JJᵀ + λI)⁻¹e
        with λ = 1e-4 m², until |e| < 1 µm or `iterations` steps."""
        q = np.array(q0, dtype=float)
        frame_jacobian, model, data = self.pin.computeFrameJacobian, self.model, self.data
        flange, world_aligned, position = self.flange, self._world_aligned, self._flange_translation
        sqrt, solve, damping = math.sqrt, _solve3, IK_DAMPING
        for _ in range(iterations):
            # `pose_and_jacobian` inline (the same call; the position is the held translation's view)
            jac = frame_jacobian(model, data, q, flange, world_aligned)
            error = target_m - position
            # |e| as np.linalg.norm computes it for a real vector (sqrt of e·e), without its dispatch
            if sqrt(error.dot(error)) < IK_TOLERANCE_M:
                break
            jac = jac[:3]
            # ndarray.dot for `@` (MATMUL_DOT): the same BLAS call (dsyrk for J·Jᵀ, dgemv for Jᵀ·x)
            transposed = jac.T
            q = q + transposed.dot(solve(jac.dot(transposed) + damping, error))
        return q

    # ----------------------------------------------------------------------------------------- dynamics
    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        return self.pin.rnea(self.model, self.data, q, qd, qdd)

    def friction(self, qd: np.ndarray) -> np.ndarray:
        # a smooth Coulomb term; qd / 1e-2 as the division by a vector of 1e-2 (the same quotients)
        return self.viscous * qd + self.coulomb * np.tanh(qd / self._coulomb_width)

    def contact_wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """(force on the flange in the world, torque about the normal), both zero off the surface."""
        position, jac = self.pose_and_jacobian(self.q)
        wrench = self._contact_wrench(position, jac)
        if wrench is None:
            return np.zeros(3), np.zeros(3)
        force, torque = wrench
        return force, np.zeros(3) if torque is None else torque

    def _contact_wrench(
        self, position: np.ndarray, jac: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The wrench at the flange placed at `position` with Jacobian `jac` (at self.q); None off the
        surface (and with no contact), so that a step adds nothing rather than Jᵀ·0; the torque None on a
        surface without torsion."""
        contact = self.contact
        if contact is None:
            return None
        normal = self._normal
        # ndarray.dot is np.dot (the same product), without the module function's dispatch
        depth = float((self._point_m - position).dot(normal))
        if depth <= 0:
            self.contact_angle0 = None
            return None
        velocity = jac[:3].dot(self.qd)  # `@` as ndarray.dot (MATMUL_DOT)
        normal_speed = -float(velocity.dot(normal))
        magnitude = max(0.0, contact.stiffness_n_per_m * depth + contact.damping_ns_per_m * normal_speed)
        # tangential = v + (n·... )n and force = m·n − c·tangential, component by component in floats: the
        # same IEEE products and sums numpy's elementwise ufuncs make (no reduction, no reordering), without
        # four ufunc calls on 3-vectors
        friction = contact.friction_ns_per_m
        vx, vy, vz = velocity.tolist()
        nx, ny, nz = self._normal_xyz
        force = np.array(
            [
                magnitude * nx - friction * (vx + normal_speed * nx),
                magnitude * ny - friction * (vy + normal_speed * ny),
                magnitude * nz - friction * (vz + normal_speed * nz),
            ]
        )
        torque = None  # no torsion: `step` adds no torque term, `contact_wrench` reports zeros
        if contact.torsion_nm_per_rad > 0:
            angle = float(self.q[6])
            if self.contact_angle0 is None:
                self.contact_angle0 = angle
            torque = -contact.torsion_nm_per_rad * (angle - self.contact_angle0) * normal
        return force, torque

    def step(self, tau: np.ndarray) -> np.ndarray:
        """Apply joint torques for one step; returns the torques actually applied (after the limits).

        One kinematic pass gives the contact's position and the Jacobian that maps its wrench to joint
        torques (the same q); a zero wrench (off the surface) or a zero torque (a surface without torsion)
        is left out rather than added as Jᵀ·0: x + ±0 is x (a zero's sign aside, which aba's sums absorb),
        so the trajectory is the same to the bit (tests/test_iiwa_fast_path.py)."""
        pin = self.pin
        q, qd = self.q, self.qd
        applied = np.minimum(np.maximum(tau, self.tau_min), self.tau_max)  # np.clip's definition
        # `pose_and_jacobian` inline (the same call)
        jac = pin.computeFrameJacobian(self.model, self.data, q, self.flange, self._world_aligned)
        wrench = self._contact_wrench(self._flange_translation, jac)
        # `friction` inline (the same expression)
        generalized = applied - (self.viscous * qd + self.coulomb * np.tanh(qd / self._coulomb_width))
        if wrench is None:
            self.force_world = np.zeros(3)
        else:
            force, torque = wrench
            self.force_world = force
            external = jac[:3].T.dot(force)  # `@` as ndarray.dot (MATMUL_DOT)
            if self._contact.torsion_nm_per_rad > 0:  # else the torque is 0 and Jᵀ·0 adds nothing
                external = external + jac[3:].T.dot(torque)
            generalized = generalized + external
        qdd = pin.aba(self.model, self.data, q, qd, generalized)
        dt = self._dt_joints  # dt as a vector: the same products as the float's
        qd = qd + dt * qdd
        self.qd = qd
        step_rad = qd * dt
        self.q = q + step_rad if self._vector_configuration else pin.integrate(self.model, q, step_rad)
        return applied

    def mass_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        q = self.q if q is None else q
        matrix = self.pin.crba(self.model, self.data, q)
        return np.triu(matrix) + np.triu(matrix, 1).T
