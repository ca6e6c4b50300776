"""pipeline.sources.plausibility on synthetic streams: which single samples and whole streams are refused,
masked or accepted, with bounds from the unit, the feature and the rig (fast: no files, no ingest run).
The corpus (tests/test_corruption_corpus.py, CASES_25) runs the same classes through `flexid ingest`."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import IngestError
from pipeline.params import IngestParams, StreamSpec
from pipeline.params.ingest import LimitsParams
from pipeline.params.rig import FLEXARM_JOINT_LIMITS
from pipeline.sources import plausibility
from pipeline.sources.stream import Stream

RATE_HZ = 100.0


def _ingest(implausible: str = "refuse", limits: bool = True) -> IngestParams:
    stream = {"feature": "action", "file": "rig.mcap", "format": "mcap", "topic": "/j", "field": "position"}
    return IngestParams(
        streams=[stream],
        implausible=implausible,
        limits=LimitsParams(joints=FLEXARM_JOINT_LIMITS, reach_m=0.88) if limits else None,
    )


def _spec(feature: str = "action", unit: str = "rad", **extra) -> StreamSpec:
    return StreamSpec(
        feature=feature, file="log.csv", format="csv", time="t", columns=["a"], unit=unit, **extra
    )


def _circle(n: int = 500, rate_hz: float = RATE_HZ, amplitude: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Three joints on a 2 s circle (0.94 rad/s at 0.3 rad): well inside the flexarm's π rad/s."""
    t = np.arange(n) / rate_hz
    q = amplitude * np.stack([np.sin(np.pi * t), np.cos(np.pi * t), np.sin(np.pi * t + 1)], axis=1)
    return t, q


def _stream(t, q, feature="action", unit="rad", names=("joint1", "joint2", "joint3")) -> Stream:
    return Stream(feature, "log.csv", "a", t, q, list(names), unit)


def test_a_smooth_motion_within_the_rigs_limits_has_no_finding():
    t, q = _circle()
    stream, mask = plausibility.check(_stream(t, q), _spec(), _ingest())
    assert mask == [] and stream.warnings == [] and len(stream.time_s) == len(t)


@pytest.mark.parametrize("sample", [0, 250, 499])
def test_a_single_sample_off_by_004_rad_is_refused_at_any_position(sample):
    """0.04 rad in 0.01 s is 4 rad/s, beyond the flexarm's π rad/s, whether first, inside or last."""
    t, q = _circle()
    q[sample, 1] += 0.04
    with pytest.raises(IngestError, match=rf"sample {sample} .*channel joint2: .* is implausible: a step of"):
        plausibility.check(_stream(t, q), _spec(), _ingest())


def test_without_the_rig_the_default_joint_bound_lets_004_rad_pass_and_catches_1_rad():
    t, q = _circle()
    q[250, 1] += 0.04
    plausibility.check(_stream(t, q.copy()), _spec(), _ingest(limits=False))
    q[250, 1] += 0.96
    with pytest.raises(IngestError, match=r"sample 250 .*beyond 50 rad/s \(any manipulator's joint\)"):
        plausibility.check(_stream(t, q), _spec(), _ingest(limits=False))


def test_a_command_may_step_a_measurement_may_not():
    t, q = _circle()
    q[250:, 0] += 0.5  # a step that stays
    plausibility.check(_stream(t, q.copy()), _spec("action"), _ingest())
    with pytest.raises(IngestError, match=r"sample 250 .*channel joint1"):
        plausibility.check(_stream(t, q, "observation.state"), _spec("observation.state"), _ingest())


def test_encoder_noise_at_1_khz_is_not_a_jump():
    """σ = 2 mrad at 1 kHz: single steps of ~7 mrad, 7 rad/s against π rad/s; the noise term allows them."""
    t, q = _circle(n=5000, rate_hz=1000.0)
    q += np.random.default_rng(0).normal(0, 0.002, q.shape)
    _, mask = plausibility.check(_stream(t, q, "observation.state"), _spec("observation.state"), _ingest())
    assert mask == []


