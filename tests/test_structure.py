"""Linear plus network (y = y₀ + Lᵀφ + N(φ)), the structure search on validation rows, and
simulation-error training, on systems whose truth is known.

Tolerances come from the effect sizes: each system's noise level (σ) and the number of test rows give the
standard error of an RMSE (about σ/√(2n)); every comparison below is at least ten of those apart on a
correct implementation, and the wrong one (named in each docstring) lands on the other side."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.evaluation import protocol, scoring, selection, splits
from pipeline.nn import export, fitting, lm, models
from pipeline.nn import spec as specs
from pipeline.params import (
    FitParams,
    FreeRunParams,
    LMParams,
    ModelSpecParams,
    NetworkParams,
    SearchParams,
    SignalParams,
)
from tests.fit_helpers import NONLINEAR_FEATURES as FEATURES
from tests.fit_helpers import NONLINEAR_PROVENANCE as PROVENANCE
from tests.fit_helpers import nonlinear_system

EPISODES, FRAMES = 5, 400
LM_SETTINGS = LMParams(epochs=40, max_fail=4)
NETWORK = NetworkParams(hidden=[6], activation="tansig")


def _variant(
    series: list[tuple[np.ndarray, np.ndarray]], input_taps, output_taps, training="series_parallel"
) -> protocol.Variant:
    model = ModelSpecParams(
        name="known",
        inputs=[SignalParams(feature="observation.force")],
        outputs=[SignalParams(feature="observation.position")],
        input_taps=input_taps,
        output_taps=output_taps,
        training=training,
    )
    spec = specs.resolve(model, FEATURES, PROVENANCE, "test")
    raw = [{"observation.force": u[:, None], "observation.position": y[:, None]} for u, y in series]
    episodes = specs.episodes_for(spec, raw)
    return protocol.Variant("network", spec, episodes, specs.rows(spec, episodes), NETWORK, LM_SETTINGS)


def _split(variant: protocol.Variant) -> splits.Split:
    lengths = [len(e.y) for e in variant.episodes]
    return splits.by_episode(variant.rows, lengths, [3], [4])


def _three_epoch_fit(structure: str) -> tuple[protocol.Variant, splits.Split, fitting.Fitted]:
    """A NARX of the nonlinear system, `structure`, three LM epochs: a model to save, load and export."""
    series = [nonlinear_system(FRAMES, 40 + k) for k in range(EPISODES)]
    variant = _variant(series, [1], [1, 2])
    split = _split(variant)
    fitted = fitting.fit(
        variant.rows.x, variant.rows.y, split.parts, [4], "logsig", lm.LMConfig(epochs=3), 0, None, structure
    )
    return variant, split, fitted


def _fit_params(structures, initialisations=2, free_run=None) -> FitParams:
    return FitParams(
        network=NETWORK,
        lm=LM_SETTINGS,
        search=SearchParams(structures=structures, hidden=[[6]], initialisations=initialisations),
        free_run=free_run or FreeRunParams(),
    )


def _held_input(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.repeat(rng.uniform(-1, 1, n // 5 + 1), 5)[:n]


def _test_headline(variant, split, fitted, mode="one_step") -> float:
    return scoring.headline(protocol.assess(variant, split, scoring.network_predictor(fitted.net))[mode])


def test_a_linear_system_chooses_the_linear_structure():
    """y(t) = 0.8 u(t−1) − 0.3 u(t−2) + e, σ = 0.05: nothing nonlinear to find. The search (on the validation
    episode) keeps the linear structure, or a network whose validation and test errors are the linear
    model's within noise. A search that ranked candidates on their training error would pick a network
    (it always fits the training noise better) and fail the first branch; one whose network ran away from
    the linear start fails the second."""
    rng = np.random.default_rng(0)
    sigma = 0.05
    series = []
    for _ in range(EPISODES):
        u = _held_input(rng, FRAMES)
        y = np.zeros(FRAMES)
        y[2:] = 0.8 * u[1:-1] - 0.3 * u[:-2]
        series.append((u, y + sigma * rng.standard_normal(FRAMES)))
    variant = _variant(series, [1, 2], [])
    split = _split(variant)
    chosen = protocol.train(variant, split, _fit_params(["linear", "network", "linear+network"]), 0, "linear")
    table = {row["candidate"]: row["validation"]["one_step"] for row in chosen.selection["table"]}
    assert len(table) == 5  # linear once, two initialisations of each network structure
    linear_val = table["linear"]
    assert linear_val == pytest.approx(sigma, rel=0.15)  # the linear model is the truth: error = noise
    standard_error = sigma / np.sqrt(2 * len(split.parts[1]))
    assert min(table.values()) == table[chosen.selection["chosen"]]
    if chosen.structure != "linear":
        assert table[chosen.selection["chosen"]] > linear_val - 3 * standard_error
    linear = fitting.fit(
        variant.rows.x, variant.rows.y, split.parts, [], "tansig", lm.LMConfig(), 0, None, "linear"
    )
    assert (
        _test_headline(variant, split, chosen) < _test_headline(variant, split, linear) + 3 * standard_error
    )


def test_on_a_nonlinear_system_linear_plus_network_beats_linear():
    """The known NARX of fit_helpers (a saturating actuator, a cubic stiffness): the search chooses
    linear+network, whose one-step test error is below half the linear ARX's on the same rows (measured:
    about a fifth). A linear+network whose network term stayed at zero (LM not training N) ties linear
    and fails."""
    series = [nonlinear_system(FRAMES, 40 + k) for k in range(EPISODES)]
    variant = _variant(series, [1], [1, 2])
    split = _split(variant)
    chosen = protocol.train(variant, split, _fit_params(["linear", "linear+network"]), 0, "nonlinear")
    assert chosen.structure == "linear+network"
    linear = fitting.fit(
        variant.rows.x, variant.rows.y, split.parts, [], "tansig", lm.LMConfig(), 0, None, "linear"
    )
    assert _test_headline(variant, split, chosen) < 0.5 * _test_headline(variant, split, linear)
    spread = chosen.selection["spread_over_initialisations"]["linear+network [6] lambda 1e-06"]
    assert spread["initialisations"] == 2 and spread["min"] <= spread["max"]


def test_levenberg_marquardt_starts_at_the_linear_fit():
    """Epoch 0 of linear+network is the least-squares solution: its training MSE equals the linear
    structure's to rounding, and no later epoch is worse. A start with N's output layer left random (or
    L not set by least squares) has a larger epoch-0 error."""
    series = [nonlinear_system(FRAMES, 40 + k) for k in range(EPISODES)]
    variant = _variant(series, [1], [1, 2])
    split = _split(variant)
    args = (variant.rows.x, variant.rows.y, split.parts)
    linear = fitting.fit(*args, [], "tansig", lm.LMConfig(), 0, None, "linear")
    both = fitting.fit(*args, [6], "tansig", lm.LMConfig(epochs=10), 0, None, "linear+network")
    assert both.result.history["train"][0] == pytest.approx(linear.result.history["train"][0], rel=1e-9)
    assert max(both.result.history["train"]) == both.result.history["train"][0]


def test_outside_the_training_range_the_linear_term_carries_the_prediction():
    """y = 2x + 0.3 tanh(3x), trained on x in [−1, 1], asked at x = 4 and 8: a sigmoid network saturates
    there (its prediction is flat: the slope between the two points is near 0), while linear+network keeps
    the linear term's slope (the true far slope is 2.0, the least-squares slope on the training rows about
    2.4; the saturated network only adds a constant). A linear+network without the price on N's weights
    (regularisation 0: N absorbs the trend, slope 0.21) or without its linear term at the output fails."""
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (600, 1))
    y = 2 * x + 0.3 * np.tanh(3 * x) + 0.01 * rng.standard_normal((600, 1))
    parts = [np.arange(0, 400), np.arange(400, 500), np.arange(500, 600)]
    config = lm.LMConfig(epochs=60, max_fail=6)
    far = np.array([[4.0], [8.0]])
    slopes = {}
    for structure in ("network", "linear+network"):
        fitted = fitting.fit(x, y, parts, [5], "logsig", config, 0, None, structure, 1e-6)
        prediction = scoring.network_predictor(fitted.net)(far)[:, 0]
        slopes[structure] = (prediction[1] - prediction[0]) / 4.0
    least_squares_slope = np.polyfit(x[parts[0], 0], y[parts[0], 0], 1)[0]
    assert least_squares_slope == pytest.approx(2.41, abs=0.05)  # 2 + 0.3·(3/σ_x² · cov(x, tanh 3x))
    # the trained L moves from the least-squares slope towards the true far slope (2.0) as N takes the
    # tanh's linear share (measured 2.24); without the penalty on N it hands nearly all of it to N (0.21)
    assert 1.6 < slopes["linear+network"] < least_squares_slope + 0.2
    assert abs(slopes["network"]) < 0.1


def test_simulation_error_training_lowers_the_free_run_error_under_output_noise():
    """x(t) = 0.9 x(t−1) + 0.5 u(t−1), measured y = x + e with σ = 0.4 (output noise). Series-parallel
    least squares on y(t−1) is biased (errors in the regressor: the pole estimate shrinks towards 0), so its
    free run misses the slow response; the simulation error is what the output-error model minimises, and
    the refinement is kept on validation and lowers the test free-run error against the noise-free output by
    more than a third. Training that ignored the refinement (or kept the series-parallel fit) fails."""
    rng = np.random.default_rng(2)
    sigma = 0.4
    noisy, clean = [], []
    for _ in range(EPISODES):
        u = np.repeat(rng.uniform(-1, 1, FRAMES // 20 + 1), 20)[:FRAMES]
        x = np.zeros(FRAMES)
        for t in range(1, FRAMES):
            x[t] = 0.9 * x[t - 1] + 0.5 * u[t - 1]
        noisy.append((u, x + sigma * rng.standard_normal(FRAMES)))
        clean.append((u, x))
    free_run = FreeRunParams(horizon_frames=40, epochs=30, max_fail=5)
    fit = _fit_params(["linear"], 1, free_run)
    series_parallel = _variant(noisy, [1], [1])
    variant = _variant(noisy, [1], [1], training="free_run")
    split = _split(variant)
    sp = protocol.train(series_parallel, split, fit, 0, "sp")
    se = protocol.train(variant, split, fit, 0, "se")
    assert se.free_run["kept"] and se.free_run["epochs"] >= 1
    truth = _variant(clean, [1], [1])  # the same rows, scored against the noise-free output

    def free_run_error(fitted):
        predicted = scoring.free_run(
            truth.spec, scoring.network_predictor(fitted.net), variant.episodes, split, variant.rows
        )
        return float(np.sqrt(np.mean((predicted - truth.rows.y[split.parts[2]]) ** 2)))

    assert free_run_error(se) < (2 / 3) * free_run_error(sp)
    with torch.no_grad():  # the y(t−1) coefficient of the refined linear model: the true pole, 0.9
        pole = float(
            se.net(torch.tensor([[0.0, 1.0]], dtype=torch.float64))
            - se.net(torch.zeros(1, 2, dtype=torch.float64))
        )
    assert pole == pytest.approx(0.9, abs=0.05)


class _Unstable(torch.nn.Module):
    """y(t) = 3 y(t−1) + u(t−1): any free run of it runs away (3^400 is finite: the divergence rule, not
    the non-finite test, has to catch it)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 3.0 * x[:, 1:2] + x[:, 0:1]


