"""`finetune` (params.yaml): seed 000's teleoperation benchmark: the operator, the classical controllers' tuning,
the residual DQN over the best of them, its training and the controllers' evaluation."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from pipeline.params.base import Positive, Strict
from pipeline.params.teleop import REGIMES, TELEOP_TASKS, Regime, TeleopTask


class OperatorParams(Strict):
    """The benchmark operator (pipeline.sim.teleop.OperatorSettings): its output bandwidth (Brooks 1990's
    1–2 Hz for unexpected signals) and the phase margin its zero-delay force loop keeps; the integral gain
    follows from both (teleop.operator_gain)."""

    bandwidth_hz: Annotated[float, Field(gt=0, le=20)] = 2.0
    phase_margin_deg: Annotated[float, Field(gt=0, lt=90)] = 60.0


class ForceLoopGridParams(Strict):
    """The robot-side force loop's gains tried on the tuning seeds (every pair; the lowest mean E_f wins)."""

    proportional: Annotated[list[Annotated[float, Field(ge=0)]], Field(min_length=1)] = [0.0, 2.0, 8.0, 32.0]
    integral_per_s: Annotated[list[Annotated[float, Field(ge=0)]], Field(min_length=1)] = [0.0, 30.0, 100.0]


class ResidualVariantParams(Strict):
    """One choice of the DQN's exploration (ε schedules), action levels and horizon (γ), trained with the
    stage's budget; the stage keeps the variant whose best validation check is lowest (ties: the first).
    Unset fields keep the finetune section's values."""

    name: Annotated[str, Field(min_length=1)]
    levels_nm: Annotated[list[float], Field(min_length=2)] | None = None
    gamma: Annotated[float, Field(ge=0, lt=1)] | None = None
    epsilon_pretrain: (
        Annotated[list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=2, max_length=2)] | None
    ) = None
    epsilon_finetune: (
        Annotated[list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=2, max_length=2)] | None
    ) = None
    lr: Positive | None = None
    n_step: Annotated[int, Field(ge=1, le=50)] | None = None

    def overrides(self) -> dict:
        return {k: v for k, v in self.model_dump().items() if k != "name" and v is not None}


ResidualBase = Literal[
    "no_comp", "smith", "smith_echo", "shifted_ff", "force_loop", "smith_echo_force", "passivity"
]
PassivityPorts = Literal["master", "slave", "both"]