def test_mask_removes_the_sample_marks_a_gap_and_lists_it():
    t, q = _circle()
    q[100, 2] += 0.2
    stream, mask = plausibility.check(_stream(t, q), _spec(), _ingest("mask"))
    assert [(m["sample"], m["channel"]) for m in mask] == [(100, "joint3")]
    assert len(stream.time_s) == 499 and t[100] not in stream.time_s
    assert stream.gaps_s == [(float(t[99]), float(t[101]))]
    assert any("sample 100" in w and "masked as implausible" in w for w in stream.warnings)


def test_degrees_declared_as_radians_on_the_rigs_joints_refused_by_its_limits():
    t, q = _circle(amplitude=np.radians(10))
    with pytest.raises(
        IngestError, match=r"channel joint\d: \d+% of the samples are beyond \[-3\.142, 3\.142\]"
    ):
        plausibility.check(_stream(t, np.degrees(q)), _spec(), _ingest())


def test_a_compressed_time_axis_is_refused_by_the_acceleration_and_names_time_scale():
    """A slow heavy arm (0.1 rad at 0.5 Hz, 0.31 rad/s) with time ×0.01: 31 rad/s passes a speed bound
    of a fast arm, but 1e4 rad/s² does not pass any joint's acceleration."""
    t, q = _circle(n=2000, rate_hz=250.0, amplitude=0.1)
    names = ("q1", "q2", "q3")  # not the rig's joints: only the default bounds
    plausibility.check(_stream(t, q, names=names), _spec(), _ingest())
    with pytest.raises(IngestError, match=r"accelerates at .*or is time_scale 0\.01 wrong"):
        plausibility.check(_stream(t * 0.01, q, names=names), _spec(time_scale=0.01), _ingest())


def test_force_beyond_its_default_range_refused_and_a_declared_range_used():
    t, _ = _circle()
    force = np.full((len(t), 1), 20.0)
    force[7, 0] = 2e5
    with pytest.raises(
        IngestError, match=r"sample 7 .*: 200000 N is implausible: beyond \[-1e\+05, 1e\+05\] N"
    ):
        plausibility.check(
            _stream(t, force, "observation.force", "N", ["fx"]), _spec("observation.force", "N"), _ingest()
        )
    force[7, 0] = 60.0
    spec = _spec("observation.force", "N", plausible_range=[-50, 50])
    with pytest.raises(IngestError, match=r"sample 7 .*: 60 N .*\(ingest\.streams\[\]\.plausible_range\)"):
        plausibility.check(_stream(t, force, "observation.force", "N", ["fx"]), spec, _ingest())


def test_tip_travel_beyond_the_reach_is_a_unit_error():
    t, q = _circle()
    tip = 0.4 + q  # metres, 0.6 m of travel: inside twice the 0.88 m reach
    spec = _spec("observation.tip_position", "m")
    plausibility.check(_stream(t, tip, "observation.tip_position", "m", "xyz"), spec, _ingest())
    with pytest.raises(IngestError, match=r"travels 6 m, more than the arm's workspace \(1\.76 m"):
        plausibility.check(_stream(t, tip * 10, "observation.tip_position", "m", "xyz"), spec, _ingest())


URDF = """<robot name="arm">
  <joint name="shoulder" type="revolute"><limit lower="-1.5" upper="1.5" velocity="2.0" effort="50"/></joint>
  <joint name="wrist" type="continuous"><limit velocity="4.0" effort="5"/></joint>
  <joint name="slide" type="prismatic"><limit lower="0" upper="0.3" velocity="0.5" effort="100"/></joint>
</robot>"""


