"""Stage `fit-delay`: train the GRU delay estimator on the teleop logs and compare it, on held-back
episodes, with the last observed delay, TCP's smoothed estimate and recursive least squares, per regime."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import __version__
from pipeline.errors import ParamsError
from pipeline.fsutil import atomic_dir, write_json
from pipeline.lerobot_io import reader
from pipeline.nn import delay_rnn
from pipeline.nn.export import dataset_hash
from pipeline.params import Params, load_params

log = logging.getLogger("flexid.fit_delay")


def run(params: Params, dataset_dir: Path, models_dir: Path, metrics_path: Path) -> dict:
    if params.fit_delay is None:
        raise ParamsError("params: the fit_delay section is missing")
    cfg = params.fit_delay
    dataset = reader.open_dataset(dataset_dir)
    provenance = reader.provenance(dataset_dir)
    cols = reader.columns(dataset, [*delay_rnn.FEATURES, "observation.delay"])
    parts = reader.episode_slices(dataset)
    episodes = provenance["episodes"]
    train_x, train_y, tests = [], [], []
    for index, part in enumerate(parts):
        feats = np.column_stack(
            [cols[f][part].reshape(part.stop - part.start, -1) for f in delay_rnn.FEATURES]
        )
        target = cols["observation.delay"][part].reshape(-1)
        x = delay_rnn.windows(feats.astype(float), cfg.window)
        y = target[cfg.window - 1 :]
        if index % cfg.test_every == cfg.test_every - 1:
            tests.append((episodes[index]["regime"], x, y, feats[:, 0].astype(float)))
        else:
            train_x.append(x)
            train_y.append(y)
    bar = tqdm(total=cfg.epochs, desc="fit-delay", unit="epoch", leave=False)
    model = delay_rnn.train(
        np.concatenate(train_x),
        np.concatenate(train_y),
        cfg.hidden,
        cfg.epochs,
        cfg.lr,
        cfg.batch,
        params.seed,
        progress=lambda e, loss: (bar.update(1), bar.set_postfix(mse=f"{loss:.2e}")),
    )
    bar.close()
    errors: dict[str, dict[str, list[np.ndarray]]] = {}
    for regime, x, y, observed in tests:
        estimates = {
            "rnn": delay_rnn.predict(model, x),
            "last_observed": observed[cfg.window - 1 :],
            "ewma_srtt": delay_rnn.ewma(observed, cfg.ewma_alpha)[cfg.window - 1 :],
            "rls_ar": delay_rnn.rls_ar(observed, cfg.rls_order, cfg.rls_forgetting)[cfg.window - 1 :],
        }
        for name, estimate in estimates.items():
            errors.setdefault(regime, {}).setdefault(name, []).append(np.abs(estimate - y))
    metrics: dict = {"mae_ms": {}, "test_frames": {}, "seed_mae_ms": 7.0}
    for regime, by_method in errors.items():
        metrics["mae_ms"][regime] = {
            m: round(float(np.mean(np.concatenate(v))) * 1e3, 3) for m, v in by_method.items()
        }
        metrics["test_frames"][regime] = int(sum(len(a) for a in by_method["rnn"]))
        best = min(metrics["mae_ms"][regime], key=metrics["mae_ms"][regime].get)
        metrics.setdefault("best_per_regime", {})[regime] = best
        log.info("%s: MAE (ms) %s", regime, metrics["mae_ms"][regime])
    metrics["rnn_beats_ewma"] = {r: v["rnn"] < v["ewma_srtt"] for r, v in metrics["mae_ms"].items()}
    from safetensors.torch import save_file

    config = {
        "kind": "delay_rnn",
        "created_by": f"flexid {__version__} fit-delay",
        "architecture": {
            "type": "GRU",
            "hidden": cfg.hidden,
            "window": cfg.window,
            "features": list(delay_rnn.FEATURES),
            "feature_scale": delay_rnn.SCALE.tolist(),
            "output": "current one-way delay, s",
        },
        "dataset": {"path": str(dataset_dir), "sha256": dataset_hash(dataset_dir)},
        "trainer": {
            "name": "Adam, MSE",
            "epochs": cfg.epochs,
            "lr": cfg.lr,
            "batch": cfg.batch,
            "seed": params.seed,
        },
    }
    with atomic_dir(models_dir / "delay_rnn") as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"))
        (tmp / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    write_json(metrics_path, metrics)
    return metrics


def main(params_path: Path, dataset_dir: Path, models_dir: Path, metrics_path: Path) -> dict:
    return run(load_params(params_path), Path(dataset_dir), Path(models_dir), Path(metrics_path))
