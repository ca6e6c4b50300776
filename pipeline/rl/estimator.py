"""The delay estimate the controllers and the policy see: an adapter over the delay estimator, so that the
controllers never read the channel's truth.

The estimator is the delay helper's (`pipeline.nn.delay_rnn.load_estimator`, issue 13): an
`OnlineEstimator` run at the operator station, `reset()` then `update(StationTick) -> s` once per control
period, estimating the round trip of the command sent now from what the station can measure (no
synchronised clocks). `Teleop` runs it; the controllers read `Teleop.delay_estimate_s`. This module is the
one place that knows where the model comes from.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.delay.baselines import LastObserved, OnlineEstimator
from pipeline.errors import FlexidError

__all__ = ["LastObserved", "OnlineEstimator", "load_delay_estimator"]


def load_delay_estimator(model_dir: Path | str) -> OnlineEstimator:
    """The fit-delay GRU (over its base baseline) from `model_dir` (models/delay_rnn)."""
    from pipeline.nn import delay_rnn

    model_dir = Path(model_dir)
    for path in (model_dir / "config.json", model_dir / "model.safetensors"):
        if not path.is_file() or path.stat().st_size == 0:
            raise FlexidError(f"{path}: the delay estimator is missing or empty (run `flexid fit-delay`)")
    try:
        return delay_rnn.load_estimator(model_dir)
    except (KeyError, ValueError, RuntimeError) as error:
        raise FlexidError(f"{model_dir / 'config.json'}: not a loadable delay_rnn model: {error}") from None
