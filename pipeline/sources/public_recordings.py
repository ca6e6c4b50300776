"""Stream mappings of the public real recordings under `real.root` (../shared/data/real) for ingest: which
field of which file is which feature, in which unit. They describe those files (not a choice), so they sit
beside the readers; the `real` stage ingests them."""

from __future__ import annotations

KUKA_AXES = [f"A{i}" for i in range(1, 7)]
KUKA_COMMON = {
    "file": "recorded_FF_A_08ms.mat",
    "format": "mat",
    "time": "rec.time_cont",
    "transpose": True,
    "unit": "deg",
    "names": KUKA_AXES,
}
KUKA_STREAMS = [
    {"feature": "action", "field": "rec.ref_pos_deg", **KUKA_COMMON},
    {"feature": "observation.state", "field": "rec.act_pos_mot_deg", **KUKA_COMMON},
    {"feature": "observation.link_angle", "field": "rec.act_pos_se_deg", **KUKA_COMMON},
]
TIAGO_BAG = {
    "file": "arm_jointstate.bag",
    "format": "ros",
    "topic": "/arm_right_controller/state",
    "unit": "rad",
}
TIAGO_STREAMS = [
    {"feature": "action", "field": "desired.positions", **TIAGO_BAG},
    {"feature": "observation.state", "field": "actual.positions", **TIAGO_BAG},
]
