"""The typed schema of params.yaml.

Every stage loads its parameters through `load_params`, which refuses an unknown key, a wrong type or an
out-of-range value with the key path (e.g. ``simulate.rig.links.0.radius_m``) before any work is done.
Units are in the names (``_m``, ``_s``, ``_hz``, ``_nm_per_rad``) and everything is SI.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.errors import ParamsError

N_JOINTS = 3

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
PerJoint = Annotated[list[float], Field(min_length=N_JOINTS, max_length=N_JOINTS)]


def _split_fractions(values: list[float]) -> list[float]:
    if any(v <= 0 for v in values) or abs(sum(values) - 1) > 1e-9:
        raise ValueError(f"train/val/test fractions must be > 0 and sum to 1, got {values}")
    return values


class Strict(BaseModel):
    """Unknown keys are errors, and ints are not silently taken for strings (or the reverse)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def _all_positive(values: list[float]) -> list[float]:
    if any(v <= 0 for v in values):
        raise ValueError(f"every value must be > 0, got {values}")
    return values


def _all_non_negative(values: list[float]) -> list[float]:
    if any(v < 0 for v in values):
        raise ValueError(f"every value must be >= 0, got {values}")
    return values


class LinkParams(Strict):
    """One flexible link: a solid round bar modelled with geometrically exact 3-D beam elements."""

    name: str
    material: str
    length_m: Positive
    radius_m: Positive
    youngs_modulus_pa: Positive
    shear_modulus_pa: Positive
    density_kg_m3: Positive
    elements: Annotated[int, Field(ge=1, le=64)] = 4
    # structural damping proportional to stiffness (Rayleigh beta), in seconds
    stiffness_damping_s: NonNegative = 2e-4
    shear_correction: Annotated[float, Field(gt=0, le=1)] = 0.9


class JointParams(Strict):
    """Per-joint drive train: motor rotor, harmonic drive (a torsional spring) and the servo loop."""

    names: Annotated[list[str], Field(min_length=N_JOINTS, max_length=N_JOINTS)] = [
        "joint1",
        "joint2",
        "joint3",
    ]
    gear_ratio: PerJoint
    motor_inertia_kg_m2: PerJoint
    drive_input_inertia_kg_m2: PerJoint
    drive_stiffness_nm_per_rad: PerJoint
    drive_damping_nms_per_rad: PerJoint
    position_gain_per_s: PerJoint
    velocity_loop_bandwidth_rad_s: PerJoint
    motor_mass_kg: PerJoint
    rated_motor_torque_nm: PerJoint

    _positive = field_validator(
        "gear_ratio",
        "motor_inertia_kg_m2",
        "drive_stiffness_nm_per_rad",
        "position_gain_per_s",
        "velocity_loop_bandwidth_rad_s",
        "rated_motor_torque_nm",
    )(_all_positive)
    _non_negative = field_validator(
        "drive_input_inertia_kg_m2", "drive_damping_nms_per_rad", "motor_mass_kg"
    )(_all_non_negative)


class RigParams(Strict):
    shoulder_height_m: Positive = 0.5
    gravity_m_s2: NonNegative = 9.81
    tip_mass_kg: NonNegative = 0.1
    links: Annotated[list[LinkParams], Field(min_length=2, max_length=2)]
    joints: JointParams


class SensorParams(Strict):
    command_rate_hz: Positive = 100.0
    encoder_rate_hz: Positive = 100.0
    encoder_pulses_per_rev: Annotated[int, Field(ge=1)] = 1000
    strain_rate_hz: Positive = 500.0
    gauge_factor: Positive = 2.1
    bridge_excitation_v: Positive = 2.0
    strain_noise: NonNegative = 2e-6
    gauge_position_from_root_m: NonNegative = 0.03
    tracker_rate_hz: Positive = 120.0
    tracker_clock_offset_s: float = 0.0137
    tracker_noise_m: NonNegative = 1e-4
    tracker_dropouts_per_s: NonNegative = 0.1
    tracker_dropout_duration_s: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.05, 0.25]
    start_time_unix_s: NonNegative = 1767268800.0  # 2026-01-01T12:00:00Z: where the rig's clock starts

    @field_validator("tracker_dropout_duration_s")
    @classmethod
    def _ordered(cls, value: list[float]) -> list[float]:
        if not 0 < value[0] <= value[1]:
            raise ValueError(f"needs 0 < min <= max, got {value}")
        return value


