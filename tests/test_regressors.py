"""Derived regressors (pipeline.nn.features through pipeline.nn.spec): the physically parameterised
inverse-dynamics model recovered by least squares on filtered derivatives and sign(q̇); the rig's rigid
forward kinematics as a feature, against raw joint angles; one model per axis on near-collinear axes;
the row contract (rows rebuilt from config.json, free-run on derived inputs); refusals that name the
valid keys."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.errors import FlexidError, ParamsError
from pipeline.evaluation import baselines, scoring, splits
from pipeline.nn import features
from pipeline.nn import spec as specs
from pipeline.params import ModelSpecParams, parse_params
from tests.conftest import with_updates

# ---- inverse dynamics of a geared axis -------------------------------------------------------------------

FPS = 200.0
RHO_M_PER_RAD = 2e-3  # carriage travel per motor radian (pinion radius over gear ratio)
MASS_KG, VISCOUS_NS_PER_M, COULOMB_N, OFFSET_N = 4.0, 15.0, 6.0, 3.0
FORCE_NOISE_N = 0.5  # load-cell noise, standard deviation
ENCODER_COUNTS = 4096  # per motor revolution: the position is quantised to 1.5 mrad
AXIS_FEATURES = {
    "observation.state": {"shape": [1], "names": ["motor"]},
    "observation.force": {"shape": [1], "names": ["carriage"]},
}


def geared_axis(seed: int, seconds: float = 20.0) -> dict[str, np.ndarray]:
    """A position-controlled carriage on a geared drive: a multisine motor angle (exact derivatives), the
    force it takes F = m ẍ + c ẋ + F_c sign(ẋ) + F_0 with x = ρ q, measured with load-cell noise; the
    encoder quantises q."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * FPS)) / FPS
    freqs_hz = np.array([0.3, 0.7, 1.3])[:, None]
    amps_rad = np.array([0.06, 0.03, 0.01])[:, None] / RHO_M_PER_RAD
    arg = 2 * np.pi * freqs_hz * t + rng.uniform(0, 2 * np.pi, (3, 1))
    q = (amps_rad * np.sin(arg)).sum(0)
    qd = (amps_rad * 2 * np.pi * freqs_hz * np.cos(arg)).sum(0)
    qdd = -(amps_rad * (2 * np.pi * freqs_hz) ** 2 * np.sin(arg)).sum(0)
    force = RHO_M_PER_RAD * (MASS_KG * qdd + VISCOUS_NS_PER_M * qd) + COULOMB_N * np.sign(qd) + OFFSET_N
    step = 2 * np.pi / ENCODER_COUNTS
    return {
        "observation.state": (np.round(q / step) * step)[:, None],
        "observation.force": (force + rng.normal(0, FORCE_NOISE_N, len(t)))[:, None],
    }


def _inverse_dynamics_model(phase: str, cutoff_hz: float = 10.0) -> ModelSpecParams:
    derivative = {"cutoff_hz": cutoff_hz, "order": 2, "phase": phase}
    return ModelSpecParams.model_validate(
        {
            "name": "inverse_dynamics",
            "inputs": [{"feature": "observation.state"}],
            "outputs": [{"feature": "observation.force"}],
            "raw_inputs": False,
            "derived": [
                {"name": "qdd", "op": "acceleration", "of": ["observation.state"], "filter": derivative},
                {"name": "qd", "op": "velocity", "of": ["observation.state"], "filter": derivative},
                {"name": "friction", "op": "sign", "of": ["qd"]},
            ],
        }
    )


