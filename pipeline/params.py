"""The typed schema of params.yaml.

Every stage loads its parameters through `load_params`, which refuses an unknown key, a wrong type or an
out-of-range value with the key path (e.g. ``rig.links.0.radius_m``) before any work is done.
Units are in the names (``_m``, ``_s``, ``_hz``, ``_nm_per_rad``) and everything is SI.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.errors import ParamsError

N_JOINTS = 3

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
PerJoint = Annotated[list[float], Field(min_length=N_JOINTS, max_length=N_JOINTS)]
# bounds on sizes that decide how long a stage runs: beyond them it cannot finish in bounded time or memory
Rate = Annotated[float, Field(gt=0, le=10000)]  # a sensor or logger rate, Hz
Duration = Annotated[float, Field(gt=0, le=3600)]  # one episode's length, s
Settle = Annotated[float, Field(ge=0, le=60)]  # a hold before or after motion, s
Epochs = Annotated[int, Field(ge=1, le=100000)]


def _split_fractions(values: list[float]) -> list[float]:
    if any(v <= 0 for v in values) or abs(sum(values) - 1) > 1e-9:
        raise ValueError(f"train/val/test fractions must be > 0 and sum to 1, got {values}")
    return values


class Strict(BaseModel):
    """Unknown keys are errors; no type is coerced into another (the string "100" is not a number, "yes" is
    not a bool, 2.0 is not an int; an int is taken where a float is expected); NaN and ±inf are refused
    everywhere (no key takes them)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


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


class RigGeometryParams(Strict):
    """The arm as built (params.yaml `rig`): the shoulder's height and each link's length, section and
    material. `simulate` builds its model from it and `align` reads it for the forward kinematics and the
    wave priors, so a real rig describes its own here and needs no `simulate` section. (A link's `elements`,
    damping and shear correction are the simulator's and are ignored by `align`.)"""

    shoulder_height_m: Positive = 0.5
    links: Annotated[list[LinkParams], Field(min_length=2, max_length=2)]


class SimRigParams(Strict):
    """What only the simulated rig needs beyond its geometry (`simulate.rig`): loads and drive trains."""

    gravity_m_s2: NonNegative = 9.81
    tip_mass_kg: NonNegative = 0.1
    joints: JointParams


class RigParams(Strict):
    """The simulator's whole rig: `rig` (geometry) and `simulate.rig` (loads, drives), put together by
    `effective_rig`."""

    shoulder_height_m: Positive = 0.5
    gravity_m_s2: NonNegative = 9.81
    tip_mass_kg: NonNegative = 0.1
    links: Annotated[list[LinkParams], Field(min_length=2, max_length=2)]
    joints: JointParams


class SensorParams(Strict):
    command_rate_hz: Rate = 100.0
    encoder_rate_hz: Rate = 100.0
    encoder_pulses_per_rev: Annotated[int, Field(ge=1, le=10**9)] = 1000
    strain_rate_hz: Rate = 500.0
    gauge_factor: Positive = 2.1
    bridge_excitation_v: Positive = 2.0
    strain_noise: NonNegative = 2e-6
    gauge_position_from_root_m: NonNegative = 0.03
    tracker_rate_hz: Annotated[float, Field(gt=0, le=2000)] = 120.0  # motion capture runs at up to ~1 kHz
    tracker_clock_offset_s: float = 0.0137
    tracker_noise_m: NonNegative = 1e-4
    tracker_dropouts_per_s: Annotated[float, Field(ge=0, le=100)] = 0.1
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
    period_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    revolutions: Annotated[float, Field(gt=0, le=100)] = 2.0
    settle_s: Settle = 1.0
    ramp_s: Settle = 0.5


class ExcitationParams(Strict):
    """Identification episodes: joint motions around the circle's centre pose."""

    count: Annotated[int, Field(ge=0, le=100)] = 2
    kind: Literal["smooth_random", "multisine"] = "smooth_random"
    duration_s: Duration = 20.0
    bandwidth_hz: Annotated[float, Field(gt=0, le=100)] = 1.0
    amplitude_rad: PerJoint = [0.3, 0.2, 0.3]
    settle_s: Settle = 1.0

    _positive = field_validator("amplitude_rad")(_all_positive)


MAX_SIMULATION_STEPS = 2e6


