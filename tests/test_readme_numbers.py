"""Every number the README quotes with a citation is the value in the file it cites (issue 27, item 10), and
the check and its rewrite are not vacuous. After a rerun changes the metrics,
`python -m pipeline.report.readme_numbers --write` rewrites the cited numbers from their files."""

from __future__ import annotations

import json
import subprocess
import sys

from pipeline.report import readme_numbers
from tests.conftest import REPO

# the README's result sections quote these files; each must carry citations (a section whose numbers were
# left uncited would not be checked)
CITED_FILES = {
    "reports/metrics/simulate.json",
    "reports/metrics/align.json",
    "reports/metrics/fit.json",
    "reports/metrics/real.json",
    "reports/metrics/teleop.json",
    "reports/metrics/export.json",
    "reports/metrics/delay_rnn.json",
    "reports/metrics/finetune.json",
    "reports/bench/align.json",
    "reports/bench/simulate.json",
    "reports/bench/walkthrough.json",
}


def test_every_cited_number_is_the_value_in_its_file():
    found, problems = readme_numbers.check(REPO / "README.md", REPO)
    assert not problems, (
        "README numbers disagree with their files (rewrite them: "
        "python -m pipeline.report.readme_numbers --write):\n" + "\n".join(problems)
    )
    assert len(found) >= 200
    assert {c.file for c in found} >= CITED_FILES


def test_the_numbers_issue_27_found_wrong_are_cited():
    text = (REPO / "README.md").read_text()
    cited = {(c.file, c.key) for c in readme_numbers.citations(text)}
    # SO-101: four joints measured, two refused (not "127–154 ms on five joints")
    assert ("reports/metrics/real.json", "so101/leader_to_follower/gripper.pos/delay_ms") in cited
    assert "127–154 ms on five joints" not in text
    # the contour's force error per episode (not "2.5 / 2.8 / 5.7 N")
    assert ("reports/metrics/teleop.json", "episodes/contour_burst_00/force_rms_error_n") in cited
    assert (
        "reports/bench/align.json",
        "results/fractional_simulated/one_delay_per_joint/2/commands_shift_error_ms",
    ) in cited
    # the export stage's cost is in no file: no figure is quoted for it
    assert "28–44 s wall" not in text


def test_a_wrong_number_a_wrong_key_and_a_null_are_each_caught(tmp_path):
    (tmp_path / "m.json").write_text(json.dumps({"a": {"b.c": [0.0123456, None]}, "d": -0.0072}))
    readme = tmp_path / "README.md"
    readme.write_text(
        "ok 12.35<!-- cite m.json a/b.c/0 ×1000 --> ms, minus −7.2<!-- cite m.json d ×1000 --> ms;\n"
        "wrong 12.4<!-- cite m.json a/b.c/0 ×1000 -->; missing 1.0<!-- cite m.json a/x -->;\n"
        "null 2.0<!-- cite m.json a/b.c/1 -->; no file 3<!-- cite nowhere.json a -->\n"
    )
    found, problems = readme_numbers.check(readme, tmp_path)
    assert len(found) == 6 and len(problems) == 4, problems
    assert problems[0].startswith("README.md:2: 12.4 (m.json a/b.c/0)") and problems[0].endswith("says 12.3")
    assert "'x' not under a" in problems[1]
    assert "README.md:3: 2.0" in problems[2] and "not a finite number" in problems[2]
    assert "nowhere.json" in problems[3]
    # the rewrite puts the file's value in at the decimals the number is written with; the others stay
    assert readme_numbers.rewrite(readme, tmp_path) == 1
    text = readme.read_text()
    assert "wrong 12.3<!--" in text and "ok 12.35<!--" in text and "minus −7.2<!--" in text
    assert "missing 1.0<!--" in text and "null 2.0<!--" in text


def test_the_rewrite_follows_the_file(tmp_path):
    (tmp_path / "m.json").write_text(json.dumps({"x": 0.2791, "y": -0.0129}))
    readme = tmp_path / "README.md"
    readme.write_text(
        "lag 0.279<!-- cite m.json x --> s, offset −13<!-- cite m.json y ×1000 --> ms, plain 0.279 s\n"
    )
    (tmp_path / "m.json").write_text(json.dumps({"x": 0.2836, "y": -0.0141}))  # a rerun moved them
    assert readme_numbers.check(readme, tmp_path)[1]  # now stale
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.report.readme_numbers", "--readme", str(readme), "--write"],
        capture_output=True,
        text=True,
    )
    # the cited numbers are rewritten; the plain one is left as it is and named as uncited (exit 1)
    assert done.returncode == 1 and "README.md:1: 0.279 has no citation" in done.stderr, done.stderr
    assert readme.read_text() == (
        "lag 0.284<!-- cite m.json x --> s, offset −14<!-- cite m.json y ×1000 --> ms, plain 0.279 s\n"
    )
    assert readme_numbers.check(readme, tmp_path)[1] == []


