"""The fit stage's prediction plot: measured against predicted (free-run) on the test rows, per output."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.report.plots import _pyplot, save


def predictions(path: Path, exported: dict) -> None:
    """One row per model, up to three output channels: the test rows, measured against simulated."""
    from pipeline.evaluation import scoring

    plt = _pyplot()
    fig, axes = plt.subplots(len(exported), 3, figsize=(13, 3.8 * len(exported)), squeeze=False)
    for row, (name, (fitted, variant, split)) in enumerate(exported.items()):
        test = split.parts[2]
        y = variant.rows.y[test]
        predicted = scoring.free_run(
            variant.spec, scoring.network_predictor(fitted.net), variant.episodes, split, variant.rows
        )
        for k in range(3):
            ax = axes[row][k]
            if k >= y.shape[1]:
                ax.axis("off")
                continue
            column = variant.spec.outputs[k]
            ax.plot(y[:, k], predicted[:, k], ".", ms=2, alpha=0.5)
            low, high = float(np.min(y[:, k])), float(np.max(y[:, k]))
            ax.plot([low, high], [low, high], "k--", lw=0.8)
            ax.set(
                title=f"{name}: {column.name} (held-out, free-run)",
                xlabel=f"measured ({column.unit})",
                ylabel=f"predicted ({column.unit})",
            )
            ax.grid(alpha=0.3)
    fig.tight_layout()
    save(fig, path)
    plt.close(fig)