class CircleParams(Strict):
    """The seed's circle: radius 0.15 m, centre (Y, Z) = (0, 0.80) m, in the vertical plane x = plane_x_m."""

    radius_m: Positive = 0.15
    centre_yz_m: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.80]
    plane_x_m: Positive = 0.45
    period_s: Positive = 5.0
    revolutions: Annotated[float, Field(gt=0)] = 2.0
    settle_s: NonNegative = 1.0
    ramp_s: NonNegative = 0.5


class ExcitationParams(Strict):
    """Identification episodes: joint motions around the circle's centre pose."""

    count: Annotated[int, Field(ge=0, le=100)] = 2
    kind: Literal["smooth_random", "multisine"] = "smooth_random"
    duration_s: Positive = 20.0
    bandwidth_hz: Positive = 1.0
    amplitude_rad: PerJoint = [0.3, 0.2, 0.3]
    settle_s: NonNegative = 1.0

    _positive = field_validator("amplitude_rad")(_all_positive)


class SimulateParams(Strict):
    step_s: Annotated[float, Field(gt=0, le=0.01)] = 0.002
    newton_tolerance: Annotated[float, Field(gt=0, le=1e-2)] = 1e-6
    # a pure transport delay applied to each joint's command inside the rig, seconds
    joint_delay_s: PerJoint = [0.0, 0.0, 0.0]
    # "sane": the values below; "seed_table1": the seed's Table 1 as printed (link 1 radius 0.5 mm,
    # drive springs 23, 1.6e-4 and 0.71e-4 N·m/rad), which is not physical and is refused
    rig_preset: Literal["sane", "seed_table1"] = "sane"
    rig: RigParams
    sensors: SensorParams = SensorParams()
    circle: CircleParams = CircleParams()
    excitation: ExcitationParams = ExcitationParams()

    @field_validator("joint_delay_s")
    @classmethod
    def _delays(cls, value: list[float]) -> list[float]:
        if any(not 0 <= v <= 2.0 for v in value):
            raise ValueError(f"each delay must be within [0, 2] s, got {value}")
        return value

    @model_validator(mode="after")
    def _rates(self) -> SimulateParams:
        fastest = max(self.sensors.strain_rate_hz, self.sensors.encoder_rate_hz, self.sensors.command_rate_hz)
        if fastest * self.step_s > 1.0 + 1e-9:
            raise ValueError(
                f"step_s={self.step_s} is longer than the fastest sensor period (1/{fastest} s); "
                "lower simulate.step_s or the sensor rates"
            )
        return self


class BridgeParams(Strict):
    """Strain-gauge bridge: volts to strain, ε = 4·V / (active_arms · GF · V_ex)."""

    gauge_factor: Positive = Field(description="the gauges' gauge factor")
    excitation_v: Positive = Field(description="the bridge's excitation voltage, V")
    active_arms: Annotated[int, Field(ge=1, le=4)] = Field(
        1, description="active gauges in the bridge (1 quarter, 2 half, 4 full bridge)"
    )


class EncoderParams(Strict):
    """Incremental encoder on the motor shaft: counts to link-side radians."""

    pulses_per_rev: Annotated[int, Field(ge=1)] = Field(description="encoder lines per motor revolution")
    gear_ratio: Positive = Field(1.0, description="motor revolutions per link revolution")
    quadrature: Literal[1, 2, 4] = Field(1, description="counts per line (4 for x4 quadrature decoding)")


