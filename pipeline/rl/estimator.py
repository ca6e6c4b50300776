"""The delay estimate the controllers and the policy see: an adapter over the delay estimator, so that the
controllers never read the channel's truth.

Every estimator has `reset()` and `update(observation) -> delay_s`, called once per control period with what
the robot measures itself: ``delay_observed_s`` (the newest command packet's delay, from its stamp),
``packet_age_s`` (its age now) and ``force_error_n`` (|contact force − desired force|). The GRU adapter reads
`models/delay_rnn` through today's `pipeline.nn.delay_rnn` API; when that API changes, only this module
changes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from pipeline.errors import FlexidError
from pipeline.nn import delay_rnn
from pipeline.sim import teleop

OBSERVATION_KEYS = ("delay_observed_s", "packet_age_s", "force_error_n")  # the order of delay_rnn.FEATURES


class DelayEstimator(Protocol):
    def reset(self) -> None: ...

    def update(self, observation: dict[str, float]) -> float: ...


class LastObservedDelay:
    """The newest packet's own delay: the baseline the GRU is measured against (and a cheap one for tests)."""

    warmup_s = 0.0

    def reset(self) -> None:
        pass

    def update(self, observation: dict[str, float]) -> float:
        return float(observation["delay_observed_s"])


class GruDelayEstimator:
    """The fit-delay GRU, run online. It was trained on frames logged at `fps` (teleop-sim's rate), one every
    CONTROL_HZ/fps control periods, so the adapter keeps the same frames and re-estimates at that rate,
    holding the estimate between. Until a full window exists, the window is padded with its first frame (the
    GRU never saw a shorter window)."""

    def __init__(self, model_dir: Path | str, fps: int):
        model_dir = Path(model_dir)
        config_path, weights_path = model_dir / "config.json", model_dir / "model.safetensors"
        for path in (config_path, weights_path):
            if not path.is_file() or path.stat().st_size == 0:
                raise FlexidError(f"{path}: the delay estimator is missing or empty (run `flexid fit-delay`)")
        from safetensors.torch import load_file

        config = json.loads(config_path.read_text())
        arch = config.get("architecture", {})
        if config.get("kind") != "delay_rnn" or "hidden" not in arch or "window" not in arch:
            raise FlexidError(
                f"{config_path}: not a delay_rnn config (needs kind and architecture.hidden/window)"
            )
        if list(arch.get("features", [])) != list(delay_rnn.FEATURES):
            raise FlexidError(
                f"{config_path}: architecture.features {arch.get('features')} are not {list(delay_rnn.FEATURES)}"
            )
        if teleop.CONTROL_HZ % fps:
            raise FlexidError(f"fps {fps}: must divide the {teleop.CONTROL_HZ} Hz control rate")
        self.window = int(arch["window"])
        self.every = teleop.CONTROL_HZ // fps
        self.warmup_s = self.window / fps  # before this, the window is padded
        self.model = delay_rnn.DelayGRU(int(arch["hidden"]))
        self.model.load_state_dict(load_file(str(weights_path)))
        self.model.eval()
        self.reset()

    def reset(self) -> None:
        self.frames: list[list[float]] = []
        self.ticks = 0
        self.estimate_s = 0.0

    def update(self, observation: dict[str, float]) -> float:
        if self.ticks % self.every == 0:
            self.frames.append([float(observation[k]) for k in OBSERVATION_KEYS])
            self.frames = self.frames[-self.window :]
            frames = [self.frames[0]] * (self.window - len(self.frames)) + self.frames
            x = np.asarray(frames)[None] * delay_rnn.SCALE
            with torch.no_grad():
                self.estimate_s = float(self.model(torch.from_numpy(x.astype(np.float32)))[0])
        self.ticks += 1
        return self.estimate_s
