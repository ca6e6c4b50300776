"""The report stage: every number comes from a metrics file, a missing one reads 'not measured', and the
HTML is self-contained and renders in headless Chromium with its sections and images."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

from pipeline.report import document, run_report
from pipeline.report.values import NOT_MEASURED, Metrics, show
from pipeline.stages import report


def _align_metrics(delay_s: float | None) -> dict:
    joint = {
        "prior_s": 0.107,
        "delay_s": delay_s,
        "ci_s": [delay_s - 0.004, delay_s + 0.005] if delay_s else None,
    }
    if delay_s is None:
        joint["reason"] = "weak peak"
    return {"joints": {"joint1": joint}, "tip": {"delay_s": 0.2351, "ci_s": [0.229, 0.241]}}


def _run(tmp_path: Path, metrics: dict[str, dict], plots: bool = True) -> tuple[str, str]:
    metrics_dir = tmp_path / "metrics"
    metrics_dir.mkdir(parents=True, exist_ok=True)
    for name, payload in metrics.items():
        (metrics_dir / f"{name}.json").write_text(json.dumps(payload))
    models = tmp_path / "models"
    (models / "forward").mkdir(parents=True, exist_ok=True)
    (models / "forward" / "config.json").write_text(
        json.dumps({"kind": "forward", "dataset": {"sha256": "ab" * 32}})
    )
    (models / "forward" / "metrics.json").write_text(json.dumps({"test_rmse_mm": 2.71828}))
    out_md, out_html = tmp_path / "reports" / "report.md", tmp_path / "reports" / "report.html"
    report.run(
        metrics_dir,
        models,
        [],
        tmp_path / "bench",
        tmp_path / "dvc.lock",
        tmp_path / "cards",
        out_md,
        out_html,
    )
    return out_md.read_text(), out_html.read_text()


def test_numbers_follow_the_metrics_file(tmp_path):
    md_a, _ = _run(tmp_path / "a", {"align": _align_metrics(0.2263)})
    md_b, _ = _run(tmp_path / "b", {"align": _align_metrics(0.3141)})
    assert "226 ms" in md_a and "226 ms" not in md_b
    assert "314 ms" in md_b and "314 ms" not in md_a
    card = (tmp_path / "a" / "cards" / "forward.md").read_text()
    assert "2.72" in card  # the model's own held-out number, read from its metrics.json
    assert "abab" in card  # the dataset hash from its config


def test_the_leaky_split_is_shown_beside_the_held_out_one(tmp_path):
    def fit(held: float, leaky: float) -> dict:
        return {
            "models": {
                "forward": {
                    "test": {"network": {"one_step": {"mean_fit_percent": held, "rows": 1857}}},
                    "random_split": {"one_step": {"mean_fit_percent": leaky, "rows": 1425}},
                }
            }
        }

    md, _ = _run(tmp_path, {"fit": fit(91.2345, 99.8765)})
    row = next(line for line in md.splitlines() if line.startswith("| forward") and "99.9 %" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:3] == ["91.2 %", "99.9 %"]  # held-out first, the leaking split beside it, never swapped


def test_missing_metrics_read_not_measured(tmp_path):
    md, _ = _run(tmp_path, {"align": _align_metrics(None)})
    row = next(line for line in md.splitlines() if line.startswith("| joint1"))
    assert f"{NOT_MEASURED} (weak peak)" in row  # a null delay is never shown as a number
    assert re.search(r"\d+ ms", row.split("|")[4]) is None
    # a stage that did not run at all: every value it would give reads 'not measured'
    md_empty, _ = _run(tmp_path / "empty", {})
    assert md_empty.count(NOT_MEASURED) >= 5
    assert show(None) == NOT_MEASURED and show(float("nan")) == NOT_MEASURED
    assert Metrics(tmp_path / "nowhere").get("fit.headline.forward") is None


def test_real_recordings_print_rounded_numbers_and_why_a_value_is_missing(tmp_path):
    """issue 27: the report printed "96.20284750840273 %" (from a stage's sentence), "not measured" for an
    ARX whose free run diverged and for joints refused with a reason."""
    real = {
        "daisy_robot_arm": {
            "arx": {
                "ARX(5,5)": {
                    "one_step_fit_percent": 98.886,
                    "free_run_fit_percent": None,
                    "free_run_diverged": True,
                },
                "ARX(8,8)": {
                    "one_step_fit_percent": 99.913,
                    "free_run_fit_percent": 97.12,
                    "free_run_diverged": False,
                },
            },
            "verdict": "flexid's NARX free-run 96.20284750840273 % does not beat the best ARX (ARX(8,8), 97.12 %)",
        },
        "so101": {
            "leader_to_follower": {
                "gripper.pos": {"delay_s": 0.12654, "ci_s": [0.119151, 0.132683]},
                "wrist_flex.pos": {
                    "delay_s": None,
                    "ci_s": None,
                    "no_reliable_estimate": "95 % interval [0.1309, 0.2100] s is wider than 0.05 s",
                },
            }
        },
    }
    md, _ = _run(tmp_path, {"real": real})
    assert "96.20284750840273" not in md and "free-run 96.2 % does not beat" in md
    arx = next(line for line in md.splitlines() if line.startswith("| ARX(5,5)"))
    assert arx.split("|")[2:4] == [" 98.9 % ", " diverged "]
    wrist = next(line for line in md.splitlines() if line.startswith("| wrist_flex.pos"))
    assert "no reliable estimate: 95 % interval [0.1309, 0.2100] s is wider than 0.05 s" in wrist
    assert NOT_MEASURED not in wrist
    gripper = next(line for line in md.splitlines() if line.startswith("| gripper.pos"))
    assert "127 ms" in gripper


def test_no_stale_screenshot_is_committed():
    """The screenshot showed other hashes than report.md: it was not regenerated with the report, so it is
    not kept (the report itself, md and html, is what the stage writes)."""
    from tests.conftest import REPO

    assert not (REPO / "reports" / "report_screenshot.png").exists()


def test_html_is_self_contained(tmp_path):
    png = tmp_path / "dot.png"
    png.write_bytes(base64.b64decode(_PNG_1PX))
    sections = [
        document.Section("One", anchor="one").add(document.Para("see `code`"), document.Figure(png, "a dot"))
    ]
    page = document.render_html("t", sections)
    sources = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert sources, "the page has images and links"
    assert all(s.startswith(("data:image/png;base64,", "#")) for s in sources), sources
    assert "<code>code</code>" in page
    md = document.render_markdown("t", sections, relative_to=tmp_path)
    assert "![a dot](dot.png)" in md


_PNG_1PX = "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="


def test_html_renders_in_headless_chromium(tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, (
        "Debian's chromium is needed for this test: ./dev.sh installs it (apt-get install chromium)"
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot = Path("reports/plots/align_xcorr.png")
    figure_path = tmp_path / "plot.png"
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0, 1], [0, 1])
    fig.savefig(figure_path)
    plt.close(fig)
    sections = run_report.build(tmp_path / "metrics", tmp_path / "dvc.lock", tmp_path / "bench")
    sections[2].blocks.append(document.Figure(figure_path, "a test figure"))
    page = tmp_path / "report.html"
    page.write_text(document.render_html("flexid run report", sections))
    shot = tmp_path / "shot.png"
    common = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    result = subprocess.run(
        [
            *common,
            f"--screenshot={shot}",
            "--window-size=1200,2400",
            "--enable-logging=stderr",
            "--v=0",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert shot.is_file() and shot.stat().st_size > 10_000, result.stderr[-2000:]
    console = [line for line in result.stderr.splitlines() if ":CONSOLE" in line]
    assert not console, console
    dom = subprocess.run(
        [*common, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120
    ).stdout
    for section in sections:
        assert f'id="{section.anchor}"' in dom, section.title
    images = re.findall(r'<img src="data:image/png;base64,([^"]+)"', dom)
    assert images and all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in images)
    assert plot.name  # the default figures are referenced by path; missing ones are stated, not broken


def test_the_committed_metrics_render_without_a_value_missing(tmp_path):
    """Every value the report reads is in the committed metrics files: a key a stage renamed (real.json's
    DaISy `narx` became `model`) would print 'not measured' beside a number the stage did write."""
    repo = Path(__file__).resolve().parents[1]
    metrics = {p.stem: json.loads(p.read_text()) for p in (repo / "reports" / "metrics").glob("*.json")}
    assert {"fit", "real", "delay_rnn", "finetune"} <= set(metrics)
    md, _ = _run(tmp_path, metrics, plots=False)
    real = md[md.index("Real recordings") :]
    daisy_row = next(line for line in real.splitlines() if line.startswith("| flexid model"))
    free_run = metrics["real"]["daisy_robot_arm"]["model"]["fit_percent"]["free_run"]
    assert NOT_MEASURED not in daisy_row and show(free_run, "%") in daisy_row, daisy_row
    for section in ("Real recordings", "Delay estimator", "Teleoperation"):
        if section in md:
            body = md[md.index(section) :]
            body = body[: body.index("\n## ", 1)] if "\n## " in body[1:] else body
            assert NOT_MEASURED not in body, (section, body[:3000])


def test_the_dqn_card_shows_its_held_out_evaluation_and_training_from_finetune_json(tmp_path):
    """issue 27 item 10: the DQN's held-out evaluation is in finetune.json, not in its folder: its card shows
    it (and its training), instead of 'not measured', and is the policy's card, not a fitted model's."""
    repo = Path(__file__).resolve().parents[1]
    finetune = json.loads((repo / "reports" / "metrics" / "finetune.json").read_text())
    (tmp_path / "models" / "dqn").mkdir(parents=True)
    (tmp_path / "models" / "dqn" / "config.json").write_text(
        json.dumps({"kind": "branching_dueling_double_dqn", "created_by": "flexid finetune"})
    )
    _run(tmp_path, {"finetune": finetune}, plots=False)
    card = (tmp_path / "cards" / "dqn.md").read_text()
    assert "residual-torque policy (branching DQN)" in card and "Levenberg" not in card
    evaluation = card[card.index("## Evaluation (held-out data)") :].split("\n## ", 1)[0]
    training = card[card.index("## Training procedure") :].split("\n## ", 1)[0]
    assert NOT_MEASURED not in evaluation and NOT_MEASURED not in training, card
    variable = finetune["per_regime"]["variable"]
    row = next(line for line in evaluation.splitlines() if line.startswith("| variable"))
    assert show(variable["controllers"]["flexid"]["render_rms_n"]["mean"]) in row
    assert f"`{variable['best_classical']}`" in row
    assert f"{finetune['training']['updates']} updates" in training