SourceFormat = Literal["ros", "mcap", "motive_csv", "csv", "mat", "video", "lerobot"]
SOURCE_FORMATS: tuple[str, ...] = SourceFormat.__args__
EPISODE_PLACEHOLDER = "{episode}"


def _key(default, formats: str | tuple[str, ...], doc: str, **kwargs):
    """A stream key with the formats it applies to and what it means: the README's stream-key table is
    generated from these (`flexid ingest --keys`), so the documentation cannot fall behind the schema."""
    formats = SOURCE_FORMATS if formats == "all" else formats
    return Field(default, description=doc, json_schema_extra={"formats": list(formats)}, **kwargs)


class StreamSpec(Strict):
    """Where one dataset feature comes from: a file (relative to the episode folder), a topic or column,
    its unit and its clock offset. `flexid ingest --inspect FILE` lists what a file holds; `flexid ingest
    --keys` prints every key of this schema, by format (the README's stream-key table)."""

    feature: Annotated[str, Field(pattern=r"^(action|observation\.[A-Za-z0-9_.]+)$")] = _key(
        ..., "all", "the dataset feature: `action` or `observation.<name>`"
    )
    file: str | None = _key(
        None,
        "all",
        "the file, relative to each episode folder; `{episode}` is replaced by the episode folder's name, "
        "and a glob (`*.mat`) must match exactly one file; lerobot: the dataset folder (or any file in it)",
    )
    files: dict[str, str] | None = _key(
        None,
        ("ros", "mcap", "motive_csv", "csv", "mat", "video"),
        "per-episode files: episode folder name → file (relative to that folder), for episodes whose files "
        "have different names; episodes not listed use `file`",
    )
    format: SourceFormat = _key(..., "all", f"the reader: one of {', '.join(SOURCE_FORMATS)}")
    topic: str | None = _key(None, ("ros", "mcap"), "the topic (required)")
    typestore: str | None = _key(
        None,
        ("ros",),
        "message definitions for bags that carry none: a rosbags Stores name (e.g. `ros2_humble`)",
    )
    field: str | None = _key(
        None,
        ("ros", "mcap", "motive_csv", "mat", "lerobot"),
        "ros/mcap: the dotted message field (required); mat: the dotted variable/struct field (required); "
        "motive_csv: `position` or `rotation` (required); lerobot: the source dataset's feature (required)",
    )
    columns: list[str] | None = _key(None, ("csv",), "the value columns, by header name (required)")
    time: str = _key(
        "header",
        ("ros", "mcap", "csv", "mat"),
        "ros/mcap: `header` (the message's stamp) or `log` (the bag's receive time); csv/mat: the time "
        "column or field (this or `rate_hz` is required)",
    )
    time_scale: Positive = _key(
        1.0, ("csv", "mat"), "multiply the time column by this to get seconds (0.001 for ms)"
    )
    rate_hz: Positive | None = _key(
        None, ("csv", "mat"), "the sample rate, for a source without a time column (sample k at k/rate_hz)"
    )
    rigid_body: str | None = _key(
        None,
        ("motive_csv",),
        "the rigid body's name (required); for a take with markers only, the marker's name",
    )
    time_origin: Literal["capture_start", "zero"] = _key(
        "capture_start",
        ("motive_csv",),
        "`capture_start`: times from the take's Capture Start Time (a wall clock); `zero`: from 0",
    )
    names: list[str] | None = _key(
        None,
        "all",
        "one name per channel (after `select`); align compares action and observation.state by these",
    )
    select: list[int] | None = _key(
        None, "all", "keep these channels (0-based) of a wider field, in this order"
    )
    transpose: bool = _key(
        False,
        ("mat",),
        "the field is stored channels × samples (`--inspect` says which); true turns it to samples × channels",
    )
    unit: str = _key(
        "1",
        "all",
        "the unit of scale·raw + offset, converted to SI: deg → rad, mm → m, mV → V, mA → A, ... "
        "(`counts` needs `encoder`; `bridge` turns V into strain)",
    )
    scale: float = _key(
        1.0,
        "all",
        "a sensor gain: the value in `unit` is scale·raw + offset, applied before the unit conversion",
    )
    offset: float = _key(0.0, "all", "a sensor offset, in `unit` (see `scale`)")
    bridge: BridgeParams | None = _key(
        None, "all", "unit V or mV from a strain-gauge bridge: converted to strain (keys below)"
    )
    encoder: EncoderParams | None = _key(
        None, "all", "unit counts from an incremental encoder: converted to radians (keys below)"
    )
    clock_offset_s: float = _key(
        0.0, "all", "seconds added to the source's clock to put it on the episode's clock"
    )

    @model_validator(mode="after")
    def _complete(self) -> StreamSpec:
        needs = {
            "ros": ("topic", "field"),
            "mcap": ("topic", "field"),
            "motive_csv": ("rigid_body", "field"),
            "mat": ("field",),
            "lerobot": ("field", "file"),
        }.get(self.format, ())
        missing = [name for name in needs if getattr(self, name) is None]
        if self.format == "csv" and not self.columns:
            missing.append("columns")
        if self.file is None and self.files is None and self.format != "lerobot":
            missing.append("file (or files)")
        if missing:
            raise ValueError(f"format {self.format} needs {', '.join(missing)}")
        if self.format == "lerobot" and self.files is not None:
            raise ValueError("a lerobot source is one dataset folder: give `file`, not `files`")
        if self.bridge is not None and self.unit not in ("V", "mV"):
            raise ValueError(f"a bridge converts volts to strain: declare unit V or mV, not {self.unit!r}")
        if self.unit == "counts" and self.encoder is None:
            raise ValueError("unit counts needs an encoder (pulses_per_rev, gear_ratio) to become radians")
        if self.format in ("csv", "mat") and self.time == "header" and self.rate_hz is None:
            raise ValueError("csv and mat sources need `time` (the time column or field) or `rate_hz`")
        if self.format in ("ros", "mcap") and self.time not in ("header", "log"):
            raise ValueError("time must be header or log for ros sources")
        return self

    def file_for(self, episode: str) -> str:
        """The file of this stream in one episode folder: its `files` entry, else `file` with `{episode}`
        replaced by the folder's name (a glob in it is resolved by the reader's caller)."""
        if self.files is not None and episode in self.files:
            return self.files[episode]
        if self.file is None:
            raise ValueError(
                f"{self.feature}: episode {episode!r} is not in `files` ({sorted(self.files or {})}) and "
                "there is no `file` for the others"
            )
        return self.file.replace(EPISODE_PLACEHOLDER, episode)


