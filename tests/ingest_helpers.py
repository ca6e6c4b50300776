"""Building ingest parameters in tests: one helper, so every test states only the mapping it exercises."""

from __future__ import annotations

from pathlib import Path

from pipeline.params import IngestParams, Params, StreamSpec, parse_params
from tests.conftest import SHARED

REAL = SHARED / "data" / "real"


# the TIAGo recordings (ros1_tiago): the right arm's controller state and the wrist's force-torque sensor
TIAGO_ARM = {"file": "arm_jointstate.bag", "format": "ros", "topic": "/arm_right_controller/state"}
TIAGO_WRIST = {"file": "force_sensor.bag", "format": "ros", "topic": "/wrist_right_ft"}
TIAGO_EPISODE = {"episodes_dir": str(REAL), "episodes": ["ros1_tiago"]}


def tiago_stream(feature: str, bag: dict, field: str, **extra) -> dict:
    """An ingest stream of one field of a TIAGo bag's topic (bag: TIAGO_ARM or TIAGO_WRIST)."""
    return {"feature": feature, **bag, "field": field, **extra}


def ingest_params(base_raw: dict, streams: list[dict], **ingest) -> Params:
    raw = {"seed": base_raw["seed"], "rig": base_raw["rig"]}  # a real rig: geometry, no simulate section
    raw["ingest"] = {"streams": streams, **ingest}
    return parse_params(raw, "test params")


def spec(**fields) -> StreamSpec:
    return StreamSpec(**fields)


def ingest_section(streams: list[dict], **ingest) -> IngestParams:
    return IngestParams(streams=streams, **ingest)


def real(*parts: str) -> Path:
    path = REAL.joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: the shared real recordings are missing (tests read ../shared/data/real)"
        )
    return path