class SimulateParams(Strict):
    step_s: Annotated[float, Field(ge=1e-5, le=0.01)] = 0.002
    newton_tolerance: Annotated[float, Field(gt=0, le=1e-2)] = 1e-6
    # a pure transport delay applied to each joint's command inside the rig, seconds
    joint_delay_s: PerJoint = [0.0, 0.0, 0.0]
    # "sane": the values below; "seed_table1": the seed's Table 1 as printed (link 1 radius 0.5 mm,
    # drive springs 23, 1.6e-4 and 0.71e-4 N·m/rad), which is not physical and is refused
    rig_preset: Literal["sane", "seed_table1"] = "sane"
    rig: SimRigParams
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
        circle = self.circle
        rig_s = 2 * (circle.settle_s + circle.ramp_s) + circle.period_s * circle.revolutions
        rig_s += self.excitation.count * (self.excitation.duration_s + 2 * self.excitation.settle_s)
        steps = rig_s / self.step_s
        if steps > MAX_SIMULATION_STEPS:
            raise ValueError(
                f"about {rig_s:.0f} s of rig time at step_s={self.step_s} is {steps:.3g} solver steps (the default "
                f"is ~3e4, about a minute); more than {MAX_SIMULATION_STEPS:.0e} steps cannot run in bounded "
                "time: shorten the episodes, fewer excitations, or a longer step"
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
    columns: Annotated[list[str], Field(min_length=1)] | None = _key(
        None, ("csv",), "the value columns, by header name (required)"
    )
    time: str = _key(
        "header",
        ("ros", "mcap", "csv", "mat"),
        "ros/mcap: `header` (the message's stamp) or `log` (the bag's receive time); csv/mat: the time "
        "column or field (this or `rate_hz` is required)",
    )
    time_scale: Annotated[float, Field(gt=0, le=1e6)] = _key(
        1.0, ("csv", "mat"), "multiply the time column by this to get seconds (0.001 for ms)"
    )
    rate_hz: Annotated[float, Field(gt=0, le=1e6)] | None = _key(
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
    names: Annotated[list[str], Field(min_length=1)] | None = _key(
        None,
        "all",
        "one name per channel (after `select`); align compares action and observation.state by these",
    )
    select: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] | None = _key(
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
    episodes: Annotated[list[str], Field(min_length=1)] | None = None
    reference: str = "action"  # the feature whose clock starts the episode (frame times are k/fps after it)
    max_gap_s: Annotated[float, Field(gt=0, le=3600)] = (
        0.05  # longer gaps are marked invalid, not interpolated
    )
    # a disagreement between a source's two clocks beyond this is an error; in a source with one clock, a step
    # forward longer than this cannot be told from a clock jump, and is an error too
    clock_jump_s: Annotated[float, Field(gt=0, le=3600)] = 0.5
    anti_alias: bool = True
    # a long recording cut into episodes of this length (`<folder>_<k>`), each read through the log's time index
    # (memory bounded by a segment, not the log); null: one episode per folder. At least 10 s: each segment
    # re-reads SEGMENT_PAD_S of its neighbours on each side (pipeline/stages/ingest.py)
    segment_s: Annotated[float, Field(ge=10, le=86400)] | None = None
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
        if "lerobot" in formats and self.segment_s is not None:
            raise ValueError("segment_s cuts recording folders; a lerobot source brings its own episodes")
        return self


class LeadSweepParams(Strict):
    """A grid of leads that does not presuppose the answer: `range_s` every `step_s`, plus the seed's
    candidates (`include_s`)."""

    range_s: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.6]
    step_s: Annotated[float, Field(gt=0, le=1)] = 0.01
    include_s: list[float] = [0.28, 0.29, 0.30]  # the seed's candidates
    poly_degree: Annotated[int, Field(ge=1, le=5)] = 3
    split: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.7, 0.15, 0.15]
    bootstrap: Annotated[int, Field(ge=20, le=100000)] = (
        1000  # replicates for the best-vs-neighbour intervals
    )

    _fractions = field_validator("split")(_split_fractions)

    @field_validator("range_s")
    @classmethod
    def _range(cls, value: list[float]) -> list[float]:
        if not 0 <= value[0] < value[1] <= 5.0:
            raise ValueError(f"needs 0 <= low < high <= 5 s, got {value}")
        return value

    @model_validator(mode="after")
    def _grid_size(self) -> LeadSweepParams:
        if (self.range_s[1] - self.range_s[0]) / self.step_s > 2000:
            raise ValueError(f"range_s {self.range_s} every {self.step_s} s is over 2000 leads")
        return self

    def leads_s(self) -> list[float]:
        count = int(np.floor((self.range_s[1] - self.range_s[0]) / self.step_s + 1e-9)) + 1
        grid = self.range_s[0] + self.step_s * np.arange(count)
        return sorted({round(float(v), 6) for v in grid} | {round(float(v), 6) for v in self.include_s})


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
    # sub-window consistency check: estimate on this many equal parts of the records (fewer if a part would
    # hold under five bootstrap blocks, never fewer than the halves) and flag a joint whose parts disagree
    # with the whole beyond the bootstrap interval as non-stationary, widening its interval; 0 turns it off
    consistency_windows: Annotated[int, Field(ge=0, le=20)] = 4
    lead_sweep: LeadSweepParams = LeadSweepParams()

    @field_validator("consistency_windows")
    @classmethod
    def _windows(cls, value: int) -> int:
        if value == 1:
            raise ValueError("one window is the whole record: use 0 (off) or at least 2")
        return value

    @model_validator(mode="after")
    def _window(self) -> AlignParams:
        if self.min_lag_s >= self.max_lag_s:
            raise ValueError(f"min_lag_s {self.min_lag_s} must be below max_lag_s {self.max_lag_s}")
        return self


