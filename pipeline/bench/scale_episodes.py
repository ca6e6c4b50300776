"""`flexid bench scale-episodes`: the episodes section of reports/bench/scale.json (see pipeline/bench/scale.py).

What it measures, side by side in one run on this machine:

- **align and fit against the number of episodes.** Synthetic datasets of 10, 100 and 1000 episodes are
  built from the ingested dataset (datasets/flexarm, align's input): episode i is a crop of `--frames`
  frames of source episode i mod N at a seeded offset, with seeded Gaussian noise of 1e-3 of each channel's
  standard deviation on every float feature (validity flags kept), written with lerobot through
  pipeline/lerobot_io/writer into a temporary folder (removed afterwards). `flexid align` runs on each, then
  `flexid fit` on align's output, each in a fresh process (`child_process.measure_process`: wall time and that
  child's own peak RSS, and its CPU seconds, which a shared machine's load moves far less), serially (`--workers 1`: growth, not parallelism, is measured here).
  Fit runs with a bench overlay of params.yaml, written next to the data and recorded in the section:
  `--epochs` fixed LM epochs (max_fail above it and min_grad 0, so no early stop), leave-one-episode-out
  capped at 2 folds, and the comparisons and anchors that fit runs beside the network (unaligned, frame
  random, SysIdentPy, N4SID) off: what grows is the network's own training and scoring. Time per epoch is
  the main forward model's own fit time (the stage logs it) over its epochs.
  Cost: about 6 minutes for 10, 100 and 1000 episodes on this machine, most of it align and fit at 1000
  (flexid's writer skips lerobot's per-frame image embedding for datasets without images, which had cost
  about a second per episode); `--episodes` picks the sizes.
- **the LM trainer's memory against its chunk** (pipeline/nn/lm_memory.py): one pass of the normal
  equations, a fresh process per `chunk_rows`, at P = 1143 weights, beside the bound 8·(chunk·outputs·P + P²)
  bytes.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from pipeline import child_process, config
from pipeline.bench import scale
from pipeline.errors import FlexidError
from pipeline.lerobot_io import reader, writer

log = logging.getLogger("flexid.bench.scale_episodes")

SEED_TAG = 31  # this bench's tag in its seeds: np.random.default_rng([seed, SEED_TAG, episode])
NOISE_OF_STD = 1e-3
LM_SHAPE = {"rows": 8192, "inputs": 15, "hidden": 60, "outputs": 3}  # P = 1143
LM_CHUNKS = (128, 512, 2048, 8192)


def synthetic_dataset(source: Path, out: Path, episodes: int, frames: int, seed: int) -> dict:
    """`episodes` perturbed crops of `source`'s episodes (see the module's docstring), written with lerobot."""
    dataset = reader.open_dataset(source)
    kept = {k: f for k, f in dataset.features.items() if f["dtype"] in ("float32", "bool")}
    kept = {k: f for k, f in kept.items() if k not in writer.LEROBOT_DEFAULTS}
    cols = reader.columns(dataset, list(kept))
    parts = reader.episode_slices(dataset)
    short = [i for i, p in enumerate(parts) if p.stop - p.start < frames]
    if short:
        raise FlexidError(f"{source}: episode(s) {short} are shorter than --frames {frames}")
    scales = {k: np.nanstd(v, axis=0) for k, v in cols.items() if kept[k]["dtype"] == "float32"}

    def made():
        for i in range(episodes):
            rng = np.random.default_rng([seed, SEED_TAG, i])
            part = parts[i % len(parts)]
            start = part.start + int(rng.integers(0, part.stop - part.start - frames + 1))
            out_frames = {}
            for name, feature in kept.items():
                values = cols[name][start : start + frames].reshape(frames, -1)
                if feature["dtype"] == "float32":
                    noise = rng.normal(size=values.shape) * NOISE_OF_STD * scales[name].reshape(1, -1)
                    values = (values + noise).astype(np.float32)
                out_frames[name] = values
            yield writer.Episode(f"episode_{i:04d}", out_frames)

    provenance = dict(reader.provenance(source))
    provenance["created_by"] = provenance.get("created_by", "flexid ingest")
    provenance["synthetic"] = (
        f"flexid bench scale-episodes: {episodes} crops of {frames} frames of {source}'s episodes with seeded "
        f"noise of {NOISE_OF_STD:g} of each channel's standard deviation"
    )
    features = {
        k: {"dtype": f["dtype"], "shape": tuple(f["shape"]), "names": f.get("names")} for k, f in kept.items()
    }
    bar = tqdm(total=episodes, desc=f"writing {episodes} episodes", unit="episode", leave=False)
    written = writer.write(
        out,
        dataset.meta.repo_id,
        int(dataset.fps),
        features,
        made(),
        provenance.get("params", {}).get("task", "synthetic"),
        dataset.meta.robot_type or "unknown",
        provenance,
        progress=lambda name, n: bar.update(1),
    )
    bar.close()
    return written


def bench_params(work: Path, epochs: int) -> Path:
    """The fit overlay of params.yaml this bench runs fit with (align runs with params.yaml's own section)."""
    overlay = {
        "overlay_of": str(config.PARAMS.resolve()),
        "fit": {
            "lm": {"epochs": epochs, "max_fail": epochs + 1, "min_grad": 0.0, "goal": 0.0, "time_s": 86400},
            "loeo_max_folds": 2,
            "compare_unaligned": False,
            "compare_static": False,
            "compare_seed_network": False,
            "compare_random_split": False,
            "anchors": {"sysidentpy": False, "n4sid": False},
        },
    }
    path = work / "params.bench.yaml"
    path.write_text(yaml.safe_dump(overlay, sort_keys=False))
    return path


def measured(argv: list[str]) -> dict:
    """`child_process.measure_process`, plus that child's CPU time (user + system) and the machine's load
    around it.

    On a machine shared with other work the wall time moves with the load (here two cores, often a load of
    5 to 10); the child's own CPU seconds barely do, so growth is read from `cpu_s`. It is the increase of
    this process's RUSAGE_CHILDREN, to which the child's usage is added when measure_process reaps it."""
    load_before = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    run = child_process.measure_process(argv)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    run["cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    run["load_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return run


FITTED = re.compile(r"flexid\.fit INFO: (\S+): fitted in ([0-9.]+) s")


def _fit_row(run: dict, metrics: dict, episodes: int, frames: int) -> dict:
    fitted_s = {name: float(s) for name, s in FITTED.findall(run["stderr"])}
    forward = metrics["models"]["forward"]
    epochs = forward["network"]["epochs"]
    rows = forward["split"]["rows"]
    all_epochs = sum(m["network"]["epochs"] for m in metrics["models"].values()) + sum(
        f["network"]["epochs"]
        for m in metrics["models"].values()
        for f in m.get("loeo", {}).get("per_fold", [])
    )
    forward_s = fitted_s.get("forward")
    return {
        "episodes": episodes,
        "frames": frames,
        "time_s": run["wall_s"],
        "peak_rss_mb": run["peak_rss_mb"],
        "cpu_s": run["cpu_s"],
        "load_1min": run["load_1min"],
        "epochs": epochs,
        "epochs_all_fits": all_epochs,
        "fits": len(metrics["models"]) * (1 + forward.get("loeo", {}).get("folds", 0)),
        "train_rows": rows["train"],
        "forward_fit_s": forward_s,
        "time_per_epoch_s": None if forward_s is None or not epochs else forward_s / epochs,
        "time_per_epoch_per_train_row_us": None
        if forward_s is None or not epochs
        else forward_s / epochs / rows["train"] * 1e6,
        "stop_reason": forward["network"]["stop_reason"],
    }


def _slope(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares exponent of y ∝ x^k (log-log)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys, strict=True) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.array(pts).T
    return float(np.polyfit(lx, ly, 1)[0])


def growth(results: dict) -> dict:
    out: dict[str, Any] = {}
    for stage in ("align", "fit"):
        rows = results.get(stage) or []
        if len(rows) < 2:
            continue
        frames = [r["frames"] for r in rows]
        out[f"{stage}_time_exponent_vs_frames"] = _slope(frames, [r["time_s"] for r in rows])
        out[f"{stage}_cpu_exponent_vs_frames"] = _slope(frames, [r["cpu_s"] for r in rows])
        out[f"{stage}_cpu_per_frame_ms"] = [round(r["cpu_s"] / r["frames"] * 1e3, 4) for r in rows]
        out[f"{stage}_rss_exponent_vs_frames"] = _slope(frames, [r["peak_rss_mb"] for r in rows])
        # between the two largest sizes: the fixed cost of a process (imports, Ray-free start, plots) no
        # longer hides how the work itself grows
        a, b = rows[-2], rows[-1]
        for key, name in (("time_s", "time"), ("cpu_s", "cpu"), ("peak_rss_mb", "rss")):
            exponent = _slope([a["frames"], b["frames"]], [a[key], b[key]])
            out[f"{stage}_{name}_exponent_{a['episodes']}_to_{b['episodes']}_episodes"] = exponent
        first, last = rows[0], rows[-1]
        out[f"{stage}_time_ratio_{last['episodes']}_vs_{first['episodes']}"] = (
            last["time_s"] / first["time_s"]
        )
        out[f"{stage}_rss_ratio_{last['episodes']}_vs_{first['episodes']}"] = (
            last["peak_rss_mb"] / first["peak_rss_mb"]
        )
        out[f"{stage}_time_per_frame_ms"] = [round(r["time_s"] / r["frames"] * 1e3, 4) for r in rows]
    fit_rows = [r for r in results.get("fit") or [] if r.get("time_per_epoch_s")]
    if len(fit_rows) >= 2:
        out["fit_epoch_time_exponent_vs_train_rows"] = _slope(
            [r["train_rows"] for r in fit_rows], [r["time_per_epoch_s"] for r in fit_rows]
        )
    lm_rows = results.get("lm_memory") or []
    if len(lm_rows) >= 2:
        a, b = lm_rows[0], lm_rows[-1]
        out["lm_peak_exponent_vs_chunk"] = _slope(
            [r["chunk_rows"] for r in lm_rows], [r["peak_mb"] for r in lm_rows]
        )
        out["lm_chunk_term_copies"] = (b["peak_mb"] - a["peak_mb"]) / (
            b["chunk_term_mb"] - a["chunk_term_mb"]
        )
        out["lm_peak_over_bound"] = [round(r["peak_mb"] / r["bound_mb"], 3) for r in lm_rows]
    return out


def run(
    counts: list[int],
    frames: int,
    epochs: int,
    source: Path,
    work: Path | None,
    seed: int,
    chunks: list[int],
    out_dir: Path,
) -> dict:
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="flexid-scale-episodes-")) if own else Path(work)
    work.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"align": [], "fit": [], "lm_memory": []}
    params = bench_params(work, epochs)
    try:
        for n in tqdm(counts, desc="scale-episodes", unit="size"):
            ds, aligned = work / f"ds_{n}", work / f"aligned_{n}"
            log.info("building %d episodes of %d frames in %s", n, frames, ds)
            written = synthetic_dataset(source, ds, n, frames, seed)
            # align's and fit's first step, timed alone here: reading the columns (reader.columns)
            started = time.perf_counter()
            opened = reader.open_dataset(ds)
            reader.columns(
                opened, [k for k, f in opened.features.items() if f["dtype"] in ("float32", "bool")]
            )
            read_s = time.perf_counter() - started
            del opened
            log.info(
                "align on %d episodes (%d frames); reading its columns took %.1f s",
                n,
                written["frames"],
                read_s,
            )
            run_align = measured(
                child_process.python_argv(
                    "pipeline.cli",
                    *("align", "--params", str(params), "--dataset", str(ds), "--out", str(aligned)),
                    *("--metrics", str(work / f"align_{n}.json"), "--plots", str(work / f"plots_{n}")),
                    *("--workers", "1"),
                )
            )
            results["align"].append(
                {
                    "episodes": n,
                    "frames": written["frames"],
                    "time_s": run_align["wall_s"],
                    "peak_rss_mb": run_align["peak_rss_mb"],
                    "cpu_s": run_align["cpu_s"],
                    "load_1min": run_align["load_1min"],
                    "dataset_write_s": written[
                        "write_s"
                    ],  # the bench writing align's input (align writes as much)
                    "read_columns_s": read_s,  # open_dataset + reader.columns of align's input, in the bench
                }
            )
            log.info(
                "align: %.1f s, %.0f MB; fit on %d episodes", run_align["wall_s"], run_align["peak_rss_mb"], n
            )
            run_fit = measured(
                child_process.python_argv(
                    "pipeline.cli",
                    *("fit", "--params", str(params), "--aligned", str(aligned), "--unaligned", str(ds)),
                    *("--models", str(work / f"models_{n}"), "--metrics", str(work / f"fit_{n}.json")),
                    *("--plots", str(work / f"plots_{n}"), "--workers", "1"),
                )
            )
            fit_metrics = json.loads((work / f"fit_{n}.json").read_text())
            aligned_frames = json.loads((work / f"align_{n}.json").read_text())["aligned_dataset"]["frames"]
            results["fit"].append(_fit_row(run_fit, fit_metrics, n, aligned_frames))
            log.info("fit: %.1f s, %.0f MB", run_fit["wall_s"], run_fit["peak_rss_mb"])
            for folder in (ds, aligned, work / f"models_{n}"):  # the next size's room on disk
                shutil.rmtree(folder, ignore_errors=True)
        from pipeline.nn import lm_memory

        for chunk in tqdm(chunks, desc="LM memory", unit="chunk"):
            row = lm_memory.measure(chunk, **LM_SHAPE)
            results["lm_memory"].append(row)
            log.info("LM chunk %d: peak %.1f MB, bound %.1f MB", chunk, row["peak_mb"], row["bound_mb"])
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)
    results["growth"] = growth(results)
    results["bench_params"] = yaml.safe_load(params.read_text()) if params.exists() else None
    results["setup"] = {
        "source": str(source),
        "frames_per_episode": frames,
        "synthetic": f"crops of {frames} frames at seeded offsets, Gaussian noise of {NOISE_OF_STD:g} of each "
        "channel's std on every float feature (seed [seed, 31, episode])",
        "align": "params.yaml's align section, --workers 1, a fresh process per size",
        "fit": f"params.yaml with the overlay in bench_params ({epochs} fixed LM epochs, 2 LOEO folds, no "
        "comparisons or anchors), --workers 1, a fresh process per size, on align's output",
        "time_per_epoch": "the main forward model's fit time (its own log line) over its epochs",
        "lm_memory": "pipeline/nn/lm_memory.py: one normal-equations pass per fresh process, resident-set "
        "high-water mark (reset by /proc/self/clear_refs) minus the RSS before; glibc mmap threshold 1 MiB; "
        "bound_mb = 8 bytes × (chunk·outputs·P + P²)",
    }
    command = ["flexid bench scale-episodes", "--episodes", *map(str, counts), "--frames", str(frames)]
    results["command"] = " ".join([*command, "--epochs", str(epochs), "--chunks", *map(str, chunks)])
    path = scale.update_section("episodes", results, out_dir)
    log.info("wrote %s", path)
    return results


