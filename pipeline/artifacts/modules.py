"""What is exported: a torch module with fixed, named, documented inputs and outputs, built from a model folder.

Three shapes of controller cover the project's models:
- a feedforward map (the forward and inverse networks): one input tensor (batch, n_in) of raw physical values,
  one output (batch, n_out); the scaling is inside the module (`pipeline.nn.models.StructuredNet`);
- a recurrent estimator stepped by the runtime (the GRU delay estimator): inputs (features (batch, k), hidden
  state (layers, batch, h)) → (estimate (batch,), next hidden state); the feature scaling is inside;
- a Q-network policy (the DQN): observation (batch, n_obs) → (Q values (batch, branches, levels), the greedy
  level index per branch, and the correction it stands for, in N·m).

Each comes with an `Exportable`: the module, an example input (batch 2: a batch of 1 would let torch.export
specialise the batch dimension), and the tensors' specification that goes into the artifact's metadata.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.errors import FlexidError

BATCH = "batch"


@dataclass(frozen=True)
class TensorSpec:
    """One named input or output: dtype, shape (ints, or "batch" for the free leading dimension), unit,
    the meaning of each column where the last axis has named columns, and a sentence."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]
    unit: str
    description: str
    columns: tuple[str, ...] | None = None

    def as_dict(self) -> dict:
        out = {
            "name": self.name,
            "dtype": self.dtype,
            "shape": list(self.shape),
            "unit": self.unit,
            "description": self.description,
        }
        if self.columns is not None:
            out["columns"] = list(self.columns)
        return out


@dataclass
class Exportable:
    """A module ready for torch.export and ONNX, with its tensors described."""

    name: str
    kind: str  # "feedforward", "recurrent_step" or "q_policy"
    module: nn.Module
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    example: tuple[torch.Tensor, ...]
    description: str
    # recurrent models: which output feeds which input at the next step
    state: dict[str, str] = field(default_factory=dict)
    assumptions: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)

    def numpy_inputs(self, *arrays: np.ndarray) -> dict[str, np.ndarray]:
        return {
            spec.name: np.ascontiguousarray(a, dtype=spec.dtype)
            for spec, a in zip(self.inputs, arrays, strict=True)
        }


def _tapped_columns(features: Sequence[str], names: Sequence[str], taps: Sequence[int]) -> tuple[str, ...]:
    """Column labels in the order `pipeline.nn.data.tapped` builds rows: tap by tap, then channel."""
    feature = "+".join(features)
    return tuple(f"{feature}.{n}[t-{k}]" if k else f"{feature}.{n}[t]" for k in taps for n in names)


TIP = "observation.tip_position"
COMMAND = "action"


def _unit(value: str | dict) -> str:
    """config.units.inputs as one unit ("m") or per feature ({"observation.tip_position": "m", ...}, as the fit
    stage writes): one unit where every feature has the same, else "feature: unit" for each."""
    if isinstance(value, dict):
        distinct = list(dict.fromkeys(str(v) for v in value.values()))
        if len(distinct) == 1:
            return distinct[0]
        return "; ".join(f"{feature}: {unit}" for feature, unit in value.items())
    return str(value)


def is_inverse(config: dict) -> bool:
    """Whether a fit model is the inverse model (seed 001's feedforward controller): desired tip → commands.

    The fit stage names models freely (`fit.models[].name`, written as config `name` and `kind`), so the role
    is read from the features the model maps, not from its name."""
    arch = config.get("architecture", {})
    return list(arch.get("inputs", [])) == [TIP] and list(arch.get("outputs", [])) == [COMMAND]


def is_network(config: dict) -> bool:
    """Whether a model folder holds a fit network (`pipeline.nn.export.load` rebuilds it)."""
    return config.get("architecture", {}).get("type") == "mlp"