class IngestParams(Strict):
    fps: Annotated[int, Field(ge=1, le=10000)] = 100
    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = "flexid/flexarm"
    robot_type: str = "flexid_flexarm"
    task: str = "follow the commanded joint trajectory"
    # every sub-folder of episodes_dir is one recorded run (one episode), in name order; `episodes` picks some
    episodes_dir: str = "datasets/raw"
    episodes: list[str] | None = None
    reference: str = "action"  # the feature whose clock starts the episode (frame times are k/fps after it)
    max_gap_s: Positive = 0.05  # longer gaps are marked invalid, not interpolated across
    clock_jump_s: Positive = 0.5  # a disagreement between a source's two clocks beyond this is an error
    anti_alias: bool = True
    streams: Annotated[list[StreamSpec], Field(min_length=1)]

    @model_validator(mode="after")
    def _features(self) -> IngestParams:
        features = [s.feature for s in self.streams]
        duplicated = sorted({f for f in features if features.count(f) > 1})
        if duplicated:
            raise ValueError(f"features mapped twice: {duplicated}")
        if self.reference not in features:
            raise ValueError(f"reference {self.reference!r} is not one of the mapped features {features}")
        formats = {s.format for s in self.streams}
        if "lerobot" in formats and formats != {"lerobot"}:
            raise ValueError("a lerobot source brings its own episodes: map every feature from it")
        return self