def add_cli(bench_sub: argparse._SubParsersAction) -> None:
    p = bench_sub.add_parser(
        "scale-episodes",
        help="align and fit time and peak RSS against 10/100/1000 episodes; the LM trainer's memory against its chunk",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--episodes", type=int, nargs="+", default=[10, 100, 1000], help="dataset sizes (episodes)"
    )
    p.add_argument("--frames", type=int, default=300, help="frames per synthetic episode (100 fps)")
    p.add_argument("--epochs", type=int, default=3, help="fixed LM epochs of every fit in the bench")
    p.add_argument("--chunks", type=int, nargs="+", default=list(LM_CHUNKS), help="LM chunk_rows to measure")
    p.add_argument(
        "--source", type=Path, default=config.DATASET_DIR, help="the ingested dataset to copy from"
    )
    p.add_argument(
        "--work", type=Path, default=None, help="keep the synthetic data here (default: a temp dir, removed)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=scale.BENCH_DIR, help="folder of scale.json and scale.png")

    def run_cli(args: argparse.Namespace) -> None:
        if any(n < 3 for n in args.episodes):
            raise FlexidError(
                "--episodes: every size must be at least 3 (fit's leave-one-episode-out needs 3)"
            )
        if not (args.source / "meta" / "info.json").is_file():
            raise FlexidError(f"--source {args.source}: not a LeRobot dataset (run `dvc checkout` or ingest)")
        run(
            sorted(args.episodes),
            args.frames,
            args.epochs,
            args.source,
            args.work,
            args.seed,
            args.chunks,
            args.out,
        )

    p.set_defaults(func=run_cli)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run it as `flexid bench scale-episodes`")
