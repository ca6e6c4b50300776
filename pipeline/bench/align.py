"""`flexid bench align`: the FFT cross-correlation against direct numpy.correlate over growing lengths
(time ratio per length, same correlation), the estimator's accuracy against injected delays (synthetic,
and fractional delays injected into the simulated rig), and the committed align.json's tracker clock
offset against the simulator's ground truth (a report: the pipeline itself never reads the truth)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from scipy import signal

from pipeline.align import xcorr
from pipeline.bench.record import BENCH_DIR, write_bench

DT = 0.01


def _pair(rng, n, delay_s, noise=0.01):
    sos = signal.butter(4, 1.0, fs=1 / DT, output="sos")
    source = signal.sosfiltfilt(sos, rng.standard_normal(n + 200))
    t_source = np.arange(n + 200) * DT - 1.0
    t = np.arange(n) * DT
    return np.interp(t, t_source, source), np.interp(
        t - delay_s, t_source, source
    ) + noise * rng.standard_normal(n)


def _timed(func, repeat):
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        func()
        best = min(best, time.perf_counter() - start)
    return best


def speed_rows(lengths: list[int], repeat: int) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for n in lengths:
        x, y = _pair(rng, n, 0.2)
        direct_s = _timed(lambda x=x, y=y: np.correlate(y, x, mode="full"), repeat)
        fft_s = _timed(lambda x=x, y=y: signal.correlate(y, x, mode="full", method="fft"), repeat)
        difference = np.max(
            np.abs(np.correlate(y, x, mode="full") - signal.correlate(y, x, mode="full", method="fft"))
        )
        estimate_s = _timed(lambda x=x, y=y: xcorr.estimate([(x, y)], DT, xcorr.Settings(bootstrap=200)), 1)
        rows.append(
            {
                "n": n,
                "direct_s": direct_s,
                "fft_s": fft_s,
                "ratio": direct_s / fft_s,
                "max_abs_difference": float(difference),
                "estimate_with_bootstrap_s": estimate_s,
            }
        )
    return rows


def accuracy_rows(delays_s: list[float], trials: int) -> list[dict]:
    rng = np.random.default_rng(1)
    rows = []
    for delay in delays_s:
        errors, covered = [], 0
        for _ in range(trials):
            x, y = _pair(rng, 3000, delay)
            e = xcorr.estimate([(x, y)], DT, xcorr.Settings(window_s=(-0.1, 1.0), bootstrap=100))
            errors.append(e.delay_s - delay)
            covered += e.ci_s is not None and e.ci_s[0] <= delay <= e.ci_s[1]
        errors = np.array(errors)
        rows.append(
            {
                "delay_s": delay,
                "mean_error_ms": float(errors.mean() * 1e3),
                "max_abs_error_ms": float(np.abs(errors).max() * 1e3),
                "ci_coverage": covered / trials,
            }
        )
    return rows


def fractional_rows(params_path: Path, delays_s: list[float], duration_s: float = 20.0) -> dict:
    """Fractional delays injected into the simulated rig (`simulate.joint_delay_s`), recovered from its
    encoders. Each delay on all three joints: against the undelayed run's encoders (a pure shift, so this
    measures the injection and the estimator). Then one delay per joint: against the commands (the servo's
    lag first), where the joints' coupling makes a different delay per joint no pure shift of each response."""
    from pipeline.params import ExcitationParams, effective_rig, load_params
    from pipeline.sim import flexarm, sensors, trajectories

    params = load_params(params_path)
    sim, rig = params.simulate, effective_rig(params)
    excitation = ExcitationParams(
        duration_s=duration_s, bandwidth_hz=1.0, amplitude_rad=[0.25, 0.2, 0.25], settle_s=1.0
    )
    traj = trajectories.excitation(rig, sim.circle, excitation, 100.0, np.random.default_rng(3), "bench")
    dt = 1 / sim.sensors.encoder_rate_hz

    def run(delays):
        result = flexarm.simulate_episode(rig, traj, sim.step_s, np.asarray(delays, dtype=float))
        return sensors.sample_rig(result, rig, sim.sensors, np.random.default_rng(0))

    base = run([0.0, 0.0, 0.0])
    uniform = []
    for delay in delays_s:
        moved = run([delay] * 3)
        for j in range(3):
            pure = xcorr.estimate(
                [(base.encoders.values[:, j], moved.encoders.values[:, j])],
                dt,
                xcorr.Settings(window_s=(-0.1, 0.4)),
            )
            uniform.append(
                {
                    "injected_s": delay,
                    "injected_samples": delay / dt,
                    "joint": j + 1,
                    "error_ms": (pure.delay_s - delay) * 1e3,
                }
            )
    per_joint_run = run(delays_s)
    per_joint = []
    for j, injected in enumerate(delays_s):
        against = [
            xcorr.estimate(
                [(r.command.values[:, j], r.encoders.values[:, j])], dt, xcorr.Settings(window_s=(-0.1, 1.0))
            )
            for r in (base, per_joint_run)
        ]
        pure = xcorr.estimate(
            [(base.encoders.values[:, j], per_joint_run.encoders.values[:, j])],
            dt,
            xcorr.Settings(window_s=(-0.1, 0.4)),
        )
        per_joint.append(
            {
                "joint": j + 1,
                "injected_s": injected,
                "injected_samples": injected / dt,
                "commands_shift_error_ms": (against[1].delay_s - against[0].delay_s - injected) * 1e3,
                "encoders_vs_undelayed_error_ms": (pure.delay_s - injected) * 1e3,
            }
        )
    return {
        "step_s": sim.step_s,
        "duration_s": duration_s,
        "same_delay_on_all_joints": uniform,
        "max_abs_error_ms_same_delay": max(abs(r["error_ms"]) for r in uniform),
        "one_delay_per_joint": per_joint,
    }


