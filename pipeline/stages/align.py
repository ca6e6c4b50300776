"""Stage `align`: per-joint delays (wave-propagation prior beside the cross-correlation measurement), the
tip's delay, the tracker's clock offset, the seed's lead sweep, and the aligned dataset the fit stage
trains on (each response advanced by its own delay)."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np

from pipeline import __version__, parallel
from pipeline.align import lead_sweep, wave, xcorr
from pipeline.errors import FlexidError, ParamsError
from pipeline.fsutil import write_json
from pipeline.lerobot_io import reader, writer
from pipeline.parallel import SERIAL, Workers
from pipeline.params import AlignParams, Params, RigGeometryParams
from pipeline.sim import kinematics

log = logging.getLogger("flexid.align")


def settings_for(align: AlignParams, window_s: tuple[float, float], seed: int) -> xcorr.Settings:
    return xcorr.Settings(
        window_s=window_s,
        min_peak_corr=align.min_peak_corr,
        max_ci_s=align.max_ci_s,
        ambiguity_ratio=align.ambiguity_ratio,
        prewhiten=align.prewhiten,
        ar_order=align.ar_order,
        bootstrap=align.bootstrap,
        block_s=align.block_s,
        seed=seed,
        windows=align.consistency_windows,
    )


def _valid_of(cols: dict, feature: str, part: slice, n: int) -> np.ndarray:
    key = f"{feature}_valid"
    return cols[key][part].ravel().astype(bool) if key in cols else np.ones(n, dtype=bool)


def _episode_masks(cols: dict, features: list[str], part: slice) -> dict[str, np.ndarray]:
    """One episode's columns of `features` and their validity (all valid where there is no `_valid`)."""
    n = part.stop - part.start
    out = {}
    for feature in features:
        out[feature] = cols[feature][part]
        out[f"{feature}_valid"] = _valid_of(cols, feature, part, n)
    return out


def _joint_terms(
    reference: str, response: str, settings: list[xcorr.Settings], fps: float, episode: dict
) -> list[xcorr.PairTerms]:
    """One episode's correlation sums for every joint channel (a task of its own: episodes are independent)."""
    masks = (episode[f"{reference}_valid"], episode[f"{response}_valid"])
    return [
        xcorr.pair_terms(episode[reference][:, j], episode[response][:, j], 1 / fps, settings[j], masks)
        for j in range(len(settings))
    ]


def joint_delays(
    cols, parts, names, align: AlignParams, fps: float, seed: int, priors=None, workers: Workers = SERIAL
) -> dict:
    """One estimate per channel of `joint_response` against the same channel of `reference`, pooled over
    the episodes; each episode's correlation sums are computed on its own (on `workers`), then pooled in
    episode order, so the estimate is the same however many workers computed them."""
    entries, settings = [], []
    for name in names:
        low = align.min_lag_s
        entry: dict = {
            "reference": f"{align.reference}[{name}]",
            "response": f"{align.joint_response}[{name}]",
        }
        if priors is not None and name in priors:
            entry["prior"] = priors[name].to_json()
            entry["prior_s"] = entry["prior"]["prior_s"]
            if not priors[name].quasi_static:
                low = max(low, priors[name].prior_s)
        entries.append(entry)
        settings.append(settings_for(align, (low, align.max_lag_s), seed))
    wanted = list(dict.fromkeys([align.reference, align.joint_response]))
    per_episode = parallel.map_items(
        functools.partial(_joint_terms, align.reference, align.joint_response, settings, fps),
        [_episode_masks(cols, wanted, part) for part in parts],
        workers,
        desc="align: joint correlations",
        names=[f"episode {i}" for i in range(len(parts))],
        unit="episode",
    )
    out = {}
    for j, (name, entry) in enumerate(zip(names, entries, strict=True)):
        estimate = xcorr.pooled([terms[j] for terms in per_episode], 1 / fps, settings[j])
        entry.update(estimate.to_json())
        entry["_estimate"] = estimate
        out[name] = entry
    return out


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
        [_episode_masks(cols, [source, tip], part) for part in parts],
        workers,
        desc=f"align: {what}",
        names=[f"episode {i}" for i in range(len(parts))],
        unit="episode",
    )
    terms = [t for episode in per_episode for t in episode["terms"]]
    axes = sorted({a for episode in per_episode for a in episode["axes"]})
    return xcorr.pooled(terms, 1 / fps, settings), axes, per_episode