def _identify(phase: str) -> tuple[np.ndarray, np.ndarray, specs.Spec]:
    """(mass, viscous, Coulomb, offset) by the linear baseline's least squares on the training episode's
    rows (regressors q̈, q̇, sign(q̇) and its bias), and their standard errors from the force noise."""
    spec = specs.resolve(_inverse_dynamics_model(phase), AXIS_FEATURES, {"fps": FPS}, "geared axis")
    recorded = [geared_axis(seed) for seed in range(3)]
    rows = specs.rows(spec, specs.episodes_for(spec, recorded))
    split = splits.by_episode(rows, [len(e["observation.force"]) for e in recorded], val=[1], test=[2])
    theta = baselines.linear_theta(rows, split)[:, 0]
    train = split.parts[0]
    design = np.column_stack([rows.x[train], np.ones(len(train))])
    # least squares' covariance under the load-cell noise: sigma² (XᵀX)⁻¹ (the encoder's quantisation,
    # through the filter, adds far less: the residual's deviation is the load cell's to 0.2 %)
    standard_error = FORCE_NOISE_N * np.sqrt(np.diag(np.linalg.inv(design.T @ design)))
    per_physical = np.array([1 / RHO_M_PER_RAD, 1 / RHO_M_PER_RAD, 1.0, 1.0])
    return theta * per_physical, standard_error * per_physical, spec


def test_least_squares_on_derived_regressors_recovers_mass_and_friction():
    """The field's inverse-dynamics model (Swevers et al. 2007): F = m ẍ + c ẋ + F_c sign(ẋ) + F_0 is
    linear in (m, c, F_c, F_0) once q̈, q̇ and sign(q̇) are regressors. Zero-phase filtered derivatives
    (offline identification) recover each within four standard errors of the load-cell noise; those
    tolerances are tight (mass 0.5 %, friction 1 %), so a mis-scaled derivative fails."""
    estimate, standard_error, spec = _identify("zero_phase")
    truth = np.array([MASS_KG, VISCOUS_NS_PER_M, COULOMB_N, OFFSET_N])
    assert spec.regressor_names() == [
        "derived:qdd[motor](t-0)",
        "derived:qd[motor](t-0)",
        "derived:friction[motor](t-0)",
    ]
    assert np.all(standard_error < 0.01 * truth)
    np.testing.assert_array_less(np.abs(estimate - truth), 4 * standard_error)
    described = spec.describe()["derived"]
    assert described[0]["filter"]["causal"] is False and "filtfilt" in described[0]["filter"]["method"]
    assert [c for d in described for c in d["columns"]] == ["motor (rad/s²)", "motor (rad/s)", "motor (1)"]


def test_a_causal_derivative_lags_and_says_so():
    """The causal estimate (what a controller could compute) lags by the filter's group delay, about
    √2/(2π·10 Hz) = 22 ms here: against a 1.3 Hz motion that moves the fitted mass by tens of per cent,
    far outside the noise, which is why zero-phase exists for offline identification."""
    estimate, standard_error, spec = _identify("causal")
    assert abs(estimate[0] - MASS_KG) > 20 * standard_error[0]
    described = spec.describe()["derived"][0]["filter"]
    assert described["causal"] is True and "lags" in described["note"]


def test_a_causal_feature_reads_no_future_frame_and_a_zero_phase_one_does():
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.standard_normal((400, 2)), axis=0)
    changed = x.copy()
    changed[300:] += 5.0
    for degree in (1, 2):
        causal, reach = features.derivative(x, degree, 100.0, 8.0, 2, "causal")
        causal_changed, _ = features.derivative(changed, degree, 100.0, 8.0, 2, "causal")
        np.testing.assert_array_equal(causal[:300], causal_changed[:300])
        assert reach.forward == 0 and reach.back == features.settle_frames(2, 8.0, 100.0) + degree
        zero, _ = features.derivative(x, degree, 100.0, 8.0, 2, "zero_phase")
        zero_changed, _ = features.derivative(changed, degree, 100.0, 8.0, 2, "zero_phase")
        assert not np.allclose(zero[250:300], zero_changed[250:300])
    # the derivatives of a ramp and of a parabola, per second and per second², from the first frame the
    # feature calls valid (`reach.back`): the filter starts at rest on the first sample, so a signal far from
    # zero (50 units here) leaves no start-up transient
    t_s = np.arange(400) / 100.0
    for phase in ("causal", "zero_phase"):
        velocity, reach = features.derivative((50 + 3.0 * t_s)[:, None], 1, 100.0, 8.0, 2, phase)
        np.testing.assert_allclose(velocity[reach.back : 400 - reach.forward], 3.0, rtol=1e-2)
        acceleration, reach = features.derivative((50 + 2.0 * t_s**2)[:, None], 2, 100.0, 8.0, 2, phase)
        np.testing.assert_allclose(acceleration[reach.back : 400 - reach.forward], 4.0, rtol=1e-2)


