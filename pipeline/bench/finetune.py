"""`flexid bench finetune`: the DQN's training throughput on this machine, measured side by side in one run:
environment decisions/s (each 5 control periods of the simulated iiwa plus a delay-GRU update), the learner's
gradient updates/s (batch 64), and how gymnasium's vector environments scale from one environment to two
(SyncVectorEnv steps them in turn; AsyncVectorEnv in one process each). Writes reports/bench/finetune.json."""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from pipeline.bench.record import write_bench
from pipeline.params import load_params
from pipeline.rl import dqn, train
from pipeline.rl.env import OBS_DIM
from pipeline.rl.estimator import load_delay_estimator
from pipeline.sim import iiwa, teleop


def make_env(params_path: Path, delay_model: Path, duration_s: float) -> gym.Env:
    """One finetune environment (module level, so AsyncVectorEnv can pickle it into a worker)."""
    params = load_params(params_path)
    estimator = load_delay_estimator(delay_model)
    return train.make_env(params.finetune, estimator, duration_s)


def _time_vector(vector: gym.vector.VectorEnv, decisions: int, seed: int) -> float:
    vector.reset(seed=seed)
    rng = np.random.default_rng(seed)
    shape = vector.action_space.shape
    vector.step(rng.integers(0, 5, shape))  # warm: the first step builds the workers' state
    start = time.perf_counter()
    for _ in range(decisions):
        vector.step(rng.integers(0, 5, shape))
    elapsed = time.perf_counter() - start
    vector.close()
    return vector.num_envs * decisions / elapsed


def main(
    params_path: Path,
    delay_model: Path,
    decisions: int = 400,
    updates: int = 500,
    out_dir: Path | None = None,
) -> dict:
    params = load_params(params_path)
    cfg = params.finetune
    duration_s = (decisions + 2) * cfg.action_every / teleop.CONTROL_HZ + 0.5  # no reset while timing
    factory = functools.partial(make_env, Path(params_path), Path(delay_model), duration_s)

    env = factory()
    env.reset(options={"rng": np.random.default_rng(0)})
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(decisions):
        env.step(rng.integers(0, len(cfg.levels_nm), iiwa.N_JOINTS))
    env_per_s = decisions / (time.perf_counter() - start)

    agent = dqn.BranchingDQN(
        OBS_DIM, iiwa.N_JOINTS, len(cfg.levels_nm), tuple(cfg.hidden), cfg.lr, cfg.gamma, cfg.target_every, 0
    )
    buffer = dqn.ReplayBuffer(4 * cfg.batch, OBS_DIM, iiwa.N_JOINTS, np.random.default_rng(0))
    for _ in range(4 * cfg.batch):
        buffer.add(rng.normal(size=OBS_DIM), rng.integers(0, 5, 7), -1.0, rng.normal(size=OBS_DIM), False)
    agent.update(buffer.sample(cfg.batch))
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(cfg.batch))
    updates_per_s = updates / (time.perf_counter() - start)

    vector = {}
    for kind, cls in (("sync", gym.vector.SyncVectorEnv), ("async", gym.vector.AsyncVectorEnv)):
        for n in (1, 2):
            vector[f"{kind}_{n}"] = _time_vector(cls([factory] * n), decisions, seed=n)
    results = {
        "decision_control_periods": cfg.action_every,
        "env_decisions_per_s": env_per_s,
        "env_control_periods_per_s": env_per_s * cfg.action_every,
        "real_time_factor": env_per_s * cfg.action_every / teleop.CONTROL_HZ,
        "gradient_updates_per_s": updates_per_s,
        "batch": cfg.batch,
        "hidden": cfg.hidden,
        "vector_env_decisions_per_s": vector,
        "scaling_1_to_2": {
            "sync": vector["sync_2"] / vector["sync_1"],
            "async": vector["async_2"] / vector["async_1"],
        },
        "updates_per_decision_affordable": updates_per_s / env_per_s,
        "load_average_1min_at_end": os.getloadavg()[0],
        "note": "the machine's 2 cores are shared; the load average says how busy they were",
    }
    path = write_bench("finetune", results) if out_dir is None else write_bench("finetune", results, out_dir)
    print("flexid bench finetune")
    print(
        f"  environment:      {env_per_s:>9,.0f} decisions/s = {env_per_s * cfg.action_every:,.0f} control periods/s"
    )
    print(
        f"  learner:          {updates_per_s:>9,.0f} gradient updates/s (batch {cfg.batch}, hidden {cfg.hidden})"
    )
    for kind in ("sync", "async"):
        print(
            f"  {kind:5s} vector env: 1 env {vector[f'{kind}_1']:,.0f}/s, 2 envs {vector[f'{kind}_2']:,.0f}/s "
            f"(×{results['scaling_1_to_2'][kind]:.2f})"
        )
    print(f"  load average (1 min): {results['load_average_1min_at_end']:.1f}; written to {path}")
    return results
