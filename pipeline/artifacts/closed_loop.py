"""Seed 001's Table 4 on the simulated rig: the inverse model drives the flexible arm along the seed's circle,
rigid inverse kinematics drives the same arm along the same circle, and both tip paths are compared with the
desired circle (fitted centre and radius, and RMS path error).

The inverse model is a feedforward controller (as in the seed): its inputs are the *desired* tip positions,
so the whole command sequence is computed before the run and the arm follows it, as it followed the IK
commands in the `simulate` stage. What the model assumes is read from its config: its input taps (frames of
the dataset it was trained on) and the lead its training rows carried (the aligned dataset advanced the tip by
its measured delay, so row t pairs the command at t with the tip at t + lead): the command at t is
model([desired(t + lead − k / fps) for k in taps]).

The tip is measured as the rig measures it: the simulated tracker (noise, dropouts) through
`pipeline.sim.sensors.sample_rig`, valid frames only; the simulator's internal state is not read.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.errors import FlexidError
from pipeline.nn import spec as specs
from pipeline.params import Params, effective_rig
from pipeline.sim import raw_episode, trajectories

log = logging.getLogger("flexid.export")

TIP = "observation.tip_position"


@dataclass(frozen=True)
class Circle:
    centre_yz_m: tuple[float, float]
    radius_m: float


def fit_circle(yz_m: np.ndarray) -> Circle:
    """Geometric least-squares circle through points (n, 2): minimises Σ (|p − c| − r)².

    Started from the algebraic (Kåsa) fit, refined by scipy's least_squares: the algebraic fit alone is
    biased towards smaller radii when the points cover the circle unevenly (a lagging arm dwells at rest)."""
    from scipy.optimize import least_squares

    yz_m = np.asarray(yz_m, dtype=float)
    if len(yz_m) < 3:
        raise FlexidError(f"a circle fit needs at least 3 points, got {len(yz_m)}")
    a = np.column_stack([2 * yz_m, np.ones(len(yz_m))])
    b = np.sum(yz_m**2, axis=1)
    (cy, cz, c), *_ = np.linalg.lstsq(a, b, rcond=None)
    r0 = float(np.sqrt(max(c + cy**2 + cz**2, 1e-12)))

    def residual(p: np.ndarray) -> np.ndarray:
        return np.hypot(yz_m[:, 0] - p[0], yz_m[:, 1] - p[1]) - p[2]

    fit = least_squares(residual, np.array([cy, cz, r0]), method="lm", xtol=1e-12, ftol=1e-12)
    return Circle((float(fit.x[0]), float(fit.x[1])), float(abs(fit.x[2])))


def path_error_m(points_m: np.ndarray, centre_yz_m, radius_m: float, plane_x_m: float) -> np.ndarray:
    """Distance of each 3-D point from the desired circle (in-plane radial error and out-of-plane x error)."""
    radial = np.hypot(points_m[:, 1] - centre_yz_m[0], points_m[:, 2] - centre_yz_m[1]) - radius_m
    return np.hypot(radial, points_m[:, 0] - plane_x_m)


def feedforward_commands(
    model: Callable[[np.ndarray], np.ndarray],
    config: dict,
    desired: Callable[[np.ndarray], np.ndarray],
    time_s: np.ndarray,
    fps: float,
) -> np.ndarray:
    """The inverse model's command at each time: inputs are the desired tip at t + lead − k/fps per tap k."""
    arch = config["architecture"]
    inputs = list(arch["inputs"])
    if inputs != [TIP]:
        raise FlexidError(
            f"closed loop: the inverse model reads {inputs}; the feedforward run supports a model of the desired "
            f"tip ({TIP!r}) only (a model that reads measured signals needs the simulator stepped in the loop)"
        )
    # derived regressors (the rig's rigid IK of the desired tip, say): built per tap from the desired tip
    # as the training rows were (pipeline.nn.spec.input_columns; filtered derivatives are refused there)
    spec = specs.from_config(config) if arch.get("derived") or not arch.get("raw_inputs", True) else None
    if arch.get("output_taps"):
        raise FlexidError(
            "closed loop: the inverse model reads its own past outputs (output taps "
            f"{arch['output_taps']}); the feedforward run supports input taps only"
        )
    lead = np.asarray(config.get("delays_s", {}).get(TIP, [0.0, 0.0, 0.0]), dtype=float).reshape(-1)
    if lead.size == 1:
        lead = np.repeat(lead, 3)
    columns = []
    for k in arch["taps"]:
        at = desired(time_s[:, None] + lead[None, :] - k / fps)  # (n, 3, 3): time per column, then xyz
        tip = np.stack([at[:, c, c] for c in range(3)], axis=1)
        columns.append(tip if spec is None else specs.input_columns(spec, tip, "closed loop"))
    x = np.concatenate(columns, axis=1)
    return np.asarray(model(x), dtype=float)