def feedforward(folder: Path, name: str) -> Exportable:
    """A network saved by the fit stage (`pipeline.nn.export.load`: raw inputs → raw outputs, scaling inside).

    Reads from config.json: architecture.inputs/input_names/outputs/output_names/taps/n_inputs/n_outputs,
    units.inputs/outputs, delays_s. The module's dtype (float64 today) becomes the artifact's dtype."""
    from pipeline.nn import export as nn_export

    net, config = nn_export.load(folder)
    arch = config["architecture"]
    dtype = next(net.parameters()).dtype
    dtype_name = str(dtype).removeprefix("torch.")
    units = {k: _unit(v) for k, v in config.get("units", {}).items()}
    taps = arch.get("taps", [0])
    # the fit stage names its regressors (NARX rows hold past outputs too); else rebuild today's layout
    input_columns = tuple(
        arch.get("regressors") or _tapped_columns(arch["inputs"], arch["input_names"], taps)
    )
    if len(input_columns) != arch["n_inputs"]:
        raise FlexidError(
            f"{folder}/config.json: architecture.n_inputs is {arch['n_inputs']} but inputs × input_names × taps "
            f"give {len(input_columns)} columns"
        )
    if arch.get("output_columns"):  # the fit stage: feature and channel name per output column
        output_columns = tuple(f"{c['feature']}.{c['name']}" for c in arch["output_columns"])
    else:
        output_columns = tuple(f"{'+'.join(arch['outputs'])}.{n}" for n in arch["output_names"])
    inputs = [
        TensorSpec(
            "inputs",
            dtype_name,
            (BATCH, arch["n_inputs"]),
            units.get("inputs", "SI"),
            f"{', '.join(arch['inputs'])} at the input taps {taps} (frames of the training dataset), raw values",
            input_columns,
        )
    ]
    outputs = [
        TensorSpec(
            "outputs",
            dtype_name,
            (BATCH, arch["n_outputs"]),
            units.get("outputs", "SI"),
            f"{', '.join(arch['outputs'])}, raw values (the scaling is inside the graph)",
            output_columns,
        )
    ]
    low, high = net.training_range()
    example = (torch.as_tensor(np.stack([low.numpy(), high.numpy()]), dtype=dtype),)
    assumptions = {
        "taps_frames": list(taps),
        "output_taps_frames": list(arch.get("output_taps", [])),
        "delays_s": config.get("delays_s", {}),
        "input_range": {
            "low": low.tolist(),
            "high": high.tolist(),
            "note": "the training rows' min/max; outside it the network extrapolates",
        },
    }
    if arch.get("derived"):
        # derived regressors (filtered derivatives, kinematics): the runtime builds those columns of a row
        # as pipeline.nn.features does (architecture.derived says how); the module takes the whole row
        assumptions["derived_regressors"] = list(arch["derived"])
    if is_inverse(config):
        tip = config.get("delays_s", {}).get(TIP)
        assumptions["lead_s"] = tip
        assumptions["usage"] = (
            "feedforward controller: the command at t is outputs(inputs built from the desired tip at "
            "t + lead_s − tap/fps), as the aligned training rows paired command(t) with tip(t + delay)"
        )
    return Exportable(
        name,
        "feedforward",
        net,
        inputs,
        outputs,
        example,
        f"{config.get('name', config.get('kind', name))} model: {', '.join(arch['inputs'])} → "
        f"{', '.join(arch['outputs'])}",
        assumptions=assumptions,
        config=config,
    )


