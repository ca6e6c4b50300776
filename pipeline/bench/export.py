"""Benchmark `export`: per-call latency of each exported artifact, one sample per call, in onnxruntime and in
torch (the `torch.export` program, and the eager in-memory module beside it), against the control period
the artifact must fit (metadata.json's control_period_s: 2 ms for the teleoperation models, the encoder
period for the arm). One thread each, as in a control loop. `Artifact.run` (its onnxruntime session opened
once with the artifact and reused by every call) is timed beside the bare `InferenceSession.run` on the
same feed, their ratio being what flexid's input checks cost. The runtimes of one artifact are timed in
interleaved blocks of calls (the order rotated per block), so the shared machine's load falls on all
alike; their outputs are checked equal (the two onnxruntime calls bit for bit). Writes
reports/bench/export.json."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.artifacts.standalone import Artifact, verify
from pipeline.bench.record import BENCH_DIR, write_bench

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


BLOCK_CALLS = 100  # calls per runtime per turn of the interleaving
WARMUP_CALLS = 50


def _stats(times_us: np.ndarray, period_us: float | None) -> dict[str, float]:
    return {
        "median_us": round(float(np.median(times_us)), 2),
        "p99_us": round(float(np.percentile(times_us, 99)), 2),
        "max_us": round(float(np.max(times_us)), 2),
        "calls": len(times_us),
        **(
            {"fraction_over_period": round(float(np.mean(times_us > period_us)), 5)}
            if period_us is not None
            else {}
        ),
    }


def time_interleaved(
    calls: dict[str, Callable[[], object]], count: int, period_us: float | None = None
) -> dict[str, dict[str, float]]:
    """`count` timed calls of each, in blocks of BLOCK_CALLS taken in turn (the order rotated per block),
    after WARMUP_CALLS untimed ones each; per call: median, p99, max (µs) and the share over the period."""
    names = list(calls)
    for name in names:
        for _ in range(WARMUP_CALLS):
            calls[name]()
    times = {name: np.empty(count) for name in names}
    for n, first in enumerate(range(0, count, BLOCK_CALLS)):
        for name in names[n % len(names) :] + names[: n % len(names)]:
            call, out = calls[name], times[name]
            for i in range(first, min(first + BLOCK_CALLS, count)):
                start = time.perf_counter_ns()
                call()
                out[i] = time.perf_counter_ns() - start
    return {name: _stats(t / 1e3, period_us) for name, t in times.items()}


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


def run(artifacts_dir: Path, models_dir: Path, count: int) -> dict:
    import onnxruntime
    import torch

    torch.set_num_threads(1)
    results: dict = {
        "load_average_1min_before": round(os.getloadavg()[0], 2),
        "note": (
            "onnxruntime and torch_export: a call of the verified artifact through flexid_artifact.py's "
            "Artifact.run (input checks included, the session opened once); onnxruntime_session: the bare "
            "InferenceSession.run on the same feed; torch_eager: the in-memory module the artifact was "
            "exported from; interleaved blocks of calls. The machine is shared: the p99 and max include other "
            "processes' preemptions (see the load average)"
        ),
        "calls_per_measurement": count,
        "block_calls": BLOCK_CALLS,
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
        period_us = verify(folder)["control_period_s"] * 1e6
        artifact = Artifact(folder, "onnxruntime")
        program = Artifact(folder, "torch")
        feed = _single_sample(artifact)
        typed = artifact._check(feed)
        session = artifact._session
        calls = {
            "onnxruntime": lambda a=artifact, f=feed: a.run(**f),
            "onnxruntime_session": lambda s=session, f=typed: s.run(None, f),
            "torch_export": lambda a=program, f=feed: a.run(**f),
        }
        metadata = artifact.metadata
        eager = _eager(folder, name, Path(models_dir), metadata)
        if eager is not None:
            tensors = [torch.from_numpy(feed[s["name"]].astype(s["dtype"])) for s in metadata["inputs"]]

            def call(m=eager, t=tensors):
                with torch.no_grad():
                    return m(*t)

            calls["torch_eager"] = call
        entry: dict = time_interleaved(calls, count, period_us)
        through, bare = artifact.run(**feed), session.run(None, typed)
        entry["onnxruntime_outputs_bit_equal_to_session"] = all(
            np.array_equal(through[n], v) for n, v in zip(artifact.output_names, bare, strict=True)
        )
        entry["artifact_run_over_session_median"] = round(
            entry["onnxruntime"]["median_us"] / entry["onnxruntime_session"]["median_us"], 3
        )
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


def main(artifacts_dir: Path, models_dir: Path, calls: int, out_dir: Path = BENCH_DIR) -> dict:
    results = run(artifacts_dir, models_dir, calls)
    path = write_bench("export", results, out_dir)
    for name, entry in results["artifacts"].items():
        line = ", ".join(
            f"{k} {entry[k]['median_us']:.1f} µs (p99 {entry[k]['p99_us']:.1f})"
            for k in ("onnxruntime", "onnxruntime_session", "torch_export", "torch_eager")
            if k in entry
        )
        print(
            f"{name}: {line}; Artifact.run x{entry['artifact_run_over_session_median']:.2f} the bare session "
            f"(outputs {'bit-equal' if entry['onnxruntime_outputs_bit_equal_to_session'] else 'DIFFERENT'}); "
            f"control period {entry['control_period_us']:.0f} µs"
        )
    print(f"wrote {path}")
    return results