def test_a_derived_feature_is_invalid_where_it_reads_an_invalid_frame():
    spec = specs.resolve(_inverse_dynamics_model("causal"), AXIS_FEATURES, {"fps": FPS}, "geared axis")
    episode = geared_axis(0, seconds=3.0)
    valid = np.ones(len(episode["observation.force"]), bool)
    valid[300] = False
    episode["observation.state_valid"] = valid[:, None]
    (ep,) = specs.episodes_for(spec, [episode])
    back = spec.reach.back
    assert back == features.settle_frames(2, 10.0, FPS) + 2
    assert not ep.u_valid[:back].any() and ep.u_valid[back]
    assert not ep.u_valid[300 : 300 + back + 1].any() and ep.u_valid[300 + back + 1]
    assert spec.memory == back  # taps [0]: the row reads the feature's frames only


# ---- the rig's rigid kinematics as a feature -------------------------------------------------------------


@pytest.fixture(scope="module")
def smoke_aligned(tmp_path_factory, smoke_logs):
    from pipeline.stages import align, ingest

    _, params = smoke_logs
    root = tmp_path_factory.mktemp("regressors")
    ingest.run(params, root / "ds", root / "i.json")
    align.run(params, root / "ds", root / "aligned", root / "a.json", root / "p")
    return root / "aligned", params


def _tip_fir(derived: list[dict], raw_inputs: bool) -> dict:
    return {
        "name": "forward",
        "inputs": [{"feature": "action"}],
        "outputs": [{"feature": "observation.tip_position"}],
        "input_taps": [0, 5, 10, 20, 40],
        "derived": derived,
        "raw_inputs": raw_inputs,
    }


def test_rigid_forward_kinematics_makes_a_fir_of_the_tip_far_better_than_raw_joint_angles(
    smoke_aligned, smoke_raw
):
    """The simulated rig's forward model (commands → tracked tip): a least-squares FIR on FK(command) taps
    against the same FIR on raw joint angles, on the same held-out block. Measured 4.7 mm against 9.9 mm on
    the smoke rig (on the default rig's ten episodes, leave-one-episode-out: 3.76 mm against 10.66 mm)."""
    from pipeline.lerobot_io.dataset import load_dataset

    root, _ = smoke_aligned
    fk = [{"name": "fk", "op": "forward_kinematics", "of": ["action"]}]
    raw = dict(smoke_raw)
    raw["fit"] = {"models": [_tip_fir([], True), {**_tip_fir(fk, False), "name": "fk"}]}
    params = parse_params(raw, "smoke + FK models")  # the geometry comes from the rig section
    assert params.fit.models[1].derived[0].rig.link_lengths_m == [link.length_m for link in params.rig.links]
    dataset = load_dataset(root, ["action", "observation.tip_position"])
    resolved = [specs.resolve(m, dataset.features, dataset.provenance, root) for m in params.fit.models]
    start = max(s.memory for s in resolved)
    errors_mm, trivial = [], []
    for spec in resolved:
        rows = specs.rows(spec, specs.episodes_for(spec, dataset.episodes), start)
        split = splits.blocks(rows, dataset.lengths, (0.7, 0.15, 0.15), start)
        test = split.parts[2]
        predicted = baselines.linear(rows, split)(rows.x[test])
        errors_mm.append(scoring.headline(scoring.scores(spec, rows.y[test], predicted)))
        trivial.append(baselines.trivial(spec, rows, split)[0])
    raw_mm, fk_mm = errors_mm
    assert fk_mm < 0.6 * raw_mm
    # with FK columns beside (and instead of) the angles, the trivial predictor is the rigid FK itself
    assert trivial == ["training mean", "output = derived fk(t-0)"]
    assert resolved[1].describe()["derived"][0]["columns"] == ["x (m)", "y (m)", "z (m)"]


