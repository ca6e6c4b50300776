"""Building ingest parameters in tests: one helper, so every test states only the mapping it exercises."""

from __future__ import annotations

from pathlib import Path

from pipeline.params import IngestParams, Params, StreamSpec, parse_params
from tests.conftest import SHARED

REAL = SHARED / "data" / "real"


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
