"""Rigid kinematics of the 2-link, 3-DOF arm (joint 1 about the vertical, joints 2 and 3 horizontal).

Angles, as the rig's encoders report them: q1 is the yaw of the arm plane about +z, q2 the elevation of
link 1 above the horizontal, q3 the angle of link 2 relative to link 1 (positive bends it upwards). The
shoulder (joint 2) sits on the joint-1 axis at height `shoulder_height_m`. This is the model inverse
kinematics uses to turn a tip target into joint commands; the real (flexible) arm departs from it.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import FlexidError


def forward(q: np.ndarray, link_lengths_m: tuple[float, float], shoulder_height_m: float) -> np.ndarray:
    """Tip position (..., 3) in metres for joint angles q (..., 3) in radians."""
    q = np.asarray(q, dtype=float)
    l1, l2 = link_lengths_m
    reach = l1 * np.cos(q[..., 1]) + l2 * np.cos(q[..., 1] + q[..., 2])
    height = shoulder_height_m + l1 * np.sin(q[..., 1]) + l2 * np.sin(q[..., 1] + q[..., 2])
    return np.stack([reach * np.cos(q[..., 0]), reach * np.sin(q[..., 0]), height], axis=-1)


def inverse(
    tip_m: np.ndarray, link_lengths_m: tuple[float, float], shoulder_height_m: float, elbow_up: bool = True
) -> np.ndarray:
    """Joint angles (..., 3) that put the rigid arm's tip at `tip_m` (..., 3); refuses unreachable points."""
    tip_m = np.asarray(tip_m, dtype=float)
    l1, l2 = link_lengths_m
    reach = np.hypot(tip_m[..., 0], tip_m[..., 1])
    dz = tip_m[..., 2] - shoulder_height_m
    cos_q3 = (reach**2 + dz**2 - l1**2 - l2**2) / (2 * l1 * l2)
    if np.any(np.abs(cos_q3) > 1):
        worst = float(np.max(np.hypot(reach, dz)))
        raise FlexidError(
            f"inverse kinematics: target out of reach (distance {worst:.3f} m from the shoulder, "
            f"links {l1} + {l2} m)"
        )
    q3 = np.arccos(np.clip(cos_q3, -1.0, 1.0))
    if elbow_up:
        q3 = -q3
    q2 = np.arctan2(dz, reach) - np.arctan2(l2 * np.sin(q3), l1 + l2 * np.cos(q3))
    q1 = np.arctan2(tip_m[..., 1], tip_m[..., 0])
    return np.stack([q1, q2, q3], axis=-1)


def joint_axis_world(q1: float) -> np.ndarray:
    """Unit axis of joints 2 and 3 in the world: horizontal, normal to the arm plane, positive lifts the arm."""
    return np.array([np.sin(q1), -np.cos(q1), 0.0])


def link_directions(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors along link 1 and link 2 for joint angles q (3,)."""
    c1, s1 = np.cos(q[0]), np.sin(q[0])
    a2, a23 = q[1], q[1] + q[2]
    d1 = np.array([c1 * np.cos(a2), s1 * np.cos(a2), np.sin(a2)])
    d2 = np.array([c1 * np.cos(a23), s1 * np.cos(a23), np.sin(a23)])
    return d1, d2
