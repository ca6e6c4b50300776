"""The tracker's clock offset and the tip's delay, both from rigid forward kinematics against the tracked
tip, and the seed's lead sweep on the tip put on the encoders' clock.

Why two estimates in this order: the tracker runs on its own clock, so a delay of the tip behind the
commands is the arm's lag plus the clock offset. The encoders' rigid FK has no arm lag against the tip
(only the links' small bending), so FK(encoders) against the tracker measures the clock offset alone
(searched over ±clock_offset_max_s); the tip is then advanced by that offset and FK(commands) against it
measures the tip's delay on the encoders' clock. Nothing here knows the true offset: ingest assumes what
params.yaml says (for the simulated rig, nothing), and this measures what is left. Each estimate pools
`xcorr.pair_terms` over the episodes and the axes the motion moves.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline import parallel
from pipeline.align import lead_sweep, xcorr
from pipeline.align.joints import episode_columns, settings_for
from pipeline.align.shift import shift_episode
from pipeline.errors import ParamsError
from pipeline.parallel import SERIAL, Workers
from pipeline.params import AlignParams, Params, RigGeometryParams
from pipeline.sim import kinematics


def _fk_terms(
    source: str,
    tip: str,
    geometry: RigGeometryParams,
    tip_shift_s: float,
    fps: float,
    settings: xcorr.Settings,
    episode: dict,
) -> dict:
    """One episode's (rigid FK of `source`, tracked tip) correlation sums per moving axis, the tip advanced
    by `tip_shift_s` (the tracker's estimated clock lag) when that is known; with the (shifted) tip and its
    validity, which the lead sweep reads."""
    lengths = (geometry.links[0].length_m, geometry.links[1].length_m)
    fk = kinematics.forward(episode[source], lengths, geometry.shoulder_height_m)
    measured, valid = episode[tip], episode[f"{tip}_valid"]
    if tip_shift_s:
        measured, valid = shift_episode(measured, valid, tip_shift_s * fps)
    terms, axes = [], []
    for k, axis in enumerate("xyz"):
        if np.ptp(fk[:, k]) > 1e-3:  # an axis the motion does not move carries no timing
            terms.append(
                xcorr.pair_terms(fk[:, k], measured[:, k], 1 / fps, settings, (np.ones(len(fk), bool), valid))
            )
            axes.append(axis)
    return {"terms": terms, "axes": axes, "tip": measured, "tip_valid": valid}


def _fk_estimate(
    cols, parts, source, tip, geometry, tip_shift_s, fps, settings, workers: Workers, what: str
) -> tuple[xcorr.DelayEstimate, list[str], list[dict]]:
    """(rigid FK of `source`, tracked tip) pooled over episodes and moving axes, episode by episode on
    `workers`; returns the estimate, the axes that moved, and each episode's result."""
    per_episode = parallel.map_items(
        functools.partial(_fk_terms, source, tip, geometry, tip_shift_s, fps, settings),
        [episode_columns(cols, [source, tip], part) for part in parts],
        workers,
        desc=f"align: {what}",
        names=[f"episode {i}" for i in range(len(parts))],
        unit="episode",
    )
    terms = [t for episode in per_episode for t in episode["terms"]]
    axes = sorted({a for episode in per_episode for a in episode["axes"]})
    return xcorr.pooled(terms, 1 / fps, settings), axes, per_episode


def tip_and_clock(
    cols: dict[str, np.ndarray],
    parts: list[slice],
    align: AlignParams,
    params: Params,
    fps: float,
    workers: Workers = SERIAL,
) -> tuple[dict, dict, list[dict]]:
    """The tracker's clock offset (rigid FK of the encoders against the tracker), then the tip's delay (rigid
    FK of the commands against the tracker put on the encoders' clock by that estimate), each pooled over
    the moving axes; the third result is each episode's tip on the encoders' clock (for the lead sweep).
    Nothing here knows the true offset: ingest assumes what params.yaml says (for the
    simulated rig, nothing), and this measures what is left."""
    if params.rig is None:
        raise ParamsError(
            "params: align.tip_response needs the rig section (shoulder_height_m, links) for the forward "
            "kinematics; add it or set align.tip_response: null"
        )
    tip = align.tip_response
    window = (-align.clock_offset_max_s, align.clock_offset_max_s)
    clock, axes, _ = _fk_estimate(
        cols,
        parts,
        align.joint_response,
        tip,
        params.rig,
        0.0,
        fps,
        settings_for(align, window, params.seed),
        workers,
        "tracker clock",
    )
    assumed = 0.0
    if params.ingest is not None:
        for spec in params.ingest.streams:
            if spec.feature == tip:
                assumed = spec.clock_offset_s
    clock_entry = {
        "reference": f"rigid FK of {align.joint_response} (encoders)",
        "response": tip,
        "residual_lag_s": clock.to_json()["delay_s"],
        "ci_s": clock.to_json()["ci_s"],
        "peak_corr": clock.to_json()["peak_corr"],
        "assumed_by_ingest_s": assumed,
        "axes": axes,
        "_estimate": clock,
    }
    if clock.reliable:
        # the tracker's samples lag the encoders by the residual: ingest should have added that much less
        clock_entry["estimated_offset_s"] = round(assumed - clock.delay_s, 6)
        clock_entry["applied"] = (
            "the tip is advanced by residual_lag_s before its delay is measured, and in the aligned dataset"
        )
    else:
        clock_entry["no_reliable_estimate"] = clock.reason
    shift = clock.delay_s if clock.reliable else 0.0
    estimate, axes, shifted = _fk_estimate(
        cols,
        parts,
        align.reference,
        tip,
        params.rig,
        shift,
        fps,
        settings_for(align, (align.min_lag_s, align.max_lag_s), params.seed),
        workers,
        "tip delay",
    )
    tip_entry = {
        "reference": f"rigid FK of {align.reference}",
        "response": f"{tip}, on the encoders' clock (advanced by the tracker clock estimate)"
        if clock.reliable
        else f"{tip} (tracker clock not estimated: its offset is inside this delay)",
        **estimate.to_json(),
        "axes": axes,
        "_estimate": estimate,
        "_clock_shift_s": shift,
    }
    return tip_entry, clock_entry, shifted


def tip_lead_sweep(
    cols: dict[str, np.ndarray],
    parts: list[slice],
    shifted: list[dict],
    tip_entry: dict,
    align: AlignParams,
    fps: float,
    seed: int,
) -> dict:
    """The seed's lead sweep (`lead_sweep.sweep`) on the tip on the encoders' clock (`shifted`, from
    `tip_and_clock`), as the tip's delay was measured on it; with that delay beside it."""
    episodes = [
        (cols[align.reference][p], e["tip"], e["tip_valid"]) for p, e in zip(parts, shifted, strict=True)
    ]
    sweep = lead_sweep.sweep(
        episodes,
        fps,
        align.lead_sweep.leads_s(),
        align.lead_sweep.poly_degree,
        tuple(align.lead_sweep.split),
        seed,
        align.block_s,
        align.lead_sweep.bootstrap,
    )
    sweep["xcorr_tip_delay_s"] = tip_entry["delay_s"]
    return sweep