class LMParams(Strict):
    """trainlm's settings; the defaults are MATLAB's."""

    epochs: Epochs = 1000
    goal: NonNegative = 0.0
    min_grad: NonNegative = 1e-7
    mu: Positive = 1e-3
    mu_dec: Annotated[float, Field(gt=0, lt=1)] = 0.1
    mu_inc: Annotated[float, Field(gt=1)] = 10.0
    mu_max: Positive = 1e10
    max_fail: Annotated[int, Field(ge=1, le=100000)] = 6
    time_s: Annotated[float, Field(gt=0, le=86400)] = 120.0
    chunk_rows: Annotated[int, Field(ge=1, le=10**6)] = 4096


MAX_LM_WEIGHTS = 16000


class NetworkParams(Strict):
    hidden: Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1, max_length=20)] = [20]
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
            raise ValueError(
                f"hidden {self.hidden} is at least {weights:,d} weights: Levenberg–Marquardt's JᵀJ alone would "
                f"need {weights**2 * 8 / 1e9:,.1f} GB; at most {MAX_LM_WEIGHTS:,d} weights "
                f"({MAX_LM_WEIGHTS**2 * 8 / 1e9:.1f} GB)"
            )
        return self


# The seed's settings (DESIGN.md): ten hidden layers, and trainlm stopped at 5000 epochs, gradient 1e-15,
# 1000 validation failures, mu 1e60.
SEED_NETWORK = {"hidden": [10] * 10}
SEED_LM = {"epochs": 5000, "min_grad": 1e-15, "max_fail": 1000, "mu_max": 1e60}

Tap = Annotated[int, Field(ge=0, le=1000)]


class SignalParams(Strict):
    """One dataset feature, all its channels or some (by name from meta/info.json, or by index)."""

    feature: Annotated[str, Field(min_length=1)]
    channels: list[str | int] | None = None


class FreeRunParams(Strict):
    """Training on the simulation error: Adam over windows of `horizon_frames` in which the network is fed
    its own past outputs, started from the series-parallel (LM) solution; validation-stopped."""

    horizon_frames: Annotated[int, Field(ge=2, le=10000)] = 50
    epochs: Annotated[int, Field(ge=1)] = 100
    lr: Positive = 1e-3
    max_fail: Annotated[int, Field(ge=1)] = 10


