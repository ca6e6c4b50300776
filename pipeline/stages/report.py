"""Stage `report`: model cards, dataset cards and the run report, from what the pipeline produced.

It reads only files other stages wrote (params, dvc.lock, metrics, plots, bench files, model and dataset
folders) and writes `reports/cards/<name>.md` (Hugging Face card format), `reports/report.md` and a
self-contained `reports/report.html`. It computes nothing it reports: each number is read from a file.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from pipeline import manifest
from pipeline.fsutil import atomic_dir, atomic_file
from pipeline.report import card_texts, cards, document, run_report
from pipeline.report.values import Metrics

log = logging.getLogger("flexid.report")

TITLE = "flexid run report"


def run(
    metrics_dir: Path,
    models_dir: Path,
    datasets: list[Path],
    bench_dir: Path,
    lock_path: Path,
    cards_dir: Path,
    report_md: Path,
    report_html: Path,
) -> dict:
    metrics = Metrics(metrics_dir)
    written = []
    if (Path(models_dir) / "export").is_dir():  # the artifacts a card tells a runtime to load
        manifest.verify(Path(models_dir) / "export", "export")
    with atomic_dir(cards_dir) as tmp:
        for model_dir in sorted(p for p in Path(models_dir).iterdir() if (p / "config.json").is_file()):
            manifest.verify(model_dir, "model")  # a card describes what the stage wrote, not an edited copy
            config = json.loads((model_dir / "config.json").read_text())
            name = model_dir.name
            text = card_texts.card_text(config.get("kind", ""), name)
            export_dir = Path(models_dir) / "export" / name
            kind = config.get("kind", "")
            held_out = card_texts.held_out_tables(model_dir, metrics, kind)
            training = card_texts.dqn_training(metrics) if kind in card_texts.DQN_KINDS else None
            card = cards.model_card(name, model_dir, text, metrics, held_out, export_dir, training)
            (tmp / f"{name}.md").write_text(card)
            written.append(f"{cards_dir}/{name}.md")
            log.info("model card: %s", name)
        for dataset in datasets:
            if (Path(dataset) / "meta" / "info.json").is_file():
                manifest.verify(Path(dataset), "dataset")
                (tmp / f"dataset-{Path(dataset).name}.md").write_text(cards.dataset_card(Path(dataset)))
                written.append(f"{cards_dir}/dataset-{Path(dataset).name}.md")
                log.info("dataset card: %s", dataset)
    sections = run_report.build(metrics_dir, lock_path, bench_dir)
    with atomic_file(report_md) as handle:
        handle.write(document.render_markdown(TITLE, sections, relative_to=Path(report_md).parent))
    with atomic_file(report_html) as handle:
        handle.write(document.render_html(TITLE, sections))
    log.info("report: %s and %s (%d sections)", report_md, report_html, len(sections))
    return {"cards": written, "sections": [s.title for s in sections]}