def kuka_rows(real_dir: Path) -> dict | None:
    """The real KUKA KR300 recording (reference link angles against the link-side encoders, 10 s at 250 Hz):
    A1–A3 with their bootstrap and widened intervals and the sub-window check, as the README's walkthrough
    maps it. None when the shared recordings are not there."""
    import tempfile

    from pipeline.align.joints import joint_delays
    from pipeline.lerobot_io import reader
    from pipeline.params import AlignParams, parse_params
    from pipeline.stages import ingest

    if not (real_dir / "kuka_kr300" / "recorded_FF_A_08ms.mat").is_file():
        return None
    axes = [f"A{i}" for i in range(1, 7)]
    common = {"file": "recorded_FF_A_08ms.mat", "format": "mat", "time": "rec.time_cont", "transpose": True}
    streams = [
        {"feature": "action", "field": "rec.ref_pos_deg", "unit": "deg", "names": axes, **common},
        {
            "feature": "observation.state",
            "field": "rec.act_pos_se_deg",
            "unit": "deg",
            "names": axes,
            **common,
        },
    ]
    params = parse_params(
        {
            "ingest": {
                "fps": 250,
                "episodes_dir": str(real_dir),
                "episodes": ["kuka_kr300"],
                "streams": streams,
            }
        }
    )
    settings = AlignParams(max_lag_s=0.5, tip_response=None)
    with tempfile.TemporaryDirectory() as tmp:
        ingest.run(params, Path(tmp) / "ds", Path(tmp) / "i.json")
        dataset = reader.open_dataset(Path(tmp) / "ds")
        cols = reader.columns(dataset, ["action", "observation.state"])
        delays = joint_delays(cols, reader.episode_slices(dataset), axes, settings, dataset.fps, 0)
    keep = ("delay_s", "ci_s", "bootstrap_ci_s", "peak_corr", "consistency", "no_reliable_estimate")
    return {
        "recording": str(real_dir / "kuka_kr300" / "recorded_FF_A_08ms.mat"),
        "align": "align defaults, max_lag_s 0.5 (the README walkthrough)",
        "joints": {a: {k: v for k, v in delays[a].items() if k in keep} for a in ("A1", "A2", "A3")},
    }


