"""Model cards and dataset cards, in the Hugging Face card format (YAML metadata, then Markdown).

A card is written from what the pipeline produced: a model folder's `config.json` and `metrics.json`, the
stage metrics in `reports/metrics/`, a dataset's `meta/info.json` and `meta/flexid.json`. The YAML block is
made by `huggingface_hub.ModelCardData` / lerobot's own dataset card, so `publish` can upload the card
with the model or dataset unchanged. Every number in a card is read from one of those files at the moment
the card is written; where a file or key is missing the card says `not measured` (see `values.show`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.report.values import NOT_MEASURED, Metrics, show


@dataclass
class CardText:
    """What a card says about one kind of model, beside the numbers it reads."""

    title: str
    summary: str
    intended_use: str
    out_of_scope: str
    limitations: list[str]
    tags: list[str] = field(default_factory=list)


def flatten(node: Any, prefix: str = "", limit: int = 400) -> list[tuple[str, Any]]:
    """(dotted key, value) for every scalar and short numeric list in a JSON tree, in file order."""
    rows: list[tuple[str, Any]] = []

    def walk(value: Any, key: str) -> None:
        if len(rows) >= limit:
            return
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{key}.{k}" if key else str(k))
        elif isinstance(value, list) and value and all(isinstance(v, (dict, list)) for v in value):
            for i, v in enumerate(value):
                walk(v, f"{key}.{i}")
        elif isinstance(value, list) and len(value) > 12:
            rows.append((key, f"{len(value)} values"))
        else:
            rows.append((key, value))

    walk(node, prefix)
    return rows


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def loading_snippet(name: str, artifact_dir: Path) -> str:
    """How to run the exported artifact without flexid: onnxruntime only, names read from the metadata."""
    return (
        "import json, numpy as np, onnxruntime as ort\n"
        f'meta = json.load(open("{artifact_dir.as_posix()}/metadata.json"))\n'
        f'session = ort.InferenceSession("{artifact_dir.as_posix()}/model.onnx")\n'
        "feeds = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32)\n"
        "         for i in session.get_inputs()}\n"
        "outputs = session.run(None, feeds)  # inputs/outputs, units and shapes: meta['inputs'], meta['outputs']\n"
    )


def model_card(
    name: str,
    model_dir: Path,
    text: CardText,
    metrics: Metrics,
    evaluation: list[tuple[str, list[str], list[list[str]]]],
    export_dir: Path | None = None,
    training: list[str] | None = None,
) -> str:
    """The card of one model folder. `evaluation` holds the held-out tables (caption, header, rows) already
    formatted from the metrics files; the folder's own config and metrics are shown beside them."""
    from huggingface_hub import ModelCard, ModelCardData

    config = _read_json(model_dir / "config.json")
    own_metrics = _read_json(model_dir / "metrics.json")
    dataset = config.get("dataset", {})
    data = ModelCardData(
        library_name="pytorch",
        tags=["flexid", "system-identification", *text.tags],
        datasets=[dataset["repo_id"]] if dataset.get("repo_id") else None,
        model_name=name,
    )
    lines = [
        f"# {text.title}",
        "",
        text.summary,
        "",
        "## Model details",
        "",
        f"- Folder: `{model_dir.as_posix()}` (weights `model.safetensors`, `config.json`, `metrics.json`)",
        f"- Created by: {config.get('created_by', NOT_MEASURED)}",
    ]
    architecture = config.get("architecture", {})
    for key, value in architecture.items():
        lines.append(f"- {key}: {show(value) if not isinstance(value, str) else value}")
    lines += [
        "",
        "## Intended use",
        "",
        text.intended_use,
        "",
        "## Out-of-scope use",
        "",
        text.out_of_scope,
        "",
    ]
    lines += ["## Training data", ""]
    if dataset:
        lines.append(f"- Dataset: `{dataset.get('path', NOT_MEASURED)}` ({dataset.get('repo_id', 'local')})")
        lines.append(f"- sha256 of the dataset: `{dataset.get('sha256', NOT_MEASURED)}`")
    else:
        lines.append(
            "- Dataset: none recorded in the model's config (it was not trained on a flexid dataset)"
        )
    for key in ("delays_s", "lead_s", "units", "split"):
        if key in config:
            lines.append(f"- {key}: `{json.dumps(config[key])}`")
    lines += ["", "## Training procedure", ""]
    trainer = config.get("trainer", {})
    # a stage that records its training outside the model's config (finetune.json for the DQN) passes it
    procedure = [f"- {k}: {v}" for k, v in trainer.items()] + [f"- {line}" for line in training or []]
    lines += procedure or [f"- {NOT_MEASURED}"]
    lines += ["", "## Evaluation (held-out data)", ""]
    if not evaluation:
        lines += [f"{NOT_MEASURED}: no held-out evaluation was found in the metrics files.", ""]
    for caption, header, rows in evaluation:
        lines += [
            f"*{caption}*",
            "",
            "| " + " | ".join(header) + " |",
            "|" + "|".join("---" for _ in header) + "|",
        ]
        lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
        lines.append("")
    if own_metrics:
        lines += ["### Every number in the model's metrics.json", "", "| key | value |", "|---|---|"]
        # a null the file holds is shown as such: the stage wrote it (a diverged run, a refusal), it is not missing
        lines += [f"| `{k}` | {'null' if v is None else show(v)} |" for k, v in flatten(own_metrics)]
        lines.append("")
    lines += ["## Limitations and caveats", ""]
    lines += [f"- {item}" for item in text.limitations]
    lines += ["", "## How to load it", ""]
    lines += [
        "With flexid: `pipeline.nn.export.load` (see the config).",
        "",
    ]
    if export_dir is not None and (export_dir / "model.onnx").is_file():
        lines += [
            "Without flexid, in onnxruntime:",
            "",
            "```python",
            loading_snippet(name, export_dir).rstrip(),
            "```",
            "",
        ]
    else:
        lines += [
            f"Exported ONNX artifact: {NOT_MEASURED} (no `model.onnx` under `models/export/{name}/`).",
            "",
        ]
    card = ModelCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(lines))
    return str(card)


