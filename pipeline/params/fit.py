"""`fit` (params.yaml): the models by feature name, the network, the trainers, the splits and comparisons."""

from __future__ import annotations

import itertools
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from pipeline.params.base import (
    MAX_LM_WEIGHTS,
    Epochs,
    NonNegative,
    Positive,
    Strict,
    Tap,
    lm_cost,
    split_fractions,
)


class LMParams(Strict):
    """trainlm's settings: MATLAB's defaults but `epochs` (100, to keep the pipeline within minutes) and
    `time_s` (a safety net that fails the fit, never a stopping rule). Every default equals params.yaml's."""

    epochs: Epochs = 100
    goal: NonNegative = 0.0
    min_grad: NonNegative = 1e-7
    mu: Positive = 1e-3
    mu_dec: Annotated[float, Field(gt=0, lt=1)] = 0.1
    mu_inc: Annotated[float, Field(gt=1)] = 10.0
    mu_max: Positive = 1e10
    max_fail: Annotated[int, Field(ge=1, le=100000)] = 6
    time_s: Annotated[float, Field(gt=0, le=86400)] = 3600.0
    chunk_rows: Annotated[int, Field(ge=1, le=10**6)] = 4096


class NetworkParams(Strict):
    hidden: Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1, max_length=20)] = [10]
    activation: Literal["logsig", "tansig"] = "logsig"

    def weights(self, n_in: int, n_out: int) -> int:
        sizes = [n_in, *self.hidden, n_out]
        return sum((a + 1) * b for a, b in itertools.pairwise(sizes))

    @model_validator(mode="after")
    def _bounded(self) -> NetworkParams:
        # Levenberg–Marquardt holds JᵀJ, weights × weights float64: the hidden layers alone (one input, one
        # output) must fit the bound; fit.models checks each model's real size
        weights = self.weights(1, 1)
        if weights > MAX_LM_WEIGHTS:
            raise ValueError(f"hidden {self.hidden} is at least {weights:,d} weights: {lm_cost(weights)}")
        return self


# The seed's settings (DESIGN.md): ten hidden layers, and trainlm stopped at 5000 epochs, gradient 1e-15,
# 1000 validation failures, mu 1e60.
SEED_NETWORK = {"hidden": [10] * 10}
SEED_LM = {"epochs": 5000, "min_grad": 1e-15, "max_fail": 1000, "mu_max": 1e60}


class SignalParams(Strict):
    """One dataset feature, all its channels or some (by name from meta/info.json, or by index)."""

    feature: Annotated[str, Field(min_length=1)]
    channels: list[str | int] | None = None


class DerivativeFilterParams(Strict):
    """How a derivative is estimated from a sampled channel: a Butterworth low-pass of `order` at
    `cutoff_hz`, then a difference.

    causal: the filter run forward from rest at the first sample (scipy.signal.lfilter), then a backward
    difference; the estimate at t reads frames up to t only, so it is what a controller in the loop could
    compute, and it lags the true derivative by the filter's group delay (about order / (2π cutoff) s at low
    frequency) plus half a frame (velocity) or one frame (acceleration).
    zero_phase: the filter forward and backward (scipy.signal.filtfilt), then a central difference; no lag,
    but it reads future frames, so it serves offline identification only and is refused where the model is
    simulated on its own outputs (output taps: free-run)."""

    cutoff_hz: Annotated[float, Field(gt=0, le=10000)]
    order: Annotated[int, Field(ge=1, le=8)] = 2
    phase: Literal["causal", "zero_phase"] = "causal"


class RigKinematicsParams(Strict):
    """The rigid geometry a kinematic feature uses; filled from params.yaml's `rig` section when left out."""

    link_lengths_m: Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=2, max_length=2)]
    shoulder_height_m: Annotated[float, Field(gt=0)]


DERIVATIVE_OPS = ("velocity", "acceleration")
KINEMATIC_OPS = ("forward_kinematics", "inverse_kinematics")
DERIVED_OPS = (*DERIVATIVE_OPS, "sign", "abs", "product", *KINEMATIC_OPS)


