"""`flexid bench delay-step`: one step of the delay GRU four ways, in one run on the same inputs: the bare
numpy float64 step (`pipeline.nn.delay_rnn.NumpyGRU.step`), the in-loop step (the estimator's `update` on a
GRU tick, as `Teleop` calls it through `pipeline.rl.estimator`: the base estimate, the features from the
station's tick, their compression and the step), the eager torch module, and the exported ONNX artifact in
onnxruntime (`pipeline.artifacts.standalone.Artifact`, its session held open across calls). The four are
timed in interleaved blocks of steps (the order rotated per block), so the shared machine's load falls on
all alike. Prints the per-call median and p99 of each and its ratio to the bare step, checks that they give
the same estimates (numpy, the in-loop estimator and torch all float64: to 1e-12 s; the float32 graph: to
the export gate's tolerance), and writes reports/bench/delay_step.json with the machine and its load.

Why the loop keeps the numpy step: a 16-unit GRU is two small matrix products; a torch or onnxruntime call
costs its dispatch (tens of µs) whatever the size, while the control period is 2 ms and the GRU steps every
5 ticks. The artifact is for a runtime without flexid; its numbers here say what that runtime pays.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.bench.record import BENCH_DIR, write_bench
from pipeline.delay import baselines, episodes, network
from pipeline.nn import delay_rnn
from pipeline.sim import teleop

FLOAT64_TOLERANCE_S = 1e-12  # numpy and torch run the same float64 equations
FLOAT32_TOLERANCE_S = 1e-5  # the export gate's delay_s tolerance (params.yaml export.tolerance.delay_s)
TARGET_IN_LOOP_RATIO = 2.0  # issue 26: the in-loop GRU step at most 2x the bare numpy step
BLOCK_STEPS = 100  # steps per runtime per turn of the interleaving
WARM_STEPS = 50  # GRU steps before the timed ones: the base's first estimate waits for the first reply


def _session(base: baselines.Choice, steps: int):
    """A burst session (the regime where the correction moves) of `steps` GRU steps after the base's first
    estimate: the station's observations, the base estimates and the features, per tick."""
    period = 1.0 / teleop.CONTROL_HZ
    ticks = (steps + WARM_STEPS) * delay_rnn.STEP_TICKS
    spec = episodes.LinkSpec(period, ticks * period, 0.5, 0.01, 0.03, 50.0, network.RegimeShape())
    session = episodes.synthetic("burst", spec, np.random.default_rng(0), "bench")
    obs = session.log.observed()
    b = base.run(obs, period)
    return obs, b, delay_rnn.features(obs, b, period)


def _interleaved(calls: dict, count: int, block: int) -> tuple[dict, dict]:
    """Each runtime's `call(i)` for i in 0..count-1, its estimate and its wall time, in blocks of `block`
    steps taken in turn (the order rotated per block); `after(i)`, where a runtime has one, runs untimed
    after each call (the in-loop estimator's hold ticks, which time themselves)."""
    names = list(calls)
    estimates = {name: np.empty(count) for name in names}
    times = {name: np.empty(count) for name in names}
    for n, first in enumerate(range(0, count, block)):
        for name in names[n % len(names) :] + names[: n % len(names)]:
            call, after = calls[name]
            for i in range(first, min(first + block, count)):
                start = time.perf_counter()
                estimates[name][i] = call(i)
                times[name][i] = time.perf_counter() - start
                if after is not None:
                    after(i)
    return estimates, times