def test_a_urdfs_joint_limits_bound_the_channels_of_the_same_name(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(URDF)
    limits = plausibility.urdf_joint_limits(str(urdf))
    assert limits["shoulder"].position_rad == [-1.5, 1.5] and limits["shoulder"].speed_rad_s == 2.0
    assert limits["wrist"].position_rad is None and "slide" not in limits  # no range; not an angle
    ingest = IngestParams(streams=_ingest().streams, limits=LimitsParams(urdf=str(urdf)))
    t, q = _circle()
    names = ("shoulder", "wrist", "other")
    plausibility.check(_stream(t, q.copy(), names=names), _spec(), ingest)
    q[:, 0] += 1.4  # the shoulder beyond its 1.5 rad for most of the motion: a unit or an offset wrong
    with pytest.raises(
        IngestError,
        match=r"channel shoulder: \d+% .*beyond \[-1\.5, 1\.5\] rad \(.*arm\.urdf: joint shoulder",
    ):
        plausibility.check(_stream(t, q, names=names), _spec(), ingest)


def test_a_stamp_off_a_regular_clock_is_found_a_missing_sample_is_not():
    t, q = _circle()
    gappy = np.delete(np.arange(len(t)), [200, 201, 300])  # messages lost: their neighbours move apart
    _, mask = plausibility.check(_stream(t[gappy], q[gappy]), _spec(), _ingest("mask"))
    assert mask == []
    t = t.copy()
    t[150] += 0.8 / RATE_HZ  # 0.8 periods late, its neighbours where they were
    with pytest.raises(IngestError, match=r"sample 150 .*channel \(time\): stamp 1\.508000 s is implausible"):
        plausibility.check(_stream(t, q), _spec(), _ingest())


def _held_encoder(n: int = 400, count_rad: float = 1.534e-5) -> tuple[np.ndarray, np.ndarray]:
    """A quantised encoder (TIAGo's count, 1.534e-5 rad) at 50 Hz: a joint holds 1.1 rad, moves for 100
    samples, holds again; the others hold still, one toggling a count now and then (a legitimate lone
    sample: one count off its held neighbours)."""
    t = np.arange(n) / 50.0
    q = np.empty((n, 3))
    ramp = np.clip((np.arange(n) - 150) / 100.0, 0, 1)
    q[:, 0] = np.round((1.1 + 0.2 * (3 * ramp**2 - 2 * ramp**3)) / count_rad) * count_rad
    q[:, 1] = np.round(1.4679 / count_rad) * count_rad
    q[::37, 1] += count_rad  # toggles: one count, alone
    q[:, 2] = np.round(-1.57 / count_rad) * count_rad
    return t, q


def _flip_bit_40(value: float) -> float:
    word = np.frombuffer(np.float64(value).tobytes(), "<u8")[0] ^ np.uint64(1 << 40)
    return float(np.frombuffer(word.tobytes(), "<f8")[0])


def test_an_encoders_clean_toggles_and_motion_have_no_held_finding():
    t, q = _held_encoder()
    assert plausibility.held_spike_findings(_stream(t, q)) == []
    stream, mask = plausibility.check(_stream(t, q), _spec(), _ingest())
    assert mask == [] and stream.warnings == []


@pytest.mark.parametrize("sample", [0, 1, 60, 398, 399])
def test_mantissa_bit_40_off_a_held_value_is_refused_at_any_position(sample):
    """Bit 40 moves -1.57 rad by 2.4e-4 rad (16 counts): far inside the rig's bounds, found because its
    neighbours hold their value bit for bit (the first and last samples: the next or previous three)."""
    t, q = _held_encoder()
    q[sample, 2] = _flip_bit_40(q[sample, 2])
    (finding,) = plausibility.held_spike_findings(_stream(t, q))
    assert (finding.sample, finding.channel) == (sample, "joint3")
    assert 15 < abs(q[sample, 2] - q[sample - 1 if sample else 1, 2]) / 1.534e-5 < 17
    with pytest.raises(IngestError, match=rf"sample {sample} .*channel joint3: .* hold bit for bit"):
        plausibility.check(_stream(t, q), _spec(), _ingest())


def test_a_held_flip_is_masked_like_the_other_findings():
    t, q = _held_encoder()
    q[60, 2] = _flip_bit_40(q[60, 2])
    stream, mask = plausibility.check(_stream(t, q), _spec(), _ingest("mask"))
    assert [(m["sample"], m["channel"]) for m in mask] == [(60, "joint3")]
    assert len(stream.time_s) == len(t) - 1 and 60 not in np.round(stream.time_s * 50).astype(int)


def test_a_command_that_steps_from_a_held_value_is_not_a_held_finding():
    """A set-point that steps and holds (its neighbours on one side differ) is no lone sample."""
    t, q = _held_encoder()
    q[200:, 1] += 0.01
    q[300:, 2] -= 0.01  # a channel that holds, steps once and holds again
    assert plausibility.held_spike_findings(_stream(t, q)) == []