class DerivedParams(Strict):
    """A regressor computed from the model's input channels (or from an earlier derived feature), once per
    episode, then tapped like a raw channel (`pipeline.nn.features`).

    `of` names its sources: an input feature (every channel the model selects of it), one channel of it
    (`feature[channel]`, by name or index), or an earlier derived feature by its `name` (`name[k]` for one
    of its columns). velocity/acceleration: the filtered derivative of each source channel (`filter`
    required); sign/abs: of each source channel (Coulomb friction: sign of a velocity); product: of two
    sources, channel by channel (or one channel times each of the other); forward_kinematics: the rig's
    rigid tip position (m) of three joint angles; inverse_kinematics: the rigid joint angles (rad) of a tip
    position. `regressor: false` keeps a feature as a source only (say, a velocity only its sign uses)."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")]
    op: Literal[DERIVED_OPS]
    of: Annotated[list[Annotated[str, Field(min_length=1)]], Field(min_length=1, max_length=2)]
    filter: DerivativeFilterParams | None = None
    rig: RigKinematicsParams | None = None
    regressor: bool = True

    @model_validator(mode="after")
    def _consistent(self) -> DerivedParams:
        sources = 2 if self.op == "product" else 1
        if len(self.of) != sources:
            raise ValueError(
                f"derived {self.name!r}: {self.op} takes {sources} source(s) in `of`, got {self.of}"
            )
        if self.op in DERIVATIVE_OPS and self.filter is None:
            raise ValueError(
                f"derived {self.name!r}: {self.op} needs `filter` (cutoff_hz, order, phase: causal or "
                "zero_phase): a raw difference of a measured signal amplifies its noise"
            )
        if self.op not in DERIVATIVE_OPS and self.filter is not None:
            raise ValueError(f"derived {self.name!r}: `filter` applies to velocity and acceleration only")
        if self.op not in KINEMATIC_OPS and self.rig is not None:
            raise ValueError(f"derived {self.name!r}: `rig` applies to forward/inverse_kinematics only")
        return self


class FreeRunParams(Strict):
    """Training on the simulation error (models with `training: free_run`): Levenberg–Marquardt on the
    free-run error over non-overlapping windows of `horizon_frames` frames, each started from the measured
    outputs (multiple shooting), from the series-parallel solution, stopped after `max_fail` epochs without a
    new best validation-window error (at most `epochs`); kept only where its validation free-run error is
    below the series-parallel fit's (`pipeline.evaluation.selection`). The other trainer settings are `lm`'s."""

    horizon_frames: Annotated[int, Field(ge=2, le=10000)] = 50
    epochs: Epochs = 100
    max_fail: Annotated[int, Field(ge=1, le=100000)] = 10


Structure = Literal["linear", "network", "linear+network"]
FeatureSet = Literal["raw", "kinematic"]
Taps = Annotated[list[Annotated[int, Field(ge=0, le=10000)]], Field(max_length=50)]


class SearchParams(Strict):
    """The structure search every model's fit runs on its split's validation rows
    (`pipeline.evaluation.selection`): each structure × each hidden-layer list, `initialisations` seeds each
    (params seed + 0, 1, ...; a linear structure has one solution, fitted once) × each `regularisation`
    λ. The candidate with the
    lowest validation error (free run; one-step where the model has no output taps) is the reported and
    exported model. `structures: []` fits only each model's own `structure`; `hidden: []` (the default)
    only `network.hidden`, a list of hidden-layer lists tries each."""

    structures: Annotated[list[Structure], Field(max_length=3)] = ["linear", "network", "linear+network"]
    hidden: Annotated[
        list[Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1, max_length=20)]],
        Field(max_length=10),
    ] = []
    initialisations: Annotated[int, Field(ge=1, le=20)] = 3
    # λ of MSE + λ‖w_N‖² on the network term's weights (trainer units): without a price on N it absorbs
    # the linear trend that L should carry (and extrapolate); each value is a candidate
    regularisation: Annotated[list[NonNegative], Field(min_length=1, max_length=10)] = [1.0e-6]
    # the regressors, chosen first and by least squares alone (a stepwise search, as MATLAB's arxstruc picks
    # ARX orders): every feature set x input-tap list x output-tap list is solved on the training rows and
    # scored on the validation rows; the network structures above are then searched on the winner's
    # regressors. []: the model's own taps. raw: the model's declared inputs; kinematic: the rig's rigid
    # FK (3 joint angles in rad) or IK (a tip position in m) of them, where a `rig` section exists
    input_taps: Annotated[list[Taps], Field(max_length=20)] = [
        [0, 5, 10],
        [0, 5, 10, 20],
        [0, 5, 10, 20, 40],
        [0, 5, 10, 20, 40, 60],
        [0, 10, 20, 40, 60, 80],
    ]
    output_taps: Annotated[list[Taps], Field(max_length=20)] = []
    feature_sets: Annotated[list[FeatureSet], Field(min_length=1, max_length=2)] = ["raw", "kinematic"]

    @field_validator("structures")
    @classmethod
    def _distinct(cls, structures: list[str]) -> list[str]:
        if len(set(structures)) != len(structures):
            raise ValueError(f"structures must be distinct, got {structures}")
        return structures

    @field_validator("input_taps", "output_taps")
    @classmethod
    def _tap_lists(cls, lists: list[list[int]], info) -> list[list[int]]:
        for taps in lists:
            if len(set(taps)) != len(taps) or taps != sorted(taps):
                raise ValueError(f"{info.field_name}: each list ascending without repeats, got {taps}")
            if info.field_name == "input_taps" and not taps:
                raise ValueError("input_taps: an empty tap list reads no input")
            if info.field_name == "output_taps" and 0 in taps:
                raise ValueError(f"output_taps: frames >= 1 (y(t) is the target), got {taps}")
        return lists


class ModelSpecParams(Strict):
    """A model by feature names: y(t) = f(u(t − k) for k in input_taps, y(t − k) for k in output_taps).

    No output taps and input taps [0]: the static map; more input taps: a time-delay network (FIR-like);
    output taps: NARX. Forward and inverse models are two such specifications.

    u holds the raw input channels (unless `raw_inputs: false`) and then the `derived` features' columns
    (filtered derivatives, sign, abs, products, rigid kinematics), every one tapped alike.
    `per_output`: joint (one model of every output), separate (one model per output channel, each on all
    regressors) or axis (output channel j from channel j of every input feature only: a multi-axis
    recording fitted axis by axis, so near-collinear axes are never mixed); `pipeline.nn.spec.expand`
    turns separate/axis into one model per channel, named `<name>.<channel>`."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$")]
    inputs: Annotated[list[SignalParams], Field(min_length=1)]
    outputs: Annotated[list[SignalParams], Field(min_length=1)]
    input_taps: Annotated[list[Tap], Field(min_length=1)] = [0]
    output_taps: list[Annotated[int, Field(ge=1, le=1000)]] = []
    training: Literal["series_parallel", "free_run"] = "series_parallel"  # free_run: also tune on it
    # y = y0 + L'phi + N(phi) (linear+network), the linear term alone, or the network alone; fit.search's
    # structures (when it lists any) are searched instead
    structure: Structure = "linear+network"
    derived: Annotated[list[DerivedParams], Field(max_length=64)] = []
    raw_inputs: bool = True  # false: the raw input channels are sources of `derived` only, not regressors
    per_output: Literal["joint", "separate", "axis"] = "joint"

    @field_validator("input_taps", "output_taps")
    @classmethod
    def _distinct(cls, taps: list[int]) -> list[int]:
        if len(set(taps)) != len(taps):
            raise ValueError(f"taps must be distinct, got {taps}")
        return sorted(taps)

    @model_validator(mode="after")
    def _free_run_needs_feedback(self) -> ModelSpecParams:
        if self.training == "free_run" and not self.output_taps:
            raise ValueError(f"model {self.name!r}: training free_run needs output_taps (a NARX)")
        return self

    @model_validator(mode="after")
    def _derived_sources(self) -> ModelSpecParams:
        """Sources name input features or earlier derived features, never an output: a feature computed
        once from the recording would read the measured output, at t (a leak) and in free-run (where the
        simulated output should stand); past outputs enter through output_taps."""
        inputs = {s.feature for s in self.inputs}
        outputs = {s.feature for s in self.outputs}
        seen: list[str] = []
        for d in self.derived:
            if d.name in seen or d.name in inputs:
                raise ValueError(f"model {self.name!r}: derived name {d.name!r} is used twice")
            for ref in d.of:
                base = ref.split("[", 1)[0]
                if base in outputs and base not in seen:
                    raise ValueError(
                        f"model {self.name!r}: derived {d.name!r} reads the output feature {base!r}; derived "
                        "features are computed from the recorded channels, so one of an output would read the "
                        "measured output where free-run must use the simulated one (use output_taps)"
                    )
                if base not in inputs and base not in seen:
                    raise ValueError(
                        f"model {self.name!r}: derived {d.name!r} reads {ref!r}, which is neither an input "
                        f"feature {sorted(inputs)} nor an earlier derived feature {seen}"
                    )
            if d.filter is not None and d.filter.phase == "zero_phase" and self.output_taps:
                raise ValueError(
                    f"model {self.name!r}: derived {d.name!r} is zero-phase (it reads future frames); a NARX "
                    "is simulated on its own outputs in free-run, frame by frame: use phase causal"
                )
            seen.append(d.name)
        if not self.raw_inputs and not any(d.regressor for d in self.derived):
            raise ValueError(
                f"model {self.name!r}: raw_inputs false leaves no regressor: add a derived feature"
            )
        return self


