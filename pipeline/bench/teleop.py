"""`flexid bench teleop`: environment steps/s beside bare pinocchio aba calls/s (the ratio is the
environment's overhead), and the delay estimator's cost per control tick beside the 2 ms control period
(the GRU online, with its base baseline, as a controller would call it), measured in one run and written
to reports/bench/teleop.json with the machine."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.delay import baselines, episodes, network
from pipeline.nn import delay_rnn
from pipeline.sim import iiwa, teleop


def _estimator_ticks(model_dir: Path | None, hidden: int, ticks: int) -> dict:
    """Per-tick cost of the online GRU estimator and of its base alone, on a burst episode."""
    period = 1.0 / teleop.CONTROL_HZ
    spec = episodes.LinkSpec(period, ticks * period + 0.5, 0.0, 0.01, 0.03, 50.0, network.RegimeShape())
    ep = episodes.synthetic("burst", spec, np.random.default_rng(0), "bench")
    obs = ep.log.observed()
    stream = [baselines.StationTick.from_log(obs, k) for k in range(len(ep.log))]
    source = "untrained (architecture only)"
    if model_dir is not None and (model_dir / "model.safetensors").is_file():
        model, config = delay_rnn.load(model_dir)
        base_cfg = config["architecture"]["base"]
        base = baselines.Choice(base_cfg["name"], tuple(base_cfg["params"].items())).online(period)
        hidden = config["architecture"]["hidden"]
        source = str(model_dir)
    else:
        torch.manual_seed(0)
        model = delay_rnn.DelayGRU(hidden).double().eval()
        base = baselines.AgeAware(period)
    torch.set_num_threads(1)
    results, worst = {}, {}
    for label, estimator in (
        ("base_only", base),
        ("gru_with_base", delay_rnn.GRUDelayEstimator(model, base, period)),
    ):
        estimator.reset()
        times = np.empty(len(stream))
        for i, tick in enumerate(stream):
            start = time.perf_counter()
            estimator.update(tick)
            times[i] = time.perf_counter() - start
        results[label] = float(times.mean() * 1e3)
        worst[label] = float(np.percentile(times, 99) * 1e3)
    return {
        "model": source,
        "hidden": hidden,
        "ticks": len(stream),
        "ms_per_tick": results,
        "p99_ms_per_tick": worst,
    }


def main(
    steps: int = 2000, model_dir: Path | None = Path("models/delay_rnn"), out_dir: Path = BENCH_DIR
) -> dict:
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

    est = _estimator_ticks(model_dir, 16, steps)
    budget_ms = 1e3 / teleop.CONTROL_HZ
    gru_ms = est["ms_per_tick"]["gru_with_base"]
    results = {
        "aba_calls_per_s": aba_per_s,
        "env_steps_per_s": env_per_s,
        "env_physics_steps_per_s": env_per_s * physics_per_env_step,
        "aba_calls_per_env_physics_step": aba_per_s / (env_per_s * physics_per_env_step),
        "realtime_factor": env_per_s / teleop.CONTROL_HZ,
        "control_period_ms": budget_ms,
        "delay_estimator": est,
        "gru_ms_per_tick_over_control_period": gru_ms / budget_ms,
        "gru_p99_ms_over_control_period": est["p99_ms_per_tick"]["gru_with_base"] / budget_ms,
        "gru_step_every_ticks": delay_rnn.STEP_TICKS,
    }
    path = write_bench("teleop", results, out_dir)
    print("flexid bench teleop")
    print(f"  bare pinocchio aba:            {aba_per_s:>12,.0f} calls/s")
    print(
        f"  environment (contour, 2 ms):   {env_per_s:>12,.0f} steps/s  = {env_per_s * physics_per_env_step:,.0f} "
        f"physics steps/s; overhead per physics step = {results['aba_calls_per_env_physics_step']:.1f} aba calls"
    )
    print(f"  real-time factor:              {results['realtime_factor']:>12.2f}")
    print(
        f"  delay estimator ({est['model']}, hidden {est['hidden']}): GRU + base {gru_ms:.3f} ms per tick "
        f"(base alone {est['ms_per_tick']['base_only']:.4f} ms), {gru_ms / budget_ms:.1%} of a {budget_ms:g} ms "
        f"control period; 99th percentile {est['p99_ms_per_tick']['gru_with_base']:.3f} ms"
    )
    print(f"  written to {path}")
    return results