def test_a_free_run_that_runs_away_scores_as_diverged_and_is_never_chosen():
    series = [nonlinear_system(FRAMES, 40 + k) for k in range(EPISODES)]
    variant = _variant(series, [1], [1])
    split = _split(variant)
    val_split = selection.validation_split(split, variant.rows, variant.spec.memory)
    runaway = fitting.Fitted(_Unstable(), lm.LMResult("", 0, 0), {}, [], "tansig")
    scores = selection.validation_scores(variant, val_split, runaway)
    assert scores["free_run"] is None and scores["one_step"] is not None
    assert selection._key(scores["free_run"]) == np.inf


def test_the_validation_split_scores_validation_rows_only():
    series = [nonlinear_system(FRAMES, 40 + k) for k in range(EPISODES)]
    variant = _variant(series, [1], [1, 2])
    split = _split(variant)
    val_split = selection.validation_split(split, variant.rows, variant.spec.memory)
    np.testing.assert_array_equal(val_split.parts[2], split.parts[1])
    assert val_split.segments == [(3, 0, FRAMES)]
    blocks = splits.blocks(variant.rows, [FRAMES] * EPISODES, (0.6, 0.2, 0.2), variant.spec.memory)
    val_blocks = selection.validation_split(blocks, variant.rows, variant.spec.memory)
    for _episode, lo, hi in val_blocks.segments:
        assert lo == int(0.6 * FRAMES) and hi == int(0.8 * FRAMES)  # the validation block, its gap first


