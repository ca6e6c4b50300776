"""Stage `real`: the public real recordings in `real.root` (../shared/data/real) through flexid's own ingest,
align and fit code, into reports/metrics/real.json, so the README's real-data numbers come from `dvc repro`.

- DaISy robot arm (96-009): first half estimation, second half validation; ARX(n, n) for n = 2..10 by
  least squares, the anchors (SysIdentPy, N4SID) and flexid's NARX, one-step and free-run
  (`pipeline.evaluation.daisy`).
- KUKA KR300 R2500 (recording FF A 08 ms): command → link-side and motor-side → link-side delays per axis
  (axes whose link-side encoder does not move are refused), and reference → link, one model per axis
  chosen on the validation block among "link = reference", the FIR, the reference plus a FIR of its
  deviations and flexid's searched model (`pipeline.evaluation.kuka`), on contiguous blocks separated by
  the model's memory.
- TIAGo desired → actual and SO-101 leader → follower delays with their intervals.
- Refusals stated: what the recordings lack (SO-101 videos, the ROS 2 SQLite3 fixture's definitions).

The recordings' stream mappings describe those files, not a choice (`pipeline.sources.public_recordings`);
the settings that are choices live in params.yaml's `real` section."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from pipeline import __version__
from pipeline.align.joints import joint_delays
from pipeline.errors import FlexidError, ParamsError
from pipeline.evaluation import kuka as kuka_models
from pipeline.evaluation.daisy import daisy
from pipeline.evaluation.rlc import rlc
from pipeline.fsutil import write_json
from pipeline.lerobot_io import reader
from pipeline.lerobot_io.dataset import Dataset
from pipeline.params import (
    AlignParams,
    FitParams,
    IngestParams,
    ModelSpecParams,
    Params,
    SignalParams,
)
from pipeline.sources.public_recordings import KUKA_COMMON, KUKA_STREAMS, TIAGO_BAG, TIAGO_STREAMS

log = logging.getLogger("flexid.real")


def _ingest(
    params: Params, out: Path, streams: list[dict], **section
) -> tuple[dict, list[slice], dict, float]:
    from pipeline.stages import ingest

    section = {"repo_id": f"real/{out.name}", **section}
    run_params = params.model_copy(update={"ingest": IngestParams(streams=streams, **section)})
    ingest.run(run_params, out, out.parent / f"{out.name}.ingest.json")
    dataset = reader.open_dataset(out)
    cols = reader.columns(dataset, [k for k in dataset.features if k.startswith(("action", "observation."))])
    return cols, reader.episode_slices(dataset), dict(dataset.features), float(dataset.fps)


def _delays(cols, parts, names, reference, response, fps, seed, max_lag_s) -> dict:
    settings = AlignParams(
        reference=reference, joint_response=response, max_lag_s=max_lag_s, tip_response=None
    )
    out = {}
    for name, entry in joint_delays(cols, parts, names, settings, fps, seed).items():
        clean = {k: v for k, v in entry.items() if not k.startswith("_")}
        # no reliable estimate: the delay is null (align may already say so), never a number beside a refusal
        if clean.get("no_reliable_estimate"):
            clean["delay_s"] = None
        if clean.get("delay_s") is not None:
            clean["delay_ms"] = round(clean["delay_s"] * 1e3, 3)
        out[name] = clean
    return out


def kuka(root: Path, params: Params, work: Path, real) -> dict:
    folder = root / "kuka_kr300"
    cols, parts, features, fps = _ingest(
        params, work / "kuka", KUKA_STREAMS, fps=250, episodes_dir=str(root), episodes=["kuka_kr300"]
    )
    names = features["action"]["names"]
    moving = [
        name for j, name in enumerate(names) if float(np.ptp(cols["observation.link_angle"][:, j])) > 1e-9
    ]
    refused = {
        name: "no link-side encoder on this axis in the recording (rec.act_pos_se_deg is constant)"
        for name in names
        if name not in moving
    }
    command = _delays(
        cols, parts, names, "action", "observation.link_angle", fps, params.seed, real.max_lag_s
    )
    motor = _delays(
        cols, parts, names, "observation.state", "observation.link_angle", fps, params.seed, real.max_lag_s
    )
    for name in refused:
        for table in (command, motor):
            table[name] = {"delay_s": None, "no_reliable_estimate": refused[name]}
    lags = [motor[n]["delay_s"] for n in moving if motor[n].get("delay_s") is not None]
    # reference → link models, per the specification mechanism, on the axes that have a link encoder
    model = ModelSpecParams(
        name="kuka_reference_to_link",
        inputs=[SignalParams(feature="action", channels=moving)],
        outputs=[SignalParams(feature="observation.link_angle", channels=moving)],
        input_taps=real.kuka_taps,
    )
    episodes = [{k: v[p] for k, v in cols.items()} for p in parts]
    recording = Dataset(folder, episodes, features, reader.provenance(work / "kuka"))
    fit = params.fit or FitParams()
    reference_to_link = kuka_models.per_axis(
        model, recording, tuple(real.fractions), fit, params.seed, "real: KUKA reference → link"
    )
    reference_to_link["note"] = (
        "one model per axis (the axes are nearly collinear in this trajectory: a joint model extrapolates "
        "badly); test rows: the last block, most of them outside the training block's range"
    )
    return {
        "recording": str(folder / KUKA_COMMON["file"]),
        "fps": fps,
        "axes_with_link_encoder": moving,
        "refused_axes": refused,
        "command_to_link": command,
        "motor_to_link": motor,
        "transmission_lag_ms": {
            "per_axis": {n: motor[n].get("delay_ms") for n in moving},
            "spread_ms": round((max(lags) - min(lags)) * 1e3, 3) if lags else None,
            "note": "the motor-side to link-side lag is the transmission's; it should agree across axes",
        },
        "reference_to_link": reference_to_link,
    }


def tiago(root: Path, params: Params, work: Path, real) -> dict:
    cols, parts, features, fps = _ingest(
        params, work / "tiago", TIAGO_STREAMS, fps=50, episodes_dir=str(root), episodes=["ros1_tiago"]
    )
    names = features["observation.state"]["names"]
    return {
        "recording": str(root / "ros1_tiago" / TIAGO_BAG["file"]),
        "fps": fps,
        "desired_to_actual": _delays(
            cols, parts, names, "action", "observation.state", fps, params.seed, 0.5
        ),
    }


def so101(root: Path, params: Params, work: Path, real) -> dict:
    folder = str(root / "lerobot_v30_so101")
    # `file` is relative to the episode folder, as for every format
    source = {"file": "lerobot_v30_so101", "format": "lerobot"}
    streams = [
        {"feature": "action", **source, "field": "action"},
        {"feature": "observation.state", **source, "field": "observation.state"},
    ]
    cols, parts, features, fps = _ingest(params, work / "so101", streams, fps=30, episodes_dir=str(root))
    names = features["observation.state"]["names"]
    return {
        "recording": folder,
        "fps": fps,
        "episodes": len(parts),
        "leader_to_follower": _delays(
            cols, parts, names, "action", "observation.state", fps, params.seed, 0.5
        ),
        "refused": "the dataset's videos were not checked in: LeRobot refuses to open it offline, so flexid reads "
        "its tabular data only (action, observation.state); no image feature is used",
    }


def sqlite3_refusal(root: Path, params: Params, work: Path) -> str:
    stream = {"feature": "observation.level", "file": ".", "format": "ros", "topic": "/rosout"}
    streams = [{**stream, "field": "level", "time": "log"}]
    try:
        _ingest(
            params,
            work / "sqlite3",
            streams,
            fps=10,
            episodes_dir=str(root / "ros2_fixtures"),
            episodes=["talker_sqlite3"],
            reference="observation.level",
        )
    except FlexidError as error:
        return f"refused by ingest: {error}"
    return "ingested (no refusal)"


def run(params: Params, metrics_path: Path) -> dict:
    if params.real is None:
        raise ParamsError("params: the real section is missing")
    real = params.real
    root = Path(real.root)
    if not root.is_dir():
        raise FlexidError(f"{root}: the real recordings folder is missing (params real.root)")
    fit = params.fit or FitParams()
    with tempfile.TemporaryDirectory(prefix="flexid-real-") as tmp:
        work = Path(tmp)
        metrics: dict = {"created_by": f"flexid {__version__} real", "root": str(root)}
        log.info("DaISy robot arm: ARX(2..10), anchors, NARX")
        metrics["daisy_robot_arm"] = daisy(root, fit, params.seed, real)
        log.info("RLC circuit: the model by order, ARX and N4SID, free-run R² on the test record")
        metrics["rlc_circuit"] = rlc(root, fit, params.seed, real)
        log.info("DaISy: %s", metrics["daisy_robot_arm"]["verdict"])
        log.info("RLC circuit: %s", metrics["rlc_circuit"]["verdict"])
        log.info("KUKA KR300: delays per axis and reference → link models")
        metrics["kuka_kr300"] = kuka(root, params, work, real)
        for axis, verdict in metrics["kuka_kr300"]["reference_to_link"]["verdicts"].items():
            log.info("KUKA %s: %s", axis, verdict)
        log.info("TIAGo and SO-101: delays")
        metrics["tiago"] = tiago(root, params, work, real)
        metrics["so101"] = so101(root, params, work, real)
        metrics["refusals"] = {
            "so101_videos": metrics["so101"]["refused"],
            "ros2_sqlite3_fixture": sqlite3_refusal(root, params, work),
        }
    write_json(metrics_path, metrics)
    return metrics