def main(
    model_dir: Path = Path("models/delay_rnn"),
    artifact_dir: Path = Path("models/export/delay_rnn"),
    steps: int = 2000,
    out_dir: Path = BENCH_DIR,
) -> dict:
    from pipeline.artifacts.standalone import Artifact
    from pipeline.rl.estimator import load_delay_estimator

    model, config = delay_rnn.load(model_dir)
    base_cfg = config["architecture"]["base"]
    base = baselines.Choice(base_cfg["name"], tuple(base_cfg["params"].items()))
    obs, b_all, x_all = _session(base, steps)
    # the GRU's ticks: every STEP_TICKS-th from the session's start, the last `steps` of them (the base
    # defined there); the in-loop estimator runs every tick from the start, the others these ticks only
    gru_ticks = np.arange(0, len(b_all), delay_rnn.STEP_TICKS)[-steps:]
    assert np.all(np.isfinite(b_all[gru_ticks])), "the timed steps start before the base's first estimate"
    x, b = x_all[gru_ticks], b_all[gru_ticks]
    count = len(x)
    torch.set_num_threads(1)
    load_before = os.getloadavg()

    numpy_step = delay_rnn.NumpyGRU(model)
    state = {"h": np.zeros(numpy_step.hidden)}

    def numpy_call(i: int) -> float:
        g, state["h"] = numpy_step.step(x[i], state["h"])
        return b[i] * (1.0 + g)

    # the loop's estimator, loaded as Teleop's callers load it, run over every tick up to the first timed one
    in_loop = load_delay_estimator(model_dir)
    in_loop.reset()
    ticks = [baselines.StationTick.from_log(obs, k) for k in range(len(b_all))]
    for k in range(gru_ticks[0]):
        in_loop.update(ticks[k])
    hold_times: list[float] = []

    def in_loop_call(i: int) -> float:
        return in_loop.update(ticks[gru_ticks[i]])

    def in_loop_hold(i: int) -> None:
        for k in range(gru_ticks[i] + 1, min(gru_ticks[i] + delay_rnn.STEP_TICKS, len(ticks))):
            start = time.perf_counter()
            in_loop.update(ticks[k])
            hold_times.append(time.perf_counter() - start)

    model = model.double().eval()
    eager = {"h": torch.zeros(1, 1, numpy_step.hidden, dtype=torch.float64)}

    def torch_call(i: int) -> float:
        with torch.no_grad():
            g, eager["h"] = model(torch.from_numpy(x[i][None, None]), eager["h"])
        return b[i] * (1.0 + float(g[0, 0]))

    artifact = Artifact(artifact_dir, "onnxruntime", threads=1)
    held = {"h": np.zeros((1, 1, numpy_step.hidden), dtype=np.float32)}

    def ort_call(i: int) -> float:
        out = artifact.run(
            features=x[i][None].astype(np.float32),
            base_s=np.array([b[i]], dtype=np.float32),
            hidden=held["h"],
        )
        held["h"] = out["next_hidden"]
        return float(out["delay_s"][0])

    # the states of the others start at zero at the first timed step; the in-loop one carries its warm-up,
    # so its estimates are compared with the batch form over the whole session instead
    estimates, times = _interleaved(
        {
            "numpy_step": (numpy_call, None),
            "in_loop_step": (in_loop_call, in_loop_hold),
            "torch_eager": (torch_call, None),
            "onnxruntime": (ort_call, None),
        },
        count,
        BLOCK_STEPS,
    )
    load_after = os.getloadavg()
    results = {}
    for name, t in times.items():
        results[name] = {
            "median_us_per_call": round(float(np.median(t)) * 1e6, 2),
            "p99_us_per_call": round(float(np.percentile(t, 99)) * 1e6, 2),
        }
    for name in results:
        results[name]["ratio_to_numpy_step"] = round(
            results[name]["median_us_per_call"] / results["numpy_step"]["median_us_per_call"], 2
        )
    hold = np.asarray(hold_times)
    results["in_loop_hold_tick"] = {
        "median_us_per_call": round(float(np.median(hold)) * 1e6, 2),
        "p99_us_per_call": round(float(np.percentile(hold, 99)) * 1e6, 2),
        "note": "update() on the ticks between GRU steps (the base estimate, the held correction)",
    }
    batch = delay_rnn.predict(model, x_all[None], b_all[None])[0][gru_ticks]
    agree = {
        "torch_eager_max_abs_s": float(np.max(np.abs(estimates["torch_eager"] - estimates["numpy_step"]))),
        "onnxruntime_max_abs_s": float(np.max(np.abs(estimates["onnxruntime"] - estimates["numpy_step"]))),
        "in_loop_vs_batch_max_abs_s": float(np.max(np.abs(estimates["in_loop_step"] - batch))),
    }
    agree["equal"] = bool(
        agree["torch_eager_max_abs_s"] <= FLOAT64_TOLERANCE_S
        and agree["in_loop_vs_batch_max_abs_s"] <= FLOAT64_TOLERANCE_S
        and agree["onnxruntime_max_abs_s"] <= FLOAT32_TOLERANCE_S
    )
    report = {
        "model": str(model_dir),
        "artifact": str(artifact_dir),
        "hidden": numpy_step.hidden,
        "calls": count,
        "threads": 1,
        "block_steps": BLOCK_STEPS,
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in load_after],
        "target_in_loop_ratio_at_most": TARGET_IN_LOOP_RATIO,
        "per_call": results,
        "agreement": agree,
        "tolerance_s": {"float64": FLOAT64_TOLERANCE_S, "float32_graph": FLOAT32_TOLERANCE_S},
        "control_period_ms": 1e3 / teleop.CONTROL_HZ,
        "gru_step_every_ticks": delay_rnn.STEP_TICKS,
    }
    path = write_bench("delay_step", report, out_dir)
    print(
        f"flexid bench delay-step ({count} GRU steps, hidden {numpy_step.hidden}, one thread, interleaved "
        f"blocks of {BLOCK_STEPS}, load {load_before[0]:.2f})"
    )
    for name, row in results.items():
        ratio = f"  x{row['ratio_to_numpy_step']:.2f} the numpy step" if "ratio_to_numpy_step" in row else ""
        print(
            f"  {name:<17} median {row['median_us_per_call']:>8.2f} µs  p99 {row['p99_us_per_call']:>8.2f} µs"
            f"{ratio}"
        )
    print(
        f"  same estimates: torch {agree['torch_eager_max_abs_s']:.1e} s, in-loop vs batch "
        f"{agree['in_loop_vs_batch_max_abs_s']:.1e} s, onnxruntime {agree['onnxruntime_max_abs_s']:.1e} s "
        f"({'equal' if agree['equal'] else 'NOT EQUAL'})"
    )
    print(f"  written to {path}")
    if not agree["equal"]:
        raise SystemExit("bench delay-step: the steps disagree beyond their tolerance")
    return report