class LeadSweepParams(Strict):
    offsets_s: list[float] = [-0.03, -0.02, -0.01, 0.0, 0.01, 0.02, 0.03]  # around the measured tip delay
    include_s: list[float] = [0.28, 0.29, 0.30]  # the seed's candidates
    poly_degree: Annotated[int, Field(ge=1, le=5)] = 3
    split: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.7, 0.15, 0.15]

    _fractions = field_validator("split")(_split_fractions)


class AlignParams(Strict):
    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = "flexid/flexarm-aligned"
    reference: str = "action"  # what was commanded
    joint_response: str = "observation.state"  # what each joint's sensor saw, channel by channel
    tip_response: str | None = "observation.tip_position"  # the tracked tip, against the rigid FK of commands
    max_lag_s: Positive = 1.0
    min_lag_s: float = -0.1  # room below zero so that a zero delay is not at the window's edge
    min_peak_corr: Annotated[float, Field(gt=0, le=1)] = 0.5
    max_ci_s: Positive = 0.05
    ambiguity_ratio: Annotated[float, Field(gt=0, le=1)] = 0.9
    # whiten both series by the reference's AR fit (Box–Jenkins): a sharper peak for coloured signals; through
    # a slow lag the whitened correlation is the impulse response, whose peak is low (a lag of 1/Kv = 0.29 s
    # at 100 Hz peaks near 0.13), so it is then refused by min_peak_corr
    prewhiten: bool = False
    ar_order: Annotated[int, Field(ge=1, le=64)] = 8
    bootstrap: Annotated[int, Field(ge=20, le=10000)] = 200
    block_s: Positive = 1.0
    clock_offset_max_s: Positive = 0.1
    lead_sweep: LeadSweepParams = LeadSweepParams()

    @model_validator(mode="after")
    def _window(self) -> AlignParams:
        if self.min_lag_s >= self.max_lag_s:
            raise ValueError(f"min_lag_s {self.min_lag_s} must be below max_lag_s {self.max_lag_s}")
        return self


class LMParams(Strict):
    """trainlm's settings; the defaults are MATLAB's."""

    epochs: Annotated[int, Field(ge=1)] = 1000
    goal: NonNegative = 0.0
    min_grad: NonNegative = 1e-7
    mu: Positive = 1e-3
    mu_dec: Annotated[float, Field(gt=0, lt=1)] = 0.1
    mu_inc: Annotated[float, Field(gt=1)] = 10.0
    mu_max: Positive = 1e10
    max_fail: Annotated[int, Field(ge=1)] = 6
    time_s: Positive = 120.0
    chunk_rows: Annotated[int, Field(ge=1)] = 4096


class NetworkParams(Strict):
    hidden: Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1, max_length=20)] = [20]
    activation: Literal["logsig", "tansig"] = "logsig"
    taps: Annotated[list[Annotated[int, Field(ge=0, le=100)]], Field(min_length=1)] = [
        0
    ]  # NARX input history


# The seed's settings (DESIGN.md): ten hidden layers, and trainlm stopped at 5000 epochs, gradient 1e-15,
# 1000 validation failures, mu 1e60.
SEED_NETWORK = {"hidden": [10] * 10}
SEED_LM = {"epochs": 5000, "min_grad": 1e-15, "max_fail": 1000, "mu_max": 1e60}


