"""The delay estimate the controllers and the policy see: an adapter over the delay estimator, so that the
controllers never read the channel's truth.

The estimator is the delay helper's (`pipeline.nn.delay_rnn.load_estimator`, issue 13): an
`OnlineEstimator` run at the operator station, `reset()` then `update(StationTick) -> s` once per control
period, estimating the round trip of the command sent now from what the station can measure (no
synchronised clocks). `Teleop` runs it; the controllers read `Teleop.delay_estimate_s`. This module is the
one place that knows where the model comes from.

For Ray tasks (the finetune evaluation trials), `EstimatorSpec` carries the model's files as bytes, so a
worker rebuilds the same estimator through the same loader without seeing models/ on its disk.
"""

from __future__ import annotations

import copy
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.delay.baselines import LastObserved, OnlineEstimator
from pipeline.errors import FlexidError

__all__ = ["EstimatorSpec", "LastObserved", "OnlineEstimator", "build_estimator", "load_delay_estimator"]

MODEL_FILES = ("config.json", "model.safetensors")


def load_delay_estimator(model_dir: Path | str) -> OnlineEstimator:
    """The fit-delay GRU (over its base baseline) from `model_dir` (models/delay_rnn)."""
    from pipeline.nn import delay_rnn

    model_dir = Path(model_dir)
    for path in (model_dir / name for name in MODEL_FILES):
        if not path.is_file() or path.stat().st_size == 0:
            raise FlexidError(f"{path}: the delay estimator is missing or empty (run `flexid fit-delay`)")
    try:
        return delay_rnn.load_estimator(model_dir)
    except (KeyError, ValueError, RuntimeError) as error:
        raise FlexidError(f"{model_dir / 'config.json'}: not a loadable delay_rnn model: {error}") from None


@dataclass(frozen=True)
class EstimatorSpec:
    """The delay estimator of `model_dir` as data: its files' bytes (a few kB), read once by the driver."""

    model_dir: str
    files: dict[str, bytes] = field(repr=False)

    @classmethod
    def read(cls, model_dir: Path | str) -> EstimatorSpec:
        load_delay_estimator(model_dir)  # refuses a missing or broken model here, in the driver, by its path
        return cls(str(model_dir), {name: (Path(model_dir) / name).read_bytes() for name in MODEL_FILES})

    def build(self) -> OnlineEstimator:
        """The estimator, rebuilt from the bytes by the one loader (`load_delay_estimator`)."""
        with tempfile.TemporaryDirectory(prefix="flexid-delay-rnn-") as tmp:
            for name, content in self.files.items():
                (Path(tmp) / name).write_bytes(content)
            return load_delay_estimator(tmp)


def build_estimator(source: EstimatorSpec | OnlineEstimator) -> OnlineEstimator:
    """A fresh estimator from a spec, or a copy of an estimator object (a baseline such as LastObserved)."""
    return source.build() if isinstance(source, EstimatorSpec) else copy.deepcopy(source)
