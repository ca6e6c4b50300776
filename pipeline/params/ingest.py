"""`ingest` (params.yaml): where each dataset feature comes from (ingest.streams), and the time base."""

from __future__ import annotations

from pathlib import PurePosixPath, PureWindowsPath
from typing import Annotated, Literal

from pydantic import Field, PrivateAttr, field_validator, model_validator

from pipeline.params.base import Positive, Strict
from pipeline.params.rig import JointLimitParams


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


class LimitsParams(Strict):
    """Physical bounds of the recorded channels, for the plausibility checks (pipeline.sources.plausibility)."""

    joints: dict[str, JointLimitParams] = Field(
        default_factory=dict, description="by channel name (a stream's `names`): each joint's range and speed"
    )
    reach_m: Positive | None = Field(
        None, description="how far the tip gets from the shoulder: a tip travelling further is mis-scaled"
    )
    urdf: str | None = Field(
        None,
        description="a URDF file: its revolute and continuous joints' <limit lower upper velocity> bound the "
        "channels of the same name (an entry of `joints` takes precedence)",
    )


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
        "and a glob (`*.mat`) must match exactly one file; lerobot: the dataset folder (or any file in it), "
        "relative to `episodes_dir` (or to the one folder `episodes` names; `.` for that folder itself)",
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
        None, ("csv",), "the value columns, by header name (or by `column_names`) (required)"
    )
    delimiter: str = _key(
        ",",
        ("csv",),
        "the cell separator: one character (`,`, `;`, a tab `\\t`), or `whitespace` for columns separated by "
        "runs of spaces and tabs (DaISy `.dat` files, most system-identification benchmark archives)",
    )
    header: bool = _key(
        True,
        ("csv",),
        "the first row names the columns; `false`: every row is data, and `column_names` names the columns",
    )
    column_names: Annotated[list[str], Field(min_length=1)] | None = _key(
        None,
        ("csv",),
        "with `header: false`: one name per column of the file, in order; `columns` and `time` use these",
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
    plausible_range: Annotated[list[float], Field(min_length=2, max_length=2)] | None = _key(
        None,
        "all",
        "[lowest, highest] physically possible value, in `unit`: a sample beyond it is implausible "
        "(default for N and N·m: ±1e5; see `ingest.implausible`)",
    )

    @field_validator("scale")
    @classmethod
    def _scale_not_zero(cls, value: float) -> float:
        if value == 0:
            raise ValueError(
                "scale 0 makes every value the offset (a constant stream): give the sensor's gain"
            )
        return value

    @field_validator("plausible_range")
    @classmethod
    def _ordered_range(cls, value):
        # (path lengths: params.load.check_path_lengths, for every path-valued key of every section)
        if value is not None and not value[0] < value[1]:
            raise ValueError(f"{value}: [lowest, highest] with lowest < highest")
        return value

    @model_validator(mode="after")
    def _keys_of_the_format(self) -> StreamSpec:
        """A key that this format does not read is refused, not ignored: `time_scale` on an MCAP log or
        `rigid_body` on a CSV would otherwise do nothing without a word."""
        foreign = sorted(
            name
            for name in self.model_fields_set
            if self.format not in (StreamSpec.model_fields[name].json_schema_extra or {}).get("formats", ())
        )
        if foreign:
            raise ValueError(
                f"{', '.join(foreign)}: not read by format {self.format} (remove; `flexid ingest --keys` "
                "lists each format's keys)"
            )
        return self

    @model_validator(mode="after")
    def _inside_the_episode_folder(self) -> StreamSpec:
        """A recording's file lies in its own episode folder: `../random_00/rig.mcap` reads the neighbour's
        log, an absolute path the same file for every episode (a lerobot source names one dataset folder,
        relative to `episodes_dir` or absolute, and is exempt)."""
        if self.format == "lerobot":
            return self
        for key, name in [("file", self.file), *((f"files.{e}", f) for e, f in (self.files or {}).items())]:
            if name is None:
                continue
            path = PurePosixPath(name.replace("\\", "/"))
            if path.is_absolute() or PureWindowsPath(name).is_absolute() or ".." in path.parts:
                raise ValueError(
                    f"{key} {name!r}: a file outside its episode folder (each episode would read the same or "
                    "another episode's file); name it relative to the episode folder, inside it"
                )
        return self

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
        if self.format == "csv" and not self.header and self.column_names is None:
            missing.append("column_names (the file has no header row: header: false)")
        if self.header and self.column_names is not None:
            raise ValueError(
                "column_names names the columns of a file without a header row: set header: false"
            )
        if self.delimiter != "whitespace" and len(self.delimiter) != 1:
            raise ValueError(f"delimiter {self.delimiter!r}: one character (',', ';', '\\t') or 'whitespace'")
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
    """The `ingest` section: where the recordings are, the time base, and each feature's stream. Every key
    has its meaning in its description: `flexid ingest --keys` prints them (the README's key tables)."""

    fps: Annotated[int, Field(ge=1, le=10000)] | Annotated[float, Field(gt=0, le=10000)] = Field(
        100,
        description="the frame rate in Hz: a whole number, or any positive rate, below 1 Hz too (`0.25`: a "
        "frame every 4 s, for a slow process); frame k is at k/fps s",
    )
    repo_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+/[A-Za-z0-9_.-]+$")] = Field(
        "flexid/flexarm", description="the dataset's name, `owner/name` (LeRobot's repo_id)"
    )
    robot_type: str = Field("flexid_flexarm", description="the robot's type, as LeRobot records it")
    task: str = Field("follow the commanded joint trajectory", description="the task of every episode")
    episodes_dir: str = Field(
        "datasets/raw",
        description="the folder of recordings: every sub-folder is one recorded run (one episode), in name order",
    )
    episodes: Annotated[list[str], Field(min_length=1)] | None = Field(
        None, description="only these sub-folders of `episodes_dir`, in this order (default: all)"
    )
    reference: str = Field(
        "action",
        description="the feature whose clock starts each episode (frame k at k/fps after its first sample); "
        "set it when no stream is mapped as `action` (e.g. `observation.level`)",
    )
    max_gap_s: Annotated[float, Field(gt=0, le=3600)] = Field(
        0.05,
        description="longer gaps are marked invalid (`<feature>_valid`), not interpolated; must exceed each "
        "stream's sample period",
    )
    clock_jump_s: Annotated[float, Field(gt=0, le=3600)] = Field(
        0.5,
        description="a disagreement between a source's two clocks beyond this is an error; with one clock, a "
        "forward step this long cannot be told from a clock jump, and is an error too",
    )
    anti_alias: bool = Field(
        True,
        description="low-pass streams faster than 1.5 × fps before sampling them (Butterworth, zero phase)",
    )
    # at least 10 s: each segment re-reads SEGMENT_PAD_S of its neighbours on each side (ingestion/items.py)
    segment_s: Annotated[float, Field(ge=10, le=86400)] | None = Field(
        None,
        description="cut a long recording into episodes of this length (`<folder>_<k>`), each read through the "
        "log's time index; null: one episode per folder",
    )
    streams: Annotated[list[StreamSpec], Field(min_length=1)] = Field(
        description="one entry per dataset feature (the stream keys below)"
    )
    implausible: Literal["refuse", "mask"] = Field(
        "refuse",
        description="a sample beyond its channel's physical bounds (range, a step beyond its speed, a stamp "
        "off a regular clock) or a lone sample off a value its neighbours hold (a flipped bit): `refuse` the "
        "stream, or `mask` the sample (removed, its frames marked invalid, listed in meta/flexid.json as "
        "implausible_samples)",
    )
    limits: LimitsParams | None = Field(
        None,
        description="joint ranges and speeds by channel name (`joints`, or a URDF: `urdf`) and the arm's "
        "reach (`reach_m`); null: from the rig section (rig.joint_limits, the links' lengths)",
    )
    # the rig section's limits, put here by Params (schema.py) when `limits` is left out: not a key of the
    # file, so it is neither dumped nor reported as differing from the defaults
    _rig_limits: LimitsParams | None = PrivateAttr(None)

    @property
    def physical_limits(self) -> LimitsParams | None:
        """The bounds the plausibility checks use: `limits` as written, else the rig's."""
        return self.limits if self.limits is not None else self._rig_limits

    @field_validator("episodes")
    @classmethod
    def _episode_names(cls, value: list[str] | None) -> list[str] | None:
        """Each episode is one sub-folder of `episodes_dir`, named once: a recording named twice would sit
        in both the training and the test folds of leave-one-episode-out."""
        if value is None:
            return value
        for name in value:
            path = PurePosixPath(name.replace("\\", "/"))
            if path.is_absolute() or ".." in path.parts or name == "":
                raise ValueError(
                    f"{name!r}: an episode is a sub-folder of episodes_dir (no '..', not absolute)"
                )
        # one recording however it is spelled (`./circle_00`, `circle_00/`)
        spelled = [PurePosixPath(name.replace("\\", "/")).as_posix() for name in value]
        twice = sorted({name for name in spelled if spelled.count(name) > 1})
        if twice:
            raise ValueError(f"{twice} named more than once: each recording is one episode")
        return value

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