def test_a_kinematic_feature_without_geometry_is_refused_where_no_rig_section_exists(smoke_raw):
    raw = {k: v for k, v in smoke_raw.items() if k not in ("rig", "simulate")}
    fk = [{"name": "fk", "op": "forward_kinematics", "of": ["action"]}]
    raw["fit"] = {"models": [_tip_fir(fk, False)]}
    with pytest.raises(ParamsError, match=r"fit\.models\.0\.derived\.0 .*needs the rig section"):
        parse_params(raw, "no rig")


# ---- one model per axis ----------------------------------------------------------------------------------

AXES = {
    "observation.state": {"shape": [3], "names": ["a1", "a2", "a3"]},
    "observation.link_angle": {"shape": [3], "names": ["a1", "a2", "a3"]},
}


LINK_NOISE_RAD = 1e-3


def _three_axes(seed: int, collinear: bool, n: int = 2000) -> dict[str, np.ndarray]:
    """Reference → link per axis: each link follows its own reference through its own first-order lag;
    in the collinear trajectory the three references move together (r = −0.999; the KUKA record's −0.99)."""
    rng = np.random.default_rng(seed)
    base = np.convolve(rng.standard_normal(n + 200), np.ones(50) / 50, "same")[100:-100]
    if collinear:
        reference = np.column_stack([base, -base, 0.5 * base]) + 0.005 * rng.standard_normal((n, 3))
    else:
        reference = np.column_stack(
            [np.convolve(rng.standard_normal(n + 200), np.ones(50) / 50, "same")[100:-100] for _ in range(3)]
        )
    link = np.zeros_like(reference)
    for j, pole in enumerate((0.8, 0.7, 0.85)):
        for t in range(1, n):
            link[t, j] = pole * link[t - 1, j] + (1 - pole) * reference[t - 1, j]
    return {
        "observation.state": reference,
        "observation.link_angle": link + 1e-4 * rng.standard_normal((n, 3)),
    }


def test_per_axis_models_do_not_mix_near_collinear_axes():
    """Fitted on a trajectory whose axes move together and tested on one where they do not, a FIR that
    mixes the axes extrapolates along directions it never saw; one FIR per axis (per_output: axis) keeps
    each link on its own reference. Expand makes one model per output channel."""
    model = ModelSpecParams.model_validate(
        {
            "name": "link",
            "inputs": [{"feature": "observation.state"}],
            "outputs": [{"feature": "observation.link_angle"}],
            "input_taps": list(range(1, 30)),
            "per_output": "axis",
        }
    )
    with pytest.raises(FlexidError, match="expand"):
        specs.resolve(model, AXES, {}, "kuka")
    per_axis = specs.expand(model, AXES)
    assert [m.name for m in per_axis] == ["link.a1", "link.a2", "link.a3"]
    assert [m.inputs[0].channels for m in per_axis] == [["a1"], ["a2"], ["a3"]]
    separate = specs.expand(model.model_copy(update={"per_output": "separate"}), AXES)
    assert [m.inputs[0].channels for m in separate] == [None] * 3
    recorded = [
        _three_axes(0, collinear=True),
        _three_axes(1, collinear=True),
        _three_axes(2, collinear=False),
    ]

    def rms_per_axis(models: list[ModelSpecParams]) -> np.ndarray:
        out = []
        for m in models:
            spec = specs.resolve(m, AXES, {}, "kuka")
            rows = specs.rows(spec, specs.episodes_for(spec, recorded))
            split = splits.by_episode(rows, [2000] * 3, val=[1], test=[2])
            test = split.parts[2]
            error = baselines.linear(rows, split)(rows.x[test]) - rows.y[test]
            out += np.sqrt(np.mean(error**2, axis=0)).tolist()
        return np.array(out)

    mixed, axis_by_axis = (
        rms_per_axis([model.model_copy(update={"per_output": "joint"})]),
        rms_per_axis(per_axis),
    )
    assert np.all(axis_by_axis < mixed / 3)
    with pytest.raises(FlexidError, match="pairs output channel j with input channel j"):
        narrow = {**model.model_dump(), "inputs": [{"feature": "observation.state", "channels": ["a1"]}]}
        specs.expand(ModelSpecParams.model_validate(narrow), AXES)


# ---- the row contract ------------------------------------------------------------------------------------


