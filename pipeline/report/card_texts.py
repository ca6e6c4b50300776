"""What a model card says in words about a model of each kind (its intended use, what is out of scope, its
limitations), and the held-out numbers recorded in the model's own folder: the parts of a card that are
not read from the run's metrics (`pipeline.report.cards` lays the card out and fills in the numbers).
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.report import cards
from pipeline.report.values import Metrics

# config.json `kind` of the finetune stage's policy (pipeline/artifacts/dqn_gate.py's DQN_KIND); "dqn" too
DQN_KINDS = ("dqn", "branching_dueling_double_dqn")


def card_text(kind: str, name: str) -> cards.CardText:
    """What a card says about a model of this kind; the numbers come from the files."""
    if kind == "delay_rnn":
        return cards.CardText(
            title=f"{name}: network-delay estimator (GRU)",
            summary="Predicts the network round trip the teleoperation command sent now will have (its "
            "forward delay plus the backward delay of the reply that echoes it), from what the operator "
            "station observes (packet timing, stamps, round trips). The GRU is one of the estimators "
            "fit-delay chooses among: the metrics say per regime and real network which one was chosen.",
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
    if kind in DQN_KINDS:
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


def _interval(cell: dict | None) -> str:
    """`mean [low, high] (n)` of a finetune.json summary cell, or not measured."""
    if not isinstance(cell, dict) or cell.get("mean") is None:
        return cards.NOT_MEASURED
    low, high = cell.get("ci95") or (None, None)
    interval = f" [{cards.show(low)}, {cards.show(high)}]" if low is not None and high is not None else ""
    return f"{cards.show(cell['mean'])}{interval} (n = {cell.get('n', '?')})"


def dqn_held_out_tables(metrics: Metrics) -> list[tuple[str, list[str], list[list[str]]]]:
    """The DQN's held-out evaluation, which `flexid finetune` writes to finetune.json (not to the model
    folder): per delay regime, E_f of `flexid` (the DQN's residual over its base) against the best classical
    controller on the same seeded test trials, with their 95 % intervals."""
    regimes = metrics.get("finetune.per_regime")
    if not isinstance(regimes, dict):
        return []
    rows = []
    for regime, entry in regimes.items():
        controllers = entry.get("controllers", {})
        best = entry.get("best_classical")
        rows.append(
            [
                regime,
                _interval(controllers.get("flexid", {}).get("render_rms_n")),
                f"`{best}`" if best else cards.NOT_MEASURED,
                _interval(controllers.get(best, {}).get("render_rms_n")) if best else cards.NOT_MEASURED,
            ]
        )
    caption = (
        "E_f (N) on the test trials of reports/metrics/finetune.json (`per_regime`): flexid (this policy's "
        "residual over its base) against the best classical controller, mean [95 % interval]"
    )
    return [(caption, ["regime", "flexid E_f", "best classical", "its E_f"], rows)]


def dqn_training(metrics: Metrics) -> list[str]:
    """How the DQN was trained, from finetune.json's `training` (its config holds no trainer section)."""
    training = metrics.get("finetune.training")
    if not isinstance(training, dict):
        return []
    episodes = training.get("episodes", {})
    lines = [
        f"episodes: {episodes.get('pretrain', '?')} pretraining + {episodes.get('finetune', '?')} fine-tuning "
        f"(simulated), {training.get('updates', '?')} updates",
    ]
    for variant in training.get("variants", []):
        lines.append(
            f"variant `{variant.get('name')}`: best validation E_f {cards.show(variant.get('best_check_render_rms_n'))}"
            f" N at episode {variant.get('kept_checkpoint_episode')} (the kept checkpoint), converged: "
            f"{variant.get('converged')}{', chosen' if variant.get('chosen') else ''}"
        )
    return lines


def held_out_tables(
    model_dir: Path, metrics: Metrics | None = None, kind: str = ""
) -> list[tuple[str, list[str], list[list[str]]]]:
    """Held-out numbers from the model folder's own metrics (the stage writes test-set results there); for
    the DQN, from finetune.json, where its stage writes them."""
    if kind in DQN_KINDS and metrics is not None:
        return dqn_held_out_tables(metrics)
    path = model_dir / "metrics.json"
    if not path.is_file():
        return []
    # a null the file holds is shown as such (a diverged run, a refusal), not as missing
    rows = [
        [f"`{k}`", "null" if v is None else cards.show(v)]
        for k, v in cards.flatten(json.loads(path.read_text()))
        if "test" in k
    ]
    return [("Held-out (test) numbers recorded with the model", ["metric", "value"], rows)] if rows else []
