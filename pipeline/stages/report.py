"""Stage `report`: model cards, dataset cards and the run report, from what the pipeline produced.

It reads only files other stages wrote (params, dvc.lock, metrics, plots, bench files, model and dataset
folders) and writes `reports/cards/<name>.md` (Hugging Face card format), `reports/report.md` and a
self-contained `reports/report.html`. It computes nothing it reports: each number is read from a file.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from pipeline.fsutil import atomic_dir, atomic_file
from pipeline.report import cards, document, run_report
from pipeline.report.values import Metrics

log = logging.getLogger("flexid.report")

TITLE = "flexid run report"


def _card_text(kind: str, name: str) -> cards.CardText:
    """What a card says about a model of this kind; the numbers come from the files."""
    if kind == "delay_rnn":
        return cards.CardText(
            title=f"{name}: network-delay estimator (GRU)",
            summary="Predicts the one-way network delay a teleoperation command will see, from what the "
            "operator station observes (packet timing, stamps, round trips).",
            intended_use="Feeding a delay compensator (Smith predictor, trajectory shift, the DQN policy) in "
            "simulation and in teleoperation over networks like those it was trained on.",
            out_of_scope="Networks whose delay statistics differ from the training traces; safety-critical "
            "control without a fallback; any claim that it beats a baseline where the metrics say it does not.",
            limitations=[
                "Trained on simulated channels and on replayed real round-trip traces; see the metrics for the "
                "regimes where the best baseline is as good or better.",
            ],
            tags=["teleoperation", "network-delay", "gru"],
        )
    if kind == "dqn":
        return cards.CardText(
            title=f"{name}: residual-torque policy (branching DQN)",
            summary="Adds small per-joint torque corrections to an inverse-dynamics feedforward under network "
            "delay, through a safety gate.",
            intended_use="The simulated KUKA LBR iiwa 7 R800 under the delay regimes it was evaluated on.",
            out_of_scope="A real robot without its own torque limits and supervision; delay regimes or tasks "
            "it was not evaluated on.",
            limitations=[
                "Trained and evaluated in simulation (pinocchio), with randomised dynamics of ±10 %."
            ],
            tags=["teleoperation", "reinforcement-learning", "dqn"],
        )
    return cards.CardText(
        title=f"{name}: {kind or 'fitted'} model",
        summary="A neural model of the rig fitted by flexid's Levenberg–Marquardt trainer; inputs, outputs "
        "and their units are listed under Model details.",
        intended_use="Simulating or inverting the rig it was identified on, within the range of its training "
        "data (flexid counts and warns about inputs outside the scaler's range).",
        out_of_scope="Other rigs, other payloads, inputs outside the training range, and closed-loop use that "
        "the export stage's validation gate has not passed.",
        limitations=[
            "Identified from the recorded (or simulated) episodes only; its error on new episodes is the "
            "held-out number, not the training number.",
        ],
        tags=["flexible-manipulator", "levenberg-marquardt"],
    )


def _evaluation_tables(model_dir: Path) -> list[tuple[str, list[str], list[list[str]]]]:
    """Held-out numbers from the model folder's own metrics (the stage writes test-set results there)."""
    path = model_dir / "metrics.json"
    if not path.is_file():
        return []
    rows = [[f"`{k}`", cards.show(v)] for k, v in cards.flatten(json.loads(path.read_text())) if "test" in k]
    return [("Held-out (test) numbers recorded with the model", ["metric", "value"], rows)] if rows else []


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
    with atomic_dir(cards_dir) as tmp:
        for model_dir in sorted(p for p in Path(models_dir).iterdir() if (p / "config.json").is_file()):
            config = json.loads((model_dir / "config.json").read_text())
            name = model_dir.name
            text = _card_text(config.get("kind", ""), name)
            export_dir = Path(models_dir) / "export" / name
            card = cards.model_card(name, model_dir, text, metrics, _evaluation_tables(model_dir), export_dir)
            (tmp / f"{name}.md").write_text(card)
            written.append(f"{cards_dir}/{name}.md")
            log.info("model card: %s", name)
        for dataset in datasets:
            if (Path(dataset) / "meta" / "info.json").is_file():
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
