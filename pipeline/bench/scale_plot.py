"""reports/bench/scale.png: the curves of scale.json, one panel per section that has been measured."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.fsutil import atomic_file


def _panels(sections: dict[str, Any]) -> list[tuple[str, Any]]:
    panels = []
    if "ingest" in sections:
        panels.append(("ingest", sections["ingest"]["results"]))
    if "episodes" in sections:
        panels.append(("episodes", sections["episodes"]["results"]))
        if sections["episodes"]["results"].get("lm_memory"):
            panels.append(("lm_memory", sections["episodes"]["results"]["lm_memory"]))
    if "workers" in sections:
        panels.append(("workers", sections["workers"]["results"]))
    return panels


def _ingest(ax, results: dict) -> None:
    rows = results["sizes"]
    mb = [r["log_mb"] for r in rows]
    ax.plot(mb, [r["ingest_s"] for r in rows], "o-", color="C0", label="wall time (s)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("MCAP log size (MB)")
    ax.set_ylabel("ingest wall time (s)", color="C0")
    twin = ax.twinx()
    twin.plot(mb, [r["peak_rss_mb"] for r in rows], "s--", color="C3", label="peak RSS (MB)")
    twin.set_ylabel("peak RSS (MB)", color="C3")
    twin.set_ylim(0, max(r["peak_rss_mb"] for r in rows) * 1.3)
    ax.set_title("ingest: time grows with the log, memory stays flat")


def _episodes(ax, results: dict) -> None:
    for stage, marker in (("align", "o-"), ("fit", "s-")):
        rows = results.get(stage) or []
        if rows:
            ax.plot([r["episodes"] for r in rows], [r["time_s"] for r in rows], marker, label=f"{stage} time")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("episodes")
    ax.set_ylabel("wall time (s)")
    ax.legend()
    ax.set_title("align and fit against the number of episodes")


def _lm_memory(ax, rows: list[dict]) -> None:
    ax.plot([r["chunk_rows"] for r in rows], [r["peak_mb"] for r in rows], "o-", label="measured peak")
    if all("bound_mb" in r for r in rows):
        ax.plot(
            [r["chunk_rows"] for r in rows],
            [r["bound_mb"] for r in rows],
            "k--",
            label="O(chunk·outputs·P + P²)",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("LM Jacobian chunk (rows)")
    ax.set_ylabel("peak memory (MB)")
    ax.legend()
    ax.set_title("the LM trainer's memory follows its chunk")


def _workers(ax, results: dict) -> None:
    names = [n for n in ("simulate", "controller_evaluation", "fit_folds") if n in results]
    width = 0.25
    for k, (key, label) in enumerate(
        (("serial_s", "serial"), ("workers_1_s", "1 worker"), ("workers_2_s", "2 workers"))
    ):
        ax.bar(
            [i + (k - 1) * width for i in range(len(names))],
            [results[n].get(key) or 0 for n in names],
            width,
            label=label,
        )
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("wall time (s)")
    ax.legend()
    ax.set_title("1 against 2 workers on this machine")


def draw(payload: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _panels(payload.get("sections", {}))
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), squeeze=False)
    draw_panel = {"ingest": _ingest, "episodes": _episodes, "lm_memory": _lm_memory, "workers": _workers}
    for ax, (name, results) in zip(axes[0], panels, strict=True):
        draw_panel[name](ax, results)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(
        f"flexid scale on {payload['machine']['cpu_model']}, {payload['machine']['usable_cores']} cores"
    )
    fig.tight_layout()
    with atomic_file(path, "wb") as handle:
        fig.savefig(handle, dpi=110, format="png")
    plt.close(fig)