def _default_models() -> list[ModelSpecParams]:
    taps = [0, 5, 10, 20, 40]
    return [
        ModelSpecParams(
            name="forward",
            inputs=[SignalParams(feature="action")],
            outputs=[SignalParams(feature="observation.tip_position")],
            input_taps=taps,
        ),
        ModelSpecParams(
            name="inverse",
            inputs=[SignalParams(feature="observation.tip_position")],
            outputs=[SignalParams(feature="action")],
            input_taps=taps,
        ),
    ]


class AnchorParams(Strict):
    """The field's reference tools on the same rows: SysIdentPy's polynomial NARX (FROLS) and N4SID.

    SysIdentPy's lags are the network's taps unless `sysidentpy_xlag` / `sysidentpy_ylag` fix them (lags
    1..n); N4SID's order is chosen among `n4sid_orders` on the validation rows, per mode."""

    sysidentpy: bool = True
    sysidentpy_degree: Annotated[int, Field(ge=1, le=3)] = 2
    sysidentpy_ylag: Annotated[int, Field(ge=1, le=50)] | None = None
    sysidentpy_xlag: Annotated[int, Field(ge=1, le=100)] | None = None
    sysidentpy_terms: Annotated[int, Field(ge=1, le=200)] = 10
    n4sid: bool = True
    n4sid_orders: Annotated[list[Annotated[int, Field(ge=1, le=50)]], Field(min_length=1)] = [2, 4, 6, 8, 10]
    n4sid_block_rows: Annotated[int, Field(ge=2, le=200)] = 20


