"""The package's floors, drawn from its imports: no import circle, and no module importing a floor above it.

The layers, lowest first (a module may import its own layer's rooms where the table below allows it, and any
room of a lower layer; never one above):

0. base: the package itself, errors, fsutil, manifest, config, logs, parallel, child_process, assets, commands (the
   command declarations are data: they name the functions they call as strings, and import only config);
   a base module may import any other (the circle check keeps them apart);
1. params: the schema of params.yaml;
2. library rooms: lerobot_io, sources, ingestion, sim, delay, align, nn, evaluation, rl, artifacts, report, sweep (which
   library room may import which: LIBRARY below, drawn from what the code does and why);
3. stages, and bench beside them (a bench may run a stage; a stage never imports a bench);
4. cli: the command line, built on all of the above and imported by none.

A room is a top-level module or package of `pipeline/`; every import counts, a function's lazy import too (it
is the same dependency, paid later). Imports are read from the source (ast), not by importing it.
"""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

PIPELINE = Path(__file__).resolve().parents[1] / "pipeline"

LAYERS: dict[str, int] = {
    **dict.fromkeys(
        (
            "pipeline",
            "errors",
            "fsutil",
            "manifest",  # the outputs' sha256 manifests: written by fsutil's swap, read by every reader
            "config",
            "logs",
            "parallel",
            "child_process",
            "commands",
            "assets",
        ),
        0,
    ),
    "params": 1,
    **dict.fromkeys(
        (
            "lerobot_io",
            "sources",
            "ingestion",
            "sim",
            "delay",
            "align",
            "nn",
            "evaluation",
            "rl",
            "artifacts",
            "report",
            "sweep",
        ),
        2,
    ),
    "stages": 3,
    "bench": 3,
    "cli": 4,
}

# Which room of the same layer a room may import (any lower layer is allowed, no higher one).
SAME_LAYER: dict[str, set[str]] = {
    "lerobot_io": set(),  # LeRobot v3 reading and writing: knows no source format and no model
    "sources": {"lerobot_io"},  # readers of raw formats; a LeRobot dataset is one of them
    "ingestion": {"sources", "lerobot_io"},  # ingest's planning, workers, spill and provenance over sources
    "sim": {
        "sources",
        "delay",
        "lerobot_io",
    },  # the simulated sensors emit what sources' units read; teleop's estimators
    "delay": set(),  # the link: its channel model (delay.network), real round-trip traces, the estimators
    "align": {
        "sim",
        "lerobot_io",
    },  # delays from arrays; the rig's rigid kinematics (sim.kinematics); episode
    # shifting writes the aligned dataset's frames in lerobot_io's shape
    # the delay GRU builds on the baselines it corrects; the rig's rigid kinematics (sim.kinematics) are a
    # feature transform of nn.features, the model align and export use
    "nn": {"delay", "sim"},
    # the evaluation protocol of fitted models; a leave-one-episode-out fold re-aligns its episodes with the
    # delays align estimated without its test episode (align.shift, the frames align itself writes)
    "evaluation": {"nn", "lerobot_io", "align"},
    "rl": {"sim", "delay", "nn"},  # the DQN in the simulated teleop loop with the delay estimator
    "artifacts": {
        "nn",
        "rl",
        "sim",
        "delay",
        "lerobot_io",
        "evaluation",
    },  # the exported models, and the closed loop that gates them
    "report": {"nn", "evaluation"},  # cards and the run report read model folders
    "sweep": {"lerobot_io"},  # Tune trials run offline (lerobot_io.writer.offline_environment)
    "stages": set(),
    "bench": {"stages"},
}

STAGE_LINES_TOTAL_MAX = 2000
STAGE_MODULE_LINES_MAX = 220


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PIPELINE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(path): path for path in sorted(PIPELINE.rglob("*.py"))}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of the package that `name` imports: `from pipeline.x import y` is pipeline.x.y where that is
    a module, else pipeline.x; a relative import is resolved against the module's package."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pipeline import config` imports the module pipeline.config; `from pipeline.params import
            # Params` imports pipeline.params (the longest prefix that is a module, below)
            targets = [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` (its nodes in order, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_every_room_has_a_layer():
    rooms = {_room(m) for m in _modules()}
    unplaced = sorted(rooms - set(LAYERS))
    assert not unplaced, f"pipeline rooms without a layer in tests/test_layers.py: {unplaced} (add each)"


def test_no_import_circle_between_modules():
    circle = _cycle(_graph())
    assert circle is None, "import circle: " + " → ".join(circle)


def test_no_import_circle_between_rooms():
    rooms: dict[str, set[str]] = {}
    for module, imported in _graph().items():
        rooms.setdefault(_room(module), set()).update(_room(i) for i in imported if _room(i) != _room(module))
    circle = _cycle(rooms)
    if circle is not None:
        graph = _graph()
        edges = [
            f"{a} → {b}: "
            + ", ".join(
                sorted(m for m, imported in graph.items() if _room(m) == a and b in map(_room, imported))
            )
            for a, b in itertools.pairwise(circle)
        ]
        raise AssertionError(
            "import circle between rooms (packages): " + " → ".join(circle) + "\n  " + "\n  ".join(edges)
        )


def test_no_module_imports_a_higher_layer():
    wrong = []
    for module, imported in sorted(_graph().items()):
        room = _room(module)
        for target in sorted(imported):
            other = _room(target)
            if other == room or other not in LAYERS or room not in LAYERS:
                continue  # within a room; an unplaced room fails test_every_room_has_a_layer
            if LAYERS[other] > LAYERS[room]:
                wrong.append(f"{module} (layer {LAYERS[room]}) imports {target} (layer {LAYERS[other]})")
            elif LAYERS[other] == LAYERS[room] > 0 and other not in SAME_LAYER.get(room, set()):
                wrong.append(
                    f"{module} imports {target}: {room} may not import {other} (tests/test_layers.py)"
                )
    assert not wrong, "imports against the layers:\n  " + "\n  ".join(wrong)


def test_the_layer_checks_see_a_back_import(tmp_path, monkeypatch):
    """The checks themselves: a library module that imports the CLI, and a circle, are both reported."""
    modules = {"pipeline.cli": Path("cli.py"), "pipeline.sweep.run": Path("run.py")}
    fake = tmp_path / "run.py"
    fake.write_text("def trial():\n    from pipeline.cli import build_parser\n")
    assert _imports("pipeline.sweep.run", fake, modules) == {"pipeline.cli"}
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_stages_are_thin():
    lines = {
        path.name: len(path.read_text(encoding="utf-8").splitlines())
        for path in sorted((PIPELINE / "stages").glob("*.py"))
    }
    total = sum(lines.values())
    assert total < STAGE_LINES_TOTAL_MAX, (
        f"pipeline/stages/ holds {total} lines (at most {STAGE_LINES_TOTAL_MAX})"
    )
    fat = {name: n for name, n in lines.items() if n > STAGE_MODULE_LINES_MAX}
    assert not fat, (
        f"stage modules over {STAGE_MODULE_LINES_MAX} lines (move the algorithm to its room): {fat}"
    )
