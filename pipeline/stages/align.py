"""Stage `align`: per-joint delays (wave-propagation prior beside the cross-correlation measurement), the
tip's delay, the tracker's clock offset, the seed's lead sweep, and the aligned dataset the fit stage
trains on (each response advanced by its own delay), whose metadata also holds every delay estimated again
without each episode (`pipeline.align.held_out`: what fit's leave-one-episode-out fold testing it applies)."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline import __version__
from pipeline.align import held_out, wave
from pipeline.align.joints import describe_method, joint_delays, wave_priors
from pipeline.align.shift import aligned_episodes, applied_advances
from pipeline.align.tip_clock import tip_and_clock, tip_lead_sweep
from pipeline.errors import FlexidError, ParamsError
from pipeline.fsutil import write_json
from pipeline.lerobot_io import reader, writer
from pipeline.nn.spec import feature_units
from pipeline.parallel import SERIAL, Workers
from pipeline.params import Params

log = logging.getLogger("flexid.align")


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

    links = params.rig.links if params.rig is not None else None
    priors = wave_priors(names, [cols[align.reference][p] for p in parts], fps, links)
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
        sweep = tip_lead_sweep(cols, parts, shifted, tip_entry, align, fps, params.seed)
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

    applied = applied_advances(align.joint_response, joints, align.tip_response, tip_entry)
    features = {
        k: v for k, v in dataset.features.items() if k in float_features and k not in writer.LEROBOT_DEFAULTS
    }
    aligned_provenance = {
        "created_by": f"flexid {__version__} align",
        "repo_id": align.repo_id,
        "fps": fps,
        "source_dataset": str(dataset_dir),
        "source_provenance": provenance,
        # the units ingest recorded, by feature: what fit reads (nn.spec.feature_units) for this dataset too
        "units": feature_units(provenance),
        "advanced_by_s": {k: [None if v is None else round(v, 6) for v in vs] for k, vs in applied.items()},
        "note": "each response feature is advanced by its delay (value at t + delay), by linear interpolation; "
        "null: no reliable estimate, not advanced; the tip's advance is the tracker clock estimate plus the "
        "tip's delay; episodes lose the frames the largest advance runs past",
    }
    held_out_entry = None
    if align.held_out_delays and len(parts) >= 3:  # leave-one-episode-out needs three episodes
        without = held_out.without_each_episode(
            cols, parts, names, params, fps, tip_entry is not None, workers
        )
        aligned_provenance["held_out_delays"] = {
            "note": held_out.NOTE,
            "all_episodes_s": applied,
            "without_episode_s": without,
        }
        held_out_entry = held_out.summary(applied, without)
        log.info(
            "delays without each episode: up to %.3f ms from all episodes'",
            held_out_entry["largest_change_ms"],
        )
    episodes_out = aligned_episodes(cols, parts, features, applied, fps, workers)
    written = writer.write(
        out_dir,
        align.repo_id,
        int(fps) if fps.is_integer() else fps,  # a slow process's rate (0.25 Hz) stays itself
        {k: _writer_feature(v) for k, v in features.items()},
        episodes_out,
        provenance.get("params", {}).get("task", "aligned"),
        dataset.meta.robot_type or "unknown",
        aligned_provenance,
    )
    log.info("wrote %s: %d frames", out_dir, written["frames"])

    metrics = {
        "fps": fps,
        "method": describe_method(
            align, [e["consistency"]["windows"] for e in joints.values() if e.get("consistency")]
        ),
        "joints": {k: _public(v) for k, v in joints.items()},
        "notes": list(wave.SEED_EQUATION_NOTES),
    }
    if any(p.quasi_static for p in priors.values()):
        metrics["notes"].append(wave.QUASI_STATIC_NOTE)
    if tip_entry is not None:
        metrics["tip"] = _public(tip_entry)
        metrics["tracker_clock_offset"] = _public(clock_entry)
        metrics["lead_sweep"] = sweep
    metrics["aligned_dataset"] = {
        "path": str(out_dir),
        "frames": written["frames"],
        "advanced_by_s": aligned_provenance["advanced_by_s"],
    }
    if held_out_entry is not None:
        metrics["held_out_delays"] = held_out_entry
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