def test_the_readme_lists_every_parameter_default_as_flexid_params_prints_it():
    """issue 27 item 1: one defaults table, printed by `flexid params --defaults` and in the README."""
    from pipeline.params.load import default_rows

    text = (REPO / "README.md").read_text()
    assert text.count(readme_numbers.DEFAULTS_BEGIN) == 1 and text.count(readme_numbers.DEFAULTS_END) == 1
    block = text[text.index(readme_numbers.DEFAULTS_BEGIN) : text.index(readme_numbers.DEFAULTS_END)]
    assert block + readme_numbers.DEFAULTS_END == readme_numbers.defaults_block(), (
        "README.md's defaults table is out of date: python -m pipeline.report.readme_numbers --write"
    )
    shown = dict(row[:2] for row in default_rows())
    # the keys a new user's own params file got wrong (issue 27): the README gives params.yaml's values
    for key in ("fit.lm.time_s", "fit.network.hidden", "ingest.fps", "evaluate.seen"):
        assert f"| `{key}` | `{shown[key]}` |" in block


def test_no_decimal_in_the_readme_prose_goes_uncited():
    """issue 27 item 10: a number the README's prose or tables quote is cited (or on the short allow-list with
    its reason), so 'every number the README quotes is checked' holds for every decimal, not only the cited."""
    uncited = readme_numbers.uncited_decimals((REPO / "README.md").read_text())
    assert not uncited, "uncited decimals (cite them: README.md's convention, or remove them):\n" + "\n".join(
        f"README.md:{line}: {number}: {context[:100]}" for line, number, context in uncited
    )
    assert len(readme_numbers.ALLOWED) <= 5 and all(reason for _, reason in readme_numbers.ALLOWED)


def test_an_uncited_decimal_is_found_wherever_prose_holds_it():
    text = (
        "The tip lags by 0.279.\n"  # at a sentence's end
        "| a table | 2.5 N |\n"
        "cited 0.28<!-- cite m.json x --> s, and in code `fps: 0.25` and\n"
        "```bash\nflexid fit --lr 0.01\n```\n"
        "<!-- x: generated by `flexid y` -->\n| 1.5 |\n<!-- /x -->\n"
        "Python 3.11 and format 1.23, version 0.4.4, a drive of 1.6e-4 N·m/rad\n"
    )
    found = readme_numbers.uncited_decimals(text)
    assert [(line, number) for line, number, _ in found] == [(1, "0.279"), (2, "2.5"), (10, "1.6e-4")]


def test_yaml_python_and_slash_keys_are_citable_and_checked(tmp_path):
    (tmp_path / "p.yaml").write_text("fit:\n  lm:\n    mu_dec: 0.1\nsim:\n  offset_s: 0.0137\n")
    (tmp_path / "seeds.py").write_text(
        "import numpy as np\nSEED = {'lead_s': [0.28, 0.29]}\nLEVELS = np.array([0.5])\n"
        "class Config:\n    jump_at_s: float = 1.5\n"
    )
    (tmp_path / "m.json").write_text(json.dumps({"reports/metrics/fit.json": {"a": {"mean": 3.443}}}))
    readme = tmp_path / "README.md"
    readme.write_text(
        "mu 0.1<!-- cite p.yaml fit/lm/mu_dec -->, offset −13.7<!-- cite p.yaml sim/offset_s ×-1000 --> ms,\n"
        "leads 0.29<!-- cite seeds.py SEED/lead_s/1 -->, jump 1.5<!-- cite seeds.py Config/jump_at_s -->,\n"
        "error 3.44<!-- cite m.json reports/metrics/fit.json/a/mean --> mm, spring 1.6e-4<!-- cite p.yaml sim/offset_s ×0.01168 -->\n"
        "wrong 0.30<!-- cite seeds.py SEED/lead_s/1 -->; computed 0.5<!-- cite seeds.py LEVELS/0 -->\n"
    )
    found, problems = readme_numbers.check(readme, tmp_path)
    assert len(found) == 8 and len(problems) == 2, problems
    assert problems[0].startswith("README.md:4: 0.30") and problems[0].endswith("the file says 0.29")
    assert "'LEVELS' not under (the top)" in problems[1]


def test_params_yaml_comments_state_no_number_they_do_not_cite():
    problems = readme_numbers.comment_decimal_problems(REPO / "params.yaml", REPO)
    assert not problems, "\n".join(problems)


def test_a_comment_number_is_its_key_s_a_seed_s_or_a_named_metric_s(tmp_path):
    (tmp_path / "reports" / "metrics").mkdir(parents=True)
    (tmp_path / "reports" / "metrics" / "export.json").write_text(json.dumps({"gate": {"rigid_mm": 25.47}}))
    for source, _ in readme_numbers.SEED_SOURCES:
        (tmp_path / source).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / source).write_text((REPO / source).read_text())
    params = tmp_path / "params.yaml"
    params.write_text(
        "a:\n"
        "  gain: 3.45                 # P loop: 3.45 1/s, lag ≈ 1/Kv = 0.29 s, the seed's lead\n"
        "  stiff: [2.0e4, 8.0e3]      # 8e3 on the elbow; the tip moves 0.5 mm\n"
        "  # a section comment about the keys below: 0.15 m\n"
        "  circle: {radius_m: 0.15}\n"
        "  limit_mm: 6.9              # rigid IK 25.47 mm (export.json gate), 24.7 in Z\n"
        "  items:\n"
        "    - name: fine             # levels of 0.05 N·m, `dvc exp run -S a.x=0.7`\n"
        "      levels: [0.05]\n"
        "  lag_s: 0.3                 # 0.29 s, without the word that makes it a quote\n"
    )
    problems = readme_numbers.comment_decimal_problems(params, tmp_path)
    assert [p.split(" is in")[0] for p in problems] == [
        "params.yaml:3: 0.5",
        "params.yaml:6: 24.7",
        "params.yaml:10: 0.29",
    ], problems