def clock_against_truth(align_json: Path, raw_dir: Path) -> dict | None:
    """The committed align.json's tracker clock estimate against the simulator's ground truth."""
    truth_files = sorted(raw_dir.glob("*/ground_truth.json"))
    if not align_json.is_file() or not truth_files:
        return None
    clock = json.loads(align_json.read_text()).get("tracker_clock_offset", {})
    truth_s = json.loads(truth_files[0].read_text())["tracker_clock_offset_s"]
    if clock.get("estimated_offset_s") is None:
        return {"truth_s": truth_s, "estimated_offset_s": None}
    return {
        "align_json": str(align_json),
        "truth_tracker_lead_s": truth_s,
        "estimated_offset_s": clock["estimated_offset_s"],
        "residual_lag_ci_s": clock.get("ci_s"),
        "error_ms": (clock["estimated_offset_s"] + truth_s) * 1e3,
    }


def main(
    lengths: list[int],
    repeat: int,
    trials: int,
    params_path: Path | None = Path("params.yaml"),
    out_dir: Path | str = BENCH_DIR,
) -> dict:
    speed = speed_rows(lengths, repeat)
    print(
        "flexid bench align: cross-correlation of n samples, direct numpy.correlate against FFT (scipy), best of",
        repeat,
    )
    print(f"{'n':>8}{'direct s':>12}{'FFT s':>12}{'direct / FFT':>14}{'max |diff|':>12}{'estimate+CI s':>15}")
    for r in speed:
        print(
            f"{r['n']:>8}{r['direct_s']:>12.5f}{r['fft_s']:>12.5f}{r['ratio']:>14.1f}{r['max_abs_difference']:>12.2e}"
            f"{r['estimate_with_bootstrap_s']:>15.4f}"
        )
    accuracy = accuracy_rows([0.0123, 0.0567, 0.1, 0.137, 0.2905, 0.5], trials)
    print(
        f"accuracy at 100 Hz on 30 s band-limited (1 Hz) signals with 1 % noise, {trials} trials per delay:"
    )
    print(f"{'delay s':>10}{'mean error ms':>15}{'max |error| ms':>16}{'95 % CI covers':>16}")
    for r in accuracy:
        print(
            f"{r['delay_s']:>10.4f}{r['mean_error_ms']:>15.3f}{r['max_abs_error_ms']:>16.3f}{r['ci_coverage']:>16.0%}"
        )
    results: dict = {"speed": speed, "accuracy": accuracy}
    if params_path is not None:
        fractional = fractional_rows(Path(params_path), [0.137, 0.061, 0.213])
        print("fractional delays injected into the simulated rig (13.7, 6.1, 21.3 samples at 100 Hz):")
        print("  same delay on all joints, encoders against the undelayed run's: errors (ms)")
        for r in fractional["same_delay_on_all_joints"]:
            print(f"    {r['injected_samples']:>5.1f} samples, joint {r['joint']}: {r['error_ms']:+.4f}")
        print("  one delay per joint (coupled joints: no pure shift): errors (ms)")
        print(f"{'joint':>8}{'samples':>9}{'vs undelayed':>14}{'vs commands':>13}")
        for r in fractional["one_delay_per_joint"]:
            print(
                f"{r['joint']:>8}{r['injected_samples']:>9.1f}{r['encoders_vs_undelayed_error_ms']:>14.3f}"
                f"{r['commands_shift_error_ms']:>13.3f}"
            )
        results["fractional_simulated"] = fractional
    kuka = kuka_rows(Path("../shared/data/real"))
    if kuka is not None:
        for axis, entry in kuka["joints"].items():
            print(f"KUKA {axis}: {entry}")
        results["kuka_kr300"] = kuka
    clock = clock_against_truth(Path("reports/metrics/align.json"), Path("datasets/raw"))
    if clock is not None:
        print(f"tracker clock: align.json {clock}")
        results["tracker_clock_vs_truth"] = clock
    path = write_bench("align", results, out_dir)
    print(f"wrote {path}")
    return results
