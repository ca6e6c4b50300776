"""What ingest records of what it wrote: the provenance (meta/flexid.json: sources with their sha256, each
episode's streams, the params) and the metrics (reports/metrics/ingest.json), both from the episodes'
summaries alone; no wall time goes into either, so the same inputs give the same bytes.
"""

from __future__ import annotations

from pathlib import Path

from pipeline import __version__
from pipeline.fsutil import sha256_file
from pipeline.ingestion.spill import Summary
from pipeline.params import IngestParams


def episode_warnings(prepared: list[Summary], ingest: IngestParams) -> list[str]:
    """Every invalid span, reader warning and interpolated short gap, one line each, by episode."""
    warnings = []
    for episode in prepared:
        for feature, entry in episode.report.items():
            if entry["invalid_frames"]:
                gaps = entry.get("gaps", [])
                where = (
                    f"{len(gaps)} gap(s) over {ingest.max_gap_s} s or marked by the source, the first "
                    f"{gaps[0][0]:.3f}–{gaps[0][1]:.3f} s after the episode's start"
                    if gaps
                    else "no gap: frames outside the stream's samples"
                )
                warnings.append(
                    f"{episode.name} {feature}: {entry['invalid_frames']} frame(s) invalid ({where})"
                )
            for warning in entry.get("warnings", []):
                warnings.append(f"{episode.name} {feature} ({entry['source']}): {warning}")
            if entry.get("short_gaps_interpolated"):
                warnings.append(
                    f"{episode.name} {feature}: {entry['short_gaps_interpolated']} short gap(s) "
                    "interpolated across"
                )
    return warnings


def params_record(ingest: IngestParams) -> dict:
    # segment_s unset is one episode per folder, what every dataset before it was: left out, so that such a
    # dataset's provenance (and its hash) stays what it was
    return ingest.model_dump(exclude={"segment_s"} if ingest.segment_s is None else None)


def source_hashes(summaries: list[Summary]) -> dict[str, str]:
    """The sha256 of every source file the episodes were read from (a folder source: "(folder)")."""
    sources = sorted({s for e in summaries for s in e.sources})
    hashes = {}
    for source in sources:
        path = Path(source)
        hashes[source] = sha256_file(path) if path.is_file() else "(folder)"
    return hashes


def provenance(
    ingest: IngestParams, hashes: dict[str, str], summaries: list[Summary], notes: list[str]
) -> dict:
    """meta/flexid.json of the dataset: the time base, the sources and each episode's streams."""
    return {
        "created_by": f"flexid {__version__} ingest",
        "repo_id": ingest.repo_id,
        "fps": ingest.fps,
        "reference": ingest.reference,
        "max_gap_s": ingest.max_gap_s,
        "invalid_fill": "hold the last valid value; see <feature>_valid",
        "time_base": "frame k of an episode is at start_time_s + k/fps on the reference stream's clock; "
        "frames cover the span every stream covers",
        "sources": hashes,
        "episodes": [
            {
                "index": i,
                "name": e.name,
                "start_time_s": e.start_time_s,
                "start_after_reference_s": round(e.start_after_reference_s, 9),
                "frames": e.frames,
                "sources": e.sources,
                "streams": e.report,
            }
            for i, e in enumerate(summaries)
        ],
        "notes": notes,
        "params": params_record(ingest),
    }


def metrics(
    ingest: IngestParams, features: dict[str, dict], summaries: list[Summary], warnings: list[str]
) -> dict:
    """reports/metrics/ingest.json: frames, features and each episode's streams."""
    total = sum(e.frames for e in summaries)
    return {
        "fps": ingest.fps,
        "episodes": len(summaries),
        "frames": total,
        "features": {name: list(f["shape"]) for name, f in features.items()},
        "per_episode": {
            e.name: {
                "frames": e.frames,
                "duration_s": round(e.frames / ingest.fps, 6),
                "streams": {
                    f: {k: v for k, v in r.items() if k not in ("notes",)} for f, r in e.report.items()
                },
            }
            for e in summaries
        },
        "warnings": warnings,
    }