def test_rows_rebuilt_from_config_and_free_run_on_derived_inputs_match_the_fit():
    """config.json's architecture (spec.architecture) rebuilds the same rows (evaluate, export's held-back
    check); a NARX with a causal derived input simulates with the same regressors (its derived columns are
    of recorded inputs, so free-run of an exact model reproduces the output)."""
    model = ModelSpecParams.model_validate(
        {
            "name": "narx",
            "inputs": [{"feature": "observation.state"}],
            "outputs": [{"feature": "observation.force"}],
            "input_taps": [0, 2],
            "output_taps": [1],
            "derived": [
                {
                    "name": "qd",
                    "op": "velocity",
                    "of": ["observation.state"],
                    "filter": {"cutoff_hz": 20.0},
                },
                {"name": "q_qd", "op": "product", "of": ["observation.state", "qd"]},
            ],
        }
    )
    spec = specs.resolve(model, AXIS_FEATURES, {"fps": FPS}, "axis")
    assert spec.n_regressors == 3 * 2 + 1
    assert spec.regressor_columns[2].unit == "rad·rad/s"
    recorded = [geared_axis(seed, seconds=4.0) for seed in range(3)]
    episodes = specs.episodes_for(spec, recorded)
    # an exact ARX on these regressors: y(t) = 0.5 y(t-1) + u-row · w
    w = np.array([0.3, -0.2, 0.01, 0.1, 0.05, -0.02])
    for ep in episodes:
        ep.y[:, 0] = 0.0
        for t in range(spec.memory, len(ep.y)):
            ep.y[t, 0] = 0.5 * ep.y[t - 1, 0] + np.concatenate([ep.u[t], ep.u[t - 2]]) @ w
    rows = specs.rows(spec, episodes)
    config = {
        "name": "narx",
        "architecture": {
            "input_columns": [specs._column_dict(c) for c in spec.inputs],
            "output_columns": [specs._column_dict(c) for c in spec.outputs],
            "taps": spec.input_taps,
            "output_taps": spec.output_taps,
            **spec.architecture(),
        },
    }
    again = specs.from_config(config)
    assert again.regressor_names() == spec.regressor_names() and again.memory == spec.memory
    rebuilt = specs.rows(again, specs.episodes_for(again, recorded))
    np.testing.assert_array_equal(rebuilt.x[:, :6], rows.x[:, :6])
    split = splits.by_episode(rows, [len(e.y) for e in episodes], val=[1], test=[2])
    theta = baselines.linear_theta(rows, split)
    free = scoring.free_run(spec, baselines.linear_predictor(theta), episodes, split, rows)
    np.testing.assert_allclose(free, rows.y[split.parts[2]], atol=1e-8)


# ---- refusals --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("derived", "extra", "reason"),
    [
        ({"name": "v", "op": "velocity", "of": ["observation.state"]}, {}, "needs `filter`"),
        (
            {
                "name": "v",
                "op": "velocity",
                "of": ["observation.state"],
                "filter": {"cutoff_hz": 5.0, "phase": "zero_phase"},
            },
            {"output_taps": [1]},
            "zero-phase",
        ),
        ({"name": "v", "op": "sign", "of": ["observation.force"]}, {}, "reads the output feature"),
        ({"name": "v", "op": "abs", "of": ["v2"]}, {}, r"neither an input feature .* nor an earlier derived"),
        ({"name": "v", "op": "product", "of": ["observation.state"]}, {}, "takes 2 source"),
        (
            {"name": "v", "op": "sign", "of": ["observation.state"], "regressor": False},
            {"raw_inputs": False},
            "no regressor",
        ),
    ],
)
def test_a_derived_feature_that_cannot_be_computed_honestly_is_refused(derived, extra, reason):
    with pytest.raises(ValidationError, match=reason):
        ModelSpecParams.model_validate(
            {
                "name": "m",
                "inputs": [{"feature": "observation.state"}],
                "outputs": [{"feature": "observation.force"}],
                "derived": [derived],
                **extra,
            }
        )


