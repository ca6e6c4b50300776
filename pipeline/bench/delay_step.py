"""`flexid bench delay-step`: one step of the delay GRU three ways, in one run on the same inputs: the numpy
float64 step the station runs in its loop (`pipeline.nn.delay_rnn.NumpyGRU`), the eager torch module, and the
exported ONNX artifact in onnxruntime (`pipeline.artifacts.standalone.Artifact`, its session held open across
calls). Prints the per-call median and p99 of each and its ratio to the numpy step, checks that the three
give the same estimates (numpy and torch both float64: to 1e-12 s; the float32 graph: to the export gate's
tolerance), and writes reports/bench/delay_step.json with the machine.

Why the loop keeps the numpy step: a 16-unit GRU is two small matrix products; a torch or onnxruntime call
costs its dispatch (tens of µs) whatever the size, while the control period is 2 ms and the GRU steps every
5 ticks. The artifact is for a runtime without flexid; its numbers here say what that runtime pays.
"""

from __future__ import annotations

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


def _inputs(base: baselines.Choice, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """GRU-rate features and base estimates from a burst session (the regime where the correction moves)."""
    period = 1.0 / teleop.CONTROL_HZ
    ticks = steps * delay_rnn.STEP_TICKS
    spec = episodes.LinkSpec(period, ticks * period, 0.5, 0.01, 0.03, 50.0, network.RegimeShape())
    session = episodes.synthetic("burst", spec, np.random.default_rng(0), "bench")
    obs = session.log.observed()
    b = base.run(obs, period)
    x = delay_rnn.features(obs, b, period)
    keep = np.flatnonzero(np.isfinite(b))[:: delay_rnn.STEP_TICKS][:steps]
    return x[keep], b[keep]


def _timed(step, count: int) -> tuple[np.ndarray, np.ndarray]:
    out, times = np.empty(count), np.empty(count)
    for i in range(count):
        start = time.perf_counter()
        out[i] = step(i)
        times[i] = time.perf_counter() - start
    return out, times


def main(
    model_dir: Path = Path("models/delay_rnn"),
    artifact_dir: Path = Path("models/export/delay_rnn"),
    steps: int = 2000,
    out_dir: Path = BENCH_DIR,
) -> dict:
    from pipeline.artifacts.standalone import Artifact

    model, config = delay_rnn.load(model_dir)
    base_cfg = config["architecture"]["base"]
    base = baselines.Choice(base_cfg["name"], tuple(base_cfg["params"].items()))
    x, b = _inputs(base, steps)
    count = len(x)
    torch.set_num_threads(1)

    numpy_step = delay_rnn.NumpyGRU(model)
    state = {"h": np.zeros(numpy_step.hidden)}

    def numpy_call(i: int) -> float:
        g, state["h"] = numpy_step.step(x[i], state["h"])
        return b[i] * (1.0 + g)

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

    results, estimates = {}, {}
    for name, call in (("numpy_step", numpy_call), ("torch_eager", torch_call), ("onnxruntime", ort_call)):
        estimates[name], times = _timed(call, count)
        results[name] = {
            "median_us_per_call": round(float(np.median(times)) * 1e6, 2),
            "p99_us_per_call": round(float(np.percentile(times, 99)) * 1e6, 2),
        }
    for name in results:
        results[name]["ratio_to_numpy_step"] = round(
            results[name]["median_us_per_call"] / results["numpy_step"]["median_us_per_call"], 2
        )
    agree = {
        "torch_eager_max_abs_s": float(np.max(np.abs(estimates["torch_eager"] - estimates["numpy_step"]))),
        "onnxruntime_max_abs_s": float(np.max(np.abs(estimates["onnxruntime"] - estimates["numpy_step"]))),
    }
    agree["equal"] = bool(
        agree["torch_eager_max_abs_s"] <= FLOAT64_TOLERANCE_S
        and agree["onnxruntime_max_abs_s"] <= FLOAT32_TOLERANCE_S
    )
    report = {
        "model": str(model_dir),
        "artifact": str(artifact_dir),
        "hidden": numpy_step.hidden,
        "calls": count,
        "threads": 1,
        "per_call": results,
        "agreement": agree,
        "tolerance_s": {"float64": FLOAT64_TOLERANCE_S, "float32_graph": FLOAT32_TOLERANCE_S},
        "control_period_ms": 1e3 / teleop.CONTROL_HZ,
        "gru_step_every_ticks": delay_rnn.STEP_TICKS,
    }
    path = write_bench("delay_step", report, out_dir)
    print(f"flexid bench delay-step ({count} GRU steps, hidden {numpy_step.hidden}, one thread)")
    for name, row in results.items():
        print(
            f"  {name:<12} median {row['median_us_per_call']:>8.2f} µs  p99 {row['p99_us_per_call']:>8.2f} µs  "
            f"x{row['ratio_to_numpy_step']:.2f} the numpy step"
        )
    print(
        f"  same estimates: torch {agree['torch_eager_max_abs_s']:.1e} s, onnxruntime "
        f"{agree['onnxruntime_max_abs_s']:.1e} s ({'equal' if agree['equal'] else 'NOT EQUAL'})"
    )
    print(f"  written to {path}")
    if not agree["equal"]:
        raise SystemExit("bench delay-step: the three steps disagree beyond their tolerance")
    return report