class ModelSpecParams(Strict):
    """A model by feature names: y(t) = f(u(t − k) for k in input_taps, y(t − k) for k in output_taps).

    No output taps and input taps [0]: the static map; more input taps: a time-delay network (FIR-like);
    output taps: NARX. Forward and inverse models are two such specifications."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$")]
    inputs: Annotated[list[SignalParams], Field(min_length=1)]
    outputs: Annotated[list[SignalParams], Field(min_length=1)]
    input_taps: Annotated[list[Tap], Field(min_length=1)] = [0]
    output_taps: list[Annotated[int, Field(ge=1, le=1000)]] = []
    training: Literal["series_parallel", "free_run"] = "series_parallel"  # free_run: also tune on it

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
    """The field's reference tools on the same rows: SysIdentPy's polynomial NARX (FROLS) and N4SID."""

    sysidentpy: bool = True
    sysidentpy_degree: Annotated[int, Field(ge=1, le=3)] = 2
    sysidentpy_ylag: Annotated[int, Field(ge=1, le=50)] = 2
    sysidentpy_xlag: Annotated[int, Field(ge=1, le=100)] = 2
    sysidentpy_terms: Annotated[int, Field(ge=1, le=200)] = 10
    n4sid: bool = True
    n4sid_order: Annotated[int, Field(ge=1, le=50)] = 6
    n4sid_block_rows: Annotated[int, Field(ge=2, le=200)] = 20


class FitParams(Strict):
    preset: Literal["default", "seed"] = "default"  # seed: the seed's network and trainlm settings
    models: Annotated[list[ModelSpecParams], Field(min_length=1)] = _default_models()
    network: NetworkParams = NetworkParams()
    lm: LMParams = LMParams()
    free_run: FreeRunParams = FreeRunParams()
    # the split of the exported models: auto = by episode where there are >= 3 episodes, else contiguous
    # blocks per episode separated by a gap of the model's memory. The frame-random split leaks
    # neighbouring frames and is only ever a labelled comparison (compare_random_split), never exported.
    split: Literal["auto", "episode", "blocks"] = "auto"
    fractions: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.7, 0.15, 0.15]
    loeo: bool = True  # leave-one-episode-out headline: mean and 95 % interval over folds
    loeo_max_folds: Annotated[int, Field(ge=2, le=1000)] = 100
    compare_unaligned: bool = True  # also fit on the unaligned dataset, to show what alignment buys
    compare_static: bool = False  # also fit without taps (the seed's static map), paired per fold
    compare_seed_network: bool = False  # also fit the seed's ten-layer network, epoch-capped
    compare_random_split: bool = False  # also the frame-random split, labelled as leaking
    # an epoch cap, not a time cap: a fit stopped by the clock is not reproducible
    seed_network_epochs: Epochs = 60
    anchors: AnchorParams = AnchorParams()

    _fractions = field_validator("fractions")(_split_fractions)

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
        network, _ = self.effective()
        for model in self.models:
            n_in = sum(len(s.channels or [0]) for s in model.inputs) * len(model.input_taps)
            n_out = sum(len(s.channels or [0]) for s in model.outputs)
            weights = network.weights(n_in + n_out * len(model.output_taps), n_out)
            if weights > MAX_LM_WEIGHTS:
                raise ValueError(
                    f"model {model.name!r}: hidden {network.hidden} with {len(model.input_taps)} input and "
                    f"{len(model.output_taps)} output taps is at least {weights:,d} weights: "
                    f"Levenberg–Marquardt's JᵀJ alone would need {weights**2 * 8 / 1e9:,.1f} GB; at most "
                    f"{MAX_LM_WEIGHTS:,d} weights ({MAX_LM_WEIGHTS**2 * 8 / 1e9:.1f} GB)"
                )
        return self

    def effective(self) -> tuple[NetworkParams, LMParams]:
        if self.preset == "default":
            return self.network, self.lm
        return self.network.model_copy(update=SEED_NETWORK), self.lm.model_copy(update=SEED_LM)


class EvaluateParams(Strict):
    """`flexid evaluate`: a saved model on another dataset with the same features."""

    model: Annotated[str, Field(min_length=1)] = "models/forward"
    dataset: Annotated[str, Field(min_length=1)] = "datasets/flexarm-aligned"
    # which episodes to score: all (a dataset the model never saw) or the trained model's test episodes
    episodes: Literal["all"] | list[Annotated[int, Field(ge=0)]] = "all"


TraceName = Literal["003", "005", "006", "010", "023", "036"]
# one name per concept: the teleoperation tasks and the network regimes, as teleop, fit_delay and finetune know them
TeleopTask = Literal["hold", "contour", "press_turn"]
SyntheticRegime = Literal["constant", "variable", "burst"]
Regime = Literal["constant", "variable", "burst", "trace"]
MAX_TELEOP_RIG_S = 7200.0


class TeleopParams(Strict):
    """The simulated iiwa 7 R800 behind a network channel (seed 000), and the channel itself."""

    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = "flexid/teleop"
    fps: Annotated[int, Field(ge=1, le=500)] = 100  # encoders at 100 Hz, as in the seed
    tasks: Annotated[list[TeleopTask], Field(min_length=1)] = [
        "hold",
        "contour",
        "press_turn",
    ]
    regimes: Annotated[list[Regime], Field(min_length=1)] = [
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

    @model_validator(mode="after")
    def _bounded(self) -> TeleopParams:
        rig_s = len(self.tasks) * len(self.regimes) * self.episodes_per_case * self.duration_s
        if rig_s > MAX_TELEOP_RIG_S:
            raise ValueError(
                f"{len(self.tasks)} tasks × {len(self.regimes)} regimes × {self.episodes_per_case} episodes × "
                f"{self.duration_s} s is {rig_s:.0f} s of 1 kHz simulation; at most "
                f"{MAX_TELEOP_RIG_S:.0f} s"
            )
        return self


class FitDelayParams(Strict):
    """The delay estimator: continuous sessions of the link (the teleop section's channel); every estimator
    fitted on the training sessions, every choice (window, α, slope, base, model, the bound's step size) made
    on the validation sessions, and only then scored on the test sessions and the test traces."""

    regimes: list[SyntheticRegime] = ["constant", "variable", "burst"]
    session_s: Annotated[float, Field(gt=1.0, le=3600)] = 60.0  # one synthetic session (a station's run)
    train_sessions: Annotated[int, Field(ge=1, le=1000)] = 4  # per synthetic regime
    validation_sessions: Annotated[int, Field(ge=1, le=1000)] = 2  # per synthetic regime, fresh seeds
    test_sessions: Annotated[int, Field(ge=1, le=1000)] = 6  # per synthetic regime, fresh seeds
    train_traces: list[TraceName] = ["005", "006", "023"]
    test_traces: list[TraceName] = ["003", "010", "036"]
    trace_session_s: Annotated[float, Field(gt=1.0, le=36000)] = 120.0  # at most; a short trace is shared out
    train_sessions_per_trace: Annotated[int, Field(ge=1, le=1000)] = 4
    validation_sessions_per_trace: Annotated[int, Field(ge=1, le=1000)] = 2  # interleaved with training ones
    test_sessions_per_trace: Annotated[int, Field(ge=1, le=1000)] = 4
    warmup_s: NonNegative = 1.0  # link time before scoring starts (every estimator has seen samples)
    block_s: Annotated[float, Field(gt=0, le=3600)] = (
        5.0  # bootstrap blocks (contiguous seconds of a session)
    )
    hidden: Annotated[int, Field(ge=1, le=1024)] = 16
    epochs: Annotated[int, Field(ge=1, le=10000)] = 8
    lr: Annotated[float, Field(gt=0, le=10)] = 1e-2
    batch_chunks: Annotated[int, Field(ge=1, le=65536)] = 128  # 1 s chunks per gradient step
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] = [0, 1, 2]
    srtt_alphas: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [
        0.03125,
        0.0625,
        0.125,
        0.25,
        0.5,
        1.0,
    ]
    median_windows_s: Annotated[list[Annotated[float, Field(gt=0, le=3600)]], Field(min_length=1)] = [
        0.1,
        2.0,
        30.0,
    ]
    rls_orders: Annotated[list[Annotated[int, Field(ge=1, le=20)]], Field(min_length=1)] = [1, 3]
    rls_forgettings: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [0.99, 0.999]
    bound_miss_rate: Annotated[float, Field(gt=0, lt=0.5)] = 0.05  # the upper bound's target: 95 % coverage
    aci_gammas: Annotated[list[Annotated[float, Field(gt=0, le=1)]], Field(min_length=1)] = [
        0.001,
        0.005,
        0.02,
    ]
    aci_window_s: Annotated[float, Field(gt=0, le=3600)] = 30.0  # the scores the quantile is taken over
    bootstrap: Annotated[int, Field(ge=10, le=100000)] = 400

    @model_validator(mode="after")
    def _disjoint_traces(self) -> FitDelayParams:
        shared = set(self.train_traces) & set(self.test_traces)
        if shared:
            raise ValueError(
                f"train_traces and test_traces must not share a trace (split by trace): {sorted(shared)}"
            )
        if self.test_traces and not self.train_traces:
            raise ValueError(
                "test_traces need train_traces (the estimators are fitted and chosen on training traces)"
            )
        return self


class ExportToleranceParams(Strict):
    """Largest |exported − in-memory| output allowed on held-back inputs, per output, in its unit."""

    forward_m: Positive = 1e-6  # 1 µm (float64 network); the tracker's noise is 100 µm
    inverse_rad: Positive = 1e-6  # 1 µrad (float64 network); one encoder count is 63 µrad
    delay_s: Positive = 1e-5  # 10 µs against a 2 ms control period
    hidden: Positive = 1e-4  # the GRU's state and relative correction (dimensionless; a float32 graph)


class ExportClosedLoopParams(Strict):
    """The seed's Table 4 as a gate: the inverse model drives the simulated arm along the circle."""

    enabled: bool = True
    radius_error_max_mm: Positive = 1.0  # the seed's network: 1.0 mm (rigid IK 6.7 mm)
    centre_error_max_mm: Positive = 6.9  # the seed's network: 6.9 mm (rigid IK 24.7 mm)
    rms_path_error_max_mm: Positive = 3.0
    beat_rigid_ik: bool = True  # the model's RMS path error must also be below rigid IK's on the same arm


class ExportDQNParams(Strict):
    """The DQN policy's gate: the exported policy in its environment (one regime) on the same seeds as the
    in-memory policy; returns must match, and Q values and corrections agree on the observations met there."""

    regime: SyntheticRegime = "variable"
    task: TeleopTask = "contour"
    # env.reset(seed=...) seeds: a stream the finetune stage never trains on ([seed, 14, phase, episode])
    seeds: Annotated[list[Annotated[int, Field(ge=0, le=2**32 - 1)]], Field(min_length=1, max_length=64)] = [
        0,
        1,
        2,
    ]
    return_abs: Positive = 1e-9  # same actions give the same episode, so the returns are equal to rounding
    q_values: Positive = 1e-9  # float64 graph: Q values and corrections (N·m) to rounding


class ExportParams(Strict):
    """Stage `export`: which model folders become validated artifacts, and the gate's thresholds."""

    # folders under --models: fit's networks by their `name` (any of fit.models; the one reading the
    # desired tip and giving the commands also drives the closed loop), delay_rnn (fit-delay), dqn (finetune)
    models: Annotated[list[Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$")]], Field(min_length=1)] = [
        "forward",
        "inverse",
        "delay_rnn",
        "dqn",
    ]
    opset: Annotated[int, Field(ge=18, le=23)] = 20  # ONNX opset of the dynamo exporter
    held_back_rows: Annotated[int, Field(ge=8, le=100_000)] = 2048  # rows (windows) for the numerical check
    example_rows: Annotated[int, Field(ge=1, le=1024)] = (
        32  # rows kept in examples.npz for a runtime's self-test
    )
    tolerance: ExportToleranceParams = ExportToleranceParams()
    closed_loop: ExportClosedLoopParams = ExportClosedLoopParams()
    dqn: ExportDQNParams = ExportDQNParams()

    @field_validator("models")
    @classmethod
    def _unique_models(cls, models: list[str]) -> list[str]:
        repeated = sorted({m for m in models if models.count(m) > 1})
        if repeated:
            raise ValueError(f"export.models names {repeated} more than once")
        return models


class RealParams(Strict):
    """Stage `real`: the public real recordings (DaISy, KUKA KR300, TIAGo, SO-101) through ingest, align, fit."""

    root: Annotated[str, Field(min_length=1)] = "../shared/data/real"
    daisy_order: Annotated[int, Field(ge=1, le=20)] = 6  # NARX input and output taps 1..n (and the anchors')
    daisy_hidden: Annotated[list[Annotated[int, Field(ge=1, le=1024)]], Field(min_length=1)] = [4]
    daisy_epochs: Annotated[int, Field(ge=1)] = 500
    daisy_max_fail: Annotated[int, Field(ge=1)] = 50
    max_lag_s: Positive = 0.1  # KUKA delay window (the transmission's lag is a few ms)
    kuka_taps: Annotated[list[Tap], Field(min_length=1)] = [0, 5, 10, 20]  # frames at 250 Hz
    fractions: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.6, 0.2, 0.2]

    _fractions = field_validator("fractions")(_split_fractions)


class FinetuneParams(Strict):
    """Stage `finetune` (seed 000's DQN): pre-train on the nominal iiwa, fine-tune on randomised ones, then
    evaluate five controllers on seeded trials with robots the policy never trained on."""

    tasks: Annotated[list[TeleopTask], Field(min_length=1)] = [
        "hold",
        "contour",
        "press_turn",
    ]
    # trace: fit-delay's held-out test traces (fit_delay.test_traces) replayed, evaluation only; the policy
    # trains on the synthetic regimes listed here
    regimes: Annotated[list[Regime], Field(min_length=1)] = [
        "constant",
        "variable",
        "burst",
        "trace",
    ]
    trials: Annotated[int, Field(ge=2, le=1000)] = 6  # seeded trials per controller, task and regime
    eval_duration_s: Annotated[float, Field(gt=1.0, le=60)] = 2.0  # E_f of the contact phase is from 1 s on
    train_duration_s: Annotated[float, Field(gt=0.1, le=60)] = 2.0
    pretrain_episodes: Annotated[int, Field(ge=1)] = 16  # nominal robot
    finetune_episodes: Annotated[int, Field(ge=1)] = 16  # randomised robots
    randomise: Annotated[float, Field(ge=0, le=0.5)] = 0.1  # mass, inertia, friction ± this fraction
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.01  # packet loss each way
    action_every: Annotated[int, Field(ge=1, le=50)] = 5  # control periods per decision (100 Hz)
    levels_nm: Annotated[list[float], Field(min_length=2)] = [-0.5, -0.25, 0.0, 0.25, 0.5]
    gate_nm: Annotated[float, Field(gt=0, le=2.0)] = 2.0  # the seed's ±2 N·m, at most
    hidden: Annotated[list[Annotated[int, Field(ge=1, le=4096)]], Field(min_length=1)] = [64, 64]
    lr: Positive = 1e-3
    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.95
    replay: Annotated[int, Field(ge=64)] = 100_000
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
    reward_scale: Positive = 1.0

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

    @field_validator("levels_nm")
    @classmethod
    def _levels_include_zero(cls, values: list[float]) -> list[float]:
        if 0.0 not in values or sorted(values) != values:
            raise ValueError(f"levels must be increasing and include 0 (the baseline's action), got {values}")
        return values


class Params(Strict):
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0  # numpy and torch take 32-bit seeds
    rig: RigGeometryParams | None = None  # the arm's geometry: read by simulate and align
    simulate: SimulateParams | None = None  # the simulated rig (a real rig has none)
    ingest: IngestParams | None = None
    align: AlignParams | None = None
    fit: FitParams | None = None
    evaluate: EvaluateParams | None = None
    real: RealParams | None = None
    teleop: TeleopParams | None = None
    fit_delay: FitDelayParams | None = None
    export: ExportParams | None = None
    finetune: FinetuneParams | None = None

    @model_validator(mode="after")
    def _test_traces_for_finetune(self) -> Params:
        trace = self.finetune is not None and "trace" in self.finetune.regimes
        if trace and (self.fit_delay is None or not self.fit_delay.test_traces):
            raise ValueError("finetune's trace regime replays fit_delay.test_traces: give at least one")
        return self

    @model_validator(mode="after")
    def _rig_for_simulate(self) -> Params:
        if self.simulate is not None and self.rig is None:
            raise ValueError("simulate needs the rig section (the arm's geometry: shoulder_height_m, links)")
        return self


# The seed's Table 1 as printed. Applied by rig_preset: seed_table1; the rig then collapses under gravity.
SEED_TABLE1_OVERRIDES = {
    "link_radius_m": [0.0005, 0.004],
    "drive_stiffness_nm_per_rad": [23.0, 1.6e-4, 0.71e-4],
}


def effective_rig(params: Params) -> RigParams:
    """The rig the simulation builds: the geometry (`rig`) with the simulated loads and drives
    (`simulate.rig`), or with the seed's Table 1 values put over them (`simulate.rig_preset`)."""
    if params.simulate is None or params.rig is None:
        raise ParamsError("params: the simulated rig needs the rig and simulate sections")
    sim = params.simulate
    rig = RigParams(
        shoulder_height_m=params.rig.shoulder_height_m,
        gravity_m_s2=sim.rig.gravity_m_s2,
        tip_mass_kg=sim.rig.tip_mass_kg,
        links=params.rig.links,
        joints=sim.rig.joints,
    )
    if sim.rig_preset == "sane":
        return rig
    links = [
        link.model_copy(update={"radius_m": radius})
        for link, radius in zip(rig.links, SEED_TABLE1_OVERRIDES["link_radius_m"], strict=True)
    ]
    joints = rig.joints.model_copy(
        update={"drive_stiffness_nm_per_rad": SEED_TABLE1_OVERRIDES["drive_stiffness_nm_per_rad"]}
    )
    return rig.model_copy(update={"links": links, "joints": joints})


def _format_errors(source: str, error: ValidationError) -> str:
    lines = [f"{source}: invalid parameters"]
    for item in error.errors():
        path = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = item["msg"]
        if item["type"] == "extra_forbidden":
            message = "unknown key (check its spelling and section)"
        got = item.get("input")
        if isinstance(got, dict):  # a whole section: its key path says which; the error says what is wrong
            lines.append(f"  {path}: {message}")
            continue
        shown = repr(got)
        shown = shown if len(shown) <= 120 else shown[:117] + "..."
        lines.append(f"  {path}: {message} (got {shown})")
    return "\n".join(lines)


def parse_params(raw: dict, source: str = "params") -> Params:
    try:
        return Params.model_validate(raw)
    except ValidationError as error:
        raise ParamsError(_format_errors(source, error)) from None


# A params file is a few kB; beyond these it is not one (or it is an alias bomb: a few lines that expand into
# billions of nodes, which PyYAML builds lazily and pydantic would then walk).
MAX_PARAMS_BYTES = 1 << 20
MAX_YAML_NODES = 200_000

_FLOAT_TAG = "tag:yaml.org,2002:float"
_INT_TAG = "tag:yaml.org,2002:int"
_BOOL_TAG = "tag:yaml.org,2002:bool"


class _ParamsLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader with YAML 1.2 core-schema scalars, and refusals for duplicate keys and for
    documents that expand beyond MAX_YAML_NODES.

    PyYAML implements YAML 1.1, where `2.0e4` (no dot-less exponent sign) is a string, `yes`/`no`/`on`/`off`
    are bools, `1_000` and `1:30` are ints and `010` is octal; dvc (ruamel.yaml) reads the same file as YAML 1.2.
    These resolvers make both read the same values: floats and ints as the 1.2 core schema writes them, and
    only true/false as bools (anything else stays a string, and a string where a number is expected is refused).
    """

    yaml_implicit_resolvers: ClassVar[dict] = {
        first: [(tag, regexp) for tag, regexp in resolvers if tag not in (_FLOAT_TAG, _INT_TAG, _BOOL_TAG)]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:
                raise yaml.constructor.ConstructorError(
                    None, None, f"unhashable key {key!r}", key_node.start_mark
                ) from None
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"duplicate key {key!r} (first at line {seen[key].line + 1}); the last would silently win",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)

    def get_single_data(self):
        node = self.get_single_node()
        if node is None:
            return None
        _check_expansion(node)
        return self.construct_document(node)


_ParamsLoader.add_implicit_resolver(
    _BOOL_TAG, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)
_ParamsLoader.add_implicit_resolver(_INT_TAG, re.compile(r"^[-+]?[0-9]+$"), list("-+0123456789"))
# decimal, as YAML 1.2 reads `010` (PyYAML's own constructor takes a leading 0 for octal)
_ParamsLoader.add_constructor(_INT_TAG, lambda loader, node: int(loader.construct_scalar(node), 10))
_ParamsLoader.add_implicit_resolver(
    _FLOAT_TAG,
    re.compile(
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
        r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
    ),
    list("-+0123456789."),
)


def _check_expansion(root) -> None:
    """Count the nodes the document expands to, aliases followed (memoised, so the count itself is cheap)."""
    sizes: dict[int, int] = {}

    def size(node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        sizes[key] = MAX_YAML_NODES + 1  # a recursive alias counts as unbounded
        if isinstance(node, yaml.MappingNode):
            total = 1 + sum(size(k) + size(v) for k, v in node.value)
        elif isinstance(node, yaml.SequenceNode):
            total = 1 + sum(size(item) for item in node.value)
        else:
            total = 1
        sizes[key] = min(total, MAX_YAML_NODES + 1)
        return sizes[key]

    if size(root) > MAX_YAML_NODES:
        raise yaml.constructor.ConstructorError(
            None,
            None,
            f"the document expands to more than {MAX_YAML_NODES:,d} values through its aliases (an alias bomb?)",
            root.start_mark,
        )


def _yaml_error_line(error: yaml.YAMLError) -> str:
    """PyYAML's multi-line message as one line: what is wrong, and where."""
    problem = getattr(error, "problem", None) or str(error).splitlines()[0]
    mark = getattr(error, "problem_mark", None) or getattr(error, "context_mark", None)
    if mark is None and isinstance(error, yaml.reader.ReaderError):
        return f"character {error.character!r} at byte {error.position} is not allowed in YAML"
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{problem}{where}"


def read_yaml(path: Path | str) -> object:
    """A params file as Python values, read as YAML 1.2 would be (see _ParamsLoader); ParamsError naming the
    file for a binary, non-UTF-8, oversized or malformed file, a duplicate key or an alias bomb."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameter file not found")
    size = path.stat().st_size
    if size > MAX_PARAMS_BYTES:
        raise ParamsError(f"{path}: {size:,d} bytes is not a parameter file (at most {MAX_PARAMS_BYTES:,d})")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ParamsError(
            f"{path}: not a UTF-8 text file (byte {error.start}: {data[error.start : error.start + 1]!r})"
        ) from None
    if "\x00" in text:
        raise ParamsError(f"{path}: a binary file (NUL byte at {text.index(chr(0))}), not YAML")
    try:
        return yaml.load(text, Loader=_ParamsLoader)
    except yaml.YAMLError as error:
        raise ParamsError(f"{path}: not valid YAML: {_yaml_error_line(error)}") from None
    except RecursionError:
        raise ParamsError(f"{path}: not valid YAML: nested too deeply") from None


OVERLAY_KEY = "overlay_of"  # a parameter file that names another holds only what differs from it


def merge_overlay(base: object, overlay: object) -> object:
    """`overlay` put over `base`: mappings merge key by key, lists of mappings of the same length merge item
    by item (so `links: [{elements: 2}, {elements: 2}]` changes one key of each link), anything else is
    replaced. Neither argument is modified."""
    if isinstance(base, dict) and isinstance(overlay, dict):
        out = dict(base)
        for key, value in overlay.items():
            out[key] = merge_overlay(base[key], value) if key in base else value
        return out
    if (
        isinstance(base, list)
        and isinstance(overlay, list)
        and len(base) == len(overlay)
        and all(isinstance(item, dict) for item in base + overlay)
    ):
        return [merge_overlay(b, o) for b, o in zip(base, overlay, strict=True)]
    return overlay


def load_raw(path: Path | str, _seen: tuple[Path, ...] = ()) -> dict:
    """The parameter mapping of one file (read_yaml); a file with `overlay_of: OTHER.yaml` (relative to
    itself) is that file with these values put over it (`merge_overlay`), so a small variant cannot drift
    from its base."""
    path = Path(path)
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise ParamsError(
            f"{path}: expected a mapping of sections at the top level, got {type(raw).__name__}"
        )
    if OVERLAY_KEY in raw:
        base_name = raw.pop(OVERLAY_KEY)
        if not isinstance(base_name, str):
            raise ParamsError(f"{path}: {OVERLAY_KEY} must be a file name, got {base_name!r}")
        base_path = path.parent / base_name
        if base_path.resolve() in _seen or base_path.resolve() == path.resolve():
            raise ParamsError(f"{path}: {OVERLAY_KEY}: {base_name} overlays itself (a cycle)")
        raw = merge_overlay(load_raw(base_path, (*_seen, path.resolve())), raw)
    return raw


def load_params(path: Path | str = "params.yaml") -> Params:
    """Read and validate params.yaml (or an overlay of it); raises ParamsError naming the file and every
    bad key path."""
    return parse_params(load_raw(path), str(path))
