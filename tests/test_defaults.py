"""One set of defaults (issue 22 item 6): a key left out of a parameter file takes the value params.yaml
writes for it, so the same experiment gives the same result whether a user writes a key or not, and
`flexid params --defaults` prints that one set."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from pipeline.errors import ParamsError
from pipeline.params import load_raw, parse_params
from pipeline.params.load import default_rows, describe

ROOT = Path(__file__).resolve().parents[1]


def _key_paths(node, prefix=()):
    """Every key path inside the sections of params.yaml, through nested mappings. Not a whole section (a
    section left out is a stage not configured, None), and not the keys of list items: an item of
    `fit.models` or `ingest.streams` is data, whose own keys have the defaults of a single entry (a
    model's input taps [0]); the lists themselves are keys, and their defaults are checked."""
    for key, value in node.items():
        path = (*prefix, key)
        if prefix:
            yield path
        if isinstance(value, dict):
            yield from _key_paths(value, path)


def _without(raw: dict, path: tuple) -> dict:
    out = copy.deepcopy(raw)
    node = out
    for part in path[:-1]:
        node = node[part]
    del node[path[-1]]
    return out


def test_leaving_out_any_key_of_params_yaml_gives_the_same_parameters():
    """Each key inside a section of params.yaml in turn (and inside sub-sections, fit.lm.time_s) is
    removed: the file either refuses (a key without a default) or validates to exactly the parameters of
    the whole file. A default that differs from params.yaml's (fit.lm.time_s 120
    against 3600 was one, the hidden size 20 against 10 another) fails here, naming the key."""
    raw = load_raw(ROOT / "params.yaml")
    whole = parse_params(raw)
    checked, required, differing = 0, 0, []
    for path in _key_paths(raw):
        try:
            without = parse_params(_without(raw, path))
        except ParamsError:
            required += 1
            continue
        checked += 1
        if without != whole:
            differing.append(".".join(str(p) for p in path))
    assert not differing, f"pydantic defaults differ from params.yaml at {differing}"
    assert checked > 150 and required > 0  # the walk reached the leaves, and some keys are required


def test_the_defaults_table_lists_params_yaml_values():
    rows = {key: shown for key, shown, _ in default_rows()}
    assert rows["fit.lm.time_s"] == "3600.0"
    assert rows["fit.network.hidden"] == "[10]"
    assert rows["fit.search.structures"] == '["linear", "network", "linear+network"]'
    assert rows["rig.links.name"] == "(required)"
    # params.yaml differs from the defaults nowhere; an overlay says where it does
    assert describe(ROOT / "params.yaml") == [
        f"{ROOT / 'params.yaml'}: valid; keys that differ from the defaults (flexid params --defaults):"
    ]
    smoke = "\n".join(describe(ROOT / "params.smoke.yaml"))
    assert "fit.lm.epochs: 40 (default 100)" in smoke


@pytest.mark.parametrize("argv", [["params", "--defaults"]])
def test_flexid_params_defaults_prints_the_table(argv, capsys):
    from pipeline import cli

    cli.main(argv)
    out = capsys.readouterr().out
    assert "fit.lm.time_s" in out and "3600.0" in out
