"""Benchmark `export`: per-call latency of each exported artifact, one sample per call, in onnxruntime and in
torch (the `torch.export` program, and the eager in-memory module beside it), against the control period
the artifact must fit (metadata.json's control_period_s: 2 ms for the teleoperation models, the encoder
period for the arm). One thread each, as in a control loop. Writes reports/bench/export.json."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.artifacts.standalone import Artifact, verify
from pipeline.bench.record import write_bench

log = logging.getLogger("flexid.bench")


def _single_sample(artifact: Artifact) -> dict[str, np.ndarray]:
    """The first held-back example, as a batch of one (recurrent states: the batch axis is the second)."""
    examples = np.load(artifact.folder / artifact.metadata["examples"]["file"])
    feed = {}
    for spec in artifact.metadata["inputs"]:
        value = examples[f"input.{spec['name']}"]
        axis = spec["shape"].index("batch")
        feed[spec["name"]] = np.ascontiguousarray(np.take(value, [0], axis=axis))
    return feed


def time_calls(
    call: Callable[[], object], calls: int, period_us: float | None = None, warmup: int = 50
) -> dict[str, float]:
    for _ in range(warmup):
        call()
    times = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter_ns()
        call()
        times[i] = time.perf_counter_ns() - start
    times_us = times / 1e3
    return {
        "median_us": round(float(np.median(times_us)), 2),
        "p99_us": round(float(np.percentile(times_us, 99)), 2),
        "max_us": round(float(np.max(times_us)), 2),
        "calls": calls,
        **(
            {"fraction_over_period": round(float(np.mean(times_us > period_us)), 5)}
            if period_us is not None
            else {}
        ),
    }


def _eager(folder: Path, name: str, models_dir: Path, metadata: dict):
    """The in-memory module the artifact was exported from, rebuilt from its model folder (if it is there)."""
    from pipeline.artifacts import modules

    source = models_dir / name
    if not (source / "config.json").is_file():
        return None
    if metadata["kind"] == "feedforward":
        return modules.feedforward(source, name).module
    if metadata["kind"] == "recurrent_step":
        return modules.delay_gru(source, name).module
    if metadata["kind"] == "q_policy":
        return modules.dqn_policy(source, name).module
    return None


def run(artifacts_dir: Path, models_dir: Path, calls: int) -> dict:
    import onnxruntime
    import torch

    torch.set_num_threads(1)
    results: dict = {
        "load_average_1min_before": round(os.getloadavg()[0], 2),
        "note": (
            "onnxruntime and torch_export: a call of the verified artifact through flexid_artifact.py's "
            "Artifact.run (input checks included); onnxruntime_session: the bare InferenceSession.run; "
            "torch_eager: the in-memory module the artifact was exported from. The machine is shared: the p99 "
            "and max include other processes' preemptions (see the load average)"
        ),
        "calls_per_measurement": calls,
        "threads": 1,
        "onnxruntime": onnxruntime.__version__,
        "torch": torch.__version__,
        "artifacts": {},
    }
    folders = sorted(p for p in Path(artifacts_dir).iterdir() if (p / "metadata.json").is_file())
    if not folders:
        raise FileNotFoundError(f"{artifacts_dir}: no artifact folders (run `dvc repro export` first)")
    for folder in folders:
        name = folder.name
        entry: dict = {}
        period_us = verify(folder)["control_period_s"] * 1e6
        for backend in ("onnxruntime", "torch"):
            artifact = Artifact(folder, backend)
            feed = _single_sample(artifact)
            entry[backend if backend == "onnxruntime" else "torch_export"] = time_calls(
                lambda a=artifact, f=feed: a.run(**f), calls, period_us
            )
            if backend == "onnxruntime":
                typed = artifact._check(feed)
                session = artifact._session
                entry["onnxruntime_session"] = time_calls(
                    lambda s=session, f=typed: s.run(None, f), calls, period_us
                )
        metadata = artifact.metadata
        eager = _eager(folder, name, Path(models_dir), metadata)
        if eager is not None:
            tensors = [torch.from_numpy(feed[s["name"]].astype(s["dtype"])) for s in metadata["inputs"]]

            def call(m=eager, t=tensors):
                with torch.no_grad():
                    return m(*t)

            entry["torch_eager"] = time_calls(call, calls, period_us)
        entry["control_period_us"] = period_us
        for key in ("onnxruntime", "onnxruntime_session", "torch_export", "torch_eager"):
            if key in entry:
                entry[key]["p99_fraction_of_period"] = round(entry[key]["p99_us"] / period_us, 5)
        entry["torch_export_over_onnxruntime_median"] = round(
            entry["torch_export"]["median_us"] / entry["onnxruntime"]["median_us"], 3
        )
        log.info(
            "%s: onnxruntime %.1f µs, torch.export %.1f µs (median per call), control period %.0f µs",
            name,
            entry["onnxruntime"]["median_us"],
            entry["torch_export"]["median_us"],
            period_us,
        )
        results["artifacts"][name] = entry
    results["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    return results


def main(artifacts_dir: Path, models_dir: Path, calls: int) -> dict:
    results = run(artifacts_dir, models_dir, calls)
    path = write_bench("export", results)
    for name, entry in results["artifacts"].items():
        line = ", ".join(
            f"{k} {entry[k]['median_us']:.1f} µs (p99 {entry[k]['p99_us']:.1f})"
            for k in ("onnxruntime", "torch_export", "torch_eager")
            if k in entry
        )
        print(f"{name}: {line}; control period {entry['control_period_us']:.0f} µs")
    print(f"wrote {path}")
    return results