def dataset_card(dataset_dir: Path, license_id: str = "other") -> str:
    """The card `publish` uploads: lerobot's own card (its YAML and structure), then flexid's provenance:
    streams, rates, gaps, clock offsets, and every source file with its sha256."""
    from lerobot.datasets.utils import create_lerobot_dataset_card

    info = _read_json(dataset_dir / "meta" / "info.json")
    provenance = _read_json(dataset_dir / "meta" / "flexid.json")
    card = create_lerobot_dataset_card(
        tags=["flexid", "system-identification"],
        dataset_info=info,
        license=license_id,
        repo_id=provenance.get("repo_id", info.get("robot_type", "local")),
    )
    lines = ["", "## Provenance (flexid)", ""]
    lines.append(f"- Written by: {provenance.get('created_by', NOT_MEASURED)}")
    lines.append(
        f"- Frames per second: {show(info.get('fps'))}; episodes: {show(info.get('total_episodes'))}; "
        f"frames: {show(info.get('total_frames'))}"
    )
    for key in ("time_base", "reference", "max_gap_s", "invalid_fill"):
        if key in provenance:
            lines.append(f"- {key}: {provenance[key]}")
    sources = provenance.get("sources", {})
    lines += ["", "### Source files", "", "| file | sha256 |", "|---|---|"]
    none = "| none recorded (made from another flexid dataset or a simulation, see Written by) | |"
    lines += [f"| `{path}` | `{digest}` |" for path, digest in sources.items()] or [none]
    lines += ["", "### Streams per episode", ""]
    header = "| episode | feature | source field | unit | native rate (Hz) | clock offset (s) | method | gaps | invalid frames |"
    lines += [header, "|" + "|".join("---" for _ in range(9)) + "|"]
    for episode in provenance.get("episodes", []):
        for feature, stream in episode.get("streams", {}).items():
            gaps = stream.get("gaps", [])
            lines.append(
                f"| {episode.get('name', episode.get('index'))} | `{feature}` | {stream.get('field', '')} | "
                f"{stream.get('unit', '')} | {show(stream.get('native_rate_hz'))} | "
                f"{show(stream.get('clock_offset_s'))} | {stream.get('method', '')} | {len(gaps)} | "
                f"{show(stream.get('invalid_frames'))} |"
            )
    for note in provenance.get("notes", []):
        lines.append(f"- {note}")
    return str(card).rstrip("\n") + "\n" + "\n".join(lines) + "\n"
