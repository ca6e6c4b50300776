"""What a model card says in words about a model of each kind (its intended use, what is out of scope, its
limitations), and the held-out numbers recorded in the model's own folder: the parts of a card that are
not read from the run's metrics (`pipeline.report.cards` lays the card out and fills in the numbers).
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.report import cards


def card_text(kind: str, name: str) -> cards.CardText:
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


def held_out_tables(model_dir: Path) -> list[tuple[str, list[str], list[list[str]]]]:
    """Held-out numbers from the model folder's own metrics (the stage writes test-set results there)."""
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
