"""The seeds' reported numbers, as printed (`../shared/seeds/`), for the report to stand beside flexid's.

These are the papers' claims, not measurements of this run; the report labels them so. Where a seed is
inconsistent with itself, the inconsistency is listed here with the seed's own numbers, so the report can
state it rather than pick the flattering reading.
"""

from __future__ import annotations

# Seed 001: a 2-link, 3-DOF flexible arm identified with Levenberg–Marquardt networks.
SEED_001 = {
    "sample_period_s": 0.01,
    "wave_prior_s": [0.000175, 0.109, 0.073],
    "lead_candidates_s": [0.28, 0.29, 0.30],
    "best_lead_s": 0.29,
    # Table 3 (the first of two tables so numbered): test-data MSE at each lead
    "forward_test_mse": {"0.28": 9.9402e-06, "0.29": 2.739e-06, "0.30": 1.0036e-04},
    "inverse_test_mse": {"0.28": 0.01554, "0.29": 0.0058988, "0.30": 0.0084634},
    # Table 4: circle fitted to the tip path, centre (Y, Z) and radius, metres
    "circle": {
        "network": {"centre_yz_m": [-0.0016, 0.8069], "radius_m": 0.1490},
        "inverse_kinematics": {"centre_yz_m": [-0.0062, 0.8247], "radius_m": 0.1433},
        "desired": {"centre_yz_m": [0.00055983, 0.8000], "radius_m": 0.1500},
    },
}

# Seed 000: 7-DOF teleoperation, RNN delay estimator, DQN torque corrections against a Smith predictor.
SEED_000 = {
    "delay_rnn_mae_ms": 7.0,
    # regime: force error E_f (N), trajectory error E_q (rad), energy (N²·m²·s), stability (s)
    "dqn": {
        "constant": {"force_rms_n": 0.32, "joint_rms_rad": 0.005, "energy": 1.24, "stable_s": 12},
        "variable": {"force_rms_n": 0.48, "joint_rms_rad": 0.008, "energy": 1.39, "stable_s": 11},
        "burst": {"force_rms_n": 0.60, "joint_rms_rad": 0.011, "energy": 1.58, "stable_s": 10},
    },
    "smith_variable": {"force_rms_n": 0.68, "joint_rms_rad": 0.015, "energy": 1.70},
    "claimed_force_reduction": 0.42,
}


def inconsistencies() -> list[str]:
    """What the seeds say against themselves, computed from their own numbers."""
    dqn, smith = SEED_000["dqn"]["variable"], SEED_000["smith_variable"]
    reduction = 1 - dqn["force_rms_n"] / smith["force_rms_n"]
    energy_change = dqn["energy"] / smith["energy"] - 1
    return [
        f"Seed 000 claims a {SEED_000['claimed_force_reduction']:.0%} force-error reduction against the Smith "
        f"predictor; its own table (variable delay, {dqn['force_rms_n']} N against {smith['force_rms_n']} N) "
        f"gives {reduction:.1%}.",
        f"Seed 000 says energy 'rose only 10 %'; its table shows {dqn['energy']} against the Smith predictor's "
        f"{smith['energy']} N²·m²·s, {energy_change:+.0%}.",
        "Seed 001's equation 10 gives the torsional wave speed as sqrt(E/ρ) (that is the longitudinal speed; "
        "torsion travels at sqrt(G/ρ)), and equation 11's sqrt(EI/ρA) has units m²/s, not m/s: a bending "
        "speed depends on frequency.",
        "Seed 001 prints two different tables as 'Table 3' (mean squared errors, and circle fits), and its "
        "Table 4 repeats the circle fit.",
        "Seed 001's Table 1 (link-1 radius 0.5 mm; drive springs 1.6e-4 and 0.71e-4 N·m/rad) cannot hold the arm "
        "up under gravity; flexid's simulation refuses those values by name.",
        "Seed 001's 'ten hidden layers' is most likely MATLAB fitnet(10): ten neurons in one hidden layer.",
    ]