class FitParams(Strict):
    preset: Literal["default", "seed"] = "default"  # seed: the seed's network and trainlm settings
    models: Annotated[list[ModelSpecParams], Field(min_length=1)] = _default_models()
    network: NetworkParams = NetworkParams()
    lm: LMParams = LMParams()
    free_run: FreeRunParams = FreeRunParams()
    search: SearchParams = SearchParams()
    # the split of the exported models: auto = by episode where there are >= 3 episodes, else contiguous
    # blocks per episode separated by a gap of the model's memory. The frame-random split leaks
    # neighbouring frames and is only ever a labelled comparison (compare_random_split), never exported.
    split: Literal["auto", "episode", "blocks"] = "auto"
    fractions: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.7, 0.15, 0.15]
    loeo: bool = True  # leave-one-episode-out headline: mean and 95 % interval over folds
    loeo_max_folds: Annotated[int, Field(ge=2, le=1000)] = 5
    compare_unaligned: bool = True  # also fit on the unaligned dataset, to show what alignment buys
    compare_static: bool = False  # also fit without taps (the seed's static map), paired per fold
    compare_seed_network: bool = False  # also fit the seed's ten-layer network, epoch-capped
    compare_random_split: bool = True  # also the frame-random split, labelled as leaking
    # an epoch cap, not a time cap: a fit stopped by the clock is not reproducible
    seed_network_epochs: Epochs = 60
    anchors: AnchorParams = AnchorParams()

    _fractions = field_validator("fractions")(split_fractions)

    @field_validator("models")
    @classmethod
    def _unique_names(cls, models: list[ModelSpecParams]) -> list[ModelSpecParams]:
        names = [m.name for m in models]
        if len(set(names)) != len(names):
            raise ValueError(f"model names must be distinct, got {names}")
        return models

    @model_validator(mode="after")
    def _bounded(self) -> FitParams:
        # Levenberg–Marquardt holds JᵀJ, weights × weights float64: bound it before any work. A signal
        # without named channels counts as one channel here (a lower estimate); `fit` checks the real size.
        for network in self.candidate_networks():
            for model in self.models:
                n_in = sum(len(s.channels or [0]) for s in model.inputs) * len(model.input_taps)
                n_out = sum(len(s.channels or [0]) for s in model.outputs)
                weights = network.weights(n_in + n_out * len(model.output_taps), n_out)
                if weights > MAX_LM_WEIGHTS:
                    raise ValueError(
                        f"model {model.name!r}: hidden {network.hidden} with {len(model.input_taps)} input and "
                        f"{len(model.output_taps)} output taps is at least {weights:,d} weights: {lm_cost(weights)}"
                    )
        return self

    def candidate_networks(self) -> list[NetworkParams]:
        """The networks the structure search fits: `search.hidden`'s lists (the seed preset: its own
        ten-layer network only), or `network` where the search lists none."""
        network, _ = self.effective()
        if self.preset == "seed" or not self.search.hidden:
            return [network]
        return [network.model_copy(update={"hidden": list(h)}) for h in self.search.hidden]

    def effective(self) -> tuple[NetworkParams, LMParams]:
        if self.preset == "default":
            return self.network, self.lm
        return self.network.model_copy(update=SEED_NETWORK), self.lm.model_copy(update=SEED_LM)