class FitParams(Strict):
    preset: Literal["default", "seed"] = "default"  # seed: the seed's network and trainlm settings
    network: NetworkParams = NetworkParams()
    lm: LMParams = LMParams()
    split: Literal["random", "contiguous"] = "random"  # the split of the exported models
    fractions: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.7, 0.15, 0.15]
    dual_input_inverse: bool = False  # the seed's proposal: desired tip and measured motor angles in
    compare_unaligned: bool = True  # also fit on the unaligned dataset, to show what alignment buys
    compare_static: bool = True  # also fit without input taps (the seed's static map)
    compare_seed_network: bool = True  # also fit the seed's ten-layer network, epoch-capped
    # an epoch cap, not a time cap: a fit stopped by the clock is not reproducible
    seed_network_epochs: Annotated[int, Field(ge=1)] = 60

    _fractions = field_validator("fractions")(_split_fractions)

    def effective(self) -> tuple[NetworkParams, LMParams]:
        if self.preset == "default":
            return self.network, self.lm
        return self.network.model_copy(update=SEED_NETWORK), self.lm.model_copy(update=SEED_LM)


TraceName = Literal["003", "005", "006", "010", "023", "036"]


class TeleopParams(Strict):
    """The simulated iiwa 7 R800 behind a network channel (seed 000), and the channel itself."""

    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = "flexid/teleop"
    fps: Annotated[int, Field(ge=1, le=500)] = 100  # encoders at 100 Hz, as in the seed
    tasks: Annotated[list[Literal["hold", "contour", "press_turn"]], Field(min_length=1)] = [
        "hold",
        "contour",
        "press_turn",
    ]
    regimes: Annotated[list[Literal["constant", "variable", "burst", "trace"]], Field(min_length=1)] = [
        "constant",
        "variable",
        "burst",
        "trace",
    ]
    episodes_per_case: Annotated[int, Field(ge=1, le=1000)] = 3
    duration_s: Annotated[float, Field(gt=1.0, le=600)] = 6.6
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.01  # packet loss probability, each way
    randomise: Annotated[float, Field(ge=0, le=0.5)] = 0.1  # mass, inertia and friction ± this fraction
    # the two ends' clocks: offset uniform in ±clock_offset_s, drift uniform in ±clock_drift_ppm, each end
    clock_offset_s: Annotated[float, Field(ge=0, le=10)] = 0.03
    clock_drift_ppm: Annotated[float, Field(ge=0, le=1000)] = 50.0
    # the variable regime (Ornstein–Uhlenbeck; see pipeline/sim/network.py for why these values)
    variable_mean_s: Positive = 0.11
    variable_sigma_s: Positive = 0.01
    variable_correlation_s: Positive = 0.7
    # the trace regime: real round-trip traces (../shared/data/real/network_rtt), replayed in turn
    trace_dir: str = "../shared/data/real/network_rtt"
    traces: list[TraceName] = ["003", "005", "006", "010", "023", "036"]

    @model_validator(mode="after")
    def _traces_for_trace_regime(self) -> TeleopParams:
        if "trace" in self.regimes and not self.traces:
            raise ValueError("the trace regime needs at least one trace in teleop.traces")
        return self