class GRUStep(nn.Module):
    """One step of the delay GRU with its hidden state in and out: the runtime carries the state.

    The fit-delay stage's estimator is base · (1 + g): a baseline's estimate (the best tuned one, named in
    the model's config) corrected by the GRU's relative output g. The graph takes the four relative features
    before compression (`pipeline.nn.delay_rnn.features` without its last step) and compresses them itself
    (sign · log1p|x|, non-finite → 0, as `delay_rnn._compress`), takes the base estimate, and returns the
    estimate in seconds, g, and the next state. The runtime calls it every `step_ticks` control ticks and
    holds g in between, as `GRUDelayEstimator` does; stepping from a zero state at an episode's start gives
    exactly the trained model over that episode."""

    def __init__(self, gru: nn.GRU, head: nn.Linear):
        super().__init__()
        self.gru, self.head = gru, head

    def forward(
        self, features: torch.Tensor, base_s: torch.Tensor, hidden: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out, next_hidden = self.gru(features.unsqueeze(1), hidden)
        correction = self.head(out[:, -1]).squeeze(-1)
        return base_s * (1.0 + correction), correction, next_hidden


def delay_gru(folder: Path, name: str) -> Exportable:
    """The GRU delay estimator saved by the fit-delay stage (`pipeline.nn.delay_rnn.load`).

    Reads from config.json: architecture.hidden/features/base/control_period_s; the step rate is
    `pipeline.nn.delay_rnn.STEP_TICKS` control ticks."""
    from pipeline.nn import delay_rnn

    model, config = delay_rnn.load(folder)
    arch = config["architecture"]
    # float32: onnxruntime 1.31's GRU kernel has no float64 ("GRU operator does not support double yet"); the
    # gate measures the float32 graph against the trained float64 model over whole held-back episodes
    single = copy.deepcopy(model).float()
    step = GRUStep(single.gru, single.head).eval()
    layers, hidden = model.gru.num_layers, model.gru.hidden_size
    dtype = "float32"
    n = len(arch["features"])
    inputs = [
        TensorSpec(
            "features",
            dtype,
            (BATCH, n),
            "1",
            "this step's features as pipeline.nn.delay_rnn.features computes them (relative to base_s, "
            "compressed by sign·log1p|x|, non-finite → 0)",
            tuple(arch["features"]),
        ),
        TensorSpec(
            "base_s", dtype, (BATCH,), "s", f"the base estimator's estimate now ({arch['base']['name']})"
        ),
        TensorSpec(
            "hidden",
            dtype,
            (layers, BATCH, hidden),
            "1",
            "the GRU state from the previous step (zeros at the start)",
        ),
    ]
    outputs = [
        TensorSpec("delay_s", dtype, (BATCH,), "s", "base_s · (1 + correction): the estimated round trip"),
        TensorSpec(
            "correction",
            dtype,
            (BATCH,),
            "1",
            "the GRU's relative correction g (hold it until the next step)",
        ),
        TensorSpec(
            "next_hidden", dtype, (layers, BATCH, hidden), "1", "feed back as `hidden` at the next step"
        ),
    ]
    torch_dtype = getattr(torch, dtype)
    example = (
        torch.zeros(2, n, dtype=torch_dtype),
        torch.full((2,), 0.1, dtype=torch_dtype),
        torch.zeros(layers, 2, hidden, dtype=torch_dtype),
    )
    period = float(arch.get("control_period_s", 0.002))
    assumptions = {
        "control_period_s": period,
        "step_ticks": delay_rnn.STEP_TICKS,
        "base": arch["base"],
        "output": arch.get("output"),
        "state": "reset hidden to zeros at an episode's start; call every step_ticks control ticks, hold g between",
        "precision": "float32 graph of a float64-trained GRU (onnxruntime's GRU has no float64 kernel)",
    }
    return Exportable(
        name,
        "recurrent_step",
        step,
        inputs,
        outputs,
        example,
        "GRU delay estimator (a correction to the best baseline), one step per call, hidden state explicit",
        state={"next_hidden": "hidden"},
        assumptions=assumptions,
        config=config,
    )


class GreedyQPolicy(nn.Module):
    """A branching Q-network's greedy policy: one branch per joint, `levels` actions per branch.

    `q_network(obs)` must return Q values shaped (batch, branches, levels). Outputs: the Q values, the greedy
    level's index per branch (int64), and the correction it stands for (N·m) through the safety gate, which
    is part of the graph so that a runtime cannot send past it. Absolute levels (this class): the
    correction is the level clipped to ±gate_nm. Increments (IncrementalQPolicy, the finetune stage's
    choice): the graph also takes the correction in force and returns clip(previous + level, ±gate_nm),
    which the runtime feeds back at the next decision (as the recurrent state of a GRU)."""

    def __init__(self, q_network: nn.Module, levels_nm: Sequence[float], gate_nm: float, dtype: torch.dtype):
        super().__init__()
        self.q_network = q_network
        self.register_buffer("levels_nm", torch.tensor(list(levels_nm), dtype=dtype))
        self.gate_nm = float(gate_nm)

    def _greedy(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q = self.q_network(observation)
        index = torch.argmax(q, dim=-1)
        return q, index, self.levels_nm[index]

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, index, level = self._greedy(observation)
        return q, index, torch.clamp(level, -self.gate_nm, self.gate_nm)


class IncrementalQPolicy(GreedyQPolicy):
    """GreedyQPolicy whose levels are increments of the correction in force (an explicit input)."""

    def forward(
        self, observation: torch.Tensor, correction_nm: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, index, level = self._greedy(observation)
        return q, index, torch.clamp(correction_nm + level, -self.gate_nm, self.gate_nm)


def q_policy(
    q_network: nn.Module,
    name: str,
    n_observation: int,
    n_branches: int,
    levels_nm: Sequence[float],
    gate_nm: float,
    incremental: bool = False,
    dtype: str = "float32",
    observation_columns: Sequence[str] | None = None,
    config: dict | None = None,
    control_period_s: float = 0.002,
) -> Exportable:
    """The DQN's greedy policy as an artifact, from the module the finetune stage trains (any module mapping
    (batch, n_observation) to Q values (batch, n_branches, levels))."""
    torch_dtype = getattr(torch, dtype)
    kind = IncrementalQPolicy if incremental else GreedyQPolicy
    policy = kind(q_network.eval(), levels_nm, gate_nm, torch_dtype).eval()
    inputs = [
        TensorSpec(
            "observation",
            dtype,
            (BATCH, n_observation),
            "SI",
            "the policy's observation, as the environment builds it",
            tuple(observation_columns) if observation_columns else None,
        )
    ]
    example: tuple[torch.Tensor, ...] = (torch.zeros(2, n_observation, dtype=torch_dtype),)
    if incremental:
        inputs.append(
            TensorSpec(
                "correction_nm",
                dtype,
                (BATCH, n_branches),
                "N·m",
                "the correction in force (zeros at the start)",
            )
        )
        example += (torch.zeros(2, n_branches, dtype=torch_dtype),)
    rule = "clip(correction_nm + level, ±gate)" if incremental else "the level clipped to ±gate"
    outputs = [
        TensorSpec("q_values", dtype, (BATCH, n_branches, len(levels_nm)), "1", "Q value of each level"),
        TensorSpec("action_index", "int64", (BATCH, n_branches), "1", "the greedy level per branch (joint)"),
        TensorSpec(
            "next_correction_nm",
            dtype,
            (BATCH, n_branches),
            "N·m",
            f"{rule}, levels {list(levels_nm)}, gate {gate_nm}",
        ),
    ]
    return Exportable(
        name,
        "q_policy",
        policy,
        inputs,
        outputs,
        example,
        "DQN greedy policy: observation → per-joint torque correction through the safety gate",
        state={"next_correction_nm": "correction_nm"} if incremental else {},
        assumptions={
            "control_period_s": control_period_s,
            "levels_nm": list(levels_nm),
            "gate_nm": gate_nm,
            "incremental": incremental,
        },
        config=config or {},
    )


def dqn_policy(folder: Path, name: str) -> Exportable:
    """The finetune stage's DQN (`models/dqn`: `pipeline.rl.dqn.BranchingDuelingQNet` weights in float64,
    config.json) as its greedy policy with the safety gate in the graph; the correction is an increment:
    next correction = clip(correction + level, ±gate), as `FinetuneEnv` applies it through `SafetyGate`.

    Reads from config.json: architecture.obs_dim/branches/levels_nm/hidden, gate_nm,
    decision_every_control_periods and control_hz (the policy's period: one decision every so many ticks)."""
    from pipeline.nn.export import read_model_files
    from pipeline.rl.dqn import BranchingDuelingQNet

    folder = Path(folder)
    config, state = read_model_files(folder)
    try:
        a = config["architecture"]
        net = BranchingDuelingQNet(a["obs_dim"], a["branches"], len(a["levels_nm"]), tuple(a["hidden"]))
        gate_nm = float(config["gate_nm"])
        period = int(config["decision_every_control_periods"]) / float(config["control_hz"])
    except KeyError as error:
        raise FlexidError(f"{folder}/config.json: {error.args[0]} missing; re-run finetune") from None
    try:
        net.load_state_dict(state)
    except RuntimeError as error:
        raise FlexidError(f"{folder}/model.safetensors: {error}") from None
    return q_policy(
        net.eval(),
        name,
        a["obs_dim"],
        a["branches"],
        a["levels_nm"],
        gate_nm,
        incremental=True,
        dtype=a.get("dtype", "float64"),
        observation_columns=None,
        config=config,
        control_period_s=period,
    )