def _desired_function(params: Params) -> Callable[[np.ndarray], np.ndarray]:
    circle = params.simulate.circle
    duration = trajectories.circle_duration_s(circle)
    yc, zc = circle.centre_yz_m

    def desired(t: np.ndarray) -> np.ndarray:
        # before the start and after the end the target holds (the circle's own settle phases)
        phase = trajectories.circle_phase(np.clip(t, 0.0, duration).ravel(), circle).reshape(np.shape(t))
        return np.stack(
            [
                np.full_like(phase, circle.plane_x_m),
                yc + circle.radius_m * np.cos(phase),
                zc + circle.radius_m * np.sin(phase),
            ],
            axis=-1,
        )

    return desired


def _run_arm(params: Params, trajectory: trajectories.Trajectory, rng_index: int) -> np.ndarray:
    """Simulate the arm on a command sequence; return the tracked tip (valid tracker frames) as (t, xyz)."""
    rng = np.random.default_rng([params.seed, 15, rng_index])
    _, streams = raw_episode.run_rig(effective_rig(params), params.simulate, trajectory, rng)
    tracker = streams.tracker
    keep = tracker.valid
    return np.column_stack([tracker.rig_time_s[keep], tracker.position_m[keep]])


def summarise(tip: np.ndarray, params: Params, desired: Callable[[np.ndarray], np.ndarray]) -> dict:
    """Fitted circle, its errors against the desired circle, and the RMS path error, over the motion.

    The window runs from the start of the motion (the end of the first settle) to the end of the episode, so
    each controller's tip has the final hold to arrive; the first hold is left out (nothing moves yet)."""
    circle = params.simulate.circle
    t, points = tip[:, 0], tip[:, 1:]
    keep = t >= circle.settle_s
    fitted = fit_circle(points[keep, 1:])
    centre = np.asarray(circle.centre_yz_m)
    errors = path_error_m(points[keep], centre, circle.radius_m, circle.plane_x_m)
    # time-synchronous: the tip against where the target was at that instant (a lag counts here, not above)
    tracking = np.linalg.norm(points[keep] - desired(t[keep]), axis=1)
    return {
        "centre_yz_m": [round(v, 6) for v in fitted.centre_yz_m],
        "radius_m": round(fitted.radius_m, 6),
        "radius_error_mm": round(abs(fitted.radius_m - circle.radius_m) * 1e3, 3),
        "centre_error_mm": round(float(np.hypot(*(np.asarray(fitted.centre_yz_m) - centre))) * 1e3, 3),
        "rms_path_error_mm": round(float(np.sqrt(np.mean(errors**2))) * 1e3, 3),
        "max_path_error_mm": round(float(np.max(errors)) * 1e3, 3),
        "rms_tracking_error_mm": round(float(np.sqrt(np.mean(tracking**2))) * 1e3, 3),
        "frames": int(keep.sum()),
    }


def table4(
    params: Params, inverse_model: Callable[[np.ndarray], np.ndarray], config: dict, fps: float
) -> dict:
    """Run the inverse model and rigid IK on the same arm along the seed's circle; the seed's Table 4."""
    sim = params.simulate
    rig = effective_rig(params)
    ik = trajectories.circle(rig, sim.circle, sim.sensors.command_rate_hz, "circle_ik")
    desired = _desired_function(params)
    command = feedforward_commands(inverse_model, config, desired, ik.time_s, fps)
    nn = trajectories.Trajectory("circle_inverse_model", "circle", ik.time_s, command, ik.tip_target_m)
    log.info("closed loop: the inverse model drives the arm along the circle (%.1f s)", ik.duration_s)
    tip_nn = _run_arm(params, nn, 0)
    log.info("closed loop: rigid inverse kinematics drives the same arm")
    tip_ik = _run_arm(params, ik, 1)
    circle = sim.circle
    seed = {
        "inverse_model": {"centre_yz_m": [-0.0016, 0.8069], "radius_m": 0.1490},
        "rigid_ik": {"centre_yz_m": [-0.0062, 0.8247], "radius_m": 0.1433},
        "desired": {"centre_yz_m": [0.00055983, 0.8000], "radius_m": 0.1500},
    }
    for entry in seed.values():
        entry["radius_error_mm"] = round(abs(entry["radius_m"] - 0.15) * 1e3, 2)
        entry["centre_error_mm"] = round(
            float(np.hypot(entry["centre_yz_m"][0], entry["centre_yz_m"][1] - 0.8)) * 1e3, 2
        )
    return {
        "desired": {"centre_yz_m": list(circle.centre_yz_m), "radius_m": circle.radius_m},
        "inverse_model": summarise(tip_nn, params, desired),
        "rigid_ik": summarise(tip_ik, params, desired),
        "lead_s": np.asarray(config.get("delays_s", {}).get(TIP, [0.0])).reshape(-1).tolist(),
        "taps_frames": list(config["architecture"]["taps"]),
        "tip_measured_by": "the simulated tracker (noise, dropouts), valid frames from the end of the first settle",
        "seed_table4": seed,
        "note": (
            "path error: distance of each tracked tip position from the desired circle (timing ignored); "
            "tracking error: distance from the target at the same instant (rigid IK's servo lag counts). "
            "Seed centre errors here are Euclidean in (Y, Z); the seed's 6.9 / 24.7 mm are the Z offsets alone. "
            "The desired circle is the one the simulate stage also drives with rigid IK (episode circle_00, part "
            "of the fit's training data as the measured tip, not as this desired path)"
        ),
    }