class FitDelayParams(Strict):
    """The delay estimator: episodes of the link (the teleop section's channel), baselines tuned on the
    training episodes, the GRU trained on the same, all scored on held-out episodes and held-out traces."""

    regimes: list[Literal["constant", "variable", "burst"]] = ["constant", "variable", "burst"]
    train_episodes: Annotated[int, Field(ge=1, le=10000)] = 16  # per synthetic regime
    test_episodes: Annotated[int, Field(ge=2, le=10000)] = 24  # per synthetic regime, fresh seeds
    train_traces: list[TraceName] = ["005", "006", "023"]
    test_traces: list[TraceName] = ["003", "010", "036"]
    episodes_per_trace: Annotated[int, Field(ge=2, le=10000)] = 24  # test traces: non-overlapping windows
    train_episodes_per_trace: Annotated[int, Field(ge=1, le=10000)] = 16  # training traces: the same
    warmup_s: NonNegative = 1.0  # link time before scoring starts (every estimator has seen samples)
    hidden: Annotated[int, Field(ge=1, le=1024)] = 16
    epochs: Annotated[int, Field(ge=1)] = 20
    lr: Positive = 1e-2
    batch_episodes: Annotated[int, Field(ge=1)] = 32
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] = [0, 1, 2]
    srtt_alphas: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [
        0.03125,
        0.0625,
        0.125,
        0.25,
        0.5,
        1.0,
    ]
    median_windows: Annotated[list[Annotated[int, Field(ge=1, le=10001)]], Field(min_length=1)] = [
        15,
        127,
        1023,
    ]
    rls_orders: Annotated[list[Annotated[int, Field(ge=1, le=20)]], Field(min_length=1)] = [1, 3]
    rls_forgettings: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [0.99, 0.999]
    bootstrap: Annotated[int, Field(ge=10, le=100000)] = 400

    @model_validator(mode="after")
    def _disjoint_traces(self) -> FitDelayParams:
        if any(w % 2 == 0 for w in self.median_windows):
            raise ValueError(
                f"median_windows must be odd (a median of an odd count), got {self.median_windows}"
            )
        shared = set(self.train_traces) & set(self.test_traces)
        if shared:
            raise ValueError(
                f"train_traces and test_traces must not share a trace (split by trace): {sorted(shared)}"
            )
        if self.test_traces and not self.train_traces:
            raise ValueError(
                "test_traces need train_traces (baselines and the GRU are tuned on training traces)"
            )
        return self


class Params(Strict):
    seed: Annotated[int, Field(ge=0)] = 0
    # the simulated rig; the params of a real rig need none (align then computes no wave prior)
    simulate: SimulateParams | None = None
    ingest: IngestParams | None = None
    align: AlignParams | None = None
    fit: FitParams | None = None
    teleop: TeleopParams | None = None
    fit_delay: FitDelayParams | None = None


# The seed's Table 1 as printed. Applied by rig_preset: seed_table1; the rig then collapses under gravity.
SEED_TABLE1_OVERRIDES = {
    "link_radius_m": [0.0005, 0.004],
    "drive_stiffness_nm_per_rad": [23.0, 1.6e-4, 0.71e-4],
}


def effective_rig(sim: SimulateParams | None) -> RigParams:
    """The rig the simulation builds: the params' rig, or the seed's Table 1 values put over it."""
    if sim is None:
        raise ParamsError("params: the simulate section is missing (the simulated rig needs it)")
    if sim.rig_preset == "sane":
        return sim.rig
    links = [
        link.model_copy(update={"radius_m": radius})
        for link, radius in zip(sim.rig.links, SEED_TABLE1_OVERRIDES["link_radius_m"], strict=True)
    ]
    joints = sim.rig.joints.model_copy(
        update={"drive_stiffness_nm_per_rad": SEED_TABLE1_OVERRIDES["drive_stiffness_nm_per_rad"]}
    )
    return sim.rig.model_copy(update={"links": links, "joints": joints})


def _format_errors(source: str, error: ValidationError) -> str:
    lines = [f"{source}: invalid parameters"]
    for item in error.errors():
        path = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = item["msg"]
        if item["type"] == "extra_forbidden":
            message = "unknown key (check its spelling and section)"
        lines.append(f"  {path}: {message} (got {item.get('input')!r})")
    return "\n".join(lines)


def parse_params(raw: dict, source: str = "params") -> Params:
    try:
        return Params.model_validate(raw)
    except ValidationError as error:
        raise ParamsError(_format_errors(source, error)) from None


def load_params(path: Path | str = "params.yaml") -> Params:
    """Read and validate params.yaml; raises ParamsError naming the file and every bad key path."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameter file not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ParamsError(f"{path}: not valid YAML: {error}") from None
    if not isinstance(raw, dict):
        raise ParamsError(
            f"{path}: expected a mapping of sections at the top level, got {type(raw).__name__}"
        )
    return parse_params(raw, str(path))