def shift_episode(values: np.ndarray, valid: np.ndarray, frames: float) -> tuple[np.ndarray, np.ndarray]:
    """values(t + frames) by linear interpolation; past the end (or between invalid frames) invalid."""
    n = len(values)
    shifted = advance_episode(np.nan_to_num(values), np.full(values.shape[1], frames))
    both = advance_episode(valid[:, None].astype(float), np.array([frames]))[:, 0] >= 1.0 - 1e-9
    inside = np.arange(n) + frames <= n - 1
    return shifted, both & inside


def tip_and_clock(
    cols, parts, align: AlignParams, params: Params, fps: float, workers: Workers = SERIAL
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


def advance_episode(values: np.ndarray, delays_frames: np.ndarray) -> np.ndarray:
    """Each column advanced by its own (sub-sample) number of frames: column k at t + delay_k."""
    out = np.empty_like(values, dtype=float)
    n = len(values)
    for k in range(values.shape[1]):
        out[:, k] = np.interp(np.arange(n) + delays_frames[k], np.arange(n), values[:, k])
    return out


def _aligned_episode(
    features: dict, delays: dict[str, np.ndarray], fps: float, cut: int, item: tuple[int, dict]
) -> writer.Episode:
    """One episode's responses advanced by their delays, less the last `cut` frames (a task of its own)."""
    index, columns = item
    n = len(next(iter(columns.values())))
    keep = n - cut
    frames = {}
    for name, feature in features.items():
        values = columns[name].reshape(n, -1)
        base = name[: -len("_valid")] if name.endswith("_valid") else name
        if base in delays:
            frames_delay = np.nan_to_num(np.asarray(delays[base], dtype=float)) * fps
            if feature["dtype"] == "bool":
                # a shifted frame is valid only if both frames it is interpolated from are
                shifted = advance_episode(values.astype(float), np.full(values.shape[1], frames_delay.max()))
                values = shifted >= 1.0 - 1e-9
            else:
                values = advance_episode(values, frames_delay)
        frames[name] = values[:keep].astype(np.float32 if feature["dtype"] == "float32" else bool)
    return writer.Episode(f"episode_{index:03d}", frames)


def aligned_episodes(
    dataset_cols, parts, features, delays: dict[str, np.ndarray], fps: float, workers: Workers = SERIAL
) -> list[writer.Episode]:
    """Responses advanced by their delays; every episode loses the frames its largest advance runs past.
    Episode by episode on `workers` (each episode's shift reads that episode only)."""
    largest = max((float(np.nanmax(np.asarray(d, dtype=float))) for d in delays.values()), default=0.0)
    largest = 0.0 if not np.isfinite(largest) else largest
    cut = int(np.ceil(max(largest, 0.0) * fps + 1e-9))
    for index, part in enumerate(parts):
        if part.stop - part.start - cut < 2:
            raise FlexidError(
                f"episode {index}: {part.stop - part.start} frames cannot be advanced by {largest:.3f} s"
            )
    shifted = {k: v for k, v in features.items() if v["dtype"] in ("float32", "bool")}
    return parallel.map_items(
        functools.partial(_aligned_episode, shifted, delays, fps, cut),
        [(index, {name: dataset_cols[name][part] for name in shifted}) for index, part in enumerate(parts)],
        workers,
        desc="align: shifting episodes",
        names=[f"episode {i}" for i in range(len(parts))],
        unit="episode",
    )


def run(
    params: Params,
    dataset_dir: Path,
    out_dir: Path,
    metrics_path: Path,
    plots_dir: Path,
    workers: Workers = SERIAL,
) -> dict:
    if params.align is None:
        raise ParamsError("params: the align section is missing")
    align = params.align
    dataset = reader.open_dataset(dataset_dir)
    provenance = reader.provenance(dataset_dir)
    fps = float(dataset.fps)
    for feature in (align.reference, align.joint_response):
        if feature not in dataset.features:
            raise FlexidError(
                f"{dataset_dir}: feature {feature!r} not in the dataset (align.reference / joint_response)"
            )
    names = dataset.features[align.joint_response]["names"]
    if dataset.features[align.reference]["names"] != names:
        raise FlexidError(
            f"{dataset_dir}: {align.reference} and {align.joint_response} name different channels: "
            f"{align.reference} has {dataset.features[align.reference]['names']}, {align.joint_response} "
            f"{names}; align pairs them channel by channel, by name: give both streams the same "
            "`names:` in ingest.streams (one per channel, in the same order) and run ingest again"
        )
    float_features = [k for k, f in dataset.features.items() if f["dtype"] in ("float32", "bool")]
    cols = reader.columns(dataset, float_features)
    parts = reader.episode_slices(dataset)

    priors = {}
    links = params.rig.links if params.rig is not None else None
    for j, name in enumerate(names):
        path = wave.ARM_PATHS.get(name)
        if path is not None and links is not None:
            frequency = wave.dominant_frequency_hz([cols[align.reference][p][:, j] for p in parts], fps)
            priors[name] = wave.prior(name, path, links, frequency)
    joints = joint_delays(cols, parts, names, align, fps, params.seed, priors, workers)
    for name, entry in joints.items():
        if "no_reliable_estimate" in entry:
            log.warning("%s: no reliable estimate: %s", name, entry["no_reliable_estimate"])
            continue
        if entry.get("consistency", {}).get("non_stationary"):
            log.warning(
                "%s: non-stationary: its %d sub-windows disagree with the whole record by up to %.2f ms; "
                "the interval is widened to cover them",
                name,
                entry["consistency"]["windows"],
                entry["consistency"]["spread_ms"],
            )
        log.info(
            "%s: delay %.4f s [%.4f, %.4f], peak correlation %.3f (%s)",
            name,
            entry["delay_s"],
            *entry["ci_s"],
            entry["peak_corr"],
            f"wave prior {entry['prior_s']:.4f} s"
            if "prior_s" in entry
            else "no wave prior: the params give no rig geometry (the rig section)"
            if links is None
            else f"no wave prior: computed only for the rig section's {', '.join(wave.ARM_PATHS)}",
        )

    tip_entry = clock_entry = sweep = None
    if align.tip_response is not None and align.tip_response in dataset.features and params.rig is None:
        log.warning(
            "%s: no tip delay: rigid forward kinematics needs the rig section's links", align.tip_response
        )
    elif align.tip_response is not None and align.tip_response in dataset.features:
        tip_entry, clock_entry, shifted = tip_and_clock(cols, parts, align, params, fps, workers)
        log.info(
            "tip: %s; tracker clock: %s",
            {k: v for k, v in tip_entry.items() if not k.startswith("_")},
            {k: v for k, v in clock_entry.items() if not k.startswith("_")},
        )
        # the tip on the encoders' clock, as the tip's delay was measured on it
        episodes = [
            (cols[align.reference][p], e["tip"], e["tip_valid"]) for p, e in zip(parts, shifted, strict=True)
        ]
        sweep = lead_sweep.sweep(
            episodes,
            fps,
            align.lead_sweep.leads_s(),
            align.lead_sweep.poly_degree,
            tuple(align.lead_sweep.split),
            params.seed,
            align.block_s,
            align.lead_sweep.bootstrap,
        )
        sweep["xcorr_tip_delay_s"] = tip_entry["delay_s"]
        log.info(
            "lead sweep: best validation MSE at %.3f s of %d leads in [%g, %g] s, %s from its neighbours "
            "(cross-correlation: %s s)",
            sweep["best_lead_s"],
            len(sweep["leads_s"]),
            sweep["leads_s"][0],
            sweep["leads_s"][-1],
            "distinguishable" if sweep["best_distinguishable"] else "not distinguishable",
            tip_entry["delay_s"],
        )

    # what the aligned dataset applies: reliable delays only; a channel without one stays where it is and
    # its advance is null (not 0: zero would read as a measured 'no delay')
    applied: dict[str, list[float | None]] = {
        align.joint_response: [j["delay_s"] for j in joints.values()]  # None where refused
    }
    if tip_entry is not None:
        clock_s = tip_entry["_clock_shift_s"]
        tip_delay = tip_entry["delay_s"]
        if clock_s or tip_delay is not None:
            total = clock_s + (tip_delay or 0.0)
            applied[align.tip_response] = [total] * 3
    features = {
        k: v for k, v in dataset.features.items() if k in float_features and k not in writer.LEROBOT_DEFAULTS
    }
    aligned_provenance = {
        "created_by": f"flexid {__version__} align",
        "repo_id": align.repo_id,
        "fps": fps,
        "source_dataset": str(dataset_dir),
        "source_provenance": provenance,
        "advanced_by_s": {k: [None if v is None else round(v, 6) for v in vs] for k, vs in applied.items()},
        "note": "each response feature is advanced by its delay (value at t + delay), by linear interpolation; "
        "null: no reliable estimate, not advanced; the tip's advance is the tracker clock estimate plus the "
        "tip's delay; episodes lose the frames the largest advance runs past",
    }
    episodes_out = aligned_episodes(cols, parts, features, applied, fps, workers)
    written = writer.write(
        out_dir,
        align.repo_id,
        int(fps),
        {k: _writer_feature(v) for k, v in features.items()},
        episodes_out,
        provenance.get("params", {}).get("task", "aligned"),
        dataset.meta.robot_type or "unknown",
        aligned_provenance,
    )
    log.info("wrote %s: %d frames", out_dir, written["frames"])

    metrics = {
        "fps": fps,
        "method": "FFT cross-correlation as a Pearson coefficient per lag over the valid overlap (means removed per lag)"
        + (", pre-whitened" if align.prewhiten else "")
        + f", cubic-spline sub-sample peak, {align.bootstrap}-replicate "
        f"moving-block bootstrap ({align.block_s:g} s blocks) for the 95 % interval, widened to cover the "
        f"estimates of {align.consistency_windows} equal sub-windows where they disagree beyond it "
        "(consistency.non_stationary); delay_s is null wherever there is no reliable estimate",
        "joints": {k: _public(v) for k, v in joints.items()},
        "notes": [
            "seed eq. 10 uses E for torsional waves: the torsional speed is sqrt(G/ρ) (sqrt(E/ρ) is the bar speed)",
            "seed eq. 11, sqrt(EI/(ρA)), has units m²/s: bending waves are dispersive, c_p = sqrt(ω)(EI/ρA)^¼, "
            "c_g = 2 c_p; priors here are group delays at each joint's dominant command frequency",
        ],
    }
    if any(p.quasi_static for p in priors.values()):
        metrics["notes"].append(
            "at these frequencies a bending wavelength is far longer than the links: they move quasi-statically, so "
            "the wave prior is not a delay the data can show; the measured lag is the servo's"
        )
    if tip_entry is not None:
        metrics["tip"] = _public(tip_entry)
        metrics["tracker_clock_offset"] = _public(clock_entry)
        metrics["lead_sweep"] = sweep
    metrics["aligned_dataset"] = {
        "path": str(out_dir),
        "frames": written["frames"],
        "advanced_by_s": aligned_provenance["advanced_by_s"],
    }
    write_json(metrics_path, metrics)
    from pipeline.report import plots

    plots.correlation_curves(
        plots_dir / "align_xcorr.png",
        {k: v["_estimate"] for k, v in joints.items()},
        None if tip_entry is None else tip_entry["_estimate"],
        priors,
    )
    if sweep is not None:
        plots.lead_sweep(plots_dir / "align_lead_sweep.png", sweep)
    return metrics


def _public(entry: dict) -> dict:
    return {k: v for k, v in entry.items() if not k.startswith("_")}


def _writer_feature(feature: dict) -> dict:
    return {"dtype": feature["dtype"], "shape": tuple(feature["shape"]), "names": feature.get("names")}
