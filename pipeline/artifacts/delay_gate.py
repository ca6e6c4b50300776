"""The gate of the delay GRU (models/delay_rnn): its exported step against the trained windowed model on
fit-delay's own held-back episodes, stepped through whole episodes from a zero state and one step from
mid-episode states, with the round-trip delay error on the scored ticks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.artifacts import gate, modules
from pipeline.artifacts.gated import Gated, exported_formats, spread
from pipeline.errors import ParamsError
from pipeline.params import Params


def gate_delay(name: str, models_dir: Path, params: Params) -> Gated:
    """The delay GRU on held-back episodes: the fit-delay stage's own test episodes (fresh seeds and the test
    traces, rebuilt from params by `pipeline.stages.fit_delay.build_episodes`), features and base estimates
    as it computes them (`fit_delay.gru_inputs`)."""
    import torch

    from pipeline.delay import baselines
    from pipeline.nn import delay_rnn
    from pipeline.stages import fit_delay

    cfg = params.export
    folder = models_dir / name
    if params.teleop is None or params.fit_delay is None:
        raise ParamsError("params: the teleop and fit_delay sections say which episodes were held back")
    exportable = modules.delay_gru(folder, name)
    model, config = delay_rnn.load(folder)
    program, proto, runners = exported_formats(exportable, cfg.opset)
    _, test, _ = fit_delay.build_episodes(params)
    test = [test[i] for i in spread(len(test), max(2, cfg.held_back_rows // 128))]
    base = config["architecture"]["base"]
    choice = baselines.Choice(base["name"], tuple((k, v) for k, v in base["params"].items()))
    x, b, target_ratio, scored = fit_delay.gru_inputs(test, choice)
    source = f"{len(test)} of fit-delay's held-back episodes (test seeds and test traces)"
    steps = x[:, :: delay_rnn.STEP_TICKS]
    base_steps = np.nan_to_num(b[:, :: delay_rnn.STEP_TICKS], nan=0.0)
    with torch.no_grad():
        g, _ = model(torch.from_numpy(steps))
    g = g.numpy()
    hidden0 = np.zeros((model.gru.num_layers, len(test), model.gru.hidden_size))
    tolerance = {
        "delay_s": cfg.tolerance.delay_s,
        "correction": cfg.tolerance.hidden,
        "next_hidden": cfg.tolerance.hidden,
    }
    checks = []
    estimates = {}
    for fmt, run in runners.items():
        hidden = hidden0
        outs, corrections = [], []
        for t in range(steps.shape[1]):
            delay, correction, hidden = run(
                np.ascontiguousarray(steps[:, t], np.float32),
                np.ascontiguousarray(base_steps[:, t], np.float32),
                np.ascontiguousarray(hidden, np.float32),
            )
            outs.append(delay)
            corrections.append(correction)
        estimates[fmt] = np.stack(outs, axis=1)
        error = float(np.max(np.abs(np.stack(corrections, axis=1) - g)))
        checks.append(
            gate.check(
                f"{fmt}.correction.episode_max_abs_error",
                error,
                cfg.tolerance.hidden,
                "1",
                f"stepped through each whole episode from a zero state against the trained model, {len(test)} episodes × {steps.shape[1]} steps",
            )
        )
    # one step from the states the in-memory model reaches half-way through each episode
    half = steps.shape[1] // 2
    with torch.no_grad():
        _, mid_state = model(torch.from_numpy(steps[:, :half]))
    step_inputs = [steps[:, half], base_steps[:, half], mid_state.numpy()]
    step_checks, reference = gate.agreement(
        exportable, runners, step_inputs, tolerance, "held-back steps, mid-episode states"
    )
    checks += step_checks
    with np.errstate(invalid="ignore"):
        truth = b * (1.0 + target_ratio)
        held = np.repeat(estimates["onnxruntime"], delay_rnn.STEP_TICKS, axis=1)[:, : x.shape[1]]
        error_s = np.abs(held - truth)[scored]
        base_error_s = np.abs(b - truth)[scored]
    results = {
        "held_back_episodes": len(test),
        "mae_ms": {
            "artifact_onnxruntime": round(float(np.nanmean(error_s)) * 1e3, 3),
            "base_alone": round(float(np.nanmean(base_error_s)) * 1e3, 3),
            "base": base,
            "note": "round-trip estimate against the target on the scored ticks of the same held-back episodes",
        },
    }
    pick = spread(len(test), cfg.example_rows)
    examples = {
        "input.features": step_inputs[0][pick],
        "input.base_s": step_inputs[1][pick],
        "input.hidden": np.ascontiguousarray(step_inputs[2][:, pick]),
        "output.delay_s": reference[0][pick],
        "output.correction": reference[1][pick],
        "output.next_hidden": np.ascontiguousarray(reference[2][:, pick]),
    }
    return Gated(
        exportable,
        program,
        proto,
        checks,
        results,
        source,
        examples,
        tolerance,
        float(config["architecture"].get("control_period_s", 0.002)),
        folder,
    )