def test_a_cutoff_above_nyquist_and_a_missing_channel_are_refused_with_what_is_valid():
    model = _inverse_dynamics_model("causal", cutoff_hz=150.0)
    with pytest.raises(FlexidError, match="Nyquist frequency 100 Hz"):
        specs.resolve(model, AXIS_FEATURES, {"fps": FPS}, "axis")
    bad = ModelSpecParams.model_validate(
        {
            "name": "m",
            "inputs": [{"feature": "observation.state"}],
            "outputs": [{"feature": "observation.force"}],
            "derived": [{"name": "s", "op": "sign", "of": ["observation.state[elbow]"]}],
        }
    )
    with pytest.raises(FlexidError, match=r"names no channel; its channels are \['motor'\]"):
        specs.resolve(bad, AXIS_FEATURES, {"fps": FPS}, "axis")


@pytest.mark.parametrize(
    ("updates", "where", "keys"),
    [
        ({"fit.lm.epochz": 3}, "fit.lm.epochz", "chunk_rows, epochs, goal, max_fail"),
        ({"bogus": 1}, "bogus", "align, evaluate, export, finetune, fit, fit_delay, ingest"),
        (
            {"rig.links.0.radiuss_m": 0.005},
            "rig.links.0.radiuss_m",
            "elements, length_m, material, name, radius_m",
        ),
        ({"ingest.streams.0.fieldz": 1}, "ingest.streams.0.fieldz", "field, file, files, format"),
        ({"fit.models.0.derivd": []}, "fit.models.0.derivd", "derived, input_taps, inputs, name"),
    ],
)
def test_an_unknown_key_is_refused_with_the_valid_keys_beside_it(default_raw, updates, where, keys):
    with pytest.raises(ParamsError) as caught:
        parse_params(with_updates(default_raw, updates), "params.yaml")
    line = next(line for line in str(caught.value).splitlines() if where in line)
    assert "unknown key" in line
    listed = line.split("valid keys here: ")[1].rsplit(" (got", 1)[0].split(", ")
    assert set(keys.split(", ")) <= set(listed) and listed == sorted(listed)
    assert where.rsplit(".", 1)[-1] not in listed


def test_an_unknown_key_inside_a_derived_feature_lists_the_filter_keys(default_raw):
    derived = [{"name": "v", "op": "velocity", "of": ["action"], "filter": {"cutoff_hz": 5.0, "cutof": 5}}]
    with pytest.raises(
        ParamsError,
        match=r"derived\.0\.filter\.cutof: unknown key .*valid keys here: cutoff_hz, order, phase",
    ):
        parse_params(with_updates(default_raw, {"fit.models.0.derived": derived}), "params.yaml")


def test_a_sweep_override_of_an_unknown_key_lists_the_valid_keys():
    from pathlib import Path

    from pipeline.sweep import overrides

    error = overrides._composition_error(
        Path("params.yaml"), ["fit.lm.epochz=5"], ValueError("Could not override 'fit.lm.epochz'")
    )
    assert "unknown key 'fit.lm.epochz'" in str(error)
    assert "valid keys here: chunk_rows, epochs, goal, max_fail" in str(error)


def test_evaluate_refuses_a_dataset_at_another_rate_than_the_derived_features_were_computed_at():
    spec = specs.resolve(_inverse_dynamics_model("causal"), AXIS_FEATURES, {"fps": FPS}, "geared axis")
    specs.check_rate(spec, {"fps": FPS}, "same")
    with pytest.raises(FlexidError, match="computed at 200 frames/s; the dataset is at 100"):
        specs.check_rate(spec, {"fps": 100}, "other")


def test_output_equals_input_needs_units_that_are_known_and_equal():
    """A pump's volts and a tank's level with no recorded unit are both 'unknown': not the same quantity."""
    model = ModelSpecParams.model_validate(
        {
            "name": "m",
            "inputs": [{"feature": "observation.pump"}],
            "outputs": [{"feature": "observation.level"}],
        }
    )
    features_ = {"observation.pump": {"shape": [1]}, "observation.level": {"shape": [1]}}
    assert not specs.resolve(model, features_, {}, "tanks").identity_baseline()
    provenance = {"units": {"observation.pump": "m", "observation.level": "m"}}
    assert specs.resolve(model, features_, provenance, "tanks").identity_baseline()
