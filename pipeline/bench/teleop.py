"""`flexid bench teleop`: environment steps/s beside bare pinocchio aba calls/s (the ratio is the
environment's overhead), and the delay GRU's inference time per control step."""

from __future__ import annotations

import time

import numpy as np
import torch

from pipeline.nn import delay_rnn
from pipeline.sim import iiwa, teleop


def main(steps: int = 2000, window: int = 50, hidden: int = 32) -> dict:
    robot = iiwa.Iiwa()
    pin, model, data = robot.pin, robot.model, robot.data
    rng = np.random.default_rng(0)
    q, qd, tau = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7), rng.uniform(-5, 5, 7)
    start = time.perf_counter()
    for _ in range(steps * 10):
        pin.aba(model, data, q, qd, tau)
    aba_per_s = steps * 10 / (time.perf_counter() - start)

    env = teleop.TeleopEnv(
        teleop.TeleopConfig(task="contour", regime="variable", duration_s=steps / teleop.CONTROL_HZ + 1)
    )
    env.reset(seed=0)
    action = np.full(7, 2)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    env_per_s = steps / (time.perf_counter() - start)
    physics_per_env_step = teleop.PHYSICS_HZ // teleop.CONTROL_HZ

    torch.manual_seed(0)
    net = delay_rnn.DelayGRU(hidden).eval()
    x = torch.zeros(1, window, len(delay_rnn.FEATURES))
    with torch.no_grad():
        for _ in range(20):
            net(x)
        start = time.perf_counter()
        for _ in range(500):
            net(x)
    rnn_ms = (time.perf_counter() - start) / 500 * 1e3
    budget_ms = 1e3 / teleop.CONTROL_HZ
    print("flexid bench teleop")
    print(f"  bare pinocchio aba:            {aba_per_s:>12,.0f} calls/s")
    print(
        f"  environment (contour, 2 ms):   {env_per_s:>12,.0f} steps/s  = {env_per_s * physics_per_env_step:,.0f} "
        f"physics steps/s; overhead per physics step = {aba_per_s / (env_per_s * physics_per_env_step):.1f} aba calls"
    )
    print(f"  real-time factor:              {env_per_s / teleop.CONTROL_HZ:>12.2f}")
    print(
        f"  delay GRU (window {window}, hidden {hidden}): {rnn_ms:.3f} ms per inference, "
        f"{rnn_ms / budget_ms:.1%} of a {budget_ms:g} ms control period"
    )
    return {"aba_per_s": aba_per_s, "env_steps_per_s": env_per_s, "rnn_ms": rnn_ms}