class FinetuneParams(Strict):
    """Stage `finetune` (seed 000's DQN): tune the classical controllers on training seeds, train the residual
    DQN over the base controller (pre-train on the nominal iiwa, fine-tune on randomised ones), keep it
    where validation shows it helps, then evaluate every controller on seeded trials with robots never
    trained on, and the stability after a 10 → 300 ms delay jump."""

    operator: OperatorParams = OperatorParams()
    force_loop: ForceLoopGridParams = ForceLoopGridParams()
    # the passivity scheme's controlled ends tried on the tuning seeds (the lowest mean E_f wins)
    passivity_ports: Annotated[list[PassivityPorts], Field(min_length=1)] = ["master", "slave", "both"]
    # the incumbent base: a challenger replaces it per regime only where its paired validation difference is
    # below -selection_margin_n with a bootstrap interval below zero (pipeline.rl.tune.select_bases)
    residual_base: ResidualBase = "smith"
    selection_margin_n: Annotated[float, Field(ge=0)] = 0.02
    tune_trials: Annotated[int, Field(ge=1, le=100)] = 1  # per task and training regime, for the force loop
    validation_trials: Annotated[int, Field(ge=1, le=100)] = 3  # per task and training regime
    check_trials: Annotated[int, Field(ge=1, le=100)] = 1  # of those, per cell, for the training's checks
    validate_every: Annotated[int, Field(ge=0)] = 15  # training episodes between validation checks (0: none)
    converged_checks: Annotated[int, Field(ge=2)] = 3  # the last checks whose spread says "converged"
    converged_tolerance: Annotated[float, Field(gt=0, lt=1)] = 0.02  # ... relative to their best
    jump_trials: Annotated[int, Field(ge=1, le=100)] = 2  # per task, the 10 → 300 ms stability trials
    jump_duration_s: Annotated[float, Field(gt=2.0, le=60)] = 6.0  # the jump is at 1.5 s

    tasks: Annotated[list[TeleopTask], Field(min_length=1)] = list(TELEOP_TASKS)
    # trace: fit-delay's held-out test traces (fit_delay.test_traces) replayed, evaluation only; the policy
    # trains on the synthetic regimes listed here
    regimes: Annotated[list[Regime], Field(min_length=1)] = list(REGIMES)
    trials: Annotated[int, Field(ge=2, le=1000)] = 4  # seeded trials per controller, task and regime
    eval_duration_s: Annotated[float, Field(gt=1.0, le=60)] = 2.0  # E_f of the contact phase is from 1 s on
    train_duration_s: Annotated[float, Field(gt=0.1, le=60)] = 2.0
    pretrain_episodes: Annotated[int, Field(ge=1)] = 24  # nominal robot
    finetune_episodes: Annotated[int, Field(ge=1)] = 36  # randomised robots
    randomise: Annotated[float, Field(ge=0, le=0.5)] = 0.1  # mass, inertia, friction ± this fraction
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.01  # packet loss each way
    action_every: Annotated[int, Field(ge=1, le=50)] = 5  # control periods per decision (100 Hz)
    levels_nm: Annotated[list[float], Field(min_length=2)] = [-0.5, -0.25, 0.0, 0.25, 0.5]
    gate_nm: Annotated[float, Field(gt=0, le=2.0)] = 2.0  # the seed's ±2 N·m, at most
    hidden: Annotated[list[Annotated[int, Field(ge=1, le=4096)]], Field(min_length=1)] = [64, 64]
    lr: Positive = 1e-3
    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.8
    replay: Annotated[int, Field(ge=64)] = 12_000  # the 60 default episodes' 12 000 decisions fill it
    batch: Annotated[int, Field(ge=1)] = 64
    learning_starts: Annotated[int, Field(ge=1)] = 500  # decisions before the first update
    train_every: Annotated[int, Field(ge=1)] = 2  # decisions per gradient update
    target_every: Annotated[int, Field(ge=1)] = 250  # updates between target-network copies
    epsilon_pretrain: Annotated[
        list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=2, max_length=2)
    ] = [
        0.5,
        0.05,
    ]
    epsilon_finetune: Annotated[
        list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=2, max_length=2)
    ] = [
        0.2,
        0.05,
    ]
    epsilon_decay_fraction: Annotated[float, Field(gt=0, le=1)] = 0.5  # of each phase's decisions
    # the conservative greedy rule: a branch corrects only where Q beats the zero increment by more than this
    # (reward units); tried on the validation seeds, ties to the larger (pipeline.rl.tune.choose_threshold)
    advantage_thresholds: Annotated[list[Annotated[float, Field(ge=0)]], Field(min_length=1)] = [
        0.0,
        0.01,
        0.1,
        1.0,
    ]
    # the DQN's choices tried on the validation seeds (pipeline.rl.tune); the first should be the section's own
    residual_variants: Annotated[list[ResidualVariantParams], Field(min_length=1)] = [
        ResidualVariantParams(name="section"),
        ResidualVariantParams(
            name="fine_short",
            levels_nm=[-0.1, -0.05, 0.0, 0.05, 0.1],
            gamma=0.8,
            epsilon_pretrain=[0.2, 0.02],
            epsilon_finetune=[0.1, 0.02],
            lr=3e-4,
            n_step=3,
        ),
    ]
    reward_scale: Positive = 1.0
    # improvement: the reward is flexid's minus its base's on the same seed and decision (the zero correction
    # earns 0, Q learns differences); cost: the seed's −cost as it is
    reward: Literal["improvement", "cost"] = "improvement"
    n_step: Annotated[int, Field(ge=1, le=50)] = 5  # decisions per return (pipeline.rl.dqn.NStepAccumulator)
    # every n-th transition goes to the held-out batch until it holds holdout_size (its TD loss: convergence);
    # 11 × 1024 spans the 60 training episodes of 200 decisions (every 4th until 512 held only the first
    # ten, nominal pre-training robots: a held-out part the fine-tuning data were not drawn like)
    holdout_every: Annotated[int, Field(ge=2)] = 11
    holdout_size: Annotated[int, Field(ge=0)] = 1024
    # fqi: offline fitted-Q iteration on a fixed dataset from the base with small perturbations
    # (pipeline.rl.fqi); dqn: the online branching DQN (pipeline.rl.train)
    trainer: Literal["fqi", "dqn"] = "fqi"
    fqi_perturb: Annotated[float, Field(ge=0, le=1)] = 0.05  # per joint and decision: a random increment ...
    fqi_revert: Annotated[float, Field(ge=0, le=1)] = 0.2  # ... or the increment back towards zero correction
    # the regression's target: behaviour, r + γ Q(s', a' the data took) (fitted Q evaluation, then the greedy
    # step over it: Brandfonbrener et al. 2021's one-step); greedy, Ernst et al.'s r + γ max_a' Q(s', a')
    fqi_target: Literal["behaviour", "greedy"] = "behaviour"
    fqi_iterations: Annotated[int, Field(ge=1, le=1000)] = 40  # regressions to the fixed point
    fqi_steps: Annotated[int, Field(ge=1)] = 200  # minibatch updates per regression (at most, if stopped) ...
    fqi_batch: Annotated[int, Field(ge=1)] = 256  # ... of this many transitions (the noisy targets need many)
    # each regression stops on the held-out fit loss: evaluated every fqi_stop_every updates (0: no stopping,
    # fqi_steps updates), ended after fqi_stop_patience evaluations without a new lowest, the lowest kept
    fqi_stop_every: Annotated[int, Field(ge=0)] = 20
    fqi_stop_patience: Annotated[int, Field(ge=1)] = 2
    fqi_check_every: Annotated[int, Field(ge=0)] = 10  # iterations between validation checks (0: first, last)
    # the last residuals whose spread says "converged"
    fqi_plateau_iterations: Annotated[int, Field(ge=2)] = 10
    fqi_plateau_tolerance: Annotated[float, Field(gt=0, lt=1)] = 0.05  # ... relative to their lowest

    @property
    def train_regimes(self) -> list[str]:
        """The synthetic regimes the policy trains on (the real traces are kept for the evaluation)."""
        return [r for r in self.regimes if r != "trace"]

    @model_validator(mode="after")
    def _a_synthetic_regime_to_train_on(self) -> FinetuneParams:
        if not self.train_regimes:
            raise ValueError(
                "finetune.regimes needs a synthetic regime (constant, variable, burst) to train on"
            )
        return self

    @model_validator(mode="after")
    def _checks_within_validation(self) -> FinetuneParams:
        if self.check_trials > self.validation_trials:
            raise ValueError(
                f"finetune.check_trials ({self.check_trials}) must not exceed finetune.validation_trials "
                f"({self.validation_trials}): the training's checks use the first validation seeds"
            )
        return self

    @model_validator(mode="after")
    def _behaviour_is_a_distribution(self) -> FinetuneParams:
        if self.fqi_perturb + self.fqi_revert > 1.0:
            raise ValueError(
                f"finetune.fqi_perturb + finetune.fqi_revert ({self.fqi_perturb} + {self.fqi_revert}) must not "
                "exceed 1: they are the probabilities of one draw per joint and decision"
            )
        return self

    def with_variant(self, variant: ResidualVariantParams) -> FinetuneParams:
        """This section with `variant`'s choices, validated as a whole (its levels must include zero)."""
        return FinetuneParams.model_validate({**self.model_dump(), **variant.overrides()})

    @field_validator("residual_variants")
    @classmethod
    def _variant_names_unique(cls, values: list[ResidualVariantParams]) -> list[ResidualVariantParams]:
        names = [v.name for v in values]
        if len(set(names)) != len(names):
            raise ValueError(f"residual variant names must be unique, got {names}")
        return values

    @field_validator("levels_nm")
    @classmethod
    def _levels_include_zero(cls, values: list[float]) -> list[float]:
        if 0.0 not in values or sorted(values) != values:
            raise ValueError(f"levels must be increasing and include 0 (the baseline's action), got {values}")
        return values