@pytest.mark.parametrize("structure", ["linear", "network", "linear+network"])
def test_every_structure_saves_loads_and_exports_to_the_same_map(tmp_path, structure):
    variant, split, fitted = _three_epoch_fit(structure)
    config = {
        "architecture": {
            "terms": structure,
            "hidden": fitted.hidden,
            "activation": "logsig",
            "n_inputs": variant.spec.n_regressors,
            "n_outputs": 1,
        }
    }
    export.save(tmp_path / "m", fitted.net, config, {})
    loaded, _ = export.load(tmp_path / "m")
    x = torch.from_numpy(variant.rows.x[:50])
    with torch.no_grad():
        assert torch.equal(loaded(x), fitted.net(x))
    low, _ = loaded.training_range()
    np.testing.assert_array_equal(low.numpy(), variant.rows.x[split.parts[0]].min(axis=0))
    program = torch.export.export(loaded, (x[:2],))
    with torch.no_grad():
        torch.testing.assert_close(program.module()(x[10:12]), fitted.net(x[10:12]), rtol=0, atol=1e-12)


def test_a_folder_without_terms_loads_as_the_seed_network(tmp_path):
    """Model folders written before the linear term (no `architecture.terms`) still load, as ScaledNet."""
    core = models.mlp(3, [4], 2)
    net = models.ScaledNet(
        core, models.Scaler(-torch.ones(3), torch.ones(3)), models.Scaler(torch.zeros(2), torch.ones(2))
    )
    arch = {"hidden": [4], "activation": "logsig", "n_inputs": 3, "n_outputs": 2}
    export.save(tmp_path / "old", net.double(), {"architecture": arch}, {})
    loaded, _ = export.load(tmp_path / "old")
    assert isinstance(loaded, models.ScaledNet)
    x = torch.rand(5, 3, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(loaded(x), net(x))


def test_the_closed_form_jacobian_equals_torch_func():
    from torch.func import functional_call, jacrev, vmap

    z = torch.randn(40, 5, dtype=torch.float64)
    for structure in models.STRUCTURES:
        for activation in ("logsig", "tansig"):
            torch.manual_seed(0)
            core = models.StructuredCore(5, 3, structure, [7], activation)
            params = {n: p.detach() for n, p in core.named_parameters()}

            def single(p, zi, core=core):
                return functional_call(core, p, (zi.unsqueeze(0),)).squeeze(0)

            jac = vmap(jacrev(single), in_dims=(None, 0))(params, z)
            reference = torch.cat([jac[n].reshape(40, 3, -1) for n in params], dim=2)
            torch.testing.assert_close(core.jacobian(params, z), reference, rtol=0, atol=1e-14)


@pytest.mark.parametrize("structure", ["linear", "linear+network"])
def test_an_onnx_artifact_of_every_structure_matches_the_module(tmp_path, structure):
    """The export path (`artifacts.modules.feedforward`, the dynamo ONNX exporter, onnxruntime): a linear
    winner exports like a network (the graph has no hidden layer), outputs equal to float64 rounding."""
    import onnxruntime

    from pipeline.artifacts import modules, writer

    variant, _, fitted = _three_epoch_fit(structure)
    arch = {
        "type": "mlp",
        "terms": structure,
        "hidden": fitted.hidden,
        "activation": "logsig",
        "inputs": ["observation.force"],
        "input_names": ["drive"],
        "outputs": ["observation.position"],
        "output_names": ["carriage"],
        "taps": [1],
        "output_taps": [1, 2],
        "regressors": variant.spec.regressor_names(),
        "n_inputs": variant.spec.n_regressors,
        "n_outputs": 1,
    }
    export.save(tmp_path / "m", fitted.net, {"name": "known", "architecture": arch, "units": {}}, {})
    exportable = modules.feedforward(tmp_path / "m", "known")
    proto = writer.onnx_model(exportable, 20)
    session = onnxruntime.InferenceSession(proto.SerializeToString())
    x = variant.rows.x[:64]
    (onnx_out,) = session.run(None, {"inputs": x})
    with torch.no_grad():
        np.testing.assert_allclose(onnx_out, fitted.net(torch.from_numpy(x)).numpy(), rtol=0, atol=1e-10)
