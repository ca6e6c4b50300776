"""Stage `ingest`: raw logs (one folder per recorded run, or someone else's LeRobot dataset) → one LeRobot v3
dataset on one time base, with provenance in meta/flexid.json and per-stream facts in the metrics.

Memory is bounded by one episode, not by the recordings, in two passes:

1. **Read and prepare**, item by item (`pipeline.ingestion.items`): an item is one episode folder, or, with
   `ingest.segment_s`, one segment of a long recording, read through its file's time index with
   SEGMENT_PAD_S of its neighbours; each is checked, converted to SI and resampled onto the frame grid
   (`pipeline.sources.episode`) on `workers`, in order, `workers.count` in flight. Each prepared episode is
   **spilled at once** to a scratch folder beside the output (`pipeline.ingestion.spill`), keeping only a
   summary (names, shapes, which features had invalid frames, the per-stream report).
2. **Write**: with every summary known (which features need a `<feature>_valid` column is decided over all
   episodes), the spilled episodes are loaded one at a time and written with lerobot's writer; the
   provenance and metrics come from the summaries (`pipeline.ingestion.record`).

The outputs do not depend on the number of workers: every item is read and prepared on its own, from its
own files, and the results are written in the items' order.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from tqdm import tqdm

from pipeline import fsutil
from pipeline.errors import ParamsError
from pipeline.fsutil import write_json
from pipeline.ingestion import items, record, spill
from pipeline.lerobot_io import writer
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params

log = logging.getLogger("flexid.ingest")


def inputs(params: Params, **_) -> dict[str, Path]:
    """The raw episodes ingest reads (the CLI refuses an --out inside them before any work)."""
    return {"ingest.episodes_dir": Path(params.ingest.episodes_dir)} if params.ingest is not None else {}


def run(params: Params, out_dir: Path, metrics_path: Path, workers: Workers = SERIAL) -> dict:
    if params.ingest is None:
        raise ParamsError("params: the ingest section is missing")
    ingest = params.ingest
    fsutil.check_output(out_dir, "ingest")  # before any work: --out . or a folder that is not ours
    notes: list[str] = []
    # wall times of the phases, logged for people and for `flexid bench scale-ingest` (read_decode and resample
    # are summed over the items: with several workers they overlap); "read_loop" is the whole first pass
    phase_s = dict.fromkeys(("plan", "read_decode", "resample", "spill", "read_loop", "hash", "write"), 0.0)
    loop_started = time.perf_counter()
    Path(out_dir).parent.mkdir(parents=True, exist_ok=True)
    # beside the output: the disk that must hold the dataset holds its spilled arrays (about its size)
    with fsutil.scratch_dir(out_dir) as scratch:  # .<out>.spill-<pid>-*: a killed run's is reclaimed
        summaries: list[spill.Summary] = []
        for index, episode in enumerate(items.prepared_episodes(ingest, workers, notes, phase_s)):
            for phase, seconds in episode.phase_s.items():
                phase_s[phase] += seconds
            started = time.perf_counter()
            summaries.append(spill.spill(episode, Path(scratch) / f"{index:06d}"))
            phase_s["spill"] += time.perf_counter() - started
            del episode
        phase_s["read_loop"] = time.perf_counter() - loop_started
        features, flagged = spill.build_features(summaries)
        warnings = list(notes) + record.episode_warnings(summaries, ingest)
        for warning in warnings:
            log.warning(warning)
        started = time.perf_counter()
        hashes = record.source_hashes(summaries)
        phase_s["hash"] = time.perf_counter() - started
        provenance = record.provenance(ingest, hashes, summaries, notes)
        total = sum(e.frames for e in summaries)
        log.info("writing %d episodes, %d frames at %g fps to %s", len(summaries), total, ingest.fps, out_dir)
        started = time.perf_counter()
        with tqdm(total=total, desc="ingest: write", unit="frame", leave=False) as bar:
            written = writer.write(
                out_dir,
                ingest.repo_id,
                ingest.fps,
                features,
                spill.spilled_for_writer(summaries, flagged),
                ingest.task,
                ingest.robot_type,
                provenance,
                progress=lambda name, n: (bar.update(n), fsutil.pause_point("ingest:write")),
            )
        phase_s["write"] = time.perf_counter() - started  # lerobot's import and set-up included
    log.info(
        "wrote %d frames in %.1f s (%.0f frames/s)",
        written["frames"],
        written["write_s"],
        written["frames"] / max(written["write_s"], 1e-9),
    )
    # one line a bench reads (pipeline/bench/scale_ingest.py); wall times stay out of the metrics, which
    # must be the same on every run
    log.info("phases: %s", " ".join(f"{phase}={seconds:.3f}s" for phase, seconds in phase_s.items()))
    metrics = record.metrics(ingest, features, summaries, warnings)
    write_json(metrics_path, metrics)
    return metrics
